"""Hostile servers and addresses: every wait `vlmpose` does has a bound, and what went wrong is one line.

Each case is a real `vlmpose run` (``--views 2 --size 64``) against the loopback OpenAI-compatible
server through litellm, a real `vlmpose bench --executor ray` or `vlmpose doctor`, or one agent call
on each provider's protocol (tests/provider_servers.py), with a time limit (a child process,
or this process's `main` on a thread): a regression fails the test at the limit instead of hanging
the suite. Warnings are checked in a child, whose stderr is what a user sees.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from fault_table import hostile_case
from openai_server import OpenAIServer, Reply
from vlmpose_core.cli.main import main
from command_lines import SMALL_VIEWS, TEACUP_BY_BOWL, run_argv

INSTRUCTION = "Put the teacup behind the bowl"
YES = json.dumps({"Faithfulness": "Yes", "Image number": 1, "Reasoning": "the teacup is behind the bowl"})
GROUP = "bounded waits"
BOUND = 20.0
"""Seconds a run against a hostile server may take with ``--timeout 2 --retries 1`` (two 2 s calls and a
short backoff, plus a child's start-up)."""
CHILD_BOUND = 120.0
"""Seconds a child ``vlmpose run`` may take where the wait guarded against is hours: its start-up (importing
litellm) alone takes tens of seconds on a loaded 2-core machine."""


def hostile_argv(kitchen_path: Path, out: Path, url: str, timeout: str = "2") -> list[str]:
    """A one-iteration run against the hostile server at ``url``: ``--timeout``, one retry, no re-ask."""
    return run_argv(
        kitchen_path,
        INSTRUCTION,
        out,
        *SMALL_VIEWS,
        "--max-iterations",
        "1",
        *TEACUP_BY_BOWL,
        "--model",
        "openai/hostile",
        "--api-base",
        url,
        "--timeout",
        timeout,
        "--retries",
        "1",
        "--retry-backoff",
        "0.05",
        "--reasks",
        "0",
    )


def bounded(argv: list[str], limit: float) -> tuple[int, str, float]:
    """`vlmpose <argv>` in a child process: (exit code, stderr, seconds); fails the test past ``limit``."""
    start = time.monotonic()
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "vlmpose_core.cli.main", *argv], capture_output=True, text=True, timeout=limit
        )
    except subprocess.TimeoutExpired as exc:
        pytest.fail(f"vlmpose {argv[0]} still running after {limit:g} s; stderr: {exc.stderr!r}")
    return proc.returncode, proc.stderr, time.monotonic() - start


def bounded_here(capfd, argv: list[str], limit: float, out: str = "err") -> tuple[int, str, float]:
    """`vlmpose <argv>` in this process on a thread: (exit code, stderr (``out="out"``: stdout), seconds);
    fails the test past ``limit`` (the test's server then closes, which ends a call still waiting on it)."""
    box: dict = {}
    capfd.readouterr()
    start = time.monotonic()
    thread = threading.Thread(target=lambda: box.setdefault("rc", main(argv)), daemon=True)
    thread.start()
    thread.join(limit)
    seconds = time.monotonic() - start
    stderr = getattr(capfd.readouterr(), out)
    if thread.is_alive():
        pytest.fail(f"vlmpose {argv[0]} still running after {limit:g} s; std{out}: {stderr!r}")
    return box["rc"], stderr, seconds


def last_line(stderr: str) -> str:
    lines = stderr.strip().splitlines()
    return lines[-1] if lines else ""


@pytest.mark.parametrize(
    "case, reply",
    [
        ("a valid answer dripped one byte every 0.5 s", Reply(YES, drip=0.5)),
        ("a chunked body that never ends", Reply(endless=True)),
    ],
)
def test_a_slow_or_endless_body_ends_as_a_timeout_and_is_retried(
    case, reply, kitchen_path, tmp_path, capfd, record_property
):
    hostile_case(record_property, GROUP, f"{case}, --timeout 2: the call ends at 2 s, is retried, one line")
    with OpenAIServer(default=reply) as server:
        rc, stderr, seconds = bounded_here(capfd, hostile_argv(kitchen_path, tmp_path / "s", server.url), BOUND)
        calls = len(server.chat_requests)
    assert rc == 1 and "Traceback" not in stderr, stderr
    assert "no answer within the 2 s timeout after 2 attempts" in last_line(stderr), stderr
    assert calls == 2  # retried like any timeout
    assert seconds < BOUND
    assert json.loads((tmp_path / "s" / "result.json").read_text())["status"] == "error"


class HeaderDripServer:
    """A loopback server that reads a request, then sends its response headers one byte every 0.3 s
    (and never a body): each read of the client answers in time, the whole call never would."""

    def __init__(self) -> None:
        import socket

        self.sock = socket.create_server(("127.0.0.1", 0))
        self.url = f"http://127.0.0.1:{self.sock.getsockname()[1]}/v1"
        self.requests = 0
        self.stop = threading.Event()
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        self.sock.settimeout(0.2)
        while not self.stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except OSError:
                continue
            threading.Thread(target=self._drip, args=(conn,), daemon=True).start()

    def _drip(self, conn) -> None:
        with conn:
            conn.recv(1 << 20)
            self.requests += 1
            for byte in b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\n" * 100:
                if self.stop.wait(0.3):
                    return
                try:
                    conn.sendall(bytes([byte]))
                except OSError:
                    return

    def close(self) -> None:
        self.stop.set()
        self.sock.close()


def test_response_headers_dripped_a_byte_at_a_time_end_at_the_timeout(kitchen_path, tmp_path, capfd, record_property):
    hostile_case(
        record_property,
        GROUP,
        "response headers dripped one byte every 0.3 s, --timeout 2: each call ends at 2 s, is retried, one line",
    )
    server = HeaderDripServer()
    try:
        rc, stderr, seconds = bounded_here(capfd, hostile_argv(kitchen_path, tmp_path / "s", server.url), BOUND)
    finally:
        server.close()
    assert rc == 1 and "Traceback" not in stderr, stderr
    assert "timeout" in last_line(stderr), stderr
    assert server.requests == 2 and seconds < BOUND


def test_a_retry_after_of_hours_is_capped_and_said(kitchen_path, tmp_path, record_property):
    hostile_case(
        record_property,
        GROUP,
        "429 with Retry-After: 7200, --timeout 2: waits 6 s (3 x --timeout), says so in one line, then the run goes on",
    )
    with OpenAIServer(Reply(status=429, retry_after=7200), Reply(YES)) as server:
        argv = hostile_argv(kitchen_path, tmp_path / "s", server.url)
        # a second retry: on a loaded machine the child's first call may spend its timeout before it is sent
        argv[argv.index("--retries") + 1] = "2"
        rc, stderr, seconds = bounded(argv, CHILD_BOUND)
    assert rc == 0 and "Traceback" not in stderr, stderr
    notes = [line for line in stderr.splitlines() if "asked to wait 7200 s" in line]
    assert len(notes) == 1 and "waiting at most 6 s" in notes[0], stderr
    assert 6.0 < seconds < CHILD_BOUND  # the capped 6 s were waited, not the 7200 asked for
    assert json.loads((tmp_path / "s" / "result.json").read_text())["status"] == "faithful"


def test_a_bad_gzip_body_is_a_decoding_error_not_a_connection_error(kitchen_path, tmp_path, capfd, record_property):
    hostile_case(
        record_property,
        GROUP,
        "Content-Encoding: gzip over garbage: one line naming the decoding error, not 'cannot connect'",
    )
    garbage = Reply(body=b"\x1f\x8b this is not gzip", headers={"Content-Encoding": "gzip"})
    with OpenAIServer(default=garbage) as server:
        capfd.readouterr()
        rc = main(hostile_argv(kitchen_path, tmp_path / "s", server.url))
        stderr = capfd.readouterr().err
    assert rc == 1 and "Traceback" not in stderr, stderr
    line = last_line(stderr)
    assert "sent an answer that could not be decoded" in line and "decompressing" in line, line
    assert "cannot connect" not in stderr and "is the server running" not in stderr


def test_negative_token_counts_are_refused_not_summed(kitchen_path, tmp_path, record_property):
    hostile_case(
        record_property,
        "bounded input",
        "usage of -1000 / -5 tokens: recorded as unknown with a warning line, never summed into result.json",
    )
    with OpenAIServer(Reply(YES, usage=(-1000, -5))) as server:  # a child: its warnings go to stderr as a user sees
        rc, stderr, _ = bounded(hostile_argv(kitchen_path, tmp_path / "s", server.url), CHILD_BOUND)
    assert rc == 0 and "Traceback" not in stderr, stderr
    assert "impossible token counts (prompt -1000, completion -5); recorded as unknown" in stderr
    [call] = json.loads((tmp_path / "s" / "result.json").read_text())["calls"]
    assert call["prompt_tokens"] is None and call["completion_tokens"] is None


def ray_bench_argv(address: str, out: Path) -> list[str]:
    """A one-task heuristic bench on the Ray cluster at ``address``."""
    suite = ["--suite", "synthetic", "--tasks", "1", "--seed", "3", "--model", "heuristic", *SMALL_VIEWS]
    return ["bench", *suite, "--executor", "ray", "--ray-address", address, "--out", str(out)]


@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="Ray is not installed")
def test_a_ray_address_where_nothing_answers_is_one_line(tmp_path, record_property):
    hostile_case(
        record_property, GROUP, "bench --executor ray --ray-address 127.0.0.1:1: one line naming it, within 30 s"
    )
    argv = ray_bench_argv("127.0.0.1:1", tmp_path / "b")
    rc, stderr, _ = bounded(argv, CHILD_BOUND)
    assert rc == 1 and "Traceback" not in stderr, stderr
    line = last_line(stderr)
    assert "no Ray cluster answers at --ray-address 127.0.0.1:1 (connection refused)" in line, line


@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="Ray is not installed")
def test_a_ray_address_of_a_server_that_is_not_ray_is_one_line(tmp_path, record_property):
    hostile_case(record_property, GROUP, "bench --ray-address of an HTTP server that is not Ray: one line, within 30 s")
    with OpenAIServer() as server:
        address = f"127.0.0.1:{server.port}"
        argv = ray_bench_argv(address, tmp_path / "b")
        rc, stderr, _ = bounded(argv, CHILD_BOUND)
    assert rc == 1 and "Traceback" not in stderr, stderr
    assert f"what answers at --ray-address {address} is not a Ray cluster" in last_line(stderr), stderr


def test_doctor_endpoint_check_of_a_model_list_that_never_ends_is_bounded(capfd, record_property):
    hostile_case(
        record_property,
        GROUP,
        "doctor's endpoint check on a model list that never ends, --timeout 2: one failing row within the bound",
    )
    with OpenAIServer() as server:
        server.get_reply = Reply(endless=True)
        rc, stdout, seconds = bounded_here(
            capfd, ["doctor", "--model", "openai/test", "--api-base", server.url, "--timeout", "2"], BOUND, out="out"
        )
    assert "Traceback" not in stdout
    assert "did not finish answering within 2 s (--timeout)" in stdout, stdout
    assert rc == 1 and seconds < BOUND


PROTOCOLS = {  # litellm prefix -> (its loopback server, a model name routed to it, its key variable)
    "openai": ("OpenAIChatServer", "openai/gpt-4o", "FAKE_OPENAI_KEY"),
    "hosted_vllm": ("VLLMServer", "hosted_vllm/Qwen/Qwen2.5-VL-7B-Instruct", None),
    "anthropic": ("AnthropicServer", "anthropic/claude-sonnet-4-5", "FAKE_ANTHROPIC_KEY"),
    "gemini": ("GeminiServer", "gemini/gemini-2.5-flash", "FAKE_GEMINI_KEY"),
    "ollama_chat": ("OllamaServer", "ollama_chat/qwen2.5vl:7b", None),
}


@pytest.mark.parametrize("protocol", sorted(PROTOCOLS))
def test_every_provider_route_ends_an_endless_body_at_the_timeout(protocol, monkeypatch, record_property):
    import provider_servers

    from vlmpose_core.agents.vlm import LiteLLMAgent, litellm_module
    from vlmpose_core.agents.vlm_failures import TransportFailure

    litellm_module()  # imported before the clock starts

    server_name, model, key_env = PROTOCOLS[protocol]
    hostile_case(
        record_property, GROUP, f"a body that never ends on the {protocol}/ route, timeout 1 s: a timeout at 1 s"
    )
    if key_env:
        monkeypatch.setenv(key_env, "test-key")
    with getattr(provider_servers, server_name)() as server:
        server.default = Reply(endless=True)
        agent = LiteLLMAgent(model, api_base=server.url, api_key_env=key_env, timeout=1, max_retries=0)
        box: dict = {}

        def ping() -> None:
            try:
                agent.ping()
            except TransportFailure as exc:
                box["error"] = exc.text

        thread = threading.Thread(target=ping, daemon=True)
        thread.start()
        thread.join(5.0)  # a call still waiting then ends when the server closes
        assert not thread.is_alive(), f"the {protocol}/ call is still waiting after 5 s"
        calls = [r for r in server.requests if server.side_answer(r) is None]  # not Ollama's /api/show lookup
        assert len(calls) == 1, [r.path for r in server.requests]
    assert "no answer within the 1 s timeout" in box.get("error", ""), box
