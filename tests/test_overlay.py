"""Overlays: axis arrows drawn into the 3D scene, view numbers, selection labels (real renders)."""

from __future__ import annotations

import numpy as np
import pytest

from vlmpose_core.errors import VlmposeError
from vlmpose_core.geometry.frame import AXIS_COLORS_RGB
from vlmpose_core.scene.io import load_scene, sample_scene_path
from vlmpose_core.render.overlay import LABEL_PALETTE, axis_arrows, default_axis_length, draw_view_number, label_objects
from vlmpose_core.geometry.pose import axis_length
from vlmpose_core.render.framing import orbit_cameras
from vlmpose_core.render.renderer import Renderer

SIZE = 320


@pytest.fixture(scope="module")
def kitchen():
    return load_scene(sample_scene_path("kitchen"))


@pytest.fixture(scope="module")
def renderer(kitchen):
    r = Renderer(kitchen)
    yield r
    r.close()


def _colour_mask(rgb: np.ndarray, colour, tol: int = 60) -> np.ndarray:
    return np.abs(rgb.astype(int) - np.asarray(colour)).max(axis=2) < tol


def test_arrows_start_at_the_aabb_faces_and_have_length_L(kitchen):
    L = default_axis_length(kitchen, "mug")
    box = kitchen["mug"].world_aabb()
    assert L == pytest.approx(axis_length(box[1] - box[0]))
    moved = kitchen.pose_of("mug").copy()
    moved[:3, 3] += [0.1, 0.0, -0.05]
    arrows = axis_arrows(kitchen, "mug", {"mug": moved}, L)
    cur = kitchen["mug"].world_aabb(moved)
    centre = (cur[0] + cur[1]) / 2
    for i, name in enumerate("xyz"):
        start = centre.copy()
        start[i] = cur[1][i]
        assert np.allclose(arrows.starts[name], start)
        assert np.allclose(arrows.tips[name] - arrows.starts[name], np.eye(3)[i] * L)
    # the geometry reaches the tips and never goes behind the faces it starts from
    assert arrows.vertices[:, 0].max() == pytest.approx(cur[1][0] + L, abs=1e-6)
    assert set(map(tuple, np.unique(arrows.colors, axis=0))) == set(AXIS_COLORS_RGB.values())
    with pytest.raises(VlmposeError, match="axis length"):
        axis_arrows(kitchen, "mug", None, 0.0)


def test_x_arrow_is_red_and_right_of_the_target_in_the_front_view(kitchen, renderer):
    cam = orbit_cameras(kitchen, ["mug"], n_views=4, size=SIZE)[0]  # view 1 looks from the front
    arrows = axis_arrows(kitchen, "mug", None, default_axis_length(kitchen, "mug"), letters=False)
    (plain,) = renderer.render([cam], number_views=False)
    (with_axes,) = renderer.render([cam], axes=arrows, number_views=False)
    red = _colour_mask(with_axes.rgb, AXIS_COLORS_RGB["x"]) & ~_colour_mask(plain.rgb, AXIS_COLORS_RGB["x"])
    green = _colour_mask(with_axes.rgb, AXIS_COLORS_RGB["y"]) & ~_colour_mask(plain.rgb, AXIS_COLORS_RGB["y"])
    assert red.sum() > 30 and green.sum() > 30
    box = kitchen["mug"].world_aabb()
    ((cu, cv),) = cam.project(((box[0] + box[1]) / 2)[None])[0]
    rows, cols = np.nonzero(red)
    assert cols.min() > cu  # every red pixel lies right of the mug's centre
    g_rows, _ = np.nonzero(green)
    assert g_rows.max() < cv  # the +y arrow points up in the image
    # arrows are overlays: they never enter the id mask or the depth map
    assert np.array_equal(plain.ids, with_axes.ids) and np.array_equal(plain.depth, with_axes.depth)


def test_arrows_are_occluded_by_objects_in_front(kitchen, renderer):
    # seen from behind (view 3 of 4), the mug's +z arrow points away and the mug hides part of it
    cams = orbit_cameras(kitchen, ["mug"], n_views=4, size=SIZE)
    arrows = axis_arrows(kitchen, "mug", None, default_axis_length(kitchen, "mug"), letters=False)
    front, back = renderer.render([cams[0], cams[2]], axes=arrows, number_views=False)
    blue = AXIS_COLORS_RGB["z"]
    visible_front = _colour_mask(front.rgb, blue, 50).sum()
    visible_back = _colour_mask(back.rgb, blue, 50).sum()
    assert visible_back < 0.5 * visible_front


def test_view_numbers_are_drawn_in_the_top_left_corner(kitchen, renderer):
    cams = orbit_cameras(kitchen, None, n_views=3, size=SIZE)
    numbered = renderer.render(cams)
    bare = renderer.render(cams, number_views=False)
    corner = slice(0, SIZE // 8)
    for a, b in zip(numbered, bare):
        assert (a.rgb[corner, corner] != b.rgb[corner, corner]).any(axis=2).mean() > 0.2
        assert np.array_equal(a.rgb[SIZE // 4 :], b.rgb[SIZE // 4 :])  # nothing else changes
    # different numbers draw differently
    assert not np.array_equal(numbered[0].rgb[corner, corner], numbered[1].rgb[corner, corner])


@pytest.mark.parametrize("size", [512, 1024])
def test_view_number_scales_with_the_image(size):
    blank = np.full((size, size, 3), 128, np.uint8)
    out = draw_view_number(blank, 7)
    changed = (out != blank).any(axis=2)
    rows, cols = np.nonzero(changed)
    assert rows.max() < size * 0.15 and cols.max() < size * 0.15  # stays in the corner
    assert rows.max() - rows.min() > size * 0.05  # tall enough to read (>= ~25 px at 512)
    assert (out[changed] < 40).all(axis=1).sum() > size * 0.5  # dark digit strokes present


def test_label_objects_numbers_visible_objects(kitchen, renderer):
    (view,) = renderer.render(orbit_cameras(kitchen, None, n_views=1, size=SIZE), number_views=False)
    rgb, labels = label_objects(view, kitchen)
    assert list(labels) == list(range(1, len(labels) + 1))
    assert "table" not in labels.values()  # scenery is not a candidate
    assert {"mug", "teapot", "plate", "bowl"} <= set(labels.values())
    # an object hidden from this view gets no label
    (hidden_view,) = renderer.render([view.camera], hidden=["mug"], number_views=False)
    _, labels2 = label_objects(hidden_view, kitchen)
    assert "mug" not in labels2.values()
    with pytest.raises(VlmposeError, match="no object named"):
        label_objects(view, kitchen, ["dragon"])


def _hue_sat(rgb_pixels: np.ndarray) -> tuple[float, float]:
    """Median hue (degrees) and saturation (0-1) of (N, 3) uint8 pixels."""
    import cv2

    hsv = cv2.cvtColor(rgb_pixels.reshape(-1, 1, 3).astype(np.uint8), cv2.COLOR_RGB2HSV_FULL).reshape(-1, 3)
    return float(np.median(hsv[:, 0])) * 360 / 256, float(np.median(hsv[:, 1])) / 255


def test_selection_image_keeps_object_colours_and_outlines_them(kitchen, renderer):
    """An instruction names colours ("the blue mug"): inside each labelled object the hue and the
    saturation stay those of the render; the object is marked by an outline in its label colour."""
    import cv2

    (view,) = renderer.render(orbit_cameras(kitchen, None, n_views=1, size=SIZE), number_views=False)
    rgb, labels = label_objects(view, kitchen)
    old_tint, _ = label_objects(view, kitchen, alpha=0.4)  # the earlier look: a 40 % tint
    shifted = []
    for number, name in labels.items():
        mask = view.ids == kitchen.index(name)
        inner = cv2.erode(mask.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
        inner &= (old_tint != rgb).any(axis=2)  # the object's own pixels: not under its label box or outline
        if inner.sum() < 20:
            continue
        (h0, s0), (h1, s1) = _hue_sat(view.rgb[inner]), _hue_sat(rgb[inner])
        if s0 > 0.25:  # a coloured object: the same colour word still fits
            assert min(abs(h0 - h1), 360 - abs(h0 - h1)) < 15, (name, h0, h1)
            assert s1 > 0.7 * s0, (name, s0, s1)
            h2, _ = _hue_sat(old_tint[inner])
            shifted.append(min(abs(h0 - h2), 360 - abs(h0 - h2)) >= 15)
        edge = mask & ~cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        colour = LABEL_PALETTE[(number - 1) % len(LABEL_PALETTE)]
        assert _colour_mask(rgb[None, edge], colour, tol=70).mean() > 0.5, name  # outlined in its label colour
    assert any(shifted)  # the check can fail: the old 40 % tint moved some object's hue


def test_proposer_close_up_shows_every_arrow_and_letter_of_an_upright_bottle(kitchen):
    """The evaluator's views frame the objects' boxes; the proposer's image of the same view is pulled
    back until the bottle's arrows, their heads and their letters are inside it too."""
    from scripted_agent import NO, YES, action, scripted_engine
    from vlmpose_core.render.overlay import arrow_extent_points, letter_margin_px

    answers = {"evaluator": [{**NO, "Image number": n} for n in (1, 2)] + [YES], "proposer": [action((0.2, 0, 0))]}
    engine, agent = scripted_engine(
        load_scene(sample_scene_path("kitchen")), answers, target="bottle", related=(), views=4, size=256
    )
    engine.run()
    ev, prop = agent.of_role("evaluator")[0], agent.of_role("proposer")[0]
    arrows = axis_arrows(prop.state.scene, "bottle", prop.state.poses, prop.state.axis_length)
    points = arrow_extent_points(arrows)
    margin = letter_margin_px(256)

    def inside(cam) -> bool:
        uv, z = cam.project(points)
        return bool((z > 0).all() and (uv >= margin).all() and (uv <= 255 - margin).all())

    assert inside(prop.state.cameras[0])
    assert not inside(ev.state.cameras[0])  # the evaluator's view 1 cut them off: the check can fail
    forward = lambda cam: cam.cam_to_world[:3, 2]  # noqa: E731
    np.testing.assert_allclose(forward(prop.state.cameras[0]), forward(ev.state.cameras[0]), atol=1e-9)


@pytest.mark.parametrize("thickness", [0.09, 0.2])
def test_arrow_extent_holds_every_arrow_whatever_its_thickness(kitchen, thickness):
    """What the proposer's close-up is framed on covers the drawn arrows, heads included."""
    from vlmpose_core.render.overlay import arrow_extent_points

    arrows = axis_arrows(kitchen, "bottle", None, default_axis_length(kitchen, "bottle"), thickness=thickness)
    points, drawn = arrow_extent_points(arrows), arrows.vertices.astype(np.float64)
    assert (points.min(axis=0) <= drawn.min(axis=0) + 1e-6).all()
    assert (points.max(axis=0) >= drawn.max(axis=0) - 1e-6).all()
