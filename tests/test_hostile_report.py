"""A hostile session exported as a step report (``vlmpose-viewer --session DIR --export-recording OUT`` writes
``OUT/steps.html``): markup in a model's rationale and raw answer, in a person's note and in an image's name is
shown as text; the page runs no script of the session's and fetches nothing outside the folder."""

from __future__ import annotations

import html
import json
import os
import sys
from html.parser import HTMLParser
from pathlib import Path

import pytest

from fault_table import hostile_case

sys.path.insert(0, str(Path(__file__).resolve().parent))
from headless_chromium import CHROMIUM, chromium  # noqa: E402
from test_viewer import INSTRUCTION, KITCHEN  # noqa: E402

RATIONALE = "</pre></div><script>alert('rationale')</script><b>view 2"
NOTE = "<img src=x onerror=\"alert('note')\"> wrong & <a href='https://example.com/'>see</a>"
IMAGE_NAME = "\"'><img src=x onerror=alert('name')>.html"
pytestmark = pytest.mark.skipif(not KITCHEN.exists(), reason="needs sample_scenes/kitchen.glb")


class Tags(HTMLParser):
    """Every start tag of a page with its attributes."""

    def __init__(self, text: str):
        super().__init__()
        self.tags: list[tuple[str, dict]] = []
        self.feed(text)

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))


def hostile_session(folder: Path) -> None:
    """A heuristic run whose evaluator answers with markup, a note with markup, and an image renamed (in the
    folder and in steps.jsonl) to a name full of markup that ends in ``.html``; the target selection's image is
    a script, not an image."""
    from vlmpose_core import Agent, Engine
    from vlmpose_core.engine.records import LoopConfig
    from vlmpose_core.scene.io import load_scene

    class MarkupEvaluator(Agent):
        name = "markup-evaluator"

        def respond(self, request):
            return {"Faithfulness": "No", "Image number": 2, "Reasoning": RATIONALE}

    engine = Engine.create(
        load_scene(KITCHEN),
        INSTRUCTION,
        session_dir=folder,
        scene_args={"scene": KITCHEN},
        agents={"evaluator": MarkupEvaluator()},
        config=LoopConfig(views=2, size=64),
    )
    for _ in range(3):  # view choice, target selection, the evaluation
        engine.step()
    engine.add_note(2, NOTE, 1)
    engine.close()
    events = folder / "steps.jsonl"
    lines = [json.loads(line) for line in events.read_text().splitlines()]
    step = next(e for e in lines if e.get("event") == "step" and e["index"] == 0)
    (folder / "images" / step["image_files"][0]).rename(folder / "images" / IMAGE_NAME)
    step["image_files"][0] = IMAGE_NAME
    events.write_text("".join(json.dumps(e) + "\n" for e in lines))
    (folder / "images" / "step0001_1.png").write_text("<script>alert('file')</script>")  # no image at all


def test_markup_in_a_session_is_text_in_the_report(tmp_path, capsys, record_property):
    from vlmpose_viewer.main import main

    hostile_case(
        record_property,
        "viewer access",
        "markup (script, an onerror image, a link) in a rationale, a raw answer, a note and an image name: "
        "the exported steps.html shows it as text, runs none of it, and requests nothing outside its folder; a session image that is no "
        "image is named as unreadable, not copied",
    )
    hostile_session(tmp_path / "s")
    out = tmp_path / "out"
    assert main(["--session", str(tmp_path / "s"), "--export-recording", str(out)]) == 0
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err and "; 1 session image unreadable, named in steps.html)" in captured.out
    text = (out / "steps.html").read_text(encoding="utf-8")
    tags = Tags(text).tags
    assert not [t for t, _ in tags if t in ("script", "iframe", "object", "embed")]
    assert not [(t, a) for t, a in tags for k in a if k.startswith("on")]
    assert all(a["src"].startswith("images/") for t, a in tags if t == "img")
    links = [a["href"] for t, a in tags if t == "a" and "href" in a]
    assert all(not h.startswith(("http:", "https:", "javascript:")) for h in links), links
    shown = html.unescape(text)
    assert shown.count(RATIONALE) == 2 and NOTE in shown and IMAGE_NAME in shown  # as text, in full (rationale, raw)
    written = sorted(p.name for p in (out / "images").iterdir())
    assert f"{IMAGE_NAME}.png" in written and all(name.endswith(".png") for name in written), written
    assert "step0001_1.png" not in written and "step0001_1.png could not be read" in shown  # said, not copied
    if not os.path.exists(CHROMIUM):
        return
    pytest.importorskip("playwright.sync_api")

    folder = out.resolve().as_uri() + "/"
    requests, dialogs = [], []
    with chromium() as browser:
        page = browser.new_page()
        page.on("request", lambda r: requests.append(r.url))
        page.on("dialog", lambda d: (dialogs.append(d.message), d.dismiss()))
        page.goto(folder + "steps.html", wait_until="load", timeout=30_000)
        for k in range(page.locator("img").count()):
            page.locator("img").nth(k).scroll_into_view_if_needed()
        page.wait_for_function(
            "() => [...document.images].every(i => i.complete && i.naturalWidth > 0)", timeout=30_000
        )
        body = page.inner_text("body")
    assert dialogs == []
    assert all(url.startswith(folder) for url in requests), requests
    assert "alert('rationale')" in body and "onerror" in body
