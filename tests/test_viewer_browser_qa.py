"""Headless Chromium at 1400×900 on a real viewer: what a person sees without scrolling sideways.

Debian's chromium driven by Playwright (as tests/test_viewer_browser.py); skipped without them.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_viewer import KITCHEN, start_app  # noqa: E402
from headless_chromium import CHROMIUM, chromium  # noqa: E402
from test_viewer_qa import person_session  # noqa: E402

pytest.importorskip("playwright.sync_api")
pytestmark = pytest.mark.skipif(
    not (os.path.exists(CHROMIUM) and KITCHEN.exists()), reason="needs /usr/bin/chromium and sample_scenes/kitchen.glb"
)

FITS = """() => {
  const table = [...document.querySelectorAll('table')].find(t => t.textContent.includes('verdict / action'));
  if (!table) return null;
  const box = table.parentElement;
  const cells = [...table.querySelectorAll('td, th')];
  return {table: table.scrollWidth, box: box.clientWidth, right: table.getBoundingClientRect().right,
          window: window.innerWidth, overflowing: cells.filter(c => c.scrollWidth > c.clientWidth + 1).length,
          text: table.innerText};
}"""


def test_step_list_fits_the_panel_at_1400x900(tmp_path):
    """Every column of the step list (the action in full, model, time, tokens, cost, branch) is in view at
    1400×900: no cell spills over and the table is no wider than the panel."""
    person_session(tmp_path / "s").session.close()
    app = start_app(tmp_path / "s", reopen=True)
    try:
        with chromium() as browser:
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            page.goto(app.url, wait_until="domcontentloaded", timeout=30_000)
            page.get_by_text("verdict / action", exact=True).first.wait_for(timeout=30_000)
            fit = page.evaluate(FITS)
    finally:
        app.close()
    assert fit is not None
    assert fit["table"] <= fit["box"] + 1 and fit["right"] <= fit["window"], fit
    assert fit["overflowing"] == 0, fit
    assert "overridden by person" in fit["text"] and "br 0" in fit["text"] and "tokens" in fit["text"]


DRAWN = """(chars) => {
  const status = [...document.querySelectorAll('p, div')].find(e => e.textContent.includes('Ready'));
  const font = getComputedStyle(status).fontSize + ' ' + getComputedStyle(status).fontFamily;
  const pixels = (text) => {
    const canvas = document.createElement('canvas');
    canvas.width = 64; canvas.height = 32;
    const g = canvas.getContext('2d');
    g.font = font; g.fillStyle = '#000'; g.fillText(text, 4, 24);
    return Array.from(g.getImageData(0, 0, 64, 32).data).join(',');
  };
  const box = pixels('\\u{10FFFD}');  // a code point no font has: the empty box
  return chars.filter(ch => pixels(ch) === box);
}"""


def test_status_marks_are_drawn_not_boxes(tmp_path):
    """Each mark the status line uses (ready, paused, stopped, error, the spinner) is a glyph the page's fonts
    have on a plain Linux machine, not the empty box a missing one is drawn as."""
    from vlmpose_viewer.view_state import MARKS, SPINNER

    app = start_app(tmp_path / "s")
    try:
        with chromium() as browser:
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            page.goto(app.url, wait_until="domcontentloaded", timeout=30_000)
            page.get_by_text("Ready", exact=False).first.wait_for(timeout=30_000)
            marks = sorted({ch for mark in (*MARKS.values(), SPINNER) for ch in mark})
            boxes = page.evaluate(DRAWN, marks)
            control = page.evaluate(DRAWN, ["\u23f8"])  # the pause sign the status had: no font here has it
    finally:
        app.close()
    if control != ["\u23f8"]:
        pytest.skip("this machine has a font with ⏸, so a missing glyph cannot be told apart")
    assert boxes == [], f"drawn as empty boxes: {boxes}"
