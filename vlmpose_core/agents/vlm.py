"""Any VLM through litellm: the agent behind every non-built-in model name.

One :meth:`LiteLLMAgent.answer` call is one loop role's question. It builds an
OpenAI-format chat (system prompt; one user message holding the context memory as
text, the filled prompt, then the numbered images as data URLs), sends it through
``litellm.completion`` and parses the answer with :func:`vlmpose_core.engine.answers.parse_answer`.

Reliability:

- transport failures (timeouts, HTTP 429, 5xx, connection errors: nothing listening, or a
  connection the server closed in the middle of its answer) are retried up to
  ``max_retries`` times with exponential backoff (``retry_base_seconds`` * 2**n, a little
  jitter), waiting what ``Retry-After`` says when the server sends it (capped at
  ``max_retry_after``); other HTTP errors (401, 403, 404, 400) fail at once;
- every answer enters through :func:`vlmpose_core.engine.answers.answer_text`: valid Unicode (a
  lone surrogate becomes U+FFFD), cut to 64 k characters with the cut noted; that text is
  what is parsed, cached, returned as ``raw`` and quoted back in a re-ask;
- an answer that does not parse (or holds two different JSON objects) is re-asked up to
  ``max_reasks`` times: the bad answer goes back as an assistant message and the
  validation error as a user message;
- a request that cannot be encoded (text that is not valid Unicode) fails at once, never
  sent and not retried;
- when either gives up, a :class:`~vlmpose_core.errors.StepError` with one line says what
  failed; its ``attempts`` attribute holds every :class:`Attempt` made for the step.

Keys come only from the environment: ``api_key_env`` names the variable, which is read
at each call and never kept on the agent, written anywhere, or put into an error text.
With ``api_base`` and no ``api_key_env`` a placeholder key is sent (local servers such as
vLLM, Ollama or LM Studio ignore it), so a real OpenAI key is never sent to them.

Image cap (``max_images``): when a request has more images than the cap, an evenly
spaced subset is sent (always including the first image) and the prompt says which
numbers were left out; answers naming a left-out image are re-asked.

Structured output (``structured_output="auto"``): a JSON-schema ``response_format`` from
:func:`vlmpose_core.engine.answers.response_schema` when ``litellm.supports_response_schema``
says the model has it, never for ``openai/<name>`` (and other local prefixes) on an
``api_base``; a 400/422 that names the response format turns it off for this agent and
the call is repeated as plain-text JSON. Either way the answer goes through the same
lenient parser. ``reasoning_effort`` is sent only where litellm lists it as supported.

Tokens and cost come from litellm's usage and cost map (``None`` when the server sent no
usage or litellm has no price for the model). With ``cache_dir`` an identical call is
answered from disk: ``Attempt.cached`` is True, ``cost_usd`` 0.0, tokens as first recorded.

litellm is imported lazily (first call), after :mod:`vlmpose_core.offline` made it use
its bundled cost map, so importing this module costs nothing and contacts no host.
"""

from __future__ import annotations

import base64
import email.utils
import io
import logging
import math
import os
import random
import re
import time
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from typing import Any, Literal

import numpy as np

from vlmpose_core import offline
from vlmpose_core.engine.answers import AnswerError, answer_text, parse_answer, response_schema
from vlmpose_core.errors import StepError, VlmposeError
from vlmpose_core.secrets import check_api_key_env, redact
from vlmpose_core.engine.agent import AgentReply, AgentRequest, Attempt, ImageInput
from vlmpose_core.agents.cache import CachedAnswer, ResponseCache

log = logging.getLogger("vlmpose.vlm")

PLACEHOLDER_KEY = "no-key"
"""Sent as the key to an ``api_base`` server when no ``api_key_env`` is given."""
PNG_COMPRESS_LEVEL = 4
"""zlib level for PNG images: a balance of upload size and encoding time (~25 ms per 1024^2 render)."""
MAX_BACKOFF_SECONDS = 30.0
_LOCAL_PREFIXES = ("openai/", "hosted_vllm/", "lm_studio/", "ollama/", "ollama_chat/")

StructuredOutput = Literal["auto", "on", "off"]


@lru_cache(maxsize=1)
def _litellm() -> Any:
    """litellm, imported on first use with vlmpose's offline defaults in force."""
    offline.ensure_offline_defaults()
    import litellm

    litellm.suppress_debug_info = True  # no "Give Feedback / Get Help" banners on errors
    litellm.telemetry = False
    return litellm


@lru_cache(maxsize=None)
def _template(name: str) -> str:
    return resources.files("vlmpose_prompts").joinpath(name).read_text(encoding="utf-8").strip()


@dataclass
class _CallResult:
    text: str
    prompt_tokens: int | None
    completion_tokens: int | None
    cost_usd: float | None
    retries: int
    seconds: float
    cached: bool = False


class _TransportFailure(Exception):
    """A call that failed for good; ``text`` is one line for the user, ``retries`` made."""

    def __init__(self, text: str, retries: int, seconds: float) -> None:
        super().__init__(text)
        self.text, self.retries, self.seconds = text, retries, seconds


class LiteLLMAgent:
    """A VLM reached through litellm (``name`` is a litellm model name, DESIGN.md).

    api_base : OpenAI-compatible server URL (vLLM, LM Studio, ...), e.g. ``http://127.0.0.1:8000/v1``.
    api_key_env : name of the environment variable holding the key (None: litellm's
        provider default such as ``OPENAI_API_KEY``; a placeholder for ``api_base`` servers).
    timeout : seconds per HTTP call. max_retries : transport retries per call.
    max_reasks : re-asks after an answer that does not parse.
    image_format : ``"png"`` or ``"jpeg"`` (with ``jpeg_quality`` 1-100).
    max_image_side : downscale images whose longer side exceeds this (pixels).
    max_images : at most this many images per call (see the module docstring).
    reasoning_effort : passed through where litellm says the model supports it.
    structured_output : ``"auto"`` (JSON-schema ``response_format`` when litellm knows the
        provider supports it; plain-text JSON for ``openai/<name>`` + ``api_base`` servers),
        ``"on"`` (always send it), ``"off"`` (never).
    cache_dir : directory of an on-disk :class:`ResponseCache` (None: no cache).
    retry_base_seconds, max_retry_after : backoff base and cap on a server's Retry-After.
    Other keyword options (meant for other agents) are ignored.
    """

    def __init__(self, name: str, *, api_base: str | None = None, api_key_env: str | None = None,
                 timeout: float = 120.0, max_retries: int = 3, max_reasks: int = 2,
                 image_format: Literal["png", "jpeg"] = "png", jpeg_quality: int = 90,
                 max_image_side: int | None = None, max_images: int | None = None,
                 reasoning_effort: str | None = None, structured_output: StructuredOutput | bool = "auto",
                 cache_dir: str | os.PathLike[str] | None = None, retry_base_seconds: float = 1.0,
                 max_retry_after: float = 60.0, **ignored: Any) -> None:
        if not isinstance(name, str) or not name.strip():
            raise VlmposeError("the model name is empty; give a litellm model name such as 'gpt-5.2' "
                               "or 'openai/<served-name>' with --api-base")
        self.name = name.strip()
        self.api_base = api_base or None
        check_api_key_env(api_key_env)  # never repeats the value: it may be a key pasted by mistake
        if api_key_env is not None and not os.environ.get(api_key_env):
            raise VlmposeError(f"environment variable {api_key_env} is not set; export it with the API key "
                               f"for {self.name} (keys are read only from the environment)")
        self.api_key_env = api_key_env
        self.timeout = _positive(timeout, "timeout", float)
        self.max_retries = _count(max_retries, "max_retries")
        self.max_reasks = _count(max_reasks, "max_reasks")
        fmt = str(image_format).lower().replace("jpg", "jpeg")
        if fmt not in ("png", "jpeg"):
            raise VlmposeError(f"image format must be 'png' or 'jpeg', got {image_format!r}")
        self.image_format = fmt
        if not isinstance(jpeg_quality, int) or not 1 <= jpeg_quality <= 100:
            raise VlmposeError(f"JPEG quality must be an integer from 1 to 100, got {jpeg_quality!r}")
        self.jpeg_quality = jpeg_quality
        self.max_image_side = None if max_image_side is None else _positive(max_image_side, "max_image_side", int)
        self.max_images = None if max_images is None else _positive(max_images, "max_images", int)
        self.reasoning_effort = reasoning_effort or None
        if isinstance(structured_output, bool):
            structured_output = "on" if structured_output else "off"
        if structured_output not in ("auto", "on", "off"):
            raise VlmposeError(f"structured output must be 'auto', 'on' or 'off', got {structured_output!r}")
        self.structured_output: StructuredOutput = structured_output
        self.cache = ResponseCache(cache_dir) if cache_dir else None
        self.retry_base_seconds = float(retry_base_seconds)
        self.max_retry_after = float(max_retry_after)
        self._schema_rejected = False
        self._reasoning_ok: bool | None = None

    def __repr__(self) -> str:  # never shows a key
        return f"LiteLLMAgent({self.name!r}, api_base={self.api_base!r}, api_key_env={self.api_key_env!r})"

    # -- the Agent protocol ---------------------------------------------------------
    def answer(self, request: AgentRequest) -> AgentReply:
        """Ask the model, re-asking on answers that do not parse; raises StepError when it gives up."""
        messages, kept = self.build_messages(request)
        response_format = self._response_format(request.kind)
        attempts: list[Attempt] = []
        for _ in range(self.max_reasks + 1):
            try:
                call = self._call(messages, response_format)
            except _TransportFailure as exc:
                attempts.append(Attempt(raw="", error=exc.text, seconds=exc.seconds, retries=exc.retries))
                raise _step_error(f"{request.role} step failed: {exc.text}", attempts) from None
            attempt = Attempt(raw=call.text, seconds=call.seconds, prompt_tokens=call.prompt_tokens,
                              completion_tokens=call.completion_tokens, cost_usd=call.cost_usd,
                              retries=call.retries, cached=call.cached)
            attempts.append(attempt)
            try:
                parsed = parse_answer(request.kind, call.text, request.limits)
                _check_kept(parsed, kept, len(request.images))
            except AnswerError as exc:
                attempt.error = _one_line(str(exc))
                messages = messages + [
                    {"role": "assistant", "content": call.text.strip() or "(empty answer)"},
                    {"role": "user", "content": _template("vlm_reask.txt").format(error=attempt.error)},
                ]
                continue
            return AgentReply(answer=parsed, raw=call.text, attempts=attempts, model=self.name)
        n = len(attempts)
        raise _step_error(f"{request.role} step failed: {self.name} gave no usable answer in {n} "
                          f"{'try' if n == 1 else 'tries'} (last problem: {attempts[-1].error}); "
                          "try again, raise the re-ask limit or use a stronger model", attempts)

    # -- messages -----------------------------------------------------------------
    def build_messages(self, request: AgentRequest) -> tuple[list[dict[str, Any]], tuple[int, ...]]:
        """OpenAI-format messages for ``request`` and the image numbers actually attached."""
        images = list(request.images)
        kept = _select_images(images, self.max_images)
        text = request.user
        if request.memory:
            turns = "\n".join(f"- [{t.role}] {_one_line(t.text)}" for t in request.memory)
            text = _template("vlm_memory.txt").format(turns=turns) + "\n" + text
        if len(kept) < len(images):
            dropped = [im.number for im in images if im.number not in kept]
            text += "\n\n" + _template("vlm_images_dropped.txt").format(
                kept=_numbers(kept), dropped=_numbers(dropped), limit=self.max_images)
        content: list[dict[str, Any]] = [{"type": "text", "text": text}]
        for im in images:
            if im.number in kept:
                content.append({"type": "image_url", "image_url": {"url": self.encode_image(im)}})
        messages: list[dict[str, Any]] = []
        if request.system.strip():
            messages.append({"role": "system", "content": request.system})
        messages.append({"role": "user", "content": content})
        return messages, tuple(kept)

    def encode_image(self, image: ImageInput) -> str:
        """``data:image/...;base64,...`` URL of one image (downscaled and encoded as configured)."""
        from PIL import Image

        pixels = np.asarray(image.pixels)
        if pixels.dtype != np.uint8 or pixels.ndim != 3 or pixels.shape[2] not in (3, 4):
            raise VlmposeError(f"image {image.number} must be (H, W, 3) uint8 RGB, got {pixels.shape} {pixels.dtype}")
        pil = Image.fromarray(np.ascontiguousarray(pixels[..., :3]))
        side = self.max_image_side
        if side and max(pil.size) > side:
            scale = side / max(pil.size)
            pil = pil.resize((max(1, round(pil.width * scale)), max(1, round(pil.height * scale))), Image.LANCZOS)
        buf = io.BytesIO()
        if self.image_format == "jpeg":
            pil.save(buf, "JPEG", quality=self.jpeg_quality)
        else:
            pil.save(buf, "PNG", compress_level=PNG_COMPRESS_LEVEL)
        return f"data:image/{self.image_format};base64," + base64.b64encode(buf.getvalue()).decode("ascii")

    # -- provider capabilities --------------------------------------------------------
    def _is_local_server(self) -> bool:
        return self.api_base is not None and self.name.startswith(_LOCAL_PREFIXES)

    def _response_format(self, kind: str) -> dict[str, Any] | None:
        if self.structured_output == "off" or self._schema_rejected:
            return None
        if self.structured_output == "auto":
            if self._is_local_server():
                return None
            try:
                if not _litellm().supports_response_schema(model=self.name):
                    return None
            except Exception:  # unknown model: plain-text JSON
                return None
        return {"type": "json_schema",
                "json_schema": {"name": kind, "schema": response_schema(kind), "strict": False}}

    def _supports_reasoning_effort(self) -> bool:
        if self._reasoning_ok is None:
            litellm = _litellm()
            try:
                model, provider, _, _ = litellm.get_llm_provider(self.name, api_base=self.api_base)
                params = litellm.get_supported_openai_params(model=model, custom_llm_provider=provider) or []
            except Exception:  # unknown provider: do not send it
                params = []
            self._reasoning_ok = "reasoning_effort" in params
            if not self._reasoning_ok:
                log.warning("%s: litellm does not list reasoning_effort for this model; not sending it", self.name)
        return self._reasoning_ok

    # -- one call, with retries and the cache ----------------------------------------
    def _call(self, messages: list[dict[str, Any]], response_format: dict[str, Any] | None) -> _CallResult:
        start = time.perf_counter()
        key = None
        if self.cache is not None:
            key = self.cache.key(self.name, messages, response_format=response_format,
                                 reasoning_effort=self.reasoning_effort)
            hit = self.cache.get(key)
            if hit is not None:
                return _CallResult(answer_text(hit.raw), hit.prompt_tokens, hit.completion_tokens, 0.0, 0,
                                   time.perf_counter() - start, cached=True)
        litellm = _litellm()
        kwargs: dict[str, Any] = {"model": self.name, "messages": messages, "timeout": self.timeout,
                                  "max_retries": 0, "num_retries": 0}
        if self.api_base:
            kwargs["api_base"] = self.api_base
        secret = self._api_key()
        if secret:
            kwargs["api_key"] = secret
        if self.reasoning_effort and self._supports_reasoning_effort():
            kwargs["reasoning_effort"] = self.reasoning_effort
        if response_format is not None:
            kwargs["response_format"] = response_format
        retries = 0
        while True:
            try:
                response = litellm.completion(**kwargs)
                break
            except Exception as exc:  # noqa: BLE001 - classified below, never shown raw
                what, detail, hint, retryable, wait = self._classify(exc, secret)
                if ("response_format" in kwargs and self.structured_output == "auto"
                        and getattr(exc, "status_code", None) in (400, 422)
                        and re.search(r"(?i)response[_ ]format|json[_ ]schema|structured", str(exc))):
                    log.info("%s rejected the JSON-schema response format; using plain-text JSON", self.name)
                    self._schema_rejected = True
                    del kwargs["response_format"]
                    continue
                if not retryable or retries >= self.max_retries:
                    tries = f" after {retries + 1} attempts" if retries else ""
                    raise _TransportFailure(f"{self.name}: {what}{tries}{detail}{hint}", retries,
                                            time.perf_counter() - start) from None
                delay = wait if wait is not None else self._backoff(retries)
                retries += 1
                log.info("%s: %s%s; retry %d/%d in %.1f s", self.name, what, detail, retries, self.max_retries, delay)
                time.sleep(delay)
        # valid Unicode, size-capped, keys redacted: what is parsed, stored, cached and re-sent
        text = redact(answer_text(_content(response)), _real_key(secret))
        prompt_tokens, completion_tokens = _usage(response)
        result = _CallResult(text, prompt_tokens, completion_tokens, _cost(litellm, response), retries,
                             time.perf_counter() - start)
        if self.cache is not None and key is not None:
            self.cache.put(key, CachedAnswer(raw=text, model=self.name, prompt_tokens=prompt_tokens,
                                             completion_tokens=completion_tokens, cost_usd=result.cost_usd))
        return result

    def _api_key(self) -> str | None:
        if self.api_key_env is not None:
            value = os.environ.get(self.api_key_env)
            if not value:
                raise _TransportFailure(f"environment variable {self.api_key_env} is not set; export it with the "
                                        f"API key for {self.name}", 0, 0.0)
            return value
        return PLACEHOLDER_KEY if self.api_base else None

    def _backoff(self, retries: int) -> float:
        base = min(MAX_BACKOFF_SECONDS, self.retry_base_seconds * 2 ** retries)
        return base * random.uniform(0.9, 1.1)

    def _classify(self, exc: Exception, secret: str | None) -> tuple[str, str, str, bool, float | None]:
        """(what happened, ': server words' or '', '; what to do' or '', retryable, Retry-After seconds or None)."""
        litellm = _litellm()
        status = getattr(exc, "status_code", None)
        status = status if isinstance(status, int) else None
        detail = redact(_detail(exc), _real_key(secret))
        if _caused_by(exc, UnicodeError):  # litellm tags a request it could not encode as HTTP 500
            return "could not encode the request (it was never sent)", detail, \
                "; check the instruction and prompt texts for broken characters", False, None
        if isinstance(exc, litellm.Timeout) or "timed out" in str(exc).lower() and status in (None, 408):
            return f"no answer within the {self.timeout:g} s timeout", "", "; raise --timeout or check the server", \
                True, None
        if isinstance(exc, litellm.RateLimitError) or status == 429:
            return "rate limited (HTTP 429)", detail, "; wait and retry, or lower the request rate", True, \
                self._retry_after(exc)
        if _dropped_mid_answer(exc):  # litellm tags these "Connection error" / HTTP 500 too
            return (f"{self.api_base or 'the provider'} closed the connection in the middle of its answer", "",
                    "; the server may have crashed or restarted, or a proxy cut the link", True, None)
        if isinstance(exc, litellm.APIConnectionError) or _is_connection_error(exc):  # litellm tags these HTTP 500
            return f"cannot connect to {self.api_base or 'the provider'}", "", "; is the server running?", True, None
        if status is not None and status >= 500:
            return f"server error (HTTP {status})", detail, "", True, self._retry_after(exc)
        if isinstance(exc, litellm.AuthenticationError) or status in (401, 403):
            where = f"${self.api_key_env}" if self.api_key_env else "the provider's API key variable (or --api-key-env)"
            return f"the server refused the API key (HTTP {status or 401})", detail, f"; check {where}", False, None
        if isinstance(exc, litellm.NotFoundError) or status == 404:
            return "model or endpoint not found (HTTP 404)", detail, "; check the model name and --api-base", \
                False, None
        if status is not None:
            return f"request rejected (HTTP {status})", detail, "", False, None
        return type(exc).__name__, detail, "", False, None

    def _retry_after(self, exc: Exception) -> float | None:
        headers = getattr(getattr(exc, "response", None), "headers", None) or getattr(exc, "litellm_response_headers", None)
        if not headers:
            return None
        try:
            value = headers.get("retry-after-ms")
            if value is not None:
                seconds = float(value) / 1000.0
            else:
                value = headers.get("retry-after")
                if value is None:
                    return None
                try:
                    seconds = float(value)
                except ValueError:
                    when = email.utils.parsedate_to_datetime(value)
                    seconds = when.timestamp() - time.time()
        except (TypeError, ValueError, OverflowError):
            return None
        if not math.isfinite(seconds):
            return None
        return min(max(seconds, 0.0), self.max_retry_after)


# -- helpers --------------------------------------------------------------------------
def _positive(value: Any, name: str, kind: type) -> Any:
    try:
        out = kind(value)
    except (TypeError, ValueError):
        raise VlmposeError(f"{name} must be a positive number, got {value!r}") from None
    if not out > 0 or (kind is float and not math.isfinite(out)):
        raise VlmposeError(f"{name} must be a positive number, got {value!r}")
    return out


def _count(value: Any, name: str) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < 0:
        raise VlmposeError(f"{name} must be a whole number >= 0, got {value!r}")
    return value


def _select_images(images: list[ImageInput], cap: int | None) -> list[int]:
    """Numbers of the images to attach: all, or ``cap`` evenly spaced ones (first included)."""
    numbers = [im.number for im in images]
    if cap is None or len(numbers) <= cap:
        return numbers
    picks = sorted({int(round(i)) for i in np.linspace(0, len(numbers) - 1, cap)})
    return [numbers[i] for i in picks]


def _check_kept(answer: Any, kept: tuple[int, ...], n_images: int) -> None:
    number = getattr(answer, "image_number", None)
    if number is not None and len(kept) < n_images and number not in kept:
        raise AnswerError(f"\"Image number\" {number} was not attached to this request; "
                          f"choose one of the attached images {_numbers(kept)}")


def _numbers(numbers: list[int] | tuple[int, ...]) -> str:
    return ", ".join(str(n) for n in numbers)


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _real_key(secret: str | None) -> str | None:
    """The key in use, unless it is the placeholder sent to local servers."""
    return None if secret == PLACEHOLDER_KEY else secret


def _detail(exc: Exception) -> str:
    """The server's own words, shortened: ': <message>' or ''."""
    text = _one_line(str(exc))
    text = re.sub(r"^(litellm\.\w+:\s*)+", "", text)
    text = re.sub(r"^(\w+Error:\s*)+", "", text)
    text = text.split(" - ", 1)[1] if " - " in text and "Exception" in text.split(" - ", 1)[0] else text
    text = text.strip()
    if not text:
        return ""
    return ": " + (text[:200] + "..." if len(text) > 200 else text)


def _caused_by(exc: BaseException | None, kind: type[BaseException]) -> bool:
    """True when ``exc`` or an exception it was raised from (or during) is a ``kind``."""
    for _ in range(8):
        if exc is None:
            return False
        if isinstance(exc, kind):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


def _is_connection_error(exc: BaseException) -> bool:
    """True when the exception (or what caused it) is a failure to reach the server at all."""
    seen = 0
    while exc is not None and seen < 8:
        if isinstance(exc, ConnectionError) or type(exc).__name__ in ("APIConnectionError", "ConnectError"):
            return True
        exc = exc.__cause__ or exc.__context__
        seen += 1
    return False


_DROPPED = ("RemoteProtocolError", "ReadError", "IncompleteRead", "ConnectionResetError", "ChunkedEncodingError",
            "ProtocolError")
"""Exception names (httpx, httpcore, h11, http.client, requests) of a connection that was made and then lost."""


def _dropped_mid_answer(exc: BaseException) -> bool:
    """True when the server was reached but the connection ended before the answer did."""
    seen = 0
    while exc is not None and seen < 8:
        name = type(exc).__name__
        if name in ("ConnectError", "ConnectionRefusedError", "ConnectTimeout"):
            return False
        if name in _DROPPED:
            return True
        exc = exc.__cause__ or exc.__context__
        seen += 1
    return False


def _content(response: Any) -> str:
    try:
        content = response.choices[0].message.content
    except (AttributeError, IndexError, KeyError, TypeError):
        return ""
    if isinstance(content, list):  # some providers return parts
        content = "".join(p.get("text", "") if isinstance(p, dict) else str(p) for p in content)
    return content or ""


def _usage(response: Any) -> tuple[int | None, int | None]:
    usage = getattr(response, "usage", None)
    p = getattr(usage, "prompt_tokens", None)
    c = getattr(usage, "completion_tokens", None)
    if not p and not c:  # litellm fills zeros when the server sent no usage
        return None, None
    return (int(p) if p is not None else None), (int(c) if c is not None else None)


def _cost(litellm: Any, response: Any) -> float | None:
    hidden = getattr(response, "_hidden_params", None) or {}
    cost = hidden.get("response_cost")
    if cost is None:
        try:
            cost = litellm.completion_cost(completion_response=response)
        except Exception:  # model not in the cost map
            return None
    try:
        cost = float(cost)
    except (TypeError, ValueError):
        return None
    return cost if math.isfinite(cost) else None


def _step_error(message: str, attempts: list[Attempt]) -> StepError:
    err = StepError(_one_line(message))
    err.attempts = attempts  # every attempt of the failed step, for the session record
    return err
