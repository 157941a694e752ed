"""Headless-browser check: the real viewer page renders the kitchen scene and the panel.

Debian's chromium (``/usr/bin/chromium``) driven by Playwright, WebGL on SwiftShader; no
browser download. Skipped when chromium or playwright is missing.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
import pytest

from headless_chromium import CHROMIUM, chromium, close_webgl_notice
from ports import free_port

KITCHEN = Path(__file__).resolve().parents[1] / "sample_scenes" / "kitchen.glb"

pytest.importorskip("playwright.sync_api")
pytestmark = pytest.mark.skipif(
    not (os.path.exists(CHROMIUM) and KITCHEN.exists()), reason="needs /usr/bin/chromium and sample_scenes/kitchen.glb"
)


@pytest.fixture()
def viewer(tmp_path):
    from vlmpose_core.scene.io import load_scene
    from vlmpose_core.engine.records import LoopConfig
    from vlmpose_viewer.server import ViewerApp

    app = ViewerApp(
        load_scene(KITCHEN),
        instruction="Place the mug to the right of the plate, handle facing left",
        model="heuristic",
        model_note="Model: **heuristic** (offline)",
        port=free_port(),
        session_dir=tmp_path / "session",
        config=LoopConfig(views=6, size=256),
    ).start()
    from vlmpose_viewer.commands import Step

    for _ in range(5):  # view choice, target, evaluation, proposal, apply: frusta, axes and a ghost to show
        app.post(Step())
    assert app.worker.wait_idle(60)
    yield app
    app.close()


def test_page_renders_scene_and_panel(viewer, tmp_path):
    from PIL import Image

    with chromium() as browser:
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.goto(viewer.url, wait_until="domcontentloaded", timeout=30_000)
        page.wait_for_selector("canvas", timeout=30_000)
        for label in ("Run", "Step", "Pause", "Timeline", "Override", "Prompts"):
            page.get_by_text(label, exact=True).first.wait_for(timeout=20_000)
        page.get_by_text("#4 Apply action", exact=False).first.wait_for(timeout=20_000)
        page.wait_for_timeout(2500)  # let the meshes arrive and a few frames draw
        close_webgl_notice(page)
        shot = page.screenshot()
        canvas_box = page.locator("canvas").first.bounding_box()
    out = Path(os.environ.get("VLMPOSE_SCREENSHOT_DIR", tmp_path)) / "viewer.png"
    out.write_bytes(shot)
    img = np.asarray(Image.open(io.BytesIO(shot)).convert("RGB")).astype(float)
    x0, y0 = int(canvas_box["x"]), int(canvas_box["y"])
    x1, y1 = x0 + int(canvas_box["width"] * 0.6), y0 + int(canvas_box["height"])
    canvas = img[y0:y1, x0:x1]
    # a blank WebGL canvas is one flat colour; the scene gives many distinct colours
    assert canvas.std() > 10.0, f"canvas looks blank (std {canvas.std():.1f}); screenshot at {out}"
    colours = len(np.unique((canvas[::4, ::4] // 16).reshape(-1, 3), axis=0))
    assert colours > 20, f"canvas shows only {colours} colour bins; screenshot at {out}"


def test_the_viewers_keys_leave_the_camera_where_it_is(viewer):
    """Viser's page moves its camera while W A S D Q E (or an arrow) is held; the viewer's own keys are others.
    Pressed as a person does (held a moment), each does its own thing and the page reports no camera move;
    holding W (the control) does move it. The camera reports come on the websocket in order, so once the
    server has acted on the last key, every report the earlier keys caused has arrived."""
    from waiting import wait_until
    from vlmpose_viewer.tab import CAMERA_KEYS, HOTKEYS

    keys = {label: key.lower() for label, key, _ in HOTKEYS}
    assert not {key.upper() for key in keys.values()} & CAMERA_KEYS
    seen: list[np.ndarray] = []  # every camera position the page reported, in order
    with chromium() as browser:
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.goto(viewer.url, wait_until="domcontentloaded", timeout=30_000)
        page.get_by_text("#4 Apply action", exact=False).first.wait_for(timeout=30_000)
        (tab,) = wait_until(viewer.live_tabs, 20, what="the page's tab")

        async def report(camera) -> None:  # on the server's event loop: in the order the page sent them
            seen.append(np.array(camera.position, dtype=float))

        tab.client.camera.on_update(report)
        page.wait_for_timeout(1000)  # the page's first reports of its camera (where it starts)
        before, reported = np.array(tab.client.camera.position, dtype=float), len(seen)

        def hold(key: str) -> None:
            page.keyboard.down(key)
            page.wait_for_timeout(250)  # a person's key press: frames are drawn while it is held
            page.keyboard.up(key)

        hold(keys["First wrong step"])
        hold(keys["Step once"])
        page.locator("h3").filter(has_text="#5 ").first.wait_for(timeout=60_000)
        hold(keys["Previous step"])
        wait_until(lambda: tab.selected == 4, 20, what="step #4 selected by its key")
        hold(keys["Next step"])
        wait_until(lambda: tab.selected == 5, 20, what="step #5 selected by its key")
        by_our_keys = seen[reported:]
        hold("w")
        wait_until(lambda: len(seen) > reported + len(by_our_keys), 30, what="the camera moved by W")
    assert all(np.allclose(p, before) for p in by_our_keys), (before, by_our_keys)
    assert not np.allclose(seen[-1], before)  # the control: W moves it, and the page says so
