"""What a person debugging a run reads in the viewer, through the real viser server and its websocket protocol.

Sessions come from real runs (``vlmpose run`` in process, the loopback OpenAI server through litellm, or the
offline heuristic); the viewer opens them as ``vlmpose-viewer --session`` does, and
:class:`viser_client.ViserTestClient` reads what the page shows.
"""

from __future__ import annotations

import json
import socket
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from openai_server import Reply  # noqa: E402
from provider_servers import OpenAIChatServer  # noqa: E402
from test_viewer import KITCHEN, INSTRUCTION, start_app, status_line, wait_ready  # noqa: E402
from viser_client import ViserTestClient  # noqa: E402

from vlmpose_core.cli.main import main as cli_main  # noqa: E402

pytestmark = pytest.mark.skipif(not KITCHEN.exists(), reason="needs sample_scenes/kitchen.glb")

QUICK = ("--views", "2", "--size", "64")


def model_run(out: Path, api_base: str, monkeypatch, *extra: str) -> int:
    """``vlmpose run`` with an OpenAI-compatible model at ``api_base`` (target chosen: the first step evaluates)."""
    monkeypatch.setenv("FAKE_OPENAI_KEY", "test-key-for-the-viewer")
    return cli_main(["run", "--scene", str(KITCHEN), "--instruction", INSTRUCTION, "--model", "openai/gpt-4o",
                     "--api-base", api_base, "--api-key-env", "FAKE_OPENAI_KEY", "--target", "mug", "--related",
                     "plate", *QUICK, "--max-iterations", "1", "--retries", "0", "--out", str(out), *extra])


def raw_window(c: ViserTestClient) -> str:
    """The Raw answer window's content (the details panel's first HTML element that is not the step list)."""
    texts = [h for h in c.html_texts() if h and "<table" not in h and "<svg" not in h]
    return "\n".join(texts)


def closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_raw_answer_window_shows_every_call_of_a_failed_step(tmp_path, monkeypatch):
    """A model that answers prose three times: the window shows the three replies, each call's problem and
    timing and that the step failed; a connection failure says so, never "answered by a person"."""
    prose = ["The mug sits left of the plate, I think.", "Honestly it looks fine to me.", "Yes. View one."]
    with OpenAIChatServer(*(Reply(t, usage=(100 + i, 7)) for i, t in enumerate(prose))) as server:
        model_run(tmp_path / "prose", server.url, monkeypatch)
    model_run(tmp_path / "down", f"http://127.0.0.1:{closed_port()}/v1", monkeypatch)
    for folder in ("prose", "down"):
        app = start_app(tmp_path / folder, reopen=True)
        c = ViserTestClient(app.url)
        try:
            wait_ready(c)
            c.wait_for(lambda cl: "Call 1 of" in raw_window(cl), 20, "the calls of the failed step")
            window = raw_window(c)
            assert "answered by a person" not in window and "no raw answer" not in window
            assert "The step failed:" in window
            if folder == "prose":
                for i, text in enumerate(prose, 1):
                    assert f"Call {i} of 3" in window and text in window, window
                assert "tokens 101 in / 7 out" in window and window.count("Problem") == 3, window
                assert "re-asked" in window
            else:
                assert "Call 1 of 1" in window and "cannot connect" in window and "(no text came back)" in window
        finally:
            c.close()
            app.close()
