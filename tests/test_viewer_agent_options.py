"""``vlmpose-viewer`` takes the agent flags ``vlmpose run`` has (``--image-policy``, ``--image-format``,
``--reasks``, ...): the model gets them on the first run, after Reset and (over the recorded ones) on a
reopened session; the Model tab shows them; a bad value is one line before serving.

The viewer is built from its own command line (``vlmpose_viewer.main``) in this process and driven
through viser's websocket protocol; the model is a loopback OpenAI chat-completions server that
checks each request's shape and keeps the images it received.
"""

from __future__ import annotations

import base64
import io
import json

from PIL import Image

from openai_server import Reply
from ports import free_port
from provider_servers import OpenAIChatServer
from test_viewer import KITCHEN, INSTRUCTION, press_step, run_cli, settled, wait_ready
from viser_client import ViserTestClient

VIEW_CHOICE = json.dumps({"Image number": 1, "Reasoning": "view 1 shows every object"})


def _images(server: OpenAIChatServer, request) -> list[tuple[str, str, tuple[int, int]]]:
    """(media type the request names, format of the bytes, (width, height)) of each image in ``request``."""
    out = []
    for media, data in server.images_sent(request):
        image = Image.open(io.BytesIO(base64.b64decode(data)))
        out.append((media, image.format, image.size))
    return out


def _viewer(*flags: str):
    from vlmpose_viewer.main import _build_app, build_parser

    args = build_parser().parse_args(
        [
            "--scene",
            str(KITCHEN),
            "--instruction",
            INSTRUCTION,
            "--port",
            str(free_port()),
            "--views",
            "2",
            "--size",
            "1024",
            *flags,
        ]
    )
    return _build_app(args).start()


def _step_and_take_request(c: ViserTestClient, server: OpenAIChatServer, expect: str):
    before = len(server.requests)
    press_step(c, expect, timeout=90)
    assert server.violations == []
    assert len(server.requests) == before + 1, "one call per step (the answer parses)"
    return server.requests[before]


def _settings_row(c: ViserTestClient, role: str) -> str:
    rows = [
        line
        for md in c.markdown_texts()
        if md.startswith("**Models in use**")
        for line in md.splitlines()
        if line.startswith(f"| {role} |")
    ]
    assert rows, c.markdown_texts()
    return rows[0]


def test_viewer_flags_reach_the_model_through_reset_and_over_a_reopened_session(tmp_path, monkeypatch):
    monkeypatch.setenv("FAKE_OPENAI_KEY", "test-key")
    session = tmp_path / "session"
    with OpenAIChatServer(default=Reply(VIEW_CHOICE)) as server:
        connection = ("--model", "openai/gpt-4o", "--api-base", server.url, "--api-key-env", "FAKE_OPENAI_KEY")
        app = _viewer(*connection, "--image-policy", "original", "--image-format", "jpeg", "--session", str(session))
        c = ViserTestClient(app.url)
        try:
            wait_ready(c)
            row = _settings_row(c, "view_choice")
            assert "`--image-format jpeg`" in row and "`--image-policy original`" in row, row
            # gpt-4o itself scales a 1024 px view to 768 px (what auto would send): original sends 1024, as JPEG
            request = _step_and_take_request(c, server, "### #0 View choice")
            assert _images(server, request) == [("image/jpeg", "JPEG", (1024, 1024))] * 2
            c.click("Reset")
            c.wait_for(
                lambda cl: (
                    app.engine is not None and app.session_dir != session and app.engine.session_dir == app.session_dir
                ),
                30,
                "a new run after Reset",
            )
            settled(app, c)  # the page shows the new run (no steps), not the old run's step #0
            request = _step_and_take_request(c, server, "### #0 View choice")
            assert _images(server, request) == [("image/jpeg", "JPEG", (1024, 1024))] * 2  # kept across Reset
        finally:
            c.close()
            app.close()
        # reopened: the recorded JPEG applies, the policy given now goes over the recorded one
        app = _viewer(*connection, "--image-policy", "auto", "--session", str(session))
        c = ViserTestClient(app.url)
        try:
            wait_ready(c)
            row = _settings_row(c, "view_choice")
            assert "`--image-format jpeg`" in row and "`--image-policy auto`" in row, row
            before = len(server.requests)
            c.click("Step")
            c.wait_for(lambda cl: len(server.requests) > before, 60, "the next step's call")
            media_and_format = {(m, f) for m, f, _ in _images(server, server.requests[before])}
            sizes = {size for _, _, size in _images(server, server.requests[before])}
            assert media_and_format == {("image/jpeg", "JPEG")} and sizes and max(min(s) for s in sizes) <= 768, sizes
        finally:
            c.close()
            app.close()
    header = json.loads((session / "session.json").read_text())
    assert {spec["options"]["image_policy"] for spec in header["models"].values()} == {"original"}  # not rewritten


def test_a_bad_agent_flag_is_one_line_before_serving():
    proc = run_cli(
        "--scene",
        str(KITCHEN),
        "--model",
        "openai/gpt-4o",
        "--api-base",
        "http://127.0.0.1:9/v1",
        "--image-policy",
        "big",
        "--port",
        str(free_port()),
        timeout=60,
    )
    lines = [ln for ln in proc.stderr.splitlines() if "error:" in ln]  # argparse: its usage, then one error line
    assert proc.returncode == 2 and len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert "argument --image-policy: invalid choice: 'big' (choose from 'auto', 'original')" in lines[0], lines[0]
    assert "http://" not in proc.stdout
