"""Conformance: `vlmpose run` against loopback emulations of each provider's own wire protocol.

Each server (tests/provider_servers.py) checks the body litellm sends against the provider's
documented shape and answers in the provider's own shape; the run must pass end to end with no
request the provider would refuse, with tokens and cost taken from the provider's usage fields,
and a provider's error body must come out as one line naming the provider and its reason.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Callable

import pytest

from openai_server import OpenAIServer, Reply
from provider_servers import AnthropicServer, GeminiServer, OllamaServer, OpenAIChatServer, VLLMServer
from scripted_agent import NO, YES, action
from vlmpose_core.cli.main import main as cli_main
from command_lines import MUG_BY_PLATE, run_argv


@dataclass(frozen=True)
class Provider:
    """One protocol under test: its server, a model name litellm routes to it, the key variable."""

    server: Callable[..., OpenAIServer]
    model: str
    key_env: str | None
    extra: tuple[str, ...] = ()


PROVIDERS = {
    # with --structured-output on the OpenAI server sees (and checks) a JSON-schema response_format
    "openai": Provider(OpenAIChatServer, "openai/gpt-4o", "FAKE_OPENAI_KEY", ("--structured-output", "on")),
    "anthropic": Provider(AnthropicServer, "anthropic/claude-sonnet-4-5", "FAKE_ANTHROPIC_KEY"),
    "gemini": Provider(GeminiServer, "gemini/gemini-2.5-flash", "FAKE_GEMINI_KEY"),
    "ollama": Provider(OllamaServer, "ollama_chat/qwen2.5vl:7b", None),
    "hosted_vllm": Provider(VLLMServer, "hosted_vllm/Qwen/Qwen2.5-VL-7B-Instruct", None),
}
USAGE = (1234, 56)  # (prompt, completion) tokens every scripted answer reports in the provider's own fields


def _run(provider: Provider, server: OpenAIServer, out, kitchen_path, *extra: str) -> int:
    args = run_argv(
        kitchen_path,
        "put the mug to the left of the plate",
        out,
        "--model",
        provider.model,
        "--api-base",
        server.url,
        *MUG_BY_PLATE,
        "--views",
        "2",
        "--size",
        "96",
        "--max-iterations",
        "2",
        "--retries",
        "0",
        *provider.extra,
        *extra,
    )
    if provider.key_env:
        args += ["--api-key-env", provider.key_env]
    return cli_main(args)


@pytest.fixture
def keys(monkeypatch):
    for p in PROVIDERS.values():
        if p.key_env:
            monkeypatch.setenv(p.key_env, f"test-key-for-{p.key_env.lower()}")


def _expected_cost(model: str, prompt: int, completion: int) -> float | None:
    import litellm

    try:
        a, b = litellm.cost_per_token(model=model, prompt_tokens=prompt, completion_tokens=completion)
    except Exception:  # noqa: BLE001 - not in the cost map: vlmpose records no cost
        return None
    return a + b


@pytest.mark.parametrize("name", list(PROVIDERS))
def test_run_passes_on_the_providers_own_protocol(name, kitchen_path, tmp_path, keys):
    provider = PROVIDERS[name]
    answers = [json.dumps(NO), json.dumps(action((0.5, 0, 0), "z", 30)), json.dumps(YES)]
    with provider.server(*(Reply(a, usage=USAGE) for a in answers)) as server:
        code = _run(provider, server, tmp_path / "out", kitchen_path)
        assert server.violations == []  # nothing the real provider would have refused
        posts = [r for r in server.requests if r.method == "POST" and server.side_answer(r) is None]
    assert code == 0
    assert len(posts) == 3
    result = json.loads((tmp_path / "out" / "result.json").read_text())
    assert result["status"] == "faithful" and result["iterations"] == 1
    expected_cost = _expected_cost(provider.model, *USAGE)
    for call in result["calls"]:
        assert (call["prompt_tokens"], call["completion_tokens"]) == USAGE
        if expected_cost is None:
            assert call["cost_usd"] in (None, 0.0)
        else:
            assert call["cost_usd"] == pytest.approx(expected_cost)
    if name in ("anthropic", "gemini"):
        assert expected_cost  # the paid providers are priced from their own usage fields
    steps = [json.loads(line) for line in (tmp_path / "out" / "steps.jsonl").read_text().splitlines()]
    attempts = [a for s in steps if s.get("event") == "step" for a in s["attempts"]]
    assert len(attempts) == len(posts)  # each call notes the image bytes that reached the server
    assert [a["image_bytes"] for a in attempts] == [sum(len(d) for _, d in server.images_sent(r)) for r in posts]
    assert all(a["image_bytes"] > 0 for a in attempts)
    if provider.key_env:  # the key went where the provider reads it, and nowhere in the session
        secret = f"test-key-for-{provider.key_env.lower()}"
        header = {"anthropic": "x-api-key", "gemini": "x-goog-api-key"}.get(name, "authorization")
        assert secret in posts[0].headers.get(header, "")
        assert not any(secret.encode() in p.read_bytes() for p in (tmp_path / "out").rglob("*") if p.is_file())


def _structured(name: str, body: dict) -> bool:
    """Whether the request asked for JSON-schema output in that provider's own spelling."""
    if name == "anthropic":
        return body.get("output_format", {}).get("type") == "json_schema"
    if name == "gemini":
        return "response_json_schema" in body.get("generationConfig", {})
    return (body.get("response_format") or {}).get("type") == "json_schema"


@pytest.mark.parametrize("name", ["openai", "anthropic", "gemini"])
def test_structured_output_is_sent_in_the_providers_spelling(name, kitchen_path, tmp_path, keys):
    provider = PROVIDERS[name]
    with provider.server(Reply(json.dumps(YES), usage=USAGE)) as server:
        _run(provider, server, tmp_path / "out", kitchen_path)
        assert server.violations == []
        assert _structured(name, server.requests[0].json)


ERRORS = {  # provider -> (scripted error reply, words the one line must hold)
    "anthropic": (Reply(status=529), ("anthropic", "overloaded", "HTTP 529")),
    "gemini": (Reply(status=429), ("gemini", "RESOURCE_EXHAUSTED")),
    "openai": (Reply("The server had an error while processing your request", status=500), ("openai", "500")),
    "ollama": (Reply('model "qwen2.5vl:7b" not found, try pulling it first', status=404), ("ollama", "not found")),
    "hosted_vllm": (Reply("The model `x` does not exist.", status=404), ("hosted_vllm", "does not exist")),
}


@pytest.mark.parametrize("name", list(ERRORS))
def test_provider_error_body_becomes_one_line(name, kitchen_path, tmp_path, keys, capsys):
    provider = PROVIDERS[name]
    reply, words = ERRORS[name]
    with provider.server(default=reply) as server:
        code = _run(provider, server, tmp_path / "out", kitchen_path)
    assert code == 1
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("vlmpose run: error: ")
    for word in words:
        assert word.lower() in err.lower(), err
    assert "{" not in err and "Traceback" not in err  # the provider's reason, not its JSON body


@pytest.mark.parametrize(
    "name,finish,words",
    [
        ("anthropic", "length", "output token limit"),
        ("gemini", "safety", "safety"),
        ("gemini", "length", "output token limit"),
        ("ollama", "length", "output token limit"),
    ],
)
def test_cut_or_blocked_answer_is_named_and_asked_again(name, finish, words, kitchen_path, tmp_path, keys):
    provider = PROVIDERS[name]
    cut = '{"Faithfulness": "Ye' if finish == "length" else ""
    with provider.server(Reply(cut, finish=finish, usage=USAGE), Reply(json.dumps(YES), usage=USAGE)) as server:
        code = _run(provider, server, tmp_path / "out", kitchen_path)
        assert server.violations == []
    assert code == 0
    steps = [json.loads(line) for line in (tmp_path / "out" / "steps.jsonl").read_text().splitlines()]
    attempts = next(s for s in steps if s.get("event") == "step")["attempts"]
    assert len(attempts) == 2 and words in attempts[0]["error"]
    assert attempts[1]["error"] is None


def test_hosted_provider_behind_an_api_base_gets_its_own_key_variable(kitchen_path, tmp_path, monkeypatch):
    """No --api-key-env: an anthropic/ name on an api_base (a proxy) sends ANTHROPIC_API_KEY, not a placeholder."""
    monkeypatch.setenv("ANTHROPIC_API_KEY", "test-key-from-anthropic-variable")
    provider = Provider(AnthropicServer, "anthropic/claude-sonnet-4-5", None)
    with AnthropicServer(Reply(json.dumps(YES), usage=USAGE)) as server:
        assert _run(provider, server, tmp_path / "out", kitchen_path) == 0
        assert server.requests[0].headers["x-api-key"] == "test-key-from-anthropic-variable"


def _png(side: int = 8, fmt: str = "PNG") -> str:
    import base64
    import io

    import numpy as np
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.full((side, side, 3), 128, np.uint8)).save(buf, fmt)
    return base64.b64encode(buf.getvalue()).decode()


def _anthropic(blocks, **extra) -> dict:
    return {"model": "claude-sonnet-4-5", "max_tokens": 100, "messages": [{"role": "user", "content": blocks}], **extra}


def _image_block(data: str, media: str = "image/png") -> dict:
    return {"type": "image", "source": {"type": "base64", "media_type": media, "data": data}}


BAD_REQUESTS = {  # name -> (server, path, body, words in the provider's error body)
    "anthropic system role": (
        AnthropicServer,
        "/v1/messages",
        {
            **_anthropic("hi"),
            "messages": [{"role": "system", "content": "be brief"}, {"role": "user", "content": "hi"}],
        },
        "top-level system field",
    ),
    "anthropic media type lies": (
        AnthropicServer,
        "/v1/messages",
        _anthropic([_image_block(_png(fmt="JPEG"))]),
        "media type says png but the data is jpeg",
    ),
    "anthropic data URL": (
        AnthropicServer,
        "/v1/messages",
        _anthropic([_image_block("data:image/png;base64," + _png())]),
        "bare base64",
    ),
    "anthropic image over 5 MB": (
        AnthropicServer,
        "/v1/messages",
        _anthropic([_image_block("A" * (5 * 1024 * 1024 + 4))]),
        "exceeds 5 MB",
    ),
    "anthropic no max_tokens": (
        AnthropicServer,
        "/v1/messages",
        {"model": "claude-sonnet-4-5", "messages": [{"role": "user", "content": "hi"}]},
        "max_tokens",
    ),
    "gemini bad base64": (
        GeminiServer,
        "/v1beta/models/gemini-2.5-flash:generateContent",
        {"contents": [{"role": "user", "parts": [{"inline_data": {"mime_type": "image/png", "data": "not base64!"}}]}]},
        "not valid base64",
    ),
    "gemini system role": (
        GeminiServer,
        "/v1beta/models/gemini-2.5-flash:generateContent",
        {"contents": [{"role": "system", "parts": [{"text": "be brief"}]}]},
        "valid role",
    ),
    "ollama data URL": (
        OllamaServer,
        "/api/chat",
        {
            "model": "qwen2.5vl:7b",
            "stream": False,
            "messages": [{"role": "user", "content": "hi", "images": ["data:image/png;base64," + _png()]}],
        },
        "bare base64",
    ),
    "openai schema name": (
        OpenAIChatServer,
        "/v1/chat/completions",
        {
            "model": "gpt-4o",
            "messages": [{"role": "user", "content": "hi"}],
            "response_format": {"type": "json_schema", "json_schema": {"name": "two words", "schema": {}}},
        },
        "not a valid name",
    ),
    "vllm too many images": (
        VLLMServer,
        "/v1/chat/completions",
        {
            "model": "Qwen/Qwen2.5-VL-7B-Instruct",
            "messages": [
                {
                    "role": "user",
                    "content": [{"type": "image_url", "image_url": {"url": "data:image/png;base64," + _png()}}] * 17,
                }
            ],
        },
        "At most 16 image(s)",
    ),
}


@pytest.mark.parametrize("case", list(BAD_REQUESTS))
def test_servers_refuse_what_the_provider_refuses(case, keys):
    """The emulations are strict: a body the provider documents as invalid gets its own error body."""
    import urllib.error
    import urllib.request

    server_class, path, body, words = BAD_REQUESTS[case]
    with server_class(default=Reply(json.dumps(YES))) as server:
        root = f"http://127.0.0.1:{server.port}"
        request = urllib.request.Request(
            root + path,
            data=json.dumps(body).encode(),
            headers={
                "Content-Type": "application/json",
                "x-api-key": "k",
                "anthropic-version": "2023-06-01",
                "x-goog-api-key": "k",
            },
        )
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(request, timeout=10)
        assert server.violations and any(words in v for v in server.violations)
    assert err.value.code == 400
    error = json.loads(err.value.read())
    assert words in json.dumps(error)
    if server_class is AnthropicServer:
        assert error["type"] == "error" and error["error"]["type"] == "invalid_request_error"
    elif server_class is GeminiServer:
        assert error["error"]["status"] == "INVALID_ARGUMENT" and error["error"]["code"] == 400
