"""The step report of an export (``vlmpose-viewer --session DIR --export-recording OUT`` writes ``OUT/steps.html``
and ``OUT/images/`` beside the recording): every step of every branch in full, the images the models saw, and
a page that loads in a browser without a request leaving the folder.

The session is a real one of two branches (tests/test_viewer_qa.py::filter_session): a failed evaluation,
its re-run on branch 1, a proposal, a person's action over it and a person's "Yes"; one step carries a note.
"""

from __future__ import annotations

import contextlib
import html
import io
import os
import re
import sys
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from headless_chromium import CHROMIUM, chromium  # noqa: E402
from test_viewer import KITCHEN  # noqa: E402
from test_viewer_qa import filter_session  # noqa: E402

pytestmark = pytest.mark.skipif(not KITCHEN.exists(), reason="needs sample_scenes/kitchen.glb")


class Page(HTMLParser):
    """The report's articles (step id -> its text), which branch section each is in, its image links, and
    every URL the page names (src / href)."""

    def __init__(self, text: str):
        super().__init__()
        self.branch_of: dict[int, str] = {}
        self.order: list[int] = []
        self.text_of: dict[int, list[str]] = {}
        self.images_of: dict[int, list[str]] = {}
        self.urls: list[str] = []
        self.top: list[str] = []
        self._section, self._step = "", None
        self.feed(text)

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "h2" and a.get("id"):
            self._section = a["id"]
        if tag == "article":
            self._step = int(a["id"].removeprefix("step-"))
            self.order.append(self._step)
            self.branch_of[self._step] = self._section
        for key in ("src", "href"):
            if a.get(key):
                self.urls.append(a[key])
        if tag == "img" and self._step is not None:
            self.images_of.setdefault(self._step, []).append(a["src"])

    def handle_endtag(self, tag):
        if tag == "article":
            self._step = None

    def handle_data(self, data):
        if self._step is not None:
            self.text_of.setdefault(self._step, []).append(data)
        elif not self.order:
            self.top.append(data)

    def step_text(self, index: int) -> str:
        return " ".join(" ".join(self.text_of.get(index, [])).split())


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """(session folder, its records, the export folder, what the command printed)."""
    from vlmpose_viewer.main import main

    root = tmp_path_factory.mktemp("report")
    engine = filter_session(root / "s")
    engine.add_note(4, "the move is\ntoo far right", 2)
    records = engine.records()
    engine.close()
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert main(["--session", str(root / "s"), "--export-recording", str(root / "out")]) == 0
    return root / "s", records, root / "out", printed.getvalue()


def test_every_step_of_every_branch_is_in_the_report_in_full(exported):
    _, records, out, _ = exported
    text = (out / "steps.html").read_text(encoding="utf-8")
    page = Page(text)
    assert page.order == [0, 1, 2, 3, 4, 5, 6]  # branch 0, then branch 1 from its fork, each step once
    assert [page.branch_of[i] for i in page.order] == ["branch-0"] * 3 + ["branch-1"] * 4
    for rec in records:
        said = page.step_text(rec.index)
        assert f"#{rec.index} " in said and f"kind {rec.kind}" in said and f"role {rec.role or '—'}" in said, said
        assert " ".join(rec.system.split()) in said and " ".join(rec.user.split()) in said, rec.index
        for attempt in rec.attempts:
            assert " ".join(str(attempt["raw"]).split()) in said
        if getattr(rec.answer, "reasoning", ""):
            assert " ".join(rec.answer.reasoning.split()) in said
        if rec.truth is not None:  # each constraint's check, ✓ or ✗
            for c in rec.truth.constraints:
                assert f"{c.name} {c.kind} {'✓' if c.ok else '✗'} {c.text}" in said, (rec.index, c.name)
    assert "error: the evaluator said nothing useful" in page.step_text(2)
    assert "the verdict (not faithful) ✓ agrees" in page.step_text(3)  # the truth says not faithful too
    assert "(overridden by person)" in page.step_text(5) and "Translation: [7.9935" in page.step_text(5)
    assert "(answered by person)" in page.step_text(6) and "✗ disagrees: a false yes" in page.step_text(6)
    assert "note by person" in page.step_text(4) and "score 2/5" in page.step_text(4)
    assert "the move is\ntoo far right" in text  # the note's own lines
    assert "after the action" in page.step_text(4)
    top = " ".join(" ".join(page.top).split())  # result.json's status, failure and truth head the page
    assert "status faithful" in top and "failure false_yes" in top and "✗ not faithful" in top, top


def test_the_images_each_step_showed_are_in_the_folder_and_open(exported):
    from PIL import Image

    session, records, out, _ = exported
    page = Page((out / "steps.html").read_text(encoding="utf-8"))
    seen = 0
    for rec in records:
        links = page.images_of.get(rec.index, [])
        assert links == [f"images/{name}" for name in rec.image_files], rec.index
        for link, name in zip(links, rec.image_files):
            with Image.open(out / link) as im:
                copied = np.asarray(im.convert("RGB"))
            with Image.open(session / "images" / name) as im:
                np.testing.assert_array_equal(copied, np.asarray(im.convert("RGB")))  # the very pixels sent
            seen += 1
    assert seen >= 10
    assert all(not re.match(r"^[a-z]+:", url) or url.startswith("data:") for url in page.urls), page.urls


def test_the_export_prints_one_line_with_the_folder_size(exported):
    _, _, out, printed = exported
    images = len(list((out / "images").iterdir()))
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    lines = [ln for ln in printed.splitlines() if ln.startswith("vlmpose-viewer: wrote")]
    assert lines == [
        f"vlmpose-viewer: wrote {out} (every branch: 7 steps on 2 branches, {images} images, {size / 1e3:.0f} KB)"
    ], printed
    index = (out / "index.html").read_text()
    assert 'src="steps.html"' in index and 'href="steps.html"' in index  # the report beside the player


@pytest.mark.skipif(not os.path.exists(CHROMIUM), reason="needs /usr/bin/chromium")
def test_the_report_loads_in_a_browser_with_no_request_leaving_the_folder(exported):
    pytest.importorskip("playwright.sync_api")

    _, records, out, _ = exported
    folder = out.resolve().as_uri() + "/"
    requests: list[str] = []
    errors: list[str] = []
    with chromium() as browser:
        page = browser.new_page(viewport={"width": 1100, "height": 800})
        page.on("request", lambda r: requests.append(r.url))
        page.on("console", lambda msg: msg.type == "error" and errors.append(msg.text))
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        page.goto(folder + "steps.html", wait_until="load", timeout=30_000)
        images = page.locator("img")
        for k in range(images.count()):  # lazy images load when seen
            images.nth(k).scroll_into_view_if_needed()
        page.wait_for_function(
            "() => [...document.images].every(i => i.complete && i.naturalWidth > 0)", timeout=30_000
        )
        drawn = page.evaluate("() => document.images.length")
        title = page.title()
    assert errors == []
    assert drawn == sum(len(r.image_files) for r in records)
    assert "vlmpose session" in title
    assert requests and all(url.startswith(folder) for url in requests), [
        u for u in requests if not u.startswith(folder)
    ]
    assert any(html.unescape(url).endswith(".png") for url in requests)
