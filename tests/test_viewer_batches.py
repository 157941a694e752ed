"""What a Step sends the page, batch by batch (tests/viser_client.py records each frame the server sends).

The page (viser's client) applies a batch of GUI updates at once, but holds any batch that touches the 3D
scene until its next WebGL frame, which takes hundreds of milliseconds where WebGL is drawn on the CPU
(headless Chromium, SwiftShader). So the new step's text must travel in a batch of its own, ahead of the
3D view's updates.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_viewer import KITCHEN, press_step, start_app, wait_ready  # noqa: E402
from viser_client import ViserTestClient  # noqa: E402

pytestmark = pytest.mark.skipif(not KITCHEN.exists(), reason="needs sample_scenes/kitchen.glb")

GUI_ONLY = ("Gui", "Notification", "RemoveNotification")
"""Message types the page applies without waiting for a WebGL frame (viser's client: messageQueue.ts)."""
SCENE_OF_A_STEP = ("CameraFrustumMessage", "SceneNodeUpdateMessage", "SetPositionMessage", "SetOrientationMessage")


def touches_scene(batch: list[tuple[str, str | None]]) -> bool:
    return any(not kind.startswith(GUI_ONLY) for kind, _ in batch)


def test_a_steps_text_reaches_the_page_in_a_gui_only_batch_before_its_3d_view(tmp_path):
    app = start_app(tmp_path / "session", views=2, size=64)
    c = ViserTestClient(app.url)
    try:
        wait_ready(c)
        for heading in ("### #0 View choice", "### #1 Target selection", "### #2 Evaluation"):
            first = len(c.batches)
            press_step(c, heading)
            sent = c.batches[first:]
            carrying = next(i for i, batch in enumerate(sent) if any(md and md.startswith(heading) for _, md in batch))
            assert not touches_scene(sent[carrying]), f"{heading}: its text waited with 3D updates {sent[carrying]}"
            c.wait_for(
                lambda cl: any(
                    kind in SCENE_OF_A_STEP for batch in cl.batches[first + carrying + 1 :] for kind, _ in batch
                ),
                20,
                f"the 3D view of {heading} after its text",
            )
    finally:
        c.close()
        app.close()
