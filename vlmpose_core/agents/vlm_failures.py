"""What went wrong in a litellm call: one line for the user, whether to retry, how long to wait.

Transport failures (timeouts, HTTP 429, 5xx, connection errors: nothing listening, or a
connection the server closed in the middle of its answer) are retryable, waiting what
``Retry-After`` says when the server sends it; other HTTP errors (401, 403, 404, 400) and
a request that could not be encoded are not. No text here ever holds the key.
"""

from __future__ import annotations

import email.utils
import json
import math
import re
import time
from typing import Any, NamedTuple

from vlmpose_core.agents.vlm_messages import one_line
from vlmpose_core.secrets import redact


class TransportFailure(Exception):
    """A call that failed for good; ``text`` is one line for the user, ``retries`` made, ``tries`` the
    seconds of each HTTP try's phases."""

    def __init__(self, text: str, retries: int, seconds: float, tries: list | None = None) -> None:
        super().__init__(text)
        self.text, self.retries, self.seconds, self.tries = text, retries, seconds, list(tries or [])


class IncompleteStream(Exception):
    """A streamed answer that ended before its finish reason came: the connection closed midway."""


class Failure(NamedTuple):
    """One failed attempt, classified: ``what`` happened, ``detail`` (': server words' or ''),
    ``hint`` ('; what to do' or ''), whether it is ``retryable``, the server's ``wait``
    (Retry-After seconds) or None, and whether that wait was ``capped`` (``detail`` says so)."""

    what: str
    detail: str
    hint: str
    retryable: bool
    wait: float | None = None
    capped: bool = False


def classify_failure(
    exc: Exception,
    litellm: Any,
    *,
    key: str | None,
    timeout: float,
    api_base: str | None,
    api_key_env: str | None,
    max_retry_after: float,
) -> Failure:
    """What a failed ``litellm.completion`` call means for the user and for the retry loop.

    litellm : the imported litellm module (its exception classes). key : the real key in use
    (redacted from the server's words). timeout : seconds per call (its whole deadline). api_base, api_key_env :
    the agent's settings, named in the hints. max_retry_after : cap on a Retry-After (seconds).
    """
    status = getattr(exc, "status_code", None)
    status = status if isinstance(status, int) else None
    detail = redact(provider_reason(exc) or _detail(exc), key)
    if _caused_by(exc, UnicodeError):  # litellm tags a request it could not encode as HTTP 500
        return Failure(
            "could not encode the request (it was never sent)",
            detail,
            "; check the instruction and prompt texts for broken characters",
            False,
        )
    if isinstance(exc, litellm.Timeout) or "timed out" in str(exc).lower() and status in (None, 408):
        return Failure(f"no answer within the {timeout:g} s timeout", "", "; raise `timeout` or check the server", True)
    if isinstance(exc, litellm.RateLimitError) or status == 429:
        note = capped_note(exc, max_retry_after)
        return Failure(
            "rate limited (HTTP 429)",
            detail + note,
            "; wait and retry, or lower the request rate",
            True,
            retry_after_seconds(exc, max_retry_after),
            bool(note),
        )
    ollama = _ollama_stream_error(exc)
    if ollama:  # an {"error": ...} line in the middle of Ollama's NDJSON stream (litellm tags it HTTP 400)
        return Failure(
            f"{api_base or 'the provider'} sent an error in the middle of its answer",
            redact(f": ollama says {ollama}", key),
            "; the model server failed while answering",
            True,
        )
    decoding = _decoding_error(exc)
    if decoding:  # litellm tags a body httpx could not decode "Connection error" too; the server was reached
        return Failure(
            f"{api_base or 'the provider'} sent an answer that could not be decoded ({decoding})",
            "",
            "; the server or a proxy in between sent a broken compressed answer",
            True,
        )
    if _dropped_mid_answer(exc):  # litellm tags these "Connection error" / HTTP 500 too
        return Failure(
            f"{api_base or 'the provider'} closed the connection in the middle of its answer",
            "",
            "; the server may have crashed or restarted, or a proxy cut the link",
            True,
        )
    if isinstance(exc, litellm.APIConnectionError) or _is_connection_error(exc):  # litellm tags these HTTP 500
        return Failure(f"cannot connect to {api_base or 'the provider'}", "", "; is the server running?", True)
    if status is not None and status >= 500:
        shown = _provider_status(exc) or status  # litellm reports Anthropic's 529 "overloaded" as 500
        note = capped_note(exc, max_retry_after)
        return Failure(
            f"server error (HTTP {shown})",
            detail + note,
            "",
            True,
            retry_after_seconds(exc, max_retry_after),
            bool(note),
        )
    if isinstance(exc, litellm.AuthenticationError) or status in (401, 403):
        where = f"${api_key_env}" if api_key_env else "the provider's API key variable (or `api_key_env`)"
        return Failure(f"the server refused the API key (HTTP {status or 401})", detail, f"; check {where}", False)
    if isinstance(exc, litellm.NotFoundError) or status == 404:
        return Failure("model or endpoint not found (HTTP 404)", detail, "; check the model name and `api_base`", False)
    if status is not None:
        return Failure(f"request rejected (HTTP {status})", detail, "", False)
    return Failure(type(exc).__name__, detail, "", False)


CUT_SHORT = {
    "length": "the answer stopped at the output token limit (finish reason length)",
    "content_filter": "the provider's safety filter stopped the answer (finish reason content_filter)",
}
"""Finish reasons (litellm's OpenAI spelling of Anthropic's max_tokens / refusal, Gemini's MAX_TOKENS /
SAFETY, Ollama's length) that explain an answer which does not parse."""


def cut_short_note(finish_reason: str | None) -> str:
    """'<why the answer was cut short>: ' for a finish reason in :data:`CUT_SHORT`, else ''."""
    note = CUT_SHORT.get(finish_reason or "")
    return f"{note}: " if note else ""


def retry_after_seconds(exc: Exception, cap: float) -> float | None:
    """Seconds the server asked to wait (:func:`requested_wait`), clamped to [0, ``cap``]; None when it
    sent none that can be read."""
    seconds = requested_wait(exc)
    return None if seconds is None else min(max(seconds, 0.0), cap)


def capped_note(exc: Exception, cap: float) -> str:
    """' (the server asked to wait N s; waiting at most CAP s)' when its Retry-After is over ``cap``, else ''."""
    seconds = requested_wait(exc)
    if seconds is None or seconds <= cap:
        return ""
    return f" (the server asked to wait {seconds:g} s; waiting at most {cap:g} s)"


def requested_wait(exc: Exception) -> float | None:
    """Seconds the server asked to wait (``Retry-After-Ms`` or ``Retry-After``: seconds or an HTTP
    date), as sent; None when it sent none that can be read."""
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
    return seconds if math.isfinite(seconds) else None


def provider_reason(exc: Exception) -> str:
    """': <provider> says <reason>: <message>' from the provider's own error body inside ``exc``
    (Anthropic ``error.type``, Gemini ``error.status``, Ollama's ``error`` text, vLLM / OpenAI
    ``type`` and ``message``), or '' when the text holds no such body."""
    text = str(exc)
    body = None
    decoder = json.JSONDecoder()
    for start in (i for i, ch in enumerate(text) if ch == "{"):
        try:
            body, _ = decoder.raw_decode(text, start)
            break
        except ValueError:
            continue
    if not isinstance(body, dict):
        return ""
    error = body.get("error", body)
    if isinstance(error, str):
        reason, message = "", error
    elif isinstance(error, dict):
        reason = error.get("status") or error.get("type") or ""
        message = error.get("message") or ""
    else:
        return ""
    if not message and not reason:
        return ""
    provider = getattr(exc, "llm_provider", None) or "the provider"
    words = one_line(f"{reason}: {message}" if reason and message else reason or message)
    return f": {provider} says " + (words[:200] + "..." if len(words) > 200 else words)


def _ollama_stream_error(exc: Exception) -> str:
    """The words of an ``{"error": ...}`` line litellm met in Ollama's stream, or ''."""
    match = re.search(r"unexpected response from Ollama: \{['\"]error['\"]: ['\"](.{1,300}?)['\"]\}", str(exc))
    return one_line(match.group(1)) if match else ""


def _detail(exc: Exception) -> str:
    """The server's own words, shortened: ': <message>' or ''."""
    text = one_line(str(exc))
    text = re.sub(r"^(litellm\.\w+:\s*)+", "", text)
    text = re.sub(r"^(\w+Error:\s*)+", "", text)
    text = text.split(" - ", 1)[1] if " - " in text and "Exception" in text.split(" - ", 1)[0] else text
    text = text.strip()
    if not text:
        return ""
    return ": " + (text[:200] + "..." if len(text) > 200 else text)


def _provider_status(exc: BaseException | None) -> int | None:
    """The HTTP status the provider itself sent: the last one set along the chain of causes."""
    found = None
    for _ in range(8):
        if exc is None:
            break
        code = getattr(exc, "status_code", None)
        found = code if isinstance(code, int) else found
        exc = exc.__cause__ or exc.__context__
    return found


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
    cur: BaseException | None = exc
    while cur is not None and seen < 8:
        if isinstance(cur, ConnectionError) or type(cur).__name__ in ("APIConnectionError", "ConnectError"):
            return True
        cur = cur.__cause__ or cur.__context__
        seen += 1
    return False


def _decoding_error(exc: BaseException | None) -> str:
    """The decoder's words when ``exc`` comes from a response body httpx could not decode (a
    ``Content-Encoding: gzip`` that is not gzip...), else ''."""
    for _ in range(8):
        if exc is None:
            return ""
        if type(exc).__name__ == "DecodingError":
            return one_line(str(exc))[:200] or "DecodingError"
        exc = exc.__cause__ or exc.__context__
    return ""


_DROPPED = (
    "RemoteProtocolError",
    "ReadError",
    "IncompleteRead",
    "ConnectionResetError",
    "ChunkedEncodingError",
    "ProtocolError",
    "IncompleteStream",
)
"""Exception names (httpx, httpcore, h11, http.client, requests) of a connection that was made and then lost."""


def _dropped_mid_answer(exc: BaseException) -> bool:
    """True when the server was reached but the connection ended before the answer did."""
    seen = 0
    cur: BaseException | None = exc
    while cur is not None and seen < 8:
        name = type(cur).__name__
        if name in ("ConnectError", "ConnectionRefusedError", "ConnectTimeout"):
            return False
        if name in _DROPPED:
            return True
        cur = cur.__cause__ or cur.__context__
        seen += 1
    return False
