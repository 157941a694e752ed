"""Hostile streams: a streamed answer cut midway, one with an error event inside it, one that never ends.

Each case is one agent call through the real litellm path to a loopback server speaking a provider's
own streaming format (tests/provider_servers.py). A cut stream and an error event are a failed attempt
that is retried (the retry answers, the record says what happened to the first try); a stream that
never ends (keep-alives, or Ollama's silence) ends at the call's ``--timeout``, as one line.
"""

from __future__ import annotations

import threading
import time

import pytest

import provider_servers
from fault_table import hostile_case
from openai_server import Reply
from test_vlm import GOOD_EVAL, make_request
from waiting import wait_until
from vlmpose_core.agents.vlm import LiteLLMAgent, litellm_module
from vlmpose_core.errors import StepError

GROUP = "bounded waits"
PROTOCOLS = {  # name -> (server class, litellm model name, key variable)
    "openai": ("OpenAIChatServer", "openai/gpt-4o", "FAKE_OPENAI_KEY"),
    "hosted_vllm": ("VLLMServer", "hosted_vllm/Qwen/Qwen2.5-VL-7B-Instruct", None),
    "anthropic": ("AnthropicServer", "anthropic/claude-sonnet-4-5", "FAKE_ANTHROPIC_KEY"),
    "gemini": ("GeminiServer", "gemini/gemini-2.5-flash", "FAKE_GEMINI_KEY"),
    "ollama": ("OllamaServer", "ollama_chat/qwen2.5vl:7b", None),
}
FIRST_TRY = {  # how the first try ends -> words its record holds
    "cut": "closed the connection in the middle of its answer",
    "error": "",  # each provider's own words: checked below
}
ERROR_WORDS = {
    "openai": "HTTP 500",
    "hosted_vllm": "HTTP 500",
    "anthropic": "HTTP 500",
    "gemini": "HTTP 503",
    "ollama": "sent an error in the middle of its answer",
}


def _agent(protocol: str, server, monkeypatch, **options) -> LiteLLMAgent:
    _server, model, key_env = PROTOCOLS[protocol]
    if key_env:
        monkeypatch.setenv(key_env, "test-key")
    return LiteLLMAgent(model, api_base=server.url, api_key_env=key_env, retry_base_seconds=0.05, **options)


@pytest.mark.parametrize("how", sorted(FIRST_TRY))
@pytest.mark.parametrize("protocol", sorted(PROTOCOLS))
def test_a_stream_cut_midway_or_broken_by_an_error_event_is_retried(protocol, how, monkeypatch, record_property):
    hostile_case(
        record_property,
        GROUP,
        f"a {protocol} stream {'cut midway' if how == 'cut' else 'with an error event'}"
        ": the try is retried, the retry's answer taken, the first try's fault noted",
    )
    server_class = getattr(provider_servers, PROTOCOLS[protocol][0])
    with server_class(Reply(GOOD_EVAL, pieces=6, stream_break=how), Reply(GOOD_EVAL, pieces=6)) as server:
        reply = _agent(protocol, server, monkeypatch, max_retries=1, timeout=10).answer(make_request())
        assert server.violations == []
        wait_until(lambda: len(server.stream_ends) == 2, timeout=5, what="the server to end both streams")
        first_end, second_end = (end for end, _ in server.stream_ends)
        # the retry's stream is read to its answer (checked below); a client may close it before the server's
        # last event, once it has the stop reason, so the server sees "complete" or "client closed"
        assert first_end == ("cut" if how == "cut" else "error sent") and second_end in ("complete", "client closed")
    (attempt,) = reply.attempts
    assert attempt.raw == GOOD_EVAL and attempt.retries == 1 and attempt.error is None
    first, second = attempt.timing["tries"]
    assert (FIRST_TRY[how] or ERROR_WORDS[protocol]) in first["error"]
    assert "error" not in second


@pytest.mark.parametrize("protocol", sorted(PROTOCOLS))
def test_a_stream_that_never_ends_ends_at_the_timeout(protocol, monkeypatch, record_property):
    hostile_case(
        record_property,
        GROUP,
        f"a {protocol} stream that sends half its answer and then only keep-alives "
        "(or nothing), timeout 1 s: one line at 1 s",
    )
    litellm_module()  # imported before the clock starts
    server_class = getattr(provider_servers, PROTOCOLS[protocol][0])
    with server_class(default=Reply(GOOD_EVAL, pieces=6, stream_break="endless")) as server:
        agent = _agent(protocol, server, monkeypatch, max_retries=0, timeout=1)
        box: dict = {}

        def call() -> None:
            started = time.monotonic()
            try:
                agent.answer(make_request())
            except StepError as exc:
                box["error"], box["seconds"] = str(exc), time.monotonic() - started

        thread = threading.Thread(target=call, daemon=True)
        thread.start()
        thread.join(6.0)  # a call still waiting then ends when the server closes
        assert not thread.is_alive(), f"the {protocol} stream is still being read after 6 s"
    assert "no answer within the 1 s timeout" in box.get("error", ""), box
    assert "\n" not in box["error"] and "Traceback" not in box["error"]
    assert box["seconds"] < 4.0
