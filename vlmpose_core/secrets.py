"""What counts as an API key, and how it is kept out of files, logs and messages.

The one place for that fact. A string *looks like a key* when it is

- a known key shape: ``sk-...`` / ``sk_...`` (OpenAI, Anthropic, many proxies), ``AIza...``
  (Google), ``ghp_`` / ``github_pat_`` (GitHub), ``hf_`` (Hugging Face), ``xox?-`` (Slack),
  ``AKIA...`` (AWS), each followed by enough key characters;
- a long high-entropy token: 32+ characters of ``[A-Za-z0-9_-.]`` with a 24+ character part
  that mixes upper case, lower case and digits, changes between them often, and has more
  than :data:`MIN_ENTROPY_BITS` bits per character (words, identifiers, paths and hex
  digests do not qualify);
- or the value of an environment variable whose name ends in ``_API_KEY`` or ``_TOKEN``
  (also ``_KEY`` and ``_SECRET``; or is exactly one of those words), whatever its length.

:func:`redact` replaces every such string in a text with :data:`REDACTED`, and also what
follows a credential label (``Authorization: Bearer ...``, ``api_key=...``) and, in every URL
(:func:`redact_url`), the userinfo password and each query value whose name says it is a
credential (key, token, secret, sig, password, ...) or that looks like a key.
:func:`check_api_key_env` refuses an ``--api-key-env`` value that is not a variable NAME,
without ever repeating the value.
"""

from __future__ import annotations

import functools
import math
import os
import re
from collections import Counter
from typing import Any

REDACTED = "[redacted key]"
MIN_TOKEN_LENGTH = 32
MIN_SEGMENT_LENGTH = 24
"""... of which one part between separators (``-``, ``_``, ``.``) is at least this long."""
MIN_ENTROPY_BITS = 3.7
"""Shannon entropy per character above which a long mixed token is taken for a key (random
base62 text has about 4.5-5; English identifiers of that length have about 3.5-3.9)."""
MIN_REDACT_LENGTH = 6
"""Environment values shorter than this are recognised by :func:`looks_like_key` but not
searched for inside longer texts (replacing every "abc" in an answer would garble it)."""
ENV_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")

_KNOWN_SHAPES = re.compile(
    r"(?<![A-Za-z0-9])(?:sk-|sk_|AIza|ghp_|gho_|ghs_|github_pat_|hf_|xox[abprs]-|AKIA)[A-Za-z0-9_\-]{12,}"
)
_TOKEN = re.compile(r"[A-Za-z0-9_\-.]{%d,}" % MIN_TOKEN_LENGTH)
_LABELLED = re.compile(
    r"(?i)(\bauthorization\b|\bx-api-key\b|\bapi[-_]?key\b)([\"':= ]+)((?:bearer|basic|token)\s+)?([^\s\"',;&}]{8,})"
)
_URL = re.compile(r"(?i)\b[a-z][a-z0-9+.\-]*://[^\s\"'<>]+")
_URL_PARTS = re.compile(r"(?is)([a-z][a-z0-9+.\-]*://)([^/?#]*)([^?#]*)(\?[^#]*)?(#.*)?")
_SECRET_PARAM = re.compile(
    r"(?i)(?:^|[^a-z])(?:api_?key|key|token|secret|pass(?:word|wd)?|pwd|sig(?:nature)?|auth|"
    r"credentials?|bearer|session|code)(?:$|[^a-z])"
)
"""A URL parameter name that says its value is a credential, as a whole word of the name (``access_token``,
``X-Amz-Signature``; not ``keyword`` or ``unicode``)."""
_SECRET_ENV_NAME = re.compile(r"(?:^|_)(?:API_KEY|KEY|TOKEN|SECRET)$", re.IGNORECASE)


def secret_env_values() -> set[str]:
    """Values of the environment variables named like a key holder (``*_API_KEY``, ``*_TOKEN``, ...).

    Read afresh each call (a test or a user may set a key at any time), but only the values of
    the names that qualify are decoded; which names qualify is remembered.
    """
    values = set()
    for name in os.environ:
        if _secret_env_name(name):
            value = os.environ.get(name)
            if value:
                values.add(value)
    return values


@functools.lru_cache(maxsize=4096)
def _secret_env_name(name: str) -> bool:
    return _SECRET_ENV_NAME.search(name) is not None


def _entropy(text: str) -> float:
    counts = Counter(text)
    n = len(text)
    return -sum(c / n * math.log2(c / n) for c in counts.values())


def _class(ch: str) -> int:
    return 0 if ch.islower() else 1 if ch.isupper() else 2


def _random_looking(part: str) -> bool:
    """Mixed case and digits, changing character class often (as random text does, and
    CamelCase words do not: about 0.6 of neighbours differ in base62 noise, under 0.4 in words),
    with high entropy."""
    if len(part) < MIN_SEGMENT_LENGTH:
        return False
    if not (re.search(r"[a-z]", part) and re.search(r"[A-Z]", part) and re.search(r"[0-9]", part)):
        return False
    changes = sum(_class(a) != _class(b) for a, b in zip(part, part[1:])) / (len(part) - 1)
    return changes >= 0.45 and _entropy(part) > MIN_ENTROPY_BITS


def _high_entropy(token: str) -> bool:
    """A long token one of whose separator-free parts looks random."""
    if len(token.strip("-_.")) < MIN_TOKEN_LENGTH:
        return False
    return any(_random_looking(part) for part in re.split(r"[-_.]", token))


def looks_like_key(text: Any) -> bool:
    """True when ``text`` (a whole value, surrounding blanks ignored) is, or holds, an API key."""
    if not isinstance(text, str):
        return False
    value = text.strip()
    if not value:
        return False
    env_values = secret_env_values()
    if value in env_values:
        return True
    if _KNOWN_SHAPES.search(value):
        return True
    if any(_high_entropy(t) for t in _TOKEN.findall(value)):
        return True
    return any(len(v) >= MIN_REDACT_LENGTH and v in value for v in env_values)


def redact(text: Any, *extra: str | None) -> Any:
    """``text`` with every key-like string replaced by :data:`REDACTED` (non-strings returned as they are).

    extra : further secrets to remove (e.g. the key in use), whatever their shape.
    """
    if not isinstance(text, str) or not text:
        return text
    return _redact(text, _secrets_to_find(extra))


def _secrets_to_find(extra: tuple[str | None, ...] = ()) -> list[str]:
    """The environment's key values (long enough to search for) and ``extra``, longest first."""
    values = {v for v in secret_env_values() if len(v) >= MIN_REDACT_LENGTH}
    values |= {v for v in extra if v}
    return sorted(values, key=len, reverse=True)


def redact_url(url: str) -> str:
    """``url`` with its userinfo password (a user name alone too: ``https://TOKEN@host`` is how tokens ride
    in URLs) and every query, fragment or ``;``-parameter value whose name says it is a credential
    (``key``, ``token``, ``secret``, ``sig``, ``pass``, ``session``, ...) or that looks like a key replaced
    by :data:`REDACTED`; other parts kept as they are."""
    m = _URL_PARTS.fullmatch(url)
    if m is None:
        return url
    scheme, authority, path, query, fragment = (g or "" for g in m.groups())
    if "@" in authority:
        userinfo, host = authority.rsplit("@", 1)
        user, colon, password = userinfo.partition(":")
        if password and not password.startswith("[redacted"):
            password = REDACTED
        elif not colon and user and not user.startswith("[redacted"):
            user = REDACTED
        authority = f"{user}{colon}{password}@{host}"
    if ";" in path:  # matrix parameters: /v1;token=KEY
        head, _, params = path.partition(";")
        path = head + _redact_params(";" + params, ";")
    return scheme + authority + path + _redact_params(query) + _redact_params(fragment)


def _unquote(text: str) -> str:
    from urllib.parse import unquote

    return unquote(text)


def _redact_params(part: str, separator: str = "&") -> str:
    """A ``?query``, ``#fragment`` or ``;params`` with the credential values of its ``name=value`` pairs redacted."""
    if len(part) < 2:
        return part
    pairs = []
    for pair in part[1:].split(separator):
        name, eq, value = pair.partition("=")
        if (
            eq
            and value
            and not value.startswith("[redacted")
            and (_SECRET_PARAM.search(_unquote(name)) or looks_like_key(_unquote(value)))
        ):
            value = REDACTED
        pairs.append(f"{name}{eq}{value}")
    return part[0] + separator.join(pairs)


def _redact(text: str, values: list[str]) -> str:
    if "://" in text:
        text = _URL.sub(lambda m: redact_url(m.group(0)), text)
    for value in values:
        text = text.replace(value, REDACTED)
    text = _KNOWN_SHAPES.sub(REDACTED, text)
    text = _TOKEN.sub(lambda m: REDACTED if _high_entropy(m.group(0)) else m.group(0), text)
    return _LABELLED.sub(_redact_label, text)


def _redact_label(m: re.Match) -> str:
    value = m.group(4)
    if value == REDACTED.split()[0] or value.startswith("[redacted"):
        return m.group(0)
    return f"{m.group(1)}{m.group(2)}{m.group(3) or ''}{REDACTED}"


def redact_deep(value: Any) -> Any:
    """:func:`redact` applied to every string inside nested dicts, lists and tuples (the environment is
    read once per call, not once per string)."""
    return _redact_deep(value, _secrets_to_find())


def _redact_deep(value: Any, secrets: list[str]) -> Any:
    if isinstance(value, str):
        return _redact(value, secrets) if value else value
    if isinstance(value, dict):
        return {k: _redact_deep(v, secrets) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_redact_deep(v, secrets) for v in value)
    return value


def check_api_key_env(value: str | None) -> str | None:
    """``value`` if it is a usable environment variable NAME (or None); else a VlmposeError.

    The message never repeats the value: a key pasted here must not reach a terminal or log.
    """
    from vlmpose_core.errors import VlmposeError

    if value is None:
        return None
    if looks_like_key(value):
        raise VlmposeError(
            "the value of `api_key_env` looks like a key itself; pass the NAME of the environment "
            "variable that holds it, e.g. `api_key_env` OPENAI_API_KEY"
        )
    if not ENV_NAME.fullmatch(value):
        raise VlmposeError(
            "`api_key_env` must be the NAME of an environment variable (letters, digits and _, "
            "not starting with a digit), e.g. `api_key_env` OPENAI_API_KEY"
        )
    return value
