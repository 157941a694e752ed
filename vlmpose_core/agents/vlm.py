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
  ``max_retry_after`` or 3 x ``timeout``, whichever is less, and a warning line says so);
  ``timeout`` bounds each whole attempt, a slow or endless body included
  (:mod:`vlmpose_core.agents.deadline`); in a pool of endpoints the next endpoint that has not
  failed in this call is tried at once, and the wait comes only once every one has (:meth:`LiteLLMAgent._attempts`);
  other HTTP errors (401, 403, 404, 400) fail at once;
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
With ``api_base`` and no ``api_key_env`` a placeholder key is sent to local servers
(``openai/``, ``hosted_vllm/``, ``ollama_chat/``... names: vLLM, Ollama or LM Studio ignore it),
so a real OpenAI key is never sent to them; other names on an ``api_base`` (a proxy for
``anthropic/`` or ``gemini/``) use the provider's own key variable when it is set.

Image cap (``max_images``): see :mod:`vlmpose_core.agents.vlm_messages`, which builds the
chat; :mod:`vlmpose_core.agents.vlm_failures` classifies what went wrong in a call.

Structured output (``structured_output="auto"``): a JSON-schema ``response_format`` from
:func:`vlmpose_core.engine.answers.response_schema` when ``litellm.supports_response_schema``
says the model has it, never for ``openai/<name>`` (and other local prefixes) on an
``api_base``; a 400/422 that names the response format turns it off for this agent and
the call is repeated as plain-text JSON. Either way the answer goes through the same
lenient parser. ``reasoning_effort`` is sent only where litellm lists it as supported.

Streaming (``stream=True``, the default; ``--no-stream`` turns it off): the answer is asked for
as a stream (``litellm.completion(stream=True)``, with ``stream_options.include_usage`` where litellm
lists it), each piece handed to the request's ``on_progress`` as it arrives, and the pieces put
together with ``litellm.stream_chunk_builder``: the answer, finish reason, tokens and cost recorded
are those of the same call made without streaming. A stream that ends without a finish reason (the
connection closed midway) is a dropped connection, retried like one; a server that answers a stream
request with no stream at all (one that ignores ``"stream": true``) is asked again at once for the
whole answer, and this agent asks it for whole answers from then on; the whole call, stream
included, stays bounded by ``timeout``. Thinking text the provider sends (``reasoning_content``) is
kept in ``Attempt.reasoning``, apart from the answer. Each attempt also keeps what was sent
(``Attempt.request``: messages with the images by reference, every parameter, never the key) and
how long each phase took (``Attempt.timing``).

Tokens and cost come from litellm's usage and cost map (``None`` when the server sent no
usage or litellm has no price for the model). With ``cache_dir`` an identical call is
answered from disk: ``Attempt.cached`` is True, ``cost_usd`` 0.0, tokens as first recorded.

litellm is imported lazily (first call), after :mod:`vlmpose_core.offline` made it use
its bundled cost map, so importing this module costs nothing and contacts no host.
"""

from __future__ import annotations

import logging
import math
import os
import random
import re
import threading
import time
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Iterator

from vlmpose_core import offline
from vlmpose_core.agents import rate_limits
from vlmpose_core.agents.cache import CachedAnswer, ResponseCache
from vlmpose_core.agents.endpoints import answered_by, read_router_file, shared_pool
from vlmpose_core.agents.vlm_failures import IncompleteStream, TransportFailure, classify_failure, cut_short_note
from vlmpose_core.agents import call_options as co
from vlmpose_core.agents.call_options import (
    IMAGE_FORMATS,
    IMAGE_POLICIES,
    STRUCTURED_OUTPUTS,
    ImageFormat,
    ImagePolicy,
    StructuredOutput,
    count,
    jpeg_quality as _jpeg_quality,
    non_negative,
    one_of,
    positive,
)
from vlmpose_core.agents.image_policy import (
    PreparedImage,
    check_request_fits,
    prepare_images,
    reserved_tokens,
    rule_for,
)
from vlmpose_core.agents.local_server import is_local_server
from vlmpose_core.agents.vlm_messages import (
    check_kept,
    chat_messages,
    one_line,
    reask_turns,
    select_images,
    sent_request,
    vlm_template,
)
from vlmpose_core.engine.agent import Agent, AgentReply, AgentRequest, Attempt, CallCancelled, CallProgress, ImageInput
from vlmpose_core.engine.answers import AnswerError, answer_text, parse_answer, response_schema
from vlmpose_core.errors import StepError, VlmposeError
from vlmpose_core.secrets import check_api_key_env, redact

log = logging.getLogger("vlmpose.vlm")

PLACEHOLDER_KEY = "no-key"
"""Sent as the key to an ``api_base`` server when no ``api_key_env`` is given."""
MAX_BACKOFF_SECONDS = 30.0
RETRY_AFTER_TIMEOUTS = 3
"""A server's Retry-After is followed up to this many times ``timeout`` (and at most ``max_retry_after``)."""
PING_SIDE = 64
"""Side (pixels) of the grey image :meth:`LiteLLMAgent.ping` sends."""


@lru_cache(maxsize=1)
def litellm_module() -> Any:
    """litellm, imported on first use with vlmpose's offline defaults in force (callers outside
    this module, such as ``vlmpose doctor``, get it here so the same defaults apply)."""
    offline.ensure_offline_defaults()
    import litellm

    from vlmpose_core.agents import deadline

    deadline.install()  # --timeout bounds each whole call, not each read (agents.deadline)

    litellm.suppress_debug_info = True  # no "Give Feedback / Get Help" banners on errors
    litellm.telemetry = False
    return litellm


_IMPORTING: list[threading.Thread] = []
"""The background litellm import started by :func:`start_litellm_import`, if any."""


def start_litellm_import() -> threading.Thread:
    """Start importing litellm on a daemon thread (3.5 s on an idle machine); see
    ``registry.import_litellm_in_background``, which starts it only for a model that needs litellm."""

    def load() -> None:
        try:
            litellm_module()
        except Exception:  # the agent reports a missing litellm itself, with a clear message
            pass

    thread = threading.Thread(target=load, name="litellm-import", daemon=True)
    _IMPORTING.append(thread)
    thread.start()
    return thread


def wait_for_litellm_import() -> None:
    """Wait for a background litellm import in progress; return at once if none was started.

    For work that can wait until the first call is on its way: on 2 busy cores, Python threads
    doing CPU work beside the import slow it down as much as they get done (one interpreter lock).
    """
    for thread in list(_IMPORTING):
        thread.join()


@dataclass
class CallResult:
    """One model call as it came back: the answer text, usage, cost (USD), retries made, seconds."""

    text: str
    prompt_tokens: int | None
    completion_tokens: int | None
    cost_usd: float | None
    retries: int
    seconds: float
    cached: bool = False
    finish_reason: str | None = None
    endpoint: str | None = None
    reasoning: str | None = None
    params: dict[str, Any] | None = None  # what went with the messages (model, timeout, schema ...; no key)
    tries: list[dict[str, Any]] | None = None  # per HTTP try: seconds of its phases, and its error


class LiteLLMAgent(Agent):
    """A VLM reached through litellm (``name`` is a litellm model name, docs/contracts.md).

    api_base : OpenAI-compatible server URL (vLLM, LM Studio, ...), e.g. ``http://127.0.0.1:8000/v1``;
        a list of several: one pool, balanced with failover (:mod:`vlmpose_core.agents.endpoints`).
    router : a litellm Router config file (YAML/JSON) holding this model's endpoints.
    api_key_env : name of the environment variable holding the key (None: litellm's
        provider default such as ``OPENAI_API_KEY``; a placeholder for ``api_base`` servers).
    timeout : seconds for each whole HTTP call (connect, headers and body: :mod:`vlmpose_core.agents.deadline`);
        an answer not complete by then is a timeout, retried like one. max_retries : transport retries per call.
    max_reasks : re-asks after an answer that does not parse.
    image_format : ``"png"`` or ``"jpeg"`` (with ``jpeg_quality`` 1-100).
    max_image_side : downscale images whose longer side exceeds this (pixels).
    image_policy : ``"auto"`` (each image at the size the provider uses, JPEG where PNG would break
        its byte limits; :mod:`vlmpose_core.agents.image_policy`) or ``"original"`` (as rendered).
        Either way a request the provider must refuse for size is never sent.
    max_images : at most this many images per call (see the module docstring).
    reasoning_effort : passed through where litellm says the model supports it.
    structured_output : ``"auto"`` (JSON-schema ``response_format`` when litellm knows the
        provider supports it; plain-text JSON for ``openai/<name>`` + ``api_base`` servers),
        ``"on"`` (always send it), ``"off"`` (never).
    cache_dir : directory of an on-disk :class:`ResponseCache` (None: no cache).
    retry_base_seconds, max_retry_after : backoff base and cap on a server's Retry-After (lowered to
        :data:`RETRY_AFTER_TIMEOUTS` times ``timeout`` when that is less; a capped wait is logged as a warning).
    stream : ask for the answer as a stream (see the module docstring); False: one whole answer.
    Other keyword options (meant for other agents) are ignored.
    """

    def __init__(
        self,
        name: str,
        *,
        api_base: str | list[str] | None = None,
        api_key_env: str | None = None,
        timeout: float = 120.0,
        max_retries: int = 3,
        max_reasks: int = 2,
        image_format: ImageFormat = "png",
        jpeg_quality: int = 90,
        max_image_side: int | None = None,
        max_images: int | None = None,
        image_policy: ImagePolicy = "auto",
        reasoning_effort: str | None = None,
        structured_output: StructuredOutput | bool = "auto",
        cache_dir: str | os.PathLike[str] | None = None,
        retry_base_seconds: float = 1.0,
        max_retry_after: float = 60.0,
        router: str | None = None,
        stream: bool = True,
        **ignored: Any,
    ) -> None:
        if not isinstance(name, str) or not name.strip():
            raise VlmposeError(
                "the model name is empty; give a litellm model name such as 'gpt-5.2' "
                "or 'openai/<served-name>' with `api_base`"
            )
        self.name = name.strip()
        bases = [api_base] if isinstance(api_base, str) else [b for b in (api_base or []) if b]
        self.api_base = bases[0] if bases else None  # the first of a pool names it in hints
        self.api_bases, self.router_file = tuple(bases), router or None
        if self.router_file:
            read_router_file(self.router_file, self.name)  # a file that does not fit is one line now, not per call
        check_api_key_env(api_key_env)  # never repeats the value: it may be a key pasted by mistake
        if api_key_env is not None and not os.environ.get(api_key_env):
            raise VlmposeError(
                f"environment variable {api_key_env} is not set; export it with the API key "
                f"for {self.name} (keys are read only from the environment)"
            )
        self.api_key_env = api_key_env
        self.timeout = positive(timeout, "timeout", float, co.MOST_TIMEOUT_S)
        self.max_retries = count(max_retries, "max_retries", co.MOST_RETRIES)
        self.max_reasks = count(max_reasks, "max_reasks", co.MOST_REASKS)
        self.image_format = one_of(str(image_format).lower().replace("jpg", "jpeg"), IMAGE_FORMATS, "image format")
        self.jpeg_quality = _jpeg_quality(jpeg_quality)
        self.max_image_side = None if max_image_side is None else positive(max_image_side, "max_image_side", int)
        self.max_images = None if max_images is None else positive(max_images, "max_images", int)
        self.image_policy: ImagePolicy = one_of(image_policy, IMAGE_POLICIES, "image policy")
        self.image_rule = rule_for(self.name, self.api_base)
        self.reasoning_effort = reasoning_effort or None
        if isinstance(structured_output, bool):
            structured_output = "on" if structured_output else "off"
        self.structured_output: StructuredOutput = one_of(structured_output, STRUCTURED_OUTPUTS, "structured output")
        self.cache = ResponseCache(cache_dir) if cache_dir else None
        self.retry_base_seconds = non_negative(retry_base_seconds, "retry_base_seconds", co.MOST_WAIT_S)
        # a server's Retry-After is capped: at max_retry_after, or a few whole calls when that is less
        self.max_retry_after = min(
            non_negative(max_retry_after, "max_retry_after", co.MOST_WAIT_S), RETRY_AFTER_TIMEOUTS * self.timeout
        )
        self.stream = co.flag(stream, "stream")
        self._schema_rejected = False
        self._reasoning_ok: bool | None = None
        self._stream_usage_ok: bool | None = None
        self._stream_refused = False  # the server answered a stream request with no stream: ask whole answers

    def __repr__(self) -> str:  # never shows a key
        return f"LiteLLMAgent({self.name!r}, api_base={self.api_base!r}, api_key_env={self.api_key_env!r})"

    # -- the Agent protocol ---------------------------------------------------------
    def answer(self, request: AgentRequest) -> AgentReply:
        """Ask the model, re-asking on answers that do not parse; raises StepError when it gives up."""
        encoding = time.perf_counter()
        messages, kept, prepared, text_bytes = self._messages(request)
        encode_s = time.perf_counter() - encoding
        image_bytes = sum(p.data_bytes for p in prepared)
        tokens = [p.tokens for p in prepared if p.tokens is not None]
        image_tokens = sum(tokens) if len(tokens) == len(prepared) else None
        reserve_images = reserved_tokens(prepared)
        response_format = self._response_format(request.kind)
        attempts: list[Attempt] = []
        for ask in range(self.max_reasks + 1):
            timing: dict[str, Any] = {"encode_s": encode_s if ask == 0 else 0.0}
            try:
                call = self._call(messages, response_format, reserve_images, _reporter(request, ask), request.on_cancel)
            except TransportFailure as exc:
                sent = sent_request(messages, self._params(response_format), prepared)
                timing["tries"] = exc.tries
                attempts.append(
                    Attempt(
                        raw="",
                        error=exc.text,
                        seconds=exc.seconds,
                        retries=exc.retries,
                        image_bytes=image_bytes,
                        image_tokens=image_tokens,
                        transport=True,
                        request=sent,
                        timing=timing,
                    )
                )
                raise _step_error(f"{request.role} step failed: {exc.text}", attempts) from None
            timing["tries"] = call.tries or []
            sent = sent_request(messages, self._params(response_format), prepared)
            attempt = Attempt(
                raw=call.text,
                seconds=call.seconds,
                prompt_tokens=call.prompt_tokens,
                completion_tokens=call.completion_tokens,
                cost_usd=call.cost_usd,
                retries=call.retries,
                cached=call.cached,
                image_bytes=image_bytes,
                image_tokens=image_tokens,
                endpoint=call.endpoint,
                reasoning=call.reasoning,
                request=sent,
                timing=timing,
            )
            attempts.append(attempt)
            parsing = time.perf_counter()
            try:
                parsed = parse_answer(request.kind, call.text, request.limits)
                check_kept(parsed, kept, len(request.images))
                timing["parse_s"] = time.perf_counter() - parsing
            except AnswerError as exc:
                timing["parse_s"] = time.perf_counter() - parsing
                attempt.error = one_line(cut_short_note(call.finish_reason) + str(exc))
                if len(attempts) > self.max_reasks:
                    break
                turns = reask_turns(call.text, attempt.error)
                text_bytes += _text_bytes(turns)
                self._check_reask_fits(request.role, prepared, text_bytes, attempts)
                messages = messages + turns
                continue
            return AgentReply(answer=parsed, raw=call.text, attempts=attempts, model=self.name)
        n = len(attempts)
        raise _step_error(
            f"{request.role} step failed: {self.name} gave no usable answer in {n} "
            f"{'try' if n == 1 else 'tries'} (last problem: {attempts[-1].error}); "
            "try again, raise the re-ask limit or use a stronger model",
            attempts,
        )

    # -- messages -----------------------------------------------------------------
    def build_messages(self, request: AgentRequest) -> tuple[list[dict[str, Any]], tuple[int, ...]]:
        """OpenAI-format messages for ``request`` and the image numbers actually attached."""
        messages, kept, _, _ = self._messages(request)
        return messages, kept

    def prompt_token_estimate(self, request: AgentRequest) -> int:
        """The prompt tokens a call for ``request`` reserves from a ``--tpm`` limit before it is sent."""
        messages, _, prepared, _ = self._messages(request)
        return rate_limits.estimate_tokens(_text_chars(messages), reserved_tokens(prepared))

    def ping(self) -> CallResult:
        """One tiny call (billed): a grey :data:`PING_SIDE` px image, prepared by the image policy like
        any request, and the one-word question of ``static_prompts/vlm_ping.txt``. No JSON schema, no
        re-ask. Raises :class:`TransportFailure` (one line) when the call fails or cannot be sent."""
        import numpy as np

        text = vlm_template("vlm_ping.txt")
        try:
            [image] = self._prepare([np.full((PING_SIDE, PING_SIDE, 3), 200, np.uint8)], _text_bytes(text))
        except VlmposeError as exc:
            raise TransportFailure(str(exc), 0, 0.0) from None
        messages = [
            {
                "role": "user",
                "content": [{"type": "text", "text": text}, {"type": "image_url", "image_url": {"url": image.url}}],
            }
        ]
        return self._call(messages, None)

    def _messages(
        self, request: AgentRequest
    ) -> tuple[list[dict[str, Any]], tuple[int, ...], list[PreparedImage], int]:
        """The messages, the attached image numbers, those images as sent (sizes, token estimates), and
        the bytes of the request's text.

        Raises StepError (one line, nothing sent) when the request would break the provider's limits.
        """
        images = list(request.images)
        kept = select_images(images, self.max_images)
        attached = [im for im in images if im.number in kept]
        text_bytes = _text_bytes([request.system, request.user, *(m.text for m in request.memory)])
        try:
            prepared = self._prepare([_pixels(im) for im in attached], text_bytes)
        except VlmposeError as exc:
            raise _step_error(f"{request.role} step failed: {exc}", []) from None
        by_number = {im.number: p for im, p in zip(attached, prepared)}
        messages, kept_numbers = chat_messages(request, self.max_images, lambda im: by_number[im.number].url)
        return messages, kept_numbers, prepared, text_bytes

    def _prepare(self, pixels: list[Any], text_bytes: int) -> list[PreparedImage]:
        """``pixels`` ((H, W, 3) uint8 each) as this agent sends them; VlmposeError when they cannot fit."""
        return prepare_images(
            pixels,
            self.image_rule,
            policy=self.image_policy,
            image_format=self.image_format,
            jpeg_quality=self.jpeg_quality,
            max_side=self.max_image_side,
            text_bytes=text_bytes,
            model=self.name,
        )

    def _check_reask_fits(
        self, role: str, prepared: list[PreparedImage], text_bytes: int, attempts: list[Attempt]
    ) -> None:
        """Raise StepError (one line, the re-ask not sent) when the grown conversation breaks the limits."""
        try:
            check_request_fits(
                prepared,
                self.image_rule,
                text_bytes,
                model=self.name,
                what="re-ask (the earlier answer and its error added)",
            )
        except VlmposeError as exc:
            raise _step_error(f"{role} step failed: {exc}", attempts) from None

    # -- provider capabilities --------------------------------------------------------
    def _is_local_server(self) -> bool:
        return is_local_server(self.name, self.api_base)

    def _response_format(self, kind: str) -> dict[str, Any] | None:
        if self.structured_output == "off" or self._schema_rejected:
            return None
        if self.structured_output == "auto":
            if self._is_local_server():
                return None
            try:
                if not litellm_module().supports_response_schema(model=self.name):
                    return None
            except Exception:  # unknown model: plain-text JSON
                return None
        return {"type": "json_schema", "json_schema": {"name": kind, "schema": response_schema(kind), "strict": False}}

    def _supports_reasoning_effort(self) -> bool:
        if self._reasoning_ok is None:
            self._reasoning_ok = "reasoning_effort" in self._supported_params()
            if not self._reasoning_ok:
                log.warning("%s: litellm does not list reasoning_effort for this model; not sending it", self.name)
        return self._reasoning_ok

    # -- one call, with retries and the cache ----------------------------------------
    def _params(self, response_format: dict[str, Any] | None) -> dict[str, Any]:
        """Everything sent beside the messages, as litellm is given it (never the key); after the call, whose
        first send decided what the model takes (an answer from the cache imports no litellm for it)."""
        params: dict[str, Any] = {"model": self.name, "timeout": self.timeout}
        if self.api_base and not self._pooled():
            params["api_base"] = self.api_base
        elif self._pooled():
            params["api_bases"] = list(self.api_bases) or None
            params["router"] = self.router_file
        if self.reasoning_effort and self._reasoning_ok is not False:
            params["reasoning_effort"] = self.reasoning_effort
        if response_format is not None and not self._schema_rejected:  # a refused schema: sent without it
            params["response_format"] = response_format
        if self._streams():
            params["stream"] = True
            if self._stream_usage_ok:
                params["stream_options"] = {"include_usage": True}
        return {k: v for k, v in params.items() if v is not None}

    def _call(
        self,
        messages: list[dict[str, Any]],
        response_format: dict[str, Any] | None,
        image_tokens: int = 0,
        progress: Any = None,
        on_cancel: Any = None,
    ) -> CallResult:
        """One answer (with transport retries); ``image_tokens``: the images' part of the prompt, for the
        token reservation of the shared rate limiter; ``progress(text, reasoning)``: called as a streamed
        answer arrives; ``on_cancel(cut)``: handed a function that ends the call at once."""
        start = time.perf_counter()
        key = None
        if self.cache is not None:
            key = self.cache.key(
                self.name, messages, response_format=response_format, reasoning_effort=self.reasoning_effort
            )
            hit = self.cache.get(key)
            if hit is not None:
                return CallResult(
                    answer_text(hit.raw),
                    hit.prompt_tokens,
                    hit.completion_tokens,
                    0.0,
                    0,
                    time.perf_counter() - start,
                    cached=True,
                    tries=[],
                )
        litellm = litellm_module()
        kwargs: dict[str, Any] = {
            "model": self.name,
            "messages": messages,
            "timeout": self.timeout,
            "max_retries": 0,
            "num_retries": 0,
        }
        if self.api_base and not self._pooled():
            kwargs["api_base"] = self.api_base
        secret = self._api_key()
        if secret:
            kwargs["api_key"] = secret
        if self.reasoning_effort and self._supports_reasoning_effort():
            kwargs["reasoning_effort"] = self.reasoning_effort
        if response_format is not None:
            kwargs["response_format"] = response_format
        estimate = rate_limits.estimate_tokens(_text_chars(messages), image_tokens)
        tries: list[dict[str, Any]] = []
        response, endpoint, retries = self._attempts(
            litellm, kwargs, estimate, secret, start, progress, tries, on_cancel
        )
        # valid Unicode, size-capped, keys redacted: what is parsed, stored, cached and re-sent
        text = redact(answer_text(_content(response)), _real_key(secret))
        thinking = _reasoning(response)
        prompt_tokens, completion_tokens = _usage(response, self.name)
        result = CallResult(
            text,
            prompt_tokens,
            completion_tokens,
            _cost(litellm, response),
            retries,
            time.perf_counter() - start,
            finish_reason=_finish_reason(response),
            endpoint=endpoint,
            tries=tries,
            reasoning=redact(answer_text(thinking), _real_key(secret)) if thinking else None,
        )
        if self.cache is not None and key is not None:
            self.cache.put(
                key,
                CachedAnswer(
                    raw=text,
                    model=self.name,
                    prompt_tokens=prompt_tokens,
                    completion_tokens=completion_tokens,
                    cost_usd=result.cost_usd,
                ),
            )
        return result

    def _attempts(
        self,
        litellm: Any,
        kwargs: dict[str, Any],
        estimate: int,
        secret: str | None,
        start: float,
        progress: Any = None,
        tries: list[dict[str, Any]] | None = None,
        on_cancel: Any = None,
    ) -> tuple[Any, str | None, int]:
        """HTTP attempts until one answers: (response, its endpoint, retries made); TransportFailure when
        they give up.

        A round ends when every endpoint (the one ``api_base``, or each of a pool's) has failed once in
        it. Inside a round the next endpoint is tried at once: one endpoint's 429 neither waits for its
        ``Retry-After`` nor pauses the other callers. At a round's end the next one waits: the shortest
        ``Retry-After`` when every endpoint of the round was rate limited (and the limiter pauses the model
        for every caller that long), else the exponential backoff.
        """
        pool = self._pool(litellm) if self._pooled() else None
        budget = self.max_retries + (pool.size - 1 if pool is not None else 0)
        retries = rounds = 0
        tried: set[str] = set()  # the pool's deployments that failed in this round
        waits: list[float | None] = []  # their Retry-After (None: none sent, or not a 429)
        tries = [] if tries is None else tries
        while True:
            target = pool.choose(tried) if pool is not None else None
            phases: dict[str, Any] = {}
            tries.append(phases)
            try:
                return (*self._send(litellm, kwargs, estimate, target, progress, phases, on_cancel), retries)
            except CallCancelled:
                phases["error"] = "cancelled"
                raise
            except NoStream:
                phases["error"] = "no stream came back: asked again for the whole answer"
                log.info("%s sent no stream; asking it for whole answers from now on", self.name)
                self._stream_refused = True
                continue
            except Exception as exc:  # noqa: BLE001 - classified below, never shown raw
                what, detail, hint, retryable, wait, capped = classify_failure(
                    exc,
                    litellm,
                    key=_real_key(secret),
                    timeout=self.timeout,
                    api_base=self.api_base,
                    api_key_env=self.api_key_env,
                    max_retry_after=self.max_retry_after,
                )
                phases["error"] = what
                if self._schema_refused(exc, kwargs):
                    continue
                delay = 0.0
                if retryable:
                    if pool is not None and target is not None:
                        tried.add(target)
                        pool.rest(target, wait)
                    waits.append(wait)
                    if pool is None or pool.choose(tried) is None:  # the round is over: every endpoint failed
                        delay = self._round_wait(waits, rounds)
                        rounds += 1
                        tried.clear()
                        waits.clear()
                if not retryable or retries >= budget:
                    tries_note = f" after {retries + 1} attempts" if retries else ""
                    raise TransportFailure(
                        f"{self.name}: {what}{tries_note}{detail}{hint}", retries, time.perf_counter() - start, tries
                    ) from None
                retries += 1
                # a capped Retry-After is said on stderr (a warning): the wait differs from what the server asked
                log.log(
                    logging.WARNING if capped else logging.INFO,
                    "%s: %s%s; retry %d/%d in %.1f s",
                    self.name,
                    what,
                    detail,
                    retries,
                    budget,
                    delay,
                )
                phases["backoff_s"] = delay
                time.sleep(delay)

    def _round_wait(self, waits: list[float | None], rounds: int) -> float:
        """Seconds before the next round, after a round whose failures sent ``waits`` (see :meth:`_attempts`);
        when all were 429s with a Retry-After the installed limiter pauses the model that long."""
        if waits and None not in waits:
            wait = min(w for w in waits if w is not None)
            limiter = rate_limits.installed()
            if limiter is not None:  # every endpoint is rate limited: every caller waits
                limiter.pause(self.name, wait)
            return wait
        return self._backoff(rounds)

    def _schema_refused(self, exc: Exception, kwargs: dict[str, Any]) -> bool:
        """Whether ``exc`` is a 400/422 naming the JSON-schema response format, which is then dropped
        from ``kwargs`` for this agent (the call is repeated as plain-text JSON)."""
        if (
            "response_format" in kwargs
            and self.structured_output == "auto"
            and getattr(exc, "status_code", None) in (400, 422)
            and re.search(r"(?i)response[_ ]format|json[_ ]schema|structured", str(exc))
        ):
            log.info("%s rejected the JSON-schema response format; using plain-text JSON", self.name)
            self._schema_rejected = True
            del kwargs["response_format"]
            return True
        return False

    # -- the endpoint pool and the shared rate limits (agents.endpoints, agents.rate_limits) --
    def _pooled(self) -> bool:
        return len(self.api_bases) > 1 or self.router_file is not None

    def _pool(self, litellm: Any):
        key_ref = (
            None
            if self.router_file
            # litellm reads os.environ/NAME itself; never the key
            else (f"os.environ/{self.api_key_env}" if self.api_key_env else PLACEHOLDER_KEY)
        )
        return shared_pool(litellm, self.name, api_bases=self.api_bases, router_file=self.router_file, key_ref=key_ref)

    def _send(
        self,
        litellm: Any,
        kwargs: dict[str, Any],
        tokens: int = 0,
        deployment: str | None = None,
        progress: Any = None,
        phases: dict[str, Any] | None = None,
        on_cancel: Any = None,
    ) -> tuple[Any, str | None]:
        """One HTTP attempt (in a pool: to ``deployment``, the id :meth:`EndpointPool.choose` gave), after
        this process's limiter gives it a turn with ``tokens`` (the prompt's estimate) reserved;
        (response, the endpoint that answered). ``phases`` gets the seconds of each part of it."""
        phases = {} if phases is None else phases
        limiter = rate_limits.installed()
        queued = time.perf_counter()
        if limiter is not None:
            limiter.before_call(self.name, tokens)
        phases["queue_s"] = time.perf_counter() - queued
        from vlmpose_core.agents.deadline import call_deadline, cuttable, was_cut

        try:
            with call_deadline(self.timeout), cuttable() as cut:
                if on_cancel is not None:
                    on_cancel(cut)  # a Stop from another thread shuts the socket this call waits on
                try:
                    if self._streams():
                        response = self._streamed(litellm, kwargs, deployment, progress, phases)
                    else:
                        sent = time.perf_counter()
                        response = (
                            self._pool(litellm).complete(kwargs, deployment)
                            if deployment is not None
                            else litellm.completion(**kwargs)
                        )
                        phases["answer_s"] = time.perf_counter() - sent
                except Exception:
                    if was_cut():  # what broke was the cut, not the server: no retry
                        raise CallCancelled("the call was ended") from None
                    raise
        except Exception:
            if limiter is not None:  # no usage reported: the reservation stands for the attempt
                limiter.after_call(self.name, None, tokens)
            raise
        if limiter is not None:
            limiter.after_call(self.name, sum(n or 0 for n in _usage(response)) or None, tokens)
        pooled_base = self._pool(litellm).api_base_of(deployment) if deployment is not None else None
        return response, answered_by(response) or pooled_base or self.api_base

    def _streamed(
        self, litellm: Any, kwargs: dict[str, Any], deployment: str | None, progress: Any, phases: dict[str, Any]
    ) -> Any:
        """One streamed HTTP attempt, its pieces handed to ``progress(text, reasoning)`` as they come; the
        response put together from them (the same fields a call without streaming returns).

        Raises :class:`IncompleteStream` when the stream ends without a finish reason (cut midway) and
        :class:`CallCancelled` when ``progress`` does (the stream is closed at once)."""
        call = {**kwargs, "stream": True}
        if self._stream_usage():
            call["stream_options"] = {"include_usage": True}
        from vlmpose_core.agents.deadline import last_content_type

        sent = time.perf_counter()
        stream = (
            self._pool(litellm).complete(call, deployment) if deployment is not None else litellm.completion(**call)
        )
        phases["headers_s"] = time.perf_counter() - sent
        raw, seen = getattr(stream, "completion_stream", None), {"chunks": 0, "usage": 0}
        if raw is not None:  # litellm counts tokens itself when the server sent none: note whether it did
            stream.completion_stream = _noting_usage(raw, seen)
        chunks: list[Any] = []
        text: list[str] = []
        thinking: list[str] = []
        finished = False
        try:
            for chunk in stream:
                chunks.append(chunk)
                choice = (getattr(chunk, "choices", None) or [None])[0]
                delta = getattr(choice, "delta", None)
                piece = getattr(delta, "content", None) or ""
                thought = getattr(delta, "reasoning_content", None) or ""
                finished = finished or bool(getattr(choice, "finish_reason", None))
                if not (piece or thought):
                    continue
                phases.setdefault("first_token_s", time.perf_counter() - sent)
                text.append(piece if isinstance(piece, str) else str(piece))
                thinking.append(thought if isinstance(thought, str) else str(thought))
                if progress is not None:
                    progress("".join(text), "".join(thinking))
        finally:
            _close_stream(stream)
            _close_stream(raw)
        phases["last_token_s"] = time.perf_counter() - sent
        if "first_token_s" not in phases and last_content_type().startswith("application/json"):
            raise NoStream()  # one JSON body, not a stream: a server that ignores "stream": true
        if not finished:
            raise IncompleteStream("the stream ended before the answer did (no finish reason)")
        response = litellm.stream_chunk_builder(chunks, messages=kwargs.get("messages"))
        if response is None:
            raise IncompleteStream("the stream held no answer")
        if seen["chunks"] and not seen["usage"] and getattr(response, "usage", None) is not None:
            response.usage.prompt_tokens = response.usage.completion_tokens = 0  # litellm's own count: none sent
        hidden = getattr(response, "_hidden_params", None)
        if isinstance(hidden, dict):  # a stream's api_base is the whole URL it read: the endpoint is said apart
            hidden.pop("api_base", None)
        if thinking and not _reasoning(response):  # a builder that drops it: what streamed is what was said
            response.choices[0].message.reasoning_content = "".join(thinking)
        return response

    def _streams(self) -> bool:
        """Whether calls ask for a stream now (``stream``, unless the server answered one without any)."""
        return self.stream and not self._stream_refused

    def _stream_usage(self) -> bool:
        """Whether litellm lists ``stream_options`` for this model (the usage then comes in the last chunk;
        other providers send it in their own stream events)."""
        if self._stream_usage_ok is None:
            self._stream_usage_ok = "stream_options" in self._supported_params()
        return self._stream_usage_ok

    def _supported_params(self) -> list[str]:
        """The OpenAI parameters litellm lists for this model's provider ([] for one it does not know: then
        no optional parameter is sent)."""
        litellm = litellm_module()
        try:
            model, provider, _, _ = litellm.get_llm_provider(self.name, api_base=self.api_base)
            return list(litellm.get_supported_openai_params(model=model, custom_llm_provider=provider) or [])
        except Exception:  # noqa: BLE001 - unknown provider
            return []

    def _api_key(self) -> str | None:
        if self.api_key_env is not None:
            value = os.environ.get(self.api_key_env)
            if not value:
                raise TransportFailure(
                    f"environment variable {self.api_key_env} is not set; export it with the API key for {self.name}",
                    0,
                    0.0,
                )
            return value
        if not self.api_base:
            return None
        # a local server gets a placeholder; a hosted provider behind an api_base (a proxy) gets its
        # own key variable as litellm reads it (ANTHROPIC_API_KEY, ...) when that is set
        return None if not self._is_local_server() and _provider_key_set(self.name) else PLACEHOLDER_KEY

    def _backoff(self, retries: int) -> float:
        base = min(MAX_BACKOFF_SECONDS, self.retry_base_seconds * 2**retries)
        return base * random.uniform(0.9, 1.1)


# -- helpers --------------------------------------------------------------------------
def _provider_key_set(model: str) -> bool:
    """Whether the environment holds the key variable litellm reads for ``model``'s provider."""
    try:
        return bool(litellm_module().validate_environment(model=model).get("keys_in_environment"))
    except Exception:  # unknown provider
        return False


def _text_bytes(texts: Any) -> int:
    """UTF-8 bytes of a text, a list of texts, or chat messages (their string or text-part contents)."""
    if isinstance(texts, str):
        return len(texts.encode("utf-8", "replace"))
    total = 0
    for item in texts:
        if isinstance(item, dict):
            content = item.get("content")
            parts = (
                [content]
                if isinstance(content, str)
                else [p.get("text", "") for p in content or [] if isinstance(p, dict)]
            )
            total += sum(_text_bytes(p) for p in parts)
        else:
            total += _text_bytes(item)
    return total


def _pixels(image: ImageInput) -> Any:
    """The (H, W, 3) uint8 RGB pixels of ``image`` (an alpha channel is dropped)."""
    import numpy as np

    pixels = np.asarray(image.pixels)
    if pixels.dtype != np.uint8 or pixels.ndim != 3 or pixels.shape[2] not in (3, 4):
        raise VlmposeError(f"image {image.number} must be (H, W, 3) uint8 RGB, got {pixels.shape} {pixels.dtype}")
    return pixels[..., :3]


def _real_key(secret: str | None) -> str | None:
    """The key in use, unless it is the placeholder sent to local servers."""
    return None if secret == PLACEHOLDER_KEY else secret


def _content(response: Any) -> str:
    try:
        content = response.choices[0].message.content
    except (AttributeError, IndexError, KeyError, TypeError):
        return ""
    if isinstance(content, list):  # some providers return parts
        content = "".join(p.get("text", "") if isinstance(p, dict) else str(p) for p in content)
    return content or ""


class NoStream(Exception):
    """A stream request answered with nothing a stream holds (the server ignored ``"stream": true``)."""


def _reasoning(response: Any) -> str:
    """The thinking text litellm mapped from the provider's own field (``reasoning_content``), or ''."""
    try:
        text = response.choices[0].message.reasoning_content
    except (AttributeError, IndexError, KeyError, TypeError):
        return ""
    return text if isinstance(text, str) else ""


def _reporter(request: AgentRequest, ask: int) -> Any:
    """``progress(text, reasoning)`` for one ask of ``request``: a :class:`CallProgress` to its ``on_progress``."""
    listener = request.on_progress
    if listener is None:
        return None
    started = time.perf_counter()

    def progress(text: str, reasoning: str) -> None:
        listener(CallProgress(text=text, reasoning=reasoning, ask=ask, seconds=time.perf_counter() - started))

    return progress


def _noting_usage(chunks: Any, seen: dict[str, int]) -> Iterator[Any]:
    """The provider's raw stream ``chunks`` as they come, counted in ``seen`` (``chunks``, and ``usage``: those
    that carry a usage)."""
    for chunk in chunks:
        usage = chunk.get("usage") if isinstance(chunk, dict) else getattr(chunk, "usage", None)
        seen["chunks"] += 1
        seen["usage"] += 1 if usage else 0
        yield chunk


def _close_stream(stream: Any) -> None:
    """End a litellm stream's HTTP response now (a stream given up midway is not read to its end)."""
    for holder in (stream, getattr(stream, "completion_stream", None)):
        for name in ("close", "response"):
            target = getattr(holder, name, None)
            target = getattr(target, "close", None) if name == "response" else target
            if callable(target):
                try:
                    target()
                except Exception:  # noqa: BLE001 - already closed, or no such thing
                    pass


def _finish_reason(response: Any) -> str | None:
    """The OpenAI-style finish reason litellm mapped from the provider's own (``length``,
    ``content_filter``, ``stop``...), or None."""
    try:
        reason = response.choices[0].finish_reason
    except (AttributeError, IndexError, KeyError, TypeError):
        return None
    return str(reason) if reason else None


def _usage(response: Any, model: str | None = None) -> tuple[int | None, int | None]:
    """(prompt, completion) tokens the provider reported, each None when it sent none or a count that
    cannot be one (negative, fractional, not a number): such a count is refused, never summed, and
    with ``model`` given a warning line says so."""
    p, c = _reported_usage(response)
    if not p and not c:  # litellm fills zeros when the server sent no usage
        return None, None
    counts = _token_count(p), _token_count(c)
    refused = _refused_counts(response)
    if refused and model is not None:
        log.warning(
            "%s: the provider reported impossible token counts (%s); recorded as unknown",
            model,
            ", ".join(refused)[:200],
        )
    return counts


def _reported_usage(response: Any) -> tuple[Any, Any]:
    """The (prompt, completion) token counts of ``response`` as the provider sent them."""
    usage = getattr(response, "usage", None)
    return getattr(usage, "prompt_tokens", None), getattr(usage, "completion_tokens", None)


def _refused_counts(response: Any) -> list[str]:
    """'prompt -1000'... for each reported token count of ``response`` that cannot be one."""
    named = zip(("prompt", "completion"), _reported_usage(response))
    return [f"{name} {value!r}" for name, value in named if value is not None and _token_count(value) is None]


def _token_count(value: Any) -> int | None:
    """``value`` as a token count (a whole number >= 0), or None when it is not one."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return None
    return int(value) if value >= 0 and value == int(value) else None


def _cost(litellm: Any, response: Any) -> float | None:
    """The call's cost (USD) as litellm prices it; None when it cannot, or the usage it would be priced
    from is impossible, or the price is negative."""
    if _refused_counts(response):
        return None
    hidden = getattr(response, "_hidden_params", None) or {}
    cost = hidden.get("response_cost")
    if cost is None and "response_cost" not in hidden:  # litellm did not price it (None: it tried, not in its map)
        try:
            cost = litellm.completion_cost(completion_response=response)
        except Exception:  # model not in the cost map
            return None
    if cost is None:
        return None
    try:
        cost = float(cost)
    except (TypeError, ValueError):
        return None
    return cost if math.isfinite(cost) and cost >= 0 else None


def _step_error(message: str, attempts: list[Attempt]) -> StepError:
    err = StepError(one_line(message))
    err.attempts = attempts  # every attempt of the failed step, for the session record
    return err


def _text_chars(messages: list[dict[str, Any]]) -> int:
    """Characters of text in OpenAI-format ``messages`` (images are counted apart)."""
    total = 0
    for message in messages:
        content = message.get("content")
        if isinstance(content, str):
            total += len(content)
        elif isinstance(content, list):
            total += sum(len(part.get("text") or "") for part in content if isinstance(part, dict))
    return total
