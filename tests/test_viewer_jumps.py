"""Timeline jumps back to steps shown before: their images come from what the page was shown, not the session's PNGs."""

from __future__ import annotations

import io
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_viewer import KITCHEN, heading, press_step, start_app, wait_ready  # noqa: E402
from viser_client import ViserTestClient  # noqa: E402

SIZES = {"thumbnail": 160, "supporting view": 512, "frustum": 256}
"""The longest side of each image the page shows of a step."""


def decoded(data: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def shown_images(c: ViserTestClient) -> dict[str, np.ndarray]:
    """The page's first thumbnail, supporting view and first frustum picture, decoded."""
    with c._lock:
        images = {
            str(e["props"].get("label")): e["props"]["_data"]
            for e in c.gui.values()
            if e["type"] == "GuiImageMessage" and e["props"].get("visible", True)
        }
        frustum = c.scene["/frusta/view_1"]["props"]["_image_data"]
    support = next(data for label, data in images.items() if label.startswith("Supporting view"))
    return {"thumbnail": decoded(images["View 1"]), "supporting view": decoded(support), "frustum": decoded(frustum)}


def mean_difference(shown: np.ndarray, full: np.ndarray) -> float:
    from vlmpose_viewer.scene_view import cap_image

    own = cap_image(full, max(shown.shape[:2]))
    return float(np.abs(shown.astype(float) - own.astype(float)).mean()) if own.shape == shown.shape else 255.0


@pytest.mark.skipif(not KITCHEN.exists(), reason="needs sample_scenes/kitchen.glb")
def test_a_jump_back_to_a_step_shown_before_shows_its_own_images_without_reading_them_again(tmp_path, monkeypatch):
    from vlmpose_viewer import server

    monkeypatch.setattr(server, "IMAGE_CACHE_BYTES", 1)  # the read images of one step kept: later steps push #2 out
    app = start_app(tmp_path / "session", views=2, size=1024)
    c = ViserTestClient(app.url)
    try:
        wait_ready(c)
        for expect in ("### #0 ", "### #1 ", "### #2 Evaluation", "### #3 Proposal", "### #4 ", "### #5 Evaluation"):
            press_step(c, expect)
        engine = app.engine
        own, later = engine.step_images(engine.steps[2]), engine.step_images(engine.steps[5])
        reads: list[str] = []
        read_image = engine.session.read_image
        monkeypatch.setattr(engine.session, "read_image", lambda name: reads.append(name) or read_image(name))
        c.set_value("Timeline step", 2)
        c.wait_for(heading(c, "### #2 Evaluation"), 20, "step #2 after the jump")
        c.wait_for(lambda cl: mean_difference(shown_images(cl)["frustum"], own[0]) < 4, 20, "step #2's pictures")
        shown = shown_images(c)
        assert {what: max(im.shape[:2]) for what, im in shown.items()} == SIZES
        sup = int(engine.steps[2].answer.image_number) - 1
        for what, im in shown.items():
            full = own[sup] if what == "supporting view" else own[0]
            assert mean_difference(im, full) < 4, what
        assert reads == [], "a step shown before was read from the session again"
        c.set_value("Timeline step", 5)
        c.wait_for(lambda cl: mean_difference(shown_images(cl)["thumbnail"], later[0]) < 4, 20, "step #5's pictures")
    finally:
        c.close()
        app.close()
