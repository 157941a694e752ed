"""The 3D view's shadows and soft light: off when a tab opens (no shadow cascades and no environment map,
two cheap directional fill lights instead: each WebGL frame of the kitchen costs about half where the browser
draws WebGL on the CPU, and the page waits for every frame), on with the Objects tab's "Shadows and soft
light" box, for that tab only; the camera frusta never cast or receive shadows."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_viewer import KITCHEN, press_step, start_app, wait_ready  # noqa: E402
from viser_client import ViserTestClient  # noqa: E402

pytestmark = pytest.mark.skipif(not KITCHEN.exists(), reason="needs sample_scenes/kitchen.glb")


BOX = "Shadows and soft light"


def fill_lights(c: ViserTestClient) -> list[dict]:
    with c._lock:
        return [dict(n) for name, n in c.scene.items() if n["type"] == "DirectionalLightMessage"]


def cheap_light(c: ViserTestClient) -> bool:
    """No shadows, no environment map, and the fill lights shown in their place."""
    lights = fill_lights(c)
    return (
        c.lights == {"enabled": True, "cast_shadow": False}
        and c.environment_map is not None
        and c.environment_map["on"] is False
        and len(lights) >= 1
        and all(n["visible"] is not False and n["props"]["cast_shadow"] is False for n in lights)
    )


def soft_light(c: ViserTestClient) -> bool:
    """Shadows, viser's environment map back, the fill lights hidden."""
    return (
        c.lights == {"enabled": True, "cast_shadow": True}
        and c.environment_map is not None
        and c.environment_map["on"] is True
        and all(n["visible"] is False for n in fill_lights(c))
    )


def test_shadows_are_off_until_the_tab_turns_them_on(tmp_path):
    app = start_app(tmp_path / "session", size=64, views=2)
    a, b = ViserTestClient(app.url), ViserTestClient(app.url)
    try:
        wait_ready(a)
        wait_ready(b)
        for c in (a, b):
            c.wait_for(lambda cl: cl.lights is not None and cl.environment_map is not None, 10, "the lighting")
            assert cheap_light(c)
        a.set_value(BOX, True)
        a.wait_for(soft_light, 10, "shadows and the environment map on in the tab that asked")
        a.set_value(BOX, False)
        a.wait_for(cheap_light, 10, "shadows and the environment map off again, the fill lights back")
        for title in ("### #0 View choice", "### #1 Target selection", "### #2 Evaluation"):
            press_step(a, title)
        a.wait_for(lambda cl: "/frusta/view_2" in cl.scene, 10, "the evaluation's frusta")
        with a._lock:
            frusta = [dict(a.scene[n]["props"]) for n in a.scene if n.startswith("/frusta/view_")]
        assert frusta and all(f["cast_shadow"] is False and f["receive_shadow"] is False for f in frusta)
        b.wait_for(lambda cl: any(md.startswith("### #2 Evaluation") for md in cl.markdown_texts()), 10, "B at #2")
        assert cheap_light(b)  # the other tab's box changed only its own
    finally:
        a.close()
        b.close()
        app.close()
