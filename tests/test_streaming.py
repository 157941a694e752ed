"""Streamed model calls through the real litellm path, on each provider's own streaming wire format.

Each loopback server (tests/provider_servers.py) streams in its provider's format when asked to
(OpenAI and vLLM chat-completion chunks with the usage in the last one, Anthropic Messages events,
Gemini ``streamGenerateContent`` server-sent events, Ollama's NDJSON). A streamed call must record
exactly what the same call without streaming records (answer, reasoning, tokens, cost, endpoint),
hand the partial answer to the request's ``on_progress`` as it arrives, and a whole `vlmpose run`
must write the same session either way, timing aside.
"""

from __future__ import annotations

import dataclasses
import json
import time

import pytest

from openai_server import Reply
from provider_servers import AnthropicServer, GeminiServer, OllamaServer, OpenAIChatServer, VLLMServer
from scripted_agent import NO, YES, action
from test_vlm import GOOD_EVAL, make_request
from vlmpose_core.agents.vlm import LiteLLMAgent
from vlmpose_core.cli.main import main as cli_main
from vlmpose_core.engine.agent import CallCancelled
from command_lines import MUG_BY_PLATE, SMALL_VIEWS, run_argv

PROVIDERS = {  # name -> (server, litellm model name, key variable, whether it returns thinking text)
    "openai": (OpenAIChatServer, "openai/gpt-4o", "FAKE_OPENAI_KEY", False),
    "hosted_vllm": (VLLMServer, "hosted_vllm/Qwen/Qwen2.5-VL-7B-Instruct", None, True),
    "anthropic": (AnthropicServer, "anthropic/claude-sonnet-4-5", "FAKE_ANTHROPIC_KEY", True),
    "gemini": (GeminiServer, "gemini/gemini-2.5-flash", "FAKE_GEMINI_KEY", True),
    "ollama": (OllamaServer, "ollama_chat/qwen2.5vl:7b", None, True),
}
USAGE = (1234, 56)
THINKING = "The mug sits left of the plate in view 2, so the instruction is not met yet."


@pytest.fixture
def keys(monkeypatch):
    for _server, _model, key_env, _thinks in PROVIDERS.values():
        if key_env:
            monkeypatch.setenv(key_env, f"test-key-for-{key_env.lower()}")


def streamed(server, request) -> bool:
    """Whether ``request`` asked ``server`` for a stream, in that provider's spelling."""
    return server.wants_stream(request)


def recorded(attempt) -> dict:
    """What an attempt records, timing aside."""
    out = dataclasses.asdict(attempt)
    for name in ("seconds", "timing"):
        out.pop(name)
    params = out["request"]["params"]
    params.pop("stream", None)
    params.pop("stream_options", None)
    return out


@pytest.mark.parametrize("name", list(PROVIDERS))
def test_a_streamed_call_records_what_the_same_call_without_streaming_does(name, keys):
    server_class, model, key_env, thinks = PROVIDERS[name]
    reply = dict(usage=USAGE, reasoning=THINKING if thinks else "", pieces=5)
    seen = []
    results = {}
    with server_class(Reply(GOOD_EVAL, **reply), Reply(GOOD_EVAL, **reply)) as server:  # one server: one endpoint
        for stream in (True, False):
            agent = LiteLLMAgent(model, api_base=server.url, api_key_env=key_env, stream=stream, max_retries=0)
            request = dataclasses.replace(make_request(), on_progress=seen.append if stream else None)
            results[stream] = agent.answer(request)
        assert server.violations == []
        posts = [r for r in server.requests if r.method == "POST" and server.side_answer(r) is None]
        assert [streamed(server, r) for r in posts] == [True, False]
    live, whole = results[True].attempts, results[False].attempts
    assert len(live) == len(whole) == 1
    assert recorded(live[0]) == recorded(whole[0])
    assert live[0].raw == GOOD_EVAL and (live[0].prompt_tokens, live[0].completion_tokens) == USAGE
    assert live[0].reasoning == (THINKING if thinks else None)  # apart from the answer, never in it
    assert THINKING not in live[0].raw
    assert results[True].answer == results[False].answer
    # the partial answer grew piece by piece, ending with the whole answer
    texts = [p.text for p in seen]
    assert len([t for t in texts if t]) >= 5 and texts[-1] == GOOD_EVAL
    assert all(later.startswith(earlier) for earlier, later in zip(texts, texts[1:]))
    assert live[0].timing["tries"][0]["first_token_s"] <= live[0].timing["tries"][0]["last_token_s"]
    assert "api_key" not in json.dumps(live[0].request)


def test_a_progress_callback_that_cancels_closes_the_stream_at_once(keys):
    """Stop in the viewer raises CallCancelled from the callback: the HTTP stream is closed, not read to its end."""
    with OpenAIChatServer(Reply(GOOD_EVAL, pieces=40, piece_delay=0.25)) as server:
        agent = LiteLLMAgent("openai/gpt-4o", api_base=server.url, api_key_env="FAKE_OPENAI_KEY", max_retries=0)

        def stop_after_two(progress) -> None:
            if len(progress.text) > 2 * len(GOOD_EVAL) // 40:
                raise CallCancelled()

        started = time.monotonic()
        with pytest.raises(CallCancelled):
            agent.answer(dataclasses.replace(make_request(), on_progress=stop_after_two))
        from waiting import wait_until

        wait_until(lambda: server.stream_ends, timeout=5, what="the server to see its stream end")
    assert server.stream_ends[0][0] == "client closed"
    assert server.stream_ends[0][1] - started < 3.0  # 40 pieces 0.25 s apart would take 10 s


def _run(server, model, key_env, out, kitchen_path, *extra) -> int:
    args = run_argv(
        kitchen_path,
        "put the mug to the left of the plate",
        out,
        "--model",
        model,
        "--api-base",
        server.url,
        *MUG_BY_PLATE,
        *SMALL_VIEWS,
        "--max-iterations",
        "2",
        "--retries",
        "0",
        *extra,
    )
    if key_env:
        args += ["--api-key-env", key_env]
    return cli_main(args)


TIMING = {"seconds", "started_at", "timing"}


def _without_timing(value):
    if isinstance(value, dict):
        return {
            k: _without_timing(v) for k, v in value.items() if k not in TIMING and k not in ("stream", "stream_options")
        }
    if isinstance(value, list):
        return [_without_timing(v) for v in value]
    return value


@pytest.mark.parametrize("name", ["openai", "anthropic"])
def test_a_streamed_run_records_the_same_session_as_one_without_streaming(name, kitchen_path, tmp_path, keys):
    server_class, model, key_env, thinks = PROVIDERS[name]
    answers = [json.dumps(NO), json.dumps(action((0.5, 0, 0), "z", 30)), json.dumps(YES)]
    events = {}
    replies = [Reply(a, usage=USAGE, reasoning=THINKING if thinks else "") for a in answers * 2]
    with server_class(*replies) as server:  # one server for both runs: one endpoint
        for flag in ("stream", "--no-stream"):
            out = tmp_path / flag.strip("-")
            assert _run(server, model, key_env, out, kitchen_path, *([flag] if flag.startswith("--") else [])) == 0
            events[flag] = [json.loads(line) for line in (out / "steps.jsonl").read_text().splitlines()]
        posts = [r for r in server.requests if r.method == "POST"]
        assert [streamed(server, r) for r in posts] == [True] * 3 + [False] * 3
    assert _without_timing(events["stream"]) == _without_timing(events["--no-stream"])
    attempts = [a for e in events["stream"] if e.get("event") == "step" for a in e["attempts"]]
    assert len(attempts) == 3 and all(a["request"]["params"]["stream"] is True for a in attempts)
    if thinks:
        assert all(a["reasoning"] == THINKING for a in attempts)


def test_a_server_that_ignores_stream_is_asked_again_for_the_whole_answer(keys):
    """Some OpenAI-compatible servers answer "stream": true with one JSON body: the answer is still taken."""
    from openai_server import OpenAIServer

    whole = json.dumps(
        {
            "id": "c1",
            "object": "chat.completion",
            "created": 0,
            "model": "test",
            "choices": [{"index": 0, "finish_reason": "stop", "message": {"role": "assistant", "content": GOOD_EVAL}}],
            "usage": {"prompt_tokens": 10, "completion_tokens": 5, "total_tokens": 15},
        }
    ).encode()
    with OpenAIServer(default=Reply(body=whole)) as server:
        agent = LiteLLMAgent("openai/test", api_base=server.url, max_retries=0)
        first = agent.answer(make_request()).attempts
        second = agent.answer(make_request()).attempts
        asked = [r.json.get("stream") for r in server.chat_requests]
    assert first[0].raw == second[0].raw == GOOD_EVAL and (first[0].prompt_tokens, first[0].completion_tokens) == (
        10,
        5,
    )
    assert "no stream came back" in first[0].timing["tries"][0]["error"] and first[0].retries == 0
    assert asked == [True, None, None]  # asked once more at once, and whole answers from then on
    assert "stream" not in second[0].request["params"]


def test_a_cut_that_comes_after_its_call_ended_never_ends_a_later_call():
    """A Stop's cut of a call that had already returned used to mark the thread's id for good; a later call
    on a thread with the same id (ids are reused) then failed at once as "stopped by the user"."""
    from vlmpose_core.agents.deadline import cuttable, was_cut

    with cuttable() as late:
        pass
    late()  # e.g. the step abandoned after this attempt returned
    with cuttable():
        assert not was_cut()
