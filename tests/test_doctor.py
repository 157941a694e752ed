"""`vlmpose doctor` against the loopback provider servers: the table a user reads, no billed call
without --ping, and one line saying what is not ready."""

from __future__ import annotations

import pytest

from openai_server import Reply
from ports import free_port
from provider_servers import AnthropicServer, GeminiServer, OllamaServer, VLLMServer
from vlmpose_core.cli.main import main as cli_main

SECRET = "test-secret-value-never-shown-1234"


def _doctor(capsys, *argv: str) -> tuple[int, dict[str, str], str]:
    code = cli_main(["doctor", *argv])
    out, err = capsys.readouterr()
    rows = {}
    for line in out.splitlines()[1:]:
        check, _, rest = line.strip().partition("  ")
        rows.setdefault(check.strip(), rest.strip())  # first row of each kind (hints repeat)
    return code, rows, out + err


def test_ready_provider_table_without_a_billed_call(capsys, monkeypatch):
    monkeypatch.setenv("FAKE_ANTHROPIC_KEY", SECRET)
    with AnthropicServer() as server:
        code, rows, text = _doctor(
            capsys,
            "--model",
            "anthropic/claude-sonnet-4-5",
            "--api-base",
            server.url,
            "--api-key-env",
            "FAKE_ANTHROPIC_KEY",
        )
        assert all(r.method == "GET" for r in server.requests) and server.requests  # the free model list only
    assert code == 0
    assert rows["key"].startswith("ok") and "FAKE_ANTHROPIC_KEY set" in rows["key"]
    assert SECRET not in text
    assert rows["images"].startswith("ok") and rows["structured output"].startswith("ok")
    assert rows["endpoint"].startswith("ok") and "answers" in rows["endpoint"]
    assert "5 MB per image" in rows["image limits"] and "32 MB per request" in rows["image limits"]
    assert "docs.claude.com" in rows["image limits"]
    assert rows["model map"].startswith("ok") and "per million" in rows["model map"]


def test_ping_makes_one_call_and_reports_its_usage(capsys, monkeypatch):
    monkeypatch.setenv("FAKE_GEMINI_KEY", SECRET)
    with GeminiServer(Reply("ok", usage=(300, 2))) as server:
        code, rows, _ = _doctor(
            capsys,
            "--model",
            "gemini/gemini-2.5-flash",
            "--api-base",
            server.url,
            "--api-key-env",
            "FAKE_GEMINI_KEY",
            "--ping",
        )
        posts = [r for r in server.requests if r.method == "POST"]
        assert len(posts) == 1 and server.violations == [] and server.images_sent(posts[0])
    assert code == 0
    assert rows["ping"].startswith("ok") and "300 in / 2 out" in rows["ping"]


def test_missing_key_names_the_variable_and_fails(capsys, monkeypatch):
    monkeypatch.delenv("ANTHROPIC_API_KEY", raising=False)
    code, rows, text = _doctor(capsys, "--model", "anthropic/claude-sonnet-4-5")
    assert code == 1
    assert rows["key"].startswith("FAIL") and "ANTHROPIC_API_KEY NOT SET" in rows["key"]
    assert text.strip().splitlines()[-1].startswith("vlmpose doctor: error: ") and "key" in text.splitlines()[-1]


def test_vllm_that_serves_another_model_is_named(capsys):
    with VLLMServer(served="Qwen/Qwen2.5-VL-7B-Instruct") as server:
        code, rows, _ = _doctor(capsys, "--model", "hosted_vllm/OpenGVLab/InternVL3-14B", "--api-base", server.url)
    assert code == 1
    assert rows["endpoint"].startswith("FAIL") and "Qwen/Qwen2.5-VL-7B-Instruct" in rows["endpoint"]
    assert "InternVL" in rows["image scaling"] and "--limit-mm-per-prompt" in rows["hint"]


def test_ollama_model_that_takes_images_is_seen_from_its_capabilities(capsys):
    with OllamaServer(models=("qwen2.5vl:7b",)) as server:
        code, rows, _ = _doctor(capsys, "--model", "ollama_chat/qwen2.5vl:7b", "--api-base", server.url)
        assert all(r.path in ("/api/tags", "/api/show") for r in server.requests)
    assert code == 0
    assert "takes images (/api/show)" in rows["endpoint"] and "Qwen2.5-VL" in rows["image scaling"]


def test_endpoint_down_and_unroutable_name_are_one_line(capsys):
    port = free_port()  # nothing listens on it
    code, rows, _ = _doctor(
        capsys, "--model", "hosted_vllm/x", "--api-base", f"http://127.0.0.1:{port}/v1", "--timeout", "2"
    )
    assert code == 1 and rows["endpoint"].startswith("FAIL") and "is the server running" in rows["endpoint"]
    code, rows, text = _doctor(capsys, "--model", "no-such-model")
    assert code == 1 and rows["provider"].startswith("FAIL") and "Traceback" not in text


class _OddListServer(VLLMServer):
    """A server whose model list has a shape doctor does not know (set per test)."""

    body: bytes = b"[]"

    def answer_get(self, request):
        return 200, self.body


@pytest.mark.parametrize(
    "body",
    [
        b'[{"id": "Qwen/Qwen2.5-VL-7B-Instruct"}]',
        b'{"data": ["Qwen/Qwen2.5-VL-7B-Instruct"]}',
        b'{"models": "Qwen/Qwen2.5-VL-7B-Instruct"}',
    ],
)
def test_a_model_list_of_another_shape_is_a_warning_row_not_a_traceback(capsys, body):
    with _OddListServer() as server:
        server.body = body
        code, rows, text = _doctor(
            capsys, "--model", "hosted_vllm/Qwen/Qwen2.5-VL-7B-Instruct", "--api-base", server.url
        )
    assert "Traceback" not in text and code == 0
    assert rows["endpoint"].startswith("warn") and "model list was not understood" in rows["endpoint"]


def test_ping_asks_the_shipped_ping_prompt_with_an_image_the_policy_prepared(monkeypatch):
    from vlmpose_core.agents.vlm import LiteLLMAgent
    from vlmpose_core.agents.vlm_messages import vlm_template

    monkeypatch.setenv("FAKE_GEMINI_KEY", SECRET)
    with GeminiServer(Reply("ok", usage=(300, 2))) as server:
        agent = LiteLLMAgent(
            "gemini/gemini-2.5-flash",
            api_base=server.url,
            api_key_env="FAKE_GEMINI_KEY",
            image_format="jpeg",
            max_retries=0,
        )
        call = agent.ping()
        (post,) = [r for r in server.requests if r.method == "POST"]
        assert server.violations == []
        media = [m for m, _ in server.images_sent(post)]
    assert call.text == "ok" and (call.prompt_tokens, call.completion_tokens) == (300, 2)
    assert media == ["image/jpeg"]  # the agent's own image settings apply to the ping
    texts = [p["text"] for turn in post.json["contents"] for p in turn["parts"] if "text" in p]
    assert texts == [vlm_template("vlm_ping.txt")]


def test_the_vllm_command_line_has_one_copy_in_doctors_hint(capsys):
    import re
    from pathlib import Path

    from vlmpose_core.cli.commands.doctor import VLLM_SERVE_INTERNVL3

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    assert all(c == VLLM_SERVE_INTERNVL3 for c in re.findall(r"vllm serve [^`|]*[^`|\s]", readme))
    _, rows, _ = _doctor(capsys, "--model", "hosted_vllm/OpenGVLab/InternVL3-14B", "--timeout", "0.2")
    assert VLLM_SERVE_INTERNVL3 in rows["hint"] and "--max-model-len 32768" in rows["hint"]
