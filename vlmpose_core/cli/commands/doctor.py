"""`vlmpose doctor`: is this model ready for vlmpose? One table, no billed call unless --ping.

Rows: the key (the variable's name and whether it is set, never its value), whether litellm
routes and knows the model, whether it takes images and structured output, whether the
endpoint answers (``--api-base``: a GET of the provider's model list, which costs nothing),
the image limits and scaling that apply (vlmpose_core/agents/image_policy.py), hints for the
paper's models, and with ``--ping`` one tiny call (billed) with its tokens and cost.
"""

from __future__ import annotations

import argparse
import re
import sys
import time
from dataclasses import dataclass

HELP = "check a model before a run: key, litellm support, images, structured output, endpoint, image limits"

OK, WARN, FAIL = "ok", "warn", "FAIL"

VLLM_SERVE_INTERNVL3 = (
    "vllm serve OpenGVLab/InternVL3-14B --trust-remote-code "
    "--limit-mm-per-prompt '{\"image\": 10}' --max-model-len 32768"
)
"""The one copy of the paper's InternVL3 server command line (README points to this hint)."""

HINTS = (  # (regex on the model name, hint): the paper's models and the local servers
    (
        r"gpt-5",
        "GPT-5.2 is the paper's reasoning model: --reasoning-effort low|medium|high sets its effort "
        "(litellm passes it where supported); the key is OPENAI_API_KEY",
    ),
    (
        r"gemini",
        "Gemini 2.5: --reasoning-effort low|medium|high becomes a thinking budget through litellm; "
        "the paper used gemini/gemini-2.5-flash-lite; the key is GEMINI_API_KEY",
    ),
    (
        r"internvl",
        f"InternVL3 on vLLM: {VLLM_SERVE_INTERNVL3}, then "
        "--model hosted_vllm/OpenGVLab/InternVL3-14B --api-base http://127.0.0.1:8000/v1",
    ),
    (
        r"^(ollama|ollama_chat)/",
        "Ollama: prefer ollama_chat/<name> (the chat route with images per message); --api-base http://127.0.0.1:11434",
    ),
    (
        r"^hosted_vllm/",
        "vLLM: the name after hosted_vllm/ must be the server's --served-model-name; raise "
        "--limit-mm-per-prompt to the number of views (--views, default 10)",
    ),
)


@dataclass
class Row:
    check: str
    status: str
    detail: str


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from vlmpose_core.cli.commands.loop_options import add_config_arguments
    from vlmpose_core.cli.values import model_name, positive_number, url

    parser.add_argument("--model", required=True, type=model_name, metavar="NAME", help="litellm model name to check")
    parser.add_argument(
        "--api-base", default=None, type=url, metavar="URL", help="the server to check (vLLM, Ollama, a proxy)"
    )
    parser.add_argument(
        "--api-key-env",
        default=None,
        metavar="VAR",
        help="NAME of the environment variable holding the key (default: the provider's own)",
    )
    parser.add_argument("--ping", action="store_true", help="make one tiny model call (billed by the provider)")
    parser.add_argument(
        "--timeout", type=positive_number(), default=10.0, metavar="SEC", help="seconds for the endpoint check and ping"
    )
    add_config_arguments(parser, ("size", "views"), help={"size": "view size for the image row"})


def run(args: argparse.Namespace) -> int:
    from vlmpose_core.agents.local_server import is_local_server
    from vlmpose_core.agents.vlm import litellm_module
    from vlmpose_core.errors import VlmposeError
    from vlmpose_core.secrets import check_api_key_env, looks_like_key

    if looks_like_key(args.model):
        raise VlmposeError("the value of --model looks like an API key; give a model name")
    check_api_key_env(args.api_key_env)
    litellm = litellm_module()
    name = args.model.strip()
    local = is_local_server(name, args.api_base)
    rows: list[Row] = []
    provider = _route(litellm, name, args.api_base, rows)
    if provider is None:
        _print_table(name, rows)
        raise VlmposeError(f"{name} is not ready: litellm cannot route it (see the table above)")
    rows.append(_key_row(litellm, name, provider, args.api_key_env, local))
    rows.append(_known_row(litellm, name))
    rows += _capability_rows(litellm, name, local)
    if args.api_base or provider in ("ollama", "ollama_chat"):  # litellm's Ollama default is this machine
        import os

        base = args.api_base or os.environ.get("OLLAMA_API_BASE") or "http://localhost:11434"
        rows.append(_endpoint_row(name, provider, base, args.api_key_env, args.timeout))
    elif local:
        rows.append(Row("endpoint", FAIL, "a local server's model needs --api-base URL (where the server listens)"))
    rows += _image_rows(name, args.api_base, args.size, args.views)
    rows += [Row("hint", "", text) for pattern, text in HINTS if re.search(pattern, name, re.I)]
    if args.ping:
        rows.append(_ping_row(name, args))
    _print_table(name, rows)
    failed = [r.check for r in rows if r.status == FAIL]
    if failed:
        raise VlmposeError(f"{name} is not ready: {', '.join(failed)} (see the table above)")
    return 0


def _route(litellm, name: str, api_base: str | None, rows: list[Row]) -> str | None:
    try:
        _, provider, _, _ = litellm.get_llm_provider(name, api_base=api_base)
    except Exception:  # noqa: BLE001 - litellm's words are long; ours say what to do
        rows.append(
            Row(
                "provider",
                FAIL,
                f"litellm cannot route {name!r}; give a provider prefix "
                "(openai/, anthropic/, gemini/, ollama_chat/, hosted_vllm/ ...)",
            )
        )
        return None
    rows.append(Row("provider", OK, f"litellm routes it to {provider}"))
    return provider


def _key_row(litellm, name: str, provider: str, api_key_env: str | None, local: bool) -> Row:
    import os

    if api_key_env:
        state = "set" if os.environ.get(api_key_env) else "NOT SET"
        return Row("key", OK if state == "set" else FAIL, f"{api_key_env} {state} (--api-key-env)")
    if local:
        return Row("key", OK, "none needed: a local server gets a placeholder key")
    try:
        env = litellm.validate_environment(model=name)
    except Exception:  # noqa: BLE001
        env = {"keys_in_environment": False, "missing_keys": []}
    missing = [k for k in env.get("missing_keys") or [] if k.endswith("_KEY")]
    if env.get("keys_in_environment") or not missing:
        return Row("key", OK, f"{provider}'s key variable is set")
    return Row("key", FAIL, f"{' or '.join(missing)} NOT SET; export it (or name another with --api-key-env)")


def _known_row(litellm, name: str) -> Row:
    try:
        info = litellm.get_model_info(name)
    except Exception:  # noqa: BLE001 - not in the model map
        return Row(
            "model map", WARN, "not in litellm's model map: no price (cost is not recorded), capabilities unknown"
        )
    price_in, price_out = info.get("input_cost_per_token"), info.get("output_cost_per_token")
    if price_in:
        return Row(
            "model map",
            OK,
            f"known; ${price_in * 1e6:g} / ${(price_out or 0) * 1e6:g} per million input / output tokens",
        )
    return Row("model map", OK, "known; no price (cost recorded as 0)")


def _capability_rows(litellm, name: str, local: bool) -> list[Row]:
    def ask(fn) -> bool | None:
        try:
            return bool(fn(model=name))
        except Exception:  # noqa: BLE001 - unknown model
            return None

    vision, schema = ask(litellm.supports_vision), ask(litellm.supports_response_schema)
    if vision:
        images = Row("images", OK, "takes images (litellm.supports_vision)")
    elif local:
        images = Row("images", WARN, "litellm does not know; the server's model decides (check the endpoint row)")
    else:
        images = Row("images", FAIL, "litellm says this model takes no images; vlmpose needs a vision model")
    if local:
        structured = Row(
            "structured output",
            OK,
            "local server: plain-text JSON by default (--structured-output on sends the schema)",
        )
    elif schema:
        structured = Row("structured output", OK, "JSON schema sent (litellm.supports_response_schema)")
    else:
        structured = Row("structured output", WARN, "no JSON schema support known: plain-text JSON, parsed leniently")
    return [images, structured]


def _endpoint_row(name: str, provider: str | None, api_base: str, api_key_env: str | None, timeout: float) -> Row:
    """GET the provider's model list at ``api_base`` (free): does it answer, and does it serve ``name``?"""
    import json
    import os
    import urllib.error
    import urllib.request

    base = api_base.rstrip("/")
    served = name.split("/", 1)[1] if "/" in name else name
    key = os.environ.get(api_key_env) if api_key_env else None
    headers: dict[str, str] = {}
    if provider == "anthropic":
        url, headers = (
            f"{base}/v1/models",
            {"x-api-key": key or os.environ.get("ANTHROPIC_API_KEY", ""), "anthropic-version": "2023-06-01"},
        )
    elif provider == "gemini":
        url, headers = f"{base}/models", {"x-goog-api-key": key or os.environ.get("GEMINI_API_KEY", "")}
    elif provider in ("ollama", "ollama_chat"):
        url = f"{base}/api/tags"
    else:
        url = f"{base}/models"
        if key:
            headers["Authorization"] = f"Bearer {key}"
    start = time.perf_counter()
    try:
        with urllib.request.urlopen(urllib.request.Request(url, headers=headers), timeout=timeout) as resp:
            body = _read_within(resp, start + timeout)
    except urllib.error.HTTPError as exc:
        return Row("endpoint", FAIL, f"{url} answered HTTP {exc.code}")
    except TimeoutError:  # a read, or the whole body, past --timeout
        return Row("endpoint", FAIL, f"{url} did not finish answering within {timeout:g} s (--timeout)")
    except (urllib.error.URLError, OSError) as exc:
        reason = getattr(exc, "reason", exc)
        return Row("endpoint", FAIL, f"no answer from {base} ({reason}); is the server running?")
    ms = (time.perf_counter() - start) * 1e3
    try:
        data = json.loads(body)
    except ValueError:
        return Row("endpoint", WARN, f"{url} answered in {ms:.0f} ms, but not with JSON")
    listed = _listed_models(data)
    if listed is None:
        return Row(
            "endpoint",
            WARN,
            f"{url} answered in {ms:.0f} ms, but its model list was not understood "
            "(expected an object with a list of models under 'data' or 'models')",
        )
    if provider in ("hosted_vllm", "ollama", "ollama_chat", "openai") and listed and served not in listed:
        return Row(
            "endpoint",
            FAIL,
            f"answers in {ms:.0f} ms but does not serve {served!r} (it serves: {', '.join(listed[:5])})",
        )
    detail = f"answers in {ms:.0f} ms" + (f"; serves {served}" if served in listed else "")
    if provider in ("ollama", "ollama_chat"):
        detail += _ollama_vision(base, served, timeout)
    return Row("endpoint", OK, detail)


MAX_LIST_BYTES = 8 << 20
"""The most of a model-list body the endpoint check reads."""


def _read_within(resp, deadline: float) -> bytes:
    """``resp``'s body, read by ``deadline`` (a ``time.perf_counter()`` value; TimeoutError after it, so a
    body dripped or never ending is an answer in time) and at most :data:`MAX_LIST_BYTES` of it."""
    body = b""
    while len(body) < MAX_LIST_BYTES:
        if time.perf_counter() > deadline:
            raise TimeoutError("the answer did not end in time")
        chunk = resp.read1(64 << 10)
        if not chunk:
            break
        body += chunk
    return body


def _listed_models(data: object) -> list[str] | None:
    """The model names in a model-list body (OpenAI/vLLM ``{"data": [{"id"}]}``, Gemini/Ollama
    ``{"models": [{"name"}]}``, Gemini's ``models/`` prefix dropped), or None when it has another shape."""
    if not isinstance(data, dict):
        return None
    entries = data.get("data") or data.get("models") or []
    if not isinstance(entries, list) or not all(isinstance(m, dict) for m in entries):
        return None
    names = [m.get("id") or m.get("name") or "" for m in entries]
    return [str(x).removeprefix("models/") for x in names]


def _ollama_vision(base: str, model: str, timeout: float) -> str:
    """'; takes images' / '; takes NO images' from Ollama's ``POST /api/show`` capabilities (free), or ''."""
    import json
    import urllib.request

    request = urllib.request.Request(
        f"{base}/api/show", data=json.dumps({"model": model}).encode(), headers={"Content-Type": "application/json"}
    )
    try:
        with urllib.request.urlopen(request, timeout=timeout) as resp:
            capabilities = json.loads(_read_within(resp, time.perf_counter() + timeout)).get("capabilities")
    except (OSError, ValueError):
        return ""
    if not isinstance(capabilities, list):
        return ""
    return "; takes images (/api/show)" if "vision" in capabilities else "; takes NO images (/api/show)"


def _image_rows(name: str, api_base: str | None, size: int, views: int) -> list[Row]:
    from vlmpose_core.agents.image_policy import MB, rule_for, target_size

    rule = rule_for(name, api_base)
    lim = rule.limits
    parts = [
        f"{lim.max_image_bytes / MB:g} MB per image" if lim.max_image_bytes else "",
        f"{lim.max_request_bytes / MB:g} MB per request" if lim.max_request_bytes else "",
        f"{lim.max_images} images per request" if lim.max_images else "",
        f"{lim.max_side} px side" if lim.max_side else "",
    ]
    limits = ", ".join(p for p in parts if p) or "none published"
    rows = [Row("image limits", OK, f"{lim.provider}: {limits}" + (f" ({lim.source})" if lim.source else ""))]
    w, h = target_size(size, size, rule, "auto", None)
    tokens = rule.family.tokens(w, h)
    estimate = (
        f", ~{tokens} tokens each, {tokens * views} per evaluation of {views} views"
        if tokens
        else ", no published token formula"
    )
    source = f" ({rule.family.source})" if rule.family.source else ""
    rows.append(
        Row(
            "image scaling",
            OK,
            f"{rule.family.name}: a {size} px view is sent at {w}x{h} under --image-policy auto{estimate}{source}",
        )
    )
    return rows


def _ping_row(name: str, args: argparse.Namespace) -> Row:
    """One tiny call through the agent's own transport and image policy (billed): :meth:`LiteLLMAgent.ping`."""
    from vlmpose_core.agents.vlm import LiteLLMAgent
    from vlmpose_core.agents.vlm_failures import TransportFailure
    from vlmpose_core.errors import VlmposeError

    try:
        agent = LiteLLMAgent(
            name, api_base=args.api_base, api_key_env=args.api_key_env, timeout=args.timeout, max_retries=0
        )
    except VlmposeError as exc:
        return Row("ping", FAIL, str(exc))
    try:
        call = agent.ping()
    except TransportFailure as exc:
        return Row("ping", FAIL, exc.text)
    cost = f", ${call.cost_usd:.6f}" if call.cost_usd else ""
    return Row(
        "ping",
        OK,
        f"answered in {call.seconds:.1f} s ({call.prompt_tokens} in / "
        f"{call.completion_tokens} out tokens{cost}): {call.text[:40]!r}",
    )


def _print_table(name: str, rows: list[Row]) -> None:
    """The table on stdout, every line redacted (an --api-base may carry a key in its userinfo or query)."""
    from vlmpose_core.secrets import redact

    width = max(len(r.check) for r in rows)
    print(redact(f"vlmpose doctor: {name}"))
    for r in rows:
        print(redact(f"  {r.check:<{width}}  {r.status:<4}  {r.detail}"))
    sys.stdout.flush()
