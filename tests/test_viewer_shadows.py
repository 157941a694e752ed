"""The 3D view's shadows: off when a tab opens (each WebGL frame of the kitchen costs about a third less
where the browser draws WebGL on the CPU, and the page waits for every frame), on with the Objects tab's
Shadows box, for that tab only; the camera frusta never cast or receive shadows."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_viewer import KITCHEN, press_step, start_app, wait_ready  # noqa: E402
from viser_client import ViserTestClient  # noqa: E402

pytestmark = pytest.mark.skipif(not KITCHEN.exists(), reason="needs sample_scenes/kitchen.glb")


def test_shadows_are_off_until_the_tab_turns_them_on(tmp_path):
    app = start_app(tmp_path / "session", size=64, views=2)
    a, b = ViserTestClient(app.url), ViserTestClient(app.url)
    try:
        wait_ready(a)
        wait_ready(b)
        for c in (a, b):
            c.wait_for(lambda cl: cl.lights is not None, 10, "the default lights")
            assert c.lights == {"enabled": True, "cast_shadow": False}
        a.set_value("Shadows", True)
        a.wait_for(lambda cl: cl.lights["cast_shadow"] is True, 10, "shadows on in the tab that asked")
        a.set_value("Shadows", False)
        a.wait_for(lambda cl: cl.lights["cast_shadow"] is False, 10, "shadows off again")
        for title in ("### #0 View choice", "### #1 Target selection", "### #2 Evaluation"):
            press_step(a, title)
        a.wait_for(lambda cl: "/frusta/view_2" in cl.scene, 10, "the evaluation's frusta")
        with a._lock:
            frusta = [dict(a.scene[n]["props"]) for n in a.scene if n.startswith("/frusta/view_")]
        assert frusta and all(f["cast_shadow"] is False and f["receive_shadow"] is False for f in frusta)
        b.wait_for(lambda cl: any(md.startswith("### #2 Evaluation") for md in cl.markdown_texts()), 10, "B at #2")
        assert b.lights == {"enabled": True, "cast_shadow": False}  # the other tab's box changed only its own
    finally:
        a.close()
        b.close()
        app.close()
