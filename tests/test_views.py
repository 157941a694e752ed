"""What the default preset shows the model: views that name their side (y-up and z-up scenes), one unit
in both roles, wording that matches the loop, and a proposer close-up whose arrows can be read."""

from __future__ import annotations

import numpy as np
import pytest

from scripted_agent import NO, ROLES, ScriptedAgent, action
from vlmpose_core.agents.registry import Engine
from vlmpose_core.engine.records import LoopConfig
from vlmpose_core.geometry.frame import AXIS_COLORS_RGB
from vlmpose_core.render.overlay import axis_arrows, end_on, view_caption
from vlmpose_core.render.renderer import Renderer


def _suite_task(index: int):
    from vlmpose_core.bench.suite import generate_suite

    return generate_suite(index + 1, seed=0)[index]  # z-up: +z up, +x front


def _episode(
    scene, target, related, *, views=4, size=128, preset="default", pick=(2,), instruction="move it", top=False
):
    answers = {"evaluator": [{**NO, "Image number": n} for n in pick], "proposer": [action((0, 0, 0))]}
    agent = ScriptedAgent(answers)
    engine = Engine.create(
        scene,
        instruction,
        agents={r: agent for r in ROLES},
        target=target,
        related=related,
        config=LoopConfig(views=views, size=size, max_iterations=len(pick), preset=preset, top_view=top),
    )
    engine.run()
    return engine, agent


@pytest.mark.parametrize("where", ["kitchen", "z-up suite task"])
def test_each_evaluator_view_is_captioned_with_its_side_and_the_prompt_lists_the_same_words(kitchen_scene, where):
    if where == "kitchen":
        scene, target, related = kitchen_scene, "mug", ["plate"]
    else:
        task = _suite_task(0)
        scene, target, related = task.scene, task.target, task.related
    engine, agent = _episode(scene, target, related, views=4)
    ev = agent.of_role("evaluator")[0]
    sides = ["front", "right", "back", "left"]  # the orbit starts at the scene's front and goes round to the right
    assert '"1 · front", "2 · right", "3 · back", "4 · left"' in ev.system
    captioned = Renderer(scene).render(
        list(ev.state.cameras), poses=ev.state.poses, captions=[view_caption(n, s) for n, s in enumerate(sides, 1)]
    )
    numbered = Renderer(scene).render(list(ev.state.cameras), poses=ev.state.poses)
    for image, want, paper in zip(ev.images, captioned, numbered):
        assert np.array_equal(image.pixels, want.rgb)  # exactly that caption in the image
        assert not np.array_equal(image.pixels, paper.rgb)
    prop = agent.of_role("proposer")[0]
    assert "view 2 · right" in prop.system and "(its view 2 · right)" in prop.user  # the supporting view keeps it


def test_both_roles_define_the_unit_by_one_fragment_in_plain_words(kitchen_scene):
    engine, agent = _episode(kitchen_scene, "teacup", ["teapot"], views=2, pick=(1,))
    ev, prop = agent.of_role("evaluator")[0], agent.of_role("proposer")[0]
    unit = engine.prompts.fill("unit", {"unit_size": "half the teacup's height", "target": "teacup"}, "default")
    # the teacup's shortest side is its height, and its longest is less than twice that: L is half the height
    assert "One unit of distance is half the teacup's height." in unit
    assert unit.strip() in ev.system and unit.strip() in prop.system
    assert "cube-like" not in ev.system and "Treat each arrow" not in prop.system  # the two old definitions are gone
    _, paper = _episode(kitchen_scene, "teacup", ["teapot"], views=2, pick=(1,), preset="paper")
    assert "cube-like" in paper.of_role("evaluator")[0].system and "One unit" not in paper.of_role("proposer")[0].system


def test_the_evaluator_knows_its_view_goes_to_the_proposer_who_may_move_far(kitchen_scene):
    engine, agent = _episode(kitchen_scene, "mug", ["plate"], views=2, pick=(1,))
    ev, prop = agent.of_role("evaluator")[0], agent.of_role("proposer")[0]
    assert "that\nview and your reasoning are all the proposer gets" in ev.system
    assert "as far as the instruction needs" in prop.system and "small" not in prop.system
    _, paper = _episode(kitchen_scene, "mug", ["plate"], views=2, pick=(1,), preset="paper")
    assert "one small change" in paper.of_role("proposer")[0].system


def _arrow_fractions(request) -> list[float]:
    """Each arrow not end-on in the close-up: its length in the close-up over the image side."""
    st = request.state
    arrows = axis_arrows(st.scene, st.target, st.poses, st.axis_length)
    cam = st.cameras[1]
    out = []
    for name in "xyz":
        if end_on(arrows, cam, name):
            continue
        uv, z = cam.project(np.stack([arrows.starts[name], arrows.tips[name]]))
        assert (z > 0).all() and (uv >= 0).all() and (uv < cam.width).all()  # whole inside the image
        out.append(float(np.linalg.norm(uv[1] - uv[0])) / cam.width)
    return out


@pytest.mark.parametrize("where", ["kitchen teacup", "z-up marker"])
def test_the_proposer_close_up_makes_every_arrow_at_least_8_percent_of_the_side(kitchen_scene, where):
    if where == "kitchen teacup":  # small and far from its reference: the whole view is most of the table
        scene, target, related = kitchen_scene, "teacup", ["teapot"]
    else:
        task = _suite_task(3)
        scene, target, related = task.scene, task.target, task.related
    engine, agent = _episode(
        scene, target, related, views=6, size=256, pick=(1, 2, 3, 4, 5, 6)
    )  # some 36° off the view
    for req in agent.of_role("proposer"):
        assert len(req.images) == 2 and len(req.state.cameras) == 2  # the close-up has its own camera
        assert min(_arrow_fractions(req)) >= 0.08
    recorded = engine.steps[-2]
    assert recorded.kind == "propose" and len(recorded.cameras) == 2  # recorded with the session
    _, paper = _episode(scene, target, related, views=4, pick=(1,), preset="paper")
    [only] = paper.of_role("proposer")[0].images  # the paper preset: the supporting view alone


def test_an_arrow_pointing_at_the_camera_gets_the_out_of_the_page_mark(kitchen_scene):
    from vlmpose_core.geometry.camera import Camera

    scene = kitchen_scene
    box = scene["mug"].world_aabb()
    centre = (box[0] + box[1]) / 2
    top = Camera.look_at(
        centre + np.array([0.0, 0.6, 0.001]),
        centre,
        np.array([0.0, 0.0, -1.0]),
        width=256,
        height=256,
        fx=400,
        fy=400,
        cx=128,
        cy=128,
    )
    length = 0.04
    images = {}
    for readable in (False, True):
        arrows = axis_arrows(scene, "mug", None, length, readable=readable)
        assert end_on(arrows, top, "y") == 1 and end_on(arrows, top, "x") == 0
        images[readable] = Renderer(scene).render([top], axes=arrows, number_views=False)[0].rgb
    uv, _ = top.project(axis_arrows(scene, "mug", None, length).tips["y"][None])
    u, v = np.round(uv[0]).astype(int)
    ring = [images[True][v + dv, u + du] for du, dv in ((0, 4), (4, 0), (0, -4), (-4, 0))]
    assert all((p > 235).all() for p in ring)  # ⊙: a white disc around the dot
    assert tuple(images[True][v, u]) == AXIS_COLORS_RGB["y"]  # its centre dot in the arrow's colour
    assert not all((images[False][v + dv, u + du] > 235).all() for du, dv in ((0, 4), (4, 0), (0, -4), (-4, 0)))


def test_an_arrow_behind_the_target_is_drawn_dashed_over_it(sample_scene_paths):
    from vlmpose_core.scene.io import load_scene

    scene = load_scene(sample_scene_paths["tabletop_position"])
    engine, agent = _episode(scene, "box", [], views=3, size=256, pick=(2,))  # from the back-right: +z (front) hidden
    req = agent.of_role("proposer")[0]
    st = req.state
    arrows = axis_arrows(st.scene, st.target, st.poses, st.axis_length)
    cam = st.cameras[0]
    uv, _ = cam.project(np.stack([arrows.starts["z"], arrows.tips["z"]]))
    along = [np.round(uv[0] + t * (uv[1] - uv[0])).astype(int) for t in np.linspace(0.1, 0.6, 12)]
    blue = np.asarray(AXIS_COLORS_RGB["z"])

    def blue_share(image):
        return np.mean(
            [
                np.abs(image[v - 1 : v + 2, u - 1 : u + 2].reshape(-1, 3).astype(int) - blue).sum(axis=1).min() < 60
                for u, v in along
            ]
        )

    assert blue_share(req.images[0].pixels) >= 0.4
    _, paper = _episode(scene, "box", [], views=3, size=256, pick=(2,), preset="paper")
    assert blue_share(paper.of_role("proposer")[0].images[0].pixels) == 0.0


def test_selection_labels_sit_beside_small_objects_with_a_leader_line(kitchen_scene):
    from vlmpose_core.render.framing import orbit_cameras
    from vlmpose_core.render.overlay import label_objects, label_placements

    cam = orbit_cameras(kitchen_scene, kitchen_scene.movable_names, n_views=1, size=384)[0]
    view = Renderer(kitchen_scene).render([cam], number_views=False)[0]

    def covered(beside: bool) -> dict[str, float]:
        out = {}
        for p in label_placements(view, kitchen_scene, kitchen_scene.movable_names, beside=beside):
            mask = view.ids == kitchen_scene.index(p.name)
            x0, y0, x1, y1 = p.box
            out[p.name] = float(mask[y0 : y1 + 1, x0 : x1 + 1].sum()) / mask.sum()
            if p.anchor is not None:  # the leader line ends on the object
                assert mask[p.anchor[1], p.anchor[0]]
        return out

    on, beside = covered(False), covered(True)
    assert set(on) == set(beside) and max(on.values()) > 0.5  # on top, a label hides most of a small object
    assert max(beside.values()) <= 0.2
    rgb_on, labels_on = label_objects(view, kitchen_scene, kitchen_scene.movable_names)
    rgb_beside, labels_beside = label_objects(view, kitchen_scene, kitchen_scene.movable_names, beside=True)
    assert labels_on == labels_beside and not np.array_equal(rgb_on, rgb_beside)


def test_top_view_is_one_more_image_looking_down_with_the_front_at_the_bottom(kitchen_scene):
    engine, agent = _episode(kitchen_scene, "mug", ["plate"], views=2, pick=(1,), top=True)
    ev, prop = agent.of_role("evaluator")[0], agent.of_role("proposer")[0]
    assert len(ev.images) == 3 and '"1 · front", "2 · back", "3 · top"' in ev.system
    assert 'Image 3, labelled "3 · top", looks straight down' in ev.system
    assert "front is at the bottom of that image" in ev.system
    top = ev.state.cameras[2]
    centre = kitchen_scene["mug"].world_aabb().mean(axis=0)
    (c, f, r), _ = top.project(
        np.stack([centre, centre + 0.1 * engine.frame.front_vec, centre + 0.1 * engine.frame.right_vec])
    )
    assert f[1] > c[1] + 5 and abs(f[0] - c[0]) < 1  # the scene's front is down the image
    assert r[0] > c[0] + 5 and abs(r[1] - c[1]) < 1  # its right is on the right
    assert len(prop.images) == 3 and 'Image 3, labelled "3 · top"' in prop.system  # the proposer gets it too
    assert np.array_equal(prop.state.cameras[2].cam_to_world, top.cam_to_world)  # the same camera, with arrows
    _, plain = _episode(kitchen_scene, "mug", ["plate"], views=2, pick=(1,))
    assert len(plain.of_role("evaluator")[0].images) == 2 and "· top" not in plain.of_role("evaluator")[0].system
