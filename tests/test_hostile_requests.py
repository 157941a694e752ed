"""A session from elsewhere whose attempts hold hostile recorded requests, thinking text and timings.

The session is a real `vlmpose run` (streamed, against the loopback OpenAI server), whose
``steps.jsonl`` is then edited by hand: a request whose messages are not a list, an image reference
with a made-up place, markup in its media type and in a try's error, a shell command in its API base,
timings that are not seconds, a request that is a string. The real viewer reopens it (driven through
viser's websocket): every step's Request tab is drawn, markup is shown escaped, the curl command keeps
the API base one quoted word, and no tab fails to redraw.
"""

from __future__ import annotations

import json

import pytest

from fault_table import hostile_case
from openai_server import OpenAIServer, Reply
from scripted_agent import NO, YES, action
from test_viewer import INSTRUCTION, KITCHEN, free_port, wait_ready
from viser_client import ViserTestClient
from vlmpose_core.cli.main import main as cli_main
from command_lines import MUG_BY_PLATE, SMALL_VIEWS, run_argv

pytestmark = pytest.mark.skipif(not KITCHEN.exists(), reason="needs sample_scenes/kitchen.glb")
GROUP = "bounded input"
EVIL_BASE = "http://127.0.0.1:9/v1'; touch /tmp/vlmpose-pwned; echo '"
HOSTILE = [  # (what the first attempt of step N is made to hold)
    {
        "request": {
            "messages": [
                {
                    "role": "user",
                    "content": [
                        {
                            "type": "image_url",
                            "image": {"attached": 99, "media_type": "<b>bold</b>", "size": "x", "bytes": -1},
                        },
                        {"type": "text", "text": 5},
                    ],
                }
            ],
            "params": {"api_base": EVIL_BASE, "model": ["not", "a", "name"]},
        },
        "timing": {
            "encode_s": "soon",
            "tries": [
                {"queue_s": 1e308, "headers_s": -5, "first_token_s": True, "error": "<img src=x onerror=alert(1)>"}
            ],
            "parse_s": None,
        },
        "reasoning": "<script>alert(2)</script>",
    },
    {"request": {"messages": "not a list", "params": 5}, "timing": "fast", "reasoning": ["not", "text"]},
    {"request": "a string", "timing": None},
]


def _session(tmp_path) -> object:
    out = tmp_path / "session"
    replies = [Reply(json.dumps(NO)), Reply(json.dumps(action((0.5, 0, 0), "z", 30))), Reply(json.dumps(YES))]
    with OpenAIServer(*replies) as server:
        code = cli_main(
            run_argv(
                KITCHEN,
                INSTRUCTION,
                out,
                "--model",
                "openai/test",
                "--api-base",
                server.url,
                *MUG_BY_PLATE,
                *SMALL_VIEWS,
                "--max-iterations",
                "2",
                "--retries",
                "0",
            )
        )
    assert code == 0
    lines = (out / "steps.jsonl").read_text().splitlines()
    model_steps = [
        i for i, line in enumerate(lines) if json.loads(line).get("event") == "step" and json.loads(line)["attempts"]
    ]
    assert len(model_steps) >= len(HOSTILE)
    for i, hostile in zip(model_steps, HOSTILE):
        event = json.loads(lines[i])
        event["attempts"][0].update(hostile)
        lines[i] = json.dumps(event)
    (out / "steps.jsonl").write_text("\n".join(lines) + "\n")
    return out


def test_hostile_recorded_requests_are_drawn_escaped_and_never_break_the_tab(tmp_path, record_property):
    hostile_case(
        record_property,
        GROUP,
        "recorded requests, thinking text and timings of every wrong shape, markup "
        "and a shell command in them: the viewer draws each step's Request tab, "
        "escaped, the API base one quoted word in curl",
    )
    from vlmpose_core.engine.records import LoopConfig
    from vlmpose_core.scene.io import load_scene
    from vlmpose_viewer.server import ViewerApp

    session = _session(tmp_path)
    app = ViewerApp(
        load_scene(KITCHEN),
        instruction=INSTRUCTION,
        model="heuristic",
        model_note="Model: heuristic",
        port=free_port(),
        session_dir=session,
        reopen=True,
        config=LoopConfig(views=2, size=64),
    )
    app.start()
    c = ViserTestClient(app.url)
    try:
        wait_ready(c)
        c.set_value("Timeline step", 0)
        c.wait_for(lambda cl: any("Attempt 1" in t for t in cl.html_texts()), 20, "step 0's request")
        summary = next(t for t in c.html_texts() if "Attempt 1" in t)
        assert "&lt;b&gt;bold&lt;/b&gt;" in summary and "<b>bold</b>" not in summary
        assert "&lt;img src=x" in summary and "<img" not in summary
        assert "&lt;script&gt;" in summary and "<script>" not in summary
        c.click("Request as curl")
        c.wait_for(lambda cl: cl.value("Request text").startswith("# images"), 10, "the curl command")
        curl = c.value("Request text")
        assert (
            "curl -sS 'http://127.0.0.1:9/v1'\"'\"'; touch /tmp/vlmpose-pwned; echo '\"'\"'/chat/completions'" in curl
        )
        c.click("Request as JSON")
        c.wait_for(lambda cl: cl.value("Request text").startswith("{"), 10, "the JSON")
        assert "<image 99: images/?" in c.value("Request text")
        c.set_value("Timeline step", 1)  # messages not a list, params a number: drawn with what fits
        c.wait_for(lambda cl: any("Attempt 1" in t and "&lt;script" not in t for t in cl.html_texts()), 20, "step 1")
        c.set_value("Timeline step", 3)  # a request that is a string: "not recorded"
        c.wait_for(
            lambda cl: (
                any(md.startswith("### #3 ") for md in cl.markdown_texts())
                and any("not recorded" in md for md in cl.markdown_texts())
                and not any("Attempt 1" in t for t in cl.html_texts())
            ),
            20,
            "step 3: not recorded",
        )
        assert not any("could not redraw" in n.get("title", "") for n in c.notifications.values())
    finally:
        c.close()
        app.close()
