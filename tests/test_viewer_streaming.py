"""The viewer while a model call streams its answer: driven through viser's websocket like a browser.

The real app runs the heuristic agent for the first two steps, then an ``openai/`` model on the
loopback server, which streams the evaluator's answer slowly (chat-completion chunks through the real
litellm path). The status line and the "Live answer" tab show the answer as it is written, long before
it ends; Stop during the stream closes the HTTP connection at once.
"""

from __future__ import annotations

import json
import time

import pytest

from openai_server import OpenAIServer, Reply
from test_viewer import KITCHEN, press_step, status_line, wait_ready
from viser_client import ViserTestClient

pytestmark = pytest.mark.skipif(not KITCHEN.exists(), reason="needs sample_scenes/kitchen.glb")

REASONING = "the mug is still on the left of the plate, so it has to move right before this holds"
ANSWER = json.dumps({"Faithfulness": "No", "Image number": 1, "Reasoning": REASONING})


def _app(session, server: OpenAIServer):
    from test_viewer import INSTRUCTION, free_port
    from vlmpose_core.engine.records import LoopConfig
    from vlmpose_core.scene.io import load_scene
    from vlmpose_viewer.server import ViewerApp

    app = ViewerApp(
        load_scene(KITCHEN),
        instruction=INSTRUCTION,
        model="heuristic",
        model_note="Model: heuristic",
        port=free_port(),
        session_dir=session,
        config=LoopConfig(views=2, size=64, max_iterations=3),
        agent_options={"max_retries": 0},
    )
    return app.start()


def _to_the_streamed_evaluation(c: ViserTestClient, server: OpenAIServer) -> None:
    wait_ready(c)
    press_step(c, "### #0 View choice")
    press_step(c, "### #1 Target selection")
    c.set_value("Model name", "openai/streamtest")
    c.set_value("API base", server.url)
    c.click("Use this model")
    c.wait_for(lambda cl: any("| evaluator | `openai/streamtest`" in md for md in cl.markdown_texts()), 20, "model")
    c.click("Step")


def _live(c: ViserTestClient) -> str:
    return "".join(t for t in c.html_texts() if "Answer so far" in t)


def test_the_answer_shows_as_it_streams_in_the_status_line_and_the_live_tab(tmp_path):
    with OpenAIServer(Reply(ANSWER, pieces=24, piece_delay=0.25)) as server:  # 6 s of streaming
        app = _app(tmp_path / "session", server)
        c = ViserTestClient(app.url)
        try:
            _to_the_streamed_evaluation(c, server)
            c.wait_for(lambda cl: "the mug is still" in status_line(cl), 20, "the Reasoning's first words")
            assert "Running evaluate" in status_line(c) and "characters so far" in status_line(c)
            c.wait_for(lambda cl: "&quot;Reasoning&quot;: &quot;the mug" in _live(cl), 10, "the live answer tab")
            assert not server.stream_ends  # all of it shown while the server is still sending
            press_step_done = lambda cl: any(md.startswith("### #2 Evaluation") for md in cl.markdown_texts())  # noqa: E731
            c.wait_for(press_step_done, 30, "the evaluation recorded")
            c.wait_for(lambda cl: not _live(cl), 10, "the live tab empty again")
            assert app.engine.records()[-1].raw == ANSWER
            _the_request_tab_gives_what_was_sent(c, server)
        finally:
            c.close()
            app.close()


def test_stop_during_a_stream_closes_the_connection_at_once(tmp_path):
    """The server goes quiet for 4 s after each piece (a model thinking): Stop still ends the call at once."""
    with OpenAIServer(Reply(ANSWER, pieces=3, piece_delay=4.0)) as server:
        app = _app(tmp_path / "session", server)
        c = ViserTestClient(app.url)
        try:
            _to_the_streamed_evaluation(c, server)
            c.wait_for(lambda cl: "characters so far" in status_line(cl), 30, "the answer streaming in")
            stopped = time.monotonic()
            c.click("Stop")
            try:
                c.wait_for(lambda cl: "Stopped" in status_line(cl), 10, "stopped")
            except TimeoutError:
                raise AssertionError(status_line(c)) from None
            from waiting import wait_until

            wait_until(lambda: server.stream_ends, timeout=5, what="the server to see its stream end")
            how, when = server.stream_ends[0]
            assert how == "client closed" and when - stopped < 1.5
            assert len(app.engine.records()) == 2 and app.engine.status == "stopped"
        finally:
            c.close()
            app.close()


def _the_request_tab_gives_what_was_sent(c: ViserTestClient, server: OpenAIServer) -> None:
    """The selected (streamed) step's Request tab: the body as sent, images by reference; curl with the key
    as a variable; the timing waterfall with the first token."""
    c.wait_for(lambda cl: any("Attempt 1" in t for t in cl.html_texts()), 10, "the request summary")
    summary = next(t for t in c.html_texts() if "Attempt 1" in t)
    assert (
        "render views" in summary
        and "to the first token" in summary
        and "streaming" in summary
        and "images/step0002_1.png" in summary
    )
    (sent,) = server.chat_requests
    c.click("Request as JSON")
    c.wait_for(lambda cl: cl.value("Request text").startswith("{"), 10, "the request as JSON")
    shown = json.loads(c.value("Request text"))
    assert shown["model"] == "streamtest" and shown["stream"] is True
    assert [m["role"] for m in shown["messages"]] == [m["role"] for m in sent.messages]
    texts = [
        p["text"]
        for m in shown["messages"]
        if isinstance(m["content"], list)
        for p in m["content"]
        if p["type"] == "text"
    ] + [m["content"] for m in shown["messages"] if isinstance(m["content"], str)]
    assert sorted(texts) == sorted(sent.texts())  # the very words sent, in full
    urls = [
        p["image_url"]["url"]
        for m in shown["messages"]
        if isinstance(m["content"], list)
        for p in m["content"]
        if p["type"] == "image_url"
    ]
    assert len(urls) == len(sent.images()) == 2
    assert all(u.startswith(f"<image {k}: images/step0002_{k}.png") for k, u in enumerate(urls, start=1))
    assert all(str(len(d.split(",", 1)[1])) in u for u, d in zip(urls, sent.images()))  # its bytes as sent
    c.click("Request as curl")
    c.wait_for(lambda cl: cl.value("Request text").startswith("# images"), 10, "the request as curl")
    curl = c.value("Request text")
    assert f"{server.url}/chat/completions" in curl and "Bearer $OPENAI_API_KEY" in curl and "no-key" not in curl


class _CountingClient(ViserTestClient):
    """A client that also counts the status-line updates holding a partial answer."""

    partial_updates = 0

    def _apply(self, m: dict) -> None:
        super()._apply(m)
        if m.get("type") == "GuiUpdateMessage" and "characters so far" in str(
            m.get("updates", {}).get("_markdown", "")
        ):
            self.partial_updates += 1


def test_a_fast_stream_is_drawn_at_most_ten_times_a_second(tmp_path):
    with OpenAIServer(Reply(ANSWER, pieces=150, piece_delay=0.02)) as server:  # 50 pieces a second for 3 s
        app = _app(tmp_path / "session", server)
        c = _CountingClient(app.url)
        try:
            _to_the_streamed_evaluation(c, server)
            c.wait_for(
                lambda cl: any(md.startswith("### #2 Evaluation") for md in cl.markdown_texts()),
                30,
                "the evaluation recorded",
            )
            from waiting import wait_until

            wait_until(lambda: server.stream_ends, timeout=5, what="the stream to end")
            first = server.first_sent[id(server.chat_requests[0])]
            seconds = server.stream_ends[0][1] - first
        finally:
            c.close()
            app.close()
    assert 3 <= c.partial_updates <= 10 * seconds + 3, (c.partial_updates, seconds)
