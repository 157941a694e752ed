"""The heuristic agent plays every loop role from geometry and converges in a few bounded steps.

Unit tests drive the agent directly on small scenes built here (y-up and z-up frames)
and apply its proposals with the real Eq. 5 (``pose.action_delta``); the end-to-end tests
run the real ``vlmpose run`` command on the sample scenes. Whether the final pose meets
the instruction is checked by the geometry helpers in this file, not by the agent.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from vlmpose_core.agents.registry import make_agent
from vlmpose_core.engine.agent import AgentRequest, WorldState
from vlmpose_core.engine.answers import AnswerLimits, parse_answer
from vlmpose_core.errors import StepError
from vlmpose_core.geometry.frame import WorldFrame
from vlmpose_core.geometry.pose import action_delta, axis_length, rotation_about_axis
from vlmpose_core.scene.model import Scene, SceneObject
from command_lines import SMALL_VIEWS, run_argv

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "sample_scenes"
FRAMES = {"y-up": WorldFrame.y_up(), "z-up": WorldFrame.z_up()}
TABLE_TOP = 0.7
SIZE = 256  # selection labels need >= 30 visible pixels per object (overlay.label_objects); at 128 px the small ones get none


# ---- scenes built from boxes and cylinders, in the frame's own (right, front, up) words ----


def _rfu(frame: WorldFrame) -> np.ndarray:
    return np.stack([frame.right_vec, frame.front_vec, frame.up_vec])


def _mesh(parts, frame) -> trimesh.Trimesh:
    """Concatenate meshes given in (right, front, up) coordinates and map them to the world axes."""
    mesh = trimesh.util.concatenate(parts)
    return trimesh.Trimesh(vertices=np.asarray(mesh.vertices) @ _rfu(frame), faces=mesh.faces, process=False)


def _box(extents, center):
    return trimesh.creation.box(extents=extents, transform=trimesh.transformations.translation_matrix(center))


def _cyl(radius, height, z0=0.0):
    return trimesh.creation.cylinder(
        radius=radius, height=height, transform=trimesh.transformations.translation_matrix([0, 0, z0 + height / 2])
    )


def _object(name, parts, frame, at, *, axes=None, scenery=False, turn=None) -> SceneObject:
    """Object whose AABB bottom rests on the table top at (right, front) = ``at``; ``turn`` = (word, deg)."""
    A = _rfu(frame)
    mesh = _mesh(parts, frame)
    pose = np.eye(4)
    if turn is not None:
        axis = "xyz"[int(np.argmax(np.abs(frame.direction(turn[0]))))]
        pose[:3, :3] = rotation_about_axis(axis, turn[1])
    v = np.asarray(mesh.vertices) @ pose[:3, :3].T @ A.T  # rfu
    lift = (TABLE_TOP if not scenery else 0.0) - v[:, 2].min()
    centre = (v.min(axis=0) + v.max(axis=0)) / 2
    pose[:3, 3] = A.T @ np.array([at[0] - centre[0], at[1] - centre[1], lift])
    world_axes = {k: np.asarray(val, float) @ A for k, val in (axes or {}).items()}
    return SceneObject(name=name, kind="mesh", pose=pose, mesh=mesh, semantic_axes=world_axes, scenery=scenery)


def build_scene(frame: WorldFrame, *, mug_turn=None, bottle_turn=None) -> Scene:
    table = _object(
        "table",
        [
            _box((1.2, 0.8, 0.04), (0, 0, TABLE_TOP - 0.02)),
            _box((0.05, 0.05, TABLE_TOP - 0.04), (0.5, 0.3, (TABLE_TOP - 0.04) / 2)),
        ],
        frame,
        (0.0, 0.0),
        scenery=True,
        axes={"up": (0, 0, 1)},
    )
    mug = _object(
        "mug",
        [_cyl(0.04, 0.1), _box((0.03, 0.012, 0.05), (0.05, 0, 0.05))],
        frame,
        (-0.3, 0.2),
        axes={"up": (0, 0, 1), "handle": (1, 0, 0)},
        turn=mug_turn,
    )
    plate = _object("plate", [_cyl(0.1, 0.02)], frame, (0.15, 0.05), axes={"up": (0, 0, 1)})
    bowl = _object(
        "bowl",
        [
            _box((0.16, 0.16, 0.01), (0, 0, 0.005)),
            _box((0.01, 0.16, 0.06), (0.075, 0, 0.03)),
            _box((0.01, 0.16, 0.06), (-0.075, 0, 0.03)),
            _box((0.16, 0.01, 0.06), (0, 0.075, 0.03)),
            _box((0.16, 0.01, 0.06), (0, -0.075, 0.03)),
        ],
        frame,
        (0.35, -0.2),
        axes={"up": (0, 0, 1)},
    )
    block = _object(
        "block",
        [_box((0.12, 0.08, 0.08), (0, 0, 0.04))],
        frame,
        (-0.15, -0.25),
        axes={"up": (0, 0, 1), "front": (0, 1, 0)},
    )
    bottle = _object(
        "bottle", [_cyl(0.03, 0.2)], frame, (0.4, 0.25), axes={"up": (0, 0, 1), "cap": (0, 0, 1)}, turn=bottle_turn
    )
    cube = _object("cube", [_box((0.04, 0.04, 0.04), (0, 0, 0.02))], frame, (-0.45, -0.1), axes={"up": (0, 0, 1)})
    return Scene(objects=[table, mug, plate, bowl, block, bottle, cube], frame=frame)


def as_points(scene: Scene) -> Scene:
    """The same scene with every object as a coloured point cloud (what the RGB-D setting produces)."""
    objects = []
    for o in scene.objects:
        pts, _ = trimesh.sample.sample_surface(o.mesh, 3000, seed=0)
        pts = np.vstack([pts, o.mesh.vertices])  # keep the extremes so the boxes match the meshes
        objects.append(
            SceneObject(
                name=o.name,
                kind="points",
                pose=o.pose,
                points=pts.astype(np.float32),
                point_colors=np.full((len(pts), 3), 128, np.uint8),
                semantic_axes=o.semantic_axes,
                scenery=o.scenery,
            )
        )
    return Scene(objects=objects, frame=scene.frame)


# ---- driving the agent directly ----


def _request(scene, kind, text, poses, *, target=None, L=None, labels=None, cameras=(), n_images=None):
    state = WorldState(
        scene=scene,
        frame=scene.frame,
        instruction=text,
        poses=dict(poses),
        target=target,
        axis_length=L,
        labels=labels or {},
        cameras=tuple(cameras),
    )
    return AgentRequest(
        kind=kind,
        system="",
        user="",
        images=(),
        memory=(),
        limits=AnswerLimits(n_images=n_images, n_labels=len(labels) if labels else None),
        state=state,
    )


def drive(scene, text, *, max_iterations=5, euler=False):
    """Selection, then evaluate/propose/apply (Eq. 5) until faithful. Returns (faithful, actions, poses, replies)."""
    agent = make_agent("heuristic")
    poses = scene.initial_poses()
    labels = {i + 1: n for i, n in enumerate(reversed(scene.movable_names))}
    sel = agent.answer(_request(scene, "target_selection", text, poses, labels=labels)).answer
    target = labels[sel.target_label]
    L = axis_length(np.ptp(scene[target].world_aabb(poses[target]), axis=0))
    replies = []
    for actions in range(max_iterations + 1):
        ev = agent.answer(_request(scene, "evaluator", text, poses, target=target, L=L))
        replies.append(ev)
        if ev.answer.faithful or actions == max_iterations:
            return ev.answer.faithful, actions, poses, replies
        kind = "proposer_euler" if euler else "proposer"
        pr = agent.answer(_request(scene, kind, text, poses, target=target, L=L))
        replies.append(pr)
        a = pr.answer
        b = scene[target].world_aabb(poses[target]).mean(axis=0)
        delta = (
            action_delta(a.translation, L, b, euler_deg=a.rotation)
            if euler
            else action_delta(a.translation, L, b, axis=a.dominant_rotation_axis, angle_deg=a.angle)
        )
        poses[target] = delta @ poses[target]


# ---- independent geometric checks (what a person would accept) ----


class Judge:
    def __init__(self, scene, poses):
        self.scene, self.poses, self.frame = scene, poses, scene.frame
        self.A = _rfu(scene.frame)

    def box(self, name):
        a = self.scene[name].world_aabb(self.scene.pose_of(name, self.poses))
        p, q = self.A @ a[0], self.A @ a[1]
        return np.minimum(p, q), np.maximum(p, q)  # (right, front, up) lo, hi

    def centre(self, name):
        lo, hi = self.box(name)
        return (lo + hi) / 2

    def side(self, t, r, word):
        i, s = {"left": (0, -1), "right": (0, 1), "front": (1, 1), "back": (1, -1)}[word]
        (tl, th), (rl, rh) = self.box(t), self.box(r)
        beyond = tl[i] >= rh[i] - 0.005 if s > 0 else th[i] <= rl[i] + 0.005
        j = 1 - i
        aligned = abs(self.centre(t)[j] - self.centre(r)[j]) <= (th[j] - tl[j] + rh[j] - rl[j]) / 2
        return beyond and aligned

    def over(self, t, r, frac=1.0):
        c, (rl, rh) = self.centre(t), self.box(r)
        half, mid = (rh - rl) / 2, (rh + rl) / 2
        return bool(np.all(np.abs(c[:2] - mid[:2]) <= frac * half[:2]))

    def on_top(self, t, r):
        return self.over(t, r, 0.9) and abs(self.box(t)[0][2] - self.box(r)[1][2]) <= 0.006

    def inside(self, t, r):
        (tl, _), (rl, rh) = self.box(t), self.box(r)
        return self.over(t, r, 0.8) and rl[2] - 0.003 <= tl[2] < rh[2]

    def between(self, t, a, b):
        p, pa, pb = self.centre(t)[:2], self.centre(a)[:2], self.centre(b)[:2]
        d = pb - pa
        s = (p - pa) @ d / (d @ d)
        return 0.2 <= s <= 0.8 and np.linalg.norm(p - pa - s * d) <= 0.3 * np.linalg.norm(d)

    def near(self, t, point_rf, tol):
        return np.linalg.norm(self.centre(t)[:2] - point_rf) <= tol

    def rests(self, t):
        return abs(self.box(t)[0][2] - self.box("table")[1][2]) <= 0.006

    def clear_of_others(self, t, allowed=()):
        lo, hi = self.box(t)
        for o in self.scene.movable_names:
            if o in (t, *allowed):
                continue
            ol, oh = self.box(o)
            if np.all(np.minimum(hi, oh) - np.maximum(lo, ol) > 0.005):
                return False
        return True

    def axis_angle(self, t, part, direction):
        v = self.scene[t].world_axis(part, self.scene.pose_of(t, self.poses))
        d = direction if isinstance(direction, np.ndarray) else self.frame.direction(direction)
        return float(np.degrees(np.arccos(np.clip(v @ d, -1, 1))))


RELATIONS = [
    ("Place the mug to the left of the block", lambda j: j.side("mug", "block", "left") and j.rests("mug")),
    ("Place the cube to the right of the plate", lambda j: j.side("cube", "plate", "right") and j.rests("cube")),
    ("Put the mug in front of the bowl", lambda j: j.side("mug", "bowl", "front") and j.rests("mug")),
    ("Move the cube behind the mug", lambda j: j.side("cube", "mug", "back") and j.rests("cube")),
    ("Put the mug on top of the block", lambda j: j.on_top("mug", "block")),
    ("Put the cube on the plate", lambda j: j.on_top("cube", "plate")),
    ("Place the cube inside the bowl", lambda j: j.inside("cube", "bowl")),
    ("Place the cube between the mug and the plate", lambda j: j.between("cube", "mug", "plate") and j.rests("cube")),
    ("Place the block in the center of the table", lambda j: j.near("block", j.centre("table")[:2], 0.08)),
]


@pytest.mark.parametrize("frame", FRAMES)
@pytest.mark.parametrize("text, ok", RELATIONS, ids=[r[0] for r in RELATIONS])
def test_each_relation_converges(frame, text, ok):
    scene = build_scene(FRAMES[frame])
    faithful, actions, poses, replies = drive(scene, text)
    judge = Judge(scene, poses)
    target = replies[-1].answer.reasoning.split("'")[1].split(":")[0]
    assert faithful and 1 <= actions <= 4, replies[-1].answer.reasoning
    assert ok(judge), replies[-1].answer.reasoning
    assert judge.clear_of_others(target, allowed=("bowl",) if "inside" in text else ())
    assert not replies[0].answer.faithful  # it did have to move


@pytest.mark.parametrize("text, ok", [RELATIONS[0], RELATIONS[6], RELATIONS[4]], ids=["left", "inside", "on top"])
def test_point_cloud_objects_work_too(text, ok):
    scene = as_points(build_scene(WorldFrame.z_up()))
    faithful, actions, poses, replies = drive(scene, text)
    assert faithful and actions <= 4, replies[-1].answer.reasoning
    assert ok(Judge(scene, poses))


ORIENTATIONS = [
    ("Stand the bottle upright", {"bottle_turn": ("right", 90)}, lambda j: j.axis_angle("bottle", "cap", "up") <= 20),
    ("Turn the bottle upside down", {}, lambda j: j.axis_angle("bottle", "cap", "down") <= 20),
    ("Lay the bottle on its side", {}, lambda j: abs(j.axis_angle("bottle", "cap", "up") - 90) <= 20),
    ("Rotate the mug so that its handle faces left", {}, lambda j: j.axis_angle("mug", "handle", "left") <= 20),
    (
        "Rotate the mug so that its handle points to the front",
        {},
        lambda j: j.axis_angle("mug", "handle", "front") <= 20 and j.axis_angle("mug", "up", "up") <= 20,
    ),
    (
        "the handle of the mug facing back, and the mug upright",
        {"mug_turn": ("front", 90)},
        lambda j: j.axis_angle("mug", "handle", "back") <= 20 and j.axis_angle("mug", "up", "up") <= 20,
    ),
    (
        "Put the bottle on the table, lying flat with the cap pointing right",
        {},
        lambda j: j.axis_angle("bottle", "cap", "right") <= 20,
    ),
    (
        "Turn the mug so its handle points toward the cube",
        {},
        lambda j: j.axis_angle("mug", "handle", _toward(j, "mug", "cube")) <= 20,
    ),
]


def _toward(judge, t, r):
    d = judge.centre(r) - judge.centre(t)
    d[2] = 0
    return judge.A.T @ (d / np.linalg.norm(d))


@pytest.mark.parametrize("frame", FRAMES)
@pytest.mark.parametrize("text, setup, ok", ORIENTATIONS, ids=[o[0] for o in ORIENTATIONS])
def test_each_orientation_converges(frame, text, setup, ok):
    scene = build_scene(FRAMES[frame], **setup)
    faithful, actions, poses, replies = drive(scene, text)
    judge = Judge(scene, poses)
    assert faithful and 1 <= actions <= 4, replies[-1].answer.reasoning
    assert ok(judge), replies[-1].answer.reasoning
    target = "mug" if "mug" in text else "bottle"
    assert judge.rests(target) and judge.clear_of_others(target)


def test_steps_are_bounded_and_never_oscillate():
    """A long move with a half turn: capped steps, one axis each, distance to the goal shrinking every step."""
    scene = build_scene(WorldFrame.y_up())
    text = "Place the mug to the right of the bottle with its handle facing left"
    faithful, actions, poses, replies = drive(scene, text)
    assert faithful and 2 <= actions <= 4
    proposals = [r.answer for r in replies if hasattr(r.answer, "translation")]
    L = axis_length(np.ptp(scene["mug"].world_aabb(), axis=0))
    cap_units = max(8.0, 0.2 / L) * 1.5
    angles = [p.angle for p in proposals]
    for p in proposals:
        assert np.linalg.norm(np.delete(p.translation, 1)) <= cap_units + 1e-6  # y is up: horizontal part capped
        assert abs(p.angle) <= 90.0 + 1e-9
    assert all(a <= 0 for a in angles) or all(a >= 0 for a in angles)  # never turns back
    # replay the actions: the horizontal distance to the final spot shrinks monotonically
    final = scene["mug"].world_aabb(poses["mug"]).mean(axis=0)
    pose, dists = scene["mug"].pose.copy(), []
    for p in proposals:
        dists.append(np.linalg.norm(np.delete(scene["mug"].world_aabb(pose).mean(axis=0) - final, 1)))
        b = scene["mug"].world_aabb(pose).mean(axis=0)
        pose = action_delta(p.translation, L, b, axis=p.dominant_rotation_axis, angle_deg=p.angle) @ pose
    assert all(a > b - 1e-6 for a, b in zip(dists, dists[1:]))


def test_euler_ablation_answers_rotation_triples_and_converges():
    scene = build_scene(WorldFrame.z_up())
    faithful, actions, poses, replies = drive(scene, "Put the mug behind the block, upside down", euler=True)
    assert faithful and actions <= 4
    rotations = [r.answer.rotation for r in replies if hasattr(r.answer, "rotation")]
    assert rotations and all(sum(1 for x in rot if x) <= 1 for rot in rotations)
    judge = Judge(scene, poses)
    assert judge.side("mug", "block", "back") and judge.axis_angle("mug", "up", "down") <= 20


def test_replies_are_the_wire_format_and_say_they_are_not_a_vlm():
    # options meant for VLM backends (as the loop passes them to every role) are accepted and ignored
    assert make_agent("heuristic", api_base="http://127.0.0.1:9", timeout=3.0).name == "heuristic"
    scene = build_scene(WorldFrame.y_up())
    _, _, _, replies = drive(scene, "Put the cube on the plate")
    kinds = ["evaluator" if hasattr(r.answer, "faithfulness") else "proposer" for r in replies]
    for kind, reply in zip(kinds, replies):
        assert parse_answer(kind, reply.raw, AnswerLimits(n_images=10)) == reply.answer
        assert reply.model == "heuristic" and len(reply.attempts) == 1 and reply.attempts[0].raw == reply.raw
        assert "not a VLM" in reply.answer.reasoning
    assert "plate" in replies[0].answer.reasoning and "on top of" in replies[0].answer.reasoning


def test_target_selection_answers_with_the_drawn_labels():
    scene = build_scene(WorldFrame.y_up())
    agent = make_agent("heuristic")
    labels = {1: "plate", 2: "bowl", 3: "mug", 4: "cube", 5: "block"}
    text = "Place the cube between the mug and the plate"
    reply = agent.answer(_request(scene, "target_selection", text, scene.initial_poses(), labels=labels))
    a = reply.answer
    assert (a.target_label, a.target_object) == (4, "cube")
    assert a.related_labels == [3, 1] and a.related_objects == ["mug", "plate"]
    parse_answer("target_selection", reply.raw, AnswerLimits(n_labels=5))
    with pytest.raises(StepError, match="has no label"):
        agent.answer(_request(scene, "target_selection", text, scene.initial_poses(), labels={1: "plate", 2: "mug"}))


def test_evaluator_points_at_the_front_view():
    from vlmpose_core.render.framing import orbit_cameras

    scene = build_scene(WorldFrame.z_up())
    # view 1 starts 180 degrees round, so the front view is image 3 of 4
    cams = orbit_cameras(scene, n_views=4, size=64, elevation_deg=30, azimuth0_deg=180)
    ev = make_agent("heuristic").answer(
        _request(
            scene,
            "evaluator",
            "Place the cube to the left of the plate",
            scene.initial_poses(),
            target="cube",
            cameras=cams,
            n_images=4,
            L=0.02,
        )
    )
    assert ev.answer.image_number == 3 and not ev.answer.faithful


@pytest.mark.parametrize("frame", FRAMES)
def test_view_choice_picks_a_view_where_the_target_shows(frame):
    """A wall hides the cube from the front: the chosen view (rendered for real) shows the cube well."""
    from vlmpose_core.render.framing import orbit_cameras
    from vlmpose_core.render.renderer import Renderer

    base = build_scene(FRAMES[frame])
    c = Judge(base, {}).centre("cube")
    wall = _object(
        "wall", [_box((0.3, 0.02, 0.3), (0, 0, 0.15))], base.frame, (c[0], c[1] + 0.08), axes={"up": (0, 0, 1)}
    )
    scene = Scene(objects=[*base.objects, wall], frame=base.frame)
    cams = orbit_cameras(scene, scene.names, n_views=4, size=128, elevation_deg=20)
    views = Renderer(scene).render(cams, number_views=False)
    shown = [int((v.ids == scene.index("cube")).sum()) for v in views]
    assert shown[0] < 0.5 * max(shown)  # the front view (image 1) really is blocked
    reply = make_agent("heuristic").answer(
        _request(
            scene, "view_choice", "Place the cube behind the plate", scene.initial_poses(), cameras=cams, n_images=4
        )
    )
    assert reply.answer.image_number != 1 and shown[reply.answer.image_number - 1] >= 0.6 * max(shown)
    assert "not a VLM" in reply.answer.reasoning


def test_evaluator_rejects_interpenetration_floating_and_wrong_side():
    scene = build_scene(WorldFrame.y_up())
    agent = make_agent("heuristic")
    text = "Place the cube to the left of the block"
    poses = scene.initial_poses()
    A = _rfu(scene.frame)
    judge = Judge(scene, poses)
    (bl, bh) = judge.box("block")

    def at(r, f, up_gap=0.0):
        p = poses["cube"].copy()
        c = judge.centre("cube")
        p[:3, 3] += A.T @ np.array([r - c[0], f - c[1], up_gap])
        return {**poses, "cube": p}

    def verdict(ps):
        return agent.answer(_request(scene, "evaluator", text, ps, target="cube", L=0.02)).answer

    good = verdict(at(bl[0] - 0.05, (bl[1] + bh[1]) / 2))
    assert good.faithful, good.reasoning
    inside = verdict(at(bl[0] + 0.01, (bl[1] + bh[1]) / 2))
    assert not inside.faithful and "interpenetrates the block" in inside.reasoning
    floating = verdict(at(bl[0] - 0.05, (bl[1] + bh[1]) / 2, up_gap=0.05))
    assert not floating.faithful and "floating" in floating.reasoning
    wrong = verdict(at(bh[0] + 0.05, (bl[1] + bh[1]) / 2))
    assert not wrong.faithful and "left of the block: no" in wrong.reasoning


@pytest.mark.parametrize(
    "text, words",
    [
        ("Put the giraffe next to the zebra", "names none of the scene's objects"),
        ("Put the mug somewhere nice", "found no relation"),
    ],
)
def test_uninterpretable_instruction_is_a_step_error(text, words):
    scene = build_scene(WorldFrame.y_up())
    agent = make_agent("heuristic")
    with pytest.raises(StepError) as info:
        agent.answer(_request(scene, "target_selection", text, scene.initial_poses(), labels={1: "mug"}))
    assert str(info.value).startswith("heuristic agent cannot interpret the instruction") and words in str(info.value)
    for kind in ("evaluator", "proposer"):  # a given target (--target) does not make the goal readable
        with pytest.raises(
            StepError,
            match="^heuristic agent cannot interpret the instruction: (found no relation|"
            "it names 'zebra', which is not in the scene)",
        ):
            agent.answer(_request(scene, kind, text, scene.initial_poses(), target="mug", L=0.04))


# ---- end to end: the real `vlmpose run` on the sample scenes ----


def _sample(name):
    from vlmpose_core.scene.io import load_scene

    return load_scene(SAMPLES / f"{name}.glb")


E2E = [
    ("kitchen", "Place the mug to the right of the plate", lambda j: j.side("mug", "plate", "right")),
    ("kitchen", "Put the teacup to the right of the bowl", lambda j: j.side("teacup", "bowl", "right")),
    ("kitchen", "Move the marker in front of the teapot", lambda j: j.side("marker", "teapot", "front")),
    ("tabletop_position", "Move the ball behind the box", lambda j: j.side("ball", "box", "back")),
    ("tabletop_position", "Put the cube on top of the box", lambda j: j.on_top("cube", "box")),
    ("tabletop_position", "Place the cube inside the bowl", lambda j: j.inside("cube", "bowl")),
    ("tabletop_position", "Place the can between the mug and the bowl", lambda j: j.between("can", "mug", "bowl")),
    (
        "tabletop_position",
        "Put the ball in the center of the table",
        lambda j: j.near("ball", j.centre("table")[:2], 0.1),
    ),
    (
        "kitchen",
        "Pour tea from the teapot into the teacup",
        lambda j: (
            j.over_tip("teapot", "teacup") and j.axis_angle("teapot", "spout", _toward(j, "teapot", "teacup")) <= 45
        ),
    ),
    ("kitchen", "Turn the bottle upside down", lambda j: j.axis_angle("bottle", "cap", "down") <= 45),
    ("tabletop_rotation", "Stand the bottle upright", lambda j: j.axis_angle("bottle", "cap", "up") <= 45),
    ("tabletop_rotation", "Lay the bottle on its side", lambda j: abs(j.axis_angle("bottle", "cap", "up") - 90) <= 45),
    ("kitchen", "Stand the marker upright", lambda j: j.axis_angle("marker", "cap", "up") <= 45),
    (
        "tabletop_rotation",
        "Place the mug to the left of the teacup on the table. We also need to specify the "
        "rotation: the handle of the mug facing right.",
        lambda j: j.side("mug", "teacup", "left") and j.axis_angle("mug", "handle", "right") <= 45,
    ),
    (
        "tabletop_rotation",
        "Rotate the teapot so its spout points to the front",
        lambda j: j.axis_angle("teapot", "spout", "front") <= 45,
    ),
    ("kitchen", "Turn the teacup so its handle faces left", lambda j: j.axis_angle("teacup", "handle", "left") <= 45),
    (
        "tabletop_rotation",
        "Turn the marker with the cap pointing down",
        lambda j: j.axis_angle("marker", "cap", "down") <= 45,
    ),
]


def _over_tip(self, t, r):
    obj = self.scene[t]
    pose = self.scene.pose_of(t, self.poses)
    v = obj.world_vertices(pose)
    tip = self.A @ v[int(np.argmax(v @ obj.world_axis("spout", pose)))]
    lo, hi = self.box(r)
    return bool(np.all((lo[:2] <= tip[:2]) & (tip[:2] <= hi[:2])) and tip[2] >= hi[2] - 0.005)


Judge.over_tip = _over_tip


E2E_EULER = [
    (
        "tabletop_rotation",
        "Lay the marker flat behind the teapot",
        lambda j: j.side("marker", "teapot", "back") and abs(j.axis_angle("marker", "cap", "up") - 90) <= 45,
    )
]


@pytest.mark.parametrize(
    "scene_name, text, ok, flags",
    [(*e, ()) for e in E2E] + [(*e, ("--euler",)) for e in E2E_EULER],
    ids=[f"{s}: {t[:50]}" for s, t, _ in E2E + E2E_EULER],
)
def test_vlmpose_run_heuristic_ends_faithful_on_sample_scenes(tmp_path, capsys, scene_name, text, ok, flags):
    """The real command, in this process (one interpreter start for all of them)."""
    from vlmpose_core.cli.main import main

    out = tmp_path / "run"
    code = main(
        run_argv(
            SAMPLES / f"{scene_name}.glb",
            text,
            out,
            "--model",
            "heuristic",
            "--size",
            str(SIZE),
            "--views",
            "4",
            *flags,
        )
    )
    result = json.loads((out / "result.json").read_text())
    assert code == 0 and result["status"] == "faithful", result["error"]
    assert 1 <= result["iterations"] <= 5 and result["model"] == "heuristic"
    scene = _sample(scene_name)
    judge = Judge(scene, {result["target"]: np.asarray(result["final_pose"])})
    assert ok(judge)
    allowed = tuple(result["related"]) if any(w in text for w in ("inside", "into")) else ()
    assert judge.clear_of_others(result["target"], allowed=allowed)
    assert judge.rests(result["target"]) or any(w in text for w in ("Pour", "on top", "inside"))


def test_vlmpose_run_stops_with_the_reason_on_an_uninterpretable_instruction(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "vlmpose_core.cli.main",
            *run_argv(
                SAMPLES / "kitchen.glb",
                "Make the kitchen look nice",
                out,
                "--model",
                "heuristic",
                *SMALL_VIEWS,
            ),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 1
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("vlmpose run: error: heuristic agent cannot interpret the instruction")
    assert "Traceback" not in proc.stderr
    result = json.loads((out / "result.json").read_text())
    assert result["status"] == "error" and "cannot interpret the instruction" in result["error"]


def _obj_folder(folder: Path, **extra_obj_text: str) -> Path:
    """A folder scene: a procedural mug (exported with trimesh) plus hand-written OBJ files."""
    from vlmpose_core.scene import assets

    folder.mkdir()
    mug = assets.build("mug").mesh.copy()
    mug.apply_translation([-0.15, 0.0, 0.0])
    mug.export(folder / "mug.obj")
    for name, text in extra_obj_text.items():
        (folder / f"{name}.obj").write_text(text)
    return folder


def test_a_flat_target_is_moved(tmp_path, capsys):
    """A sheet (zero thickness) as the target: the Eq. 4 axis length comes from its other edges."""
    from vlmpose_core.cli.main import main

    sheet = "v 0.05 0 -0.05\nv 0.15 0 -0.05\nv 0.15 0 0.05\nv 0.05 0 0.05\nf 1 3 2\nf 1 4 3\n"
    scene = _obj_folder(tmp_path / "flat", sheet=sheet)
    out = tmp_path / "run"
    code = main(
        run_argv(
            scene,
            "put the sheet to the left of the mug",
            out,
            "--model",
            "heuristic",
            "--size",
            "96",
            "--views",
            "2",
        )
    )
    result = json.loads((out / "result.json").read_text())
    assert code == 0 and result["status"] == "faithful", result["error"]
    assert result["axis_length"] == pytest.approx(0.05)  # min of the 0.1 m edges, halved (Eq. 4)
    final = np.asarray(result["final_pose"])
    assert final[0, 3] < -0.15  # now left of the mug


def test_missing_reference_object_is_named_with_the_scene_objects(tmp_path, capsys):
    from vlmpose_core.cli.main import main

    scene = _obj_folder(tmp_path / "one")
    code = main(
        run_argv(
            scene,
            "put the mug to the left of the plate",
            tmp_path / "run",
            "--model",
            "heuristic",
            *SMALL_VIEWS,
        )
    )
    assert code == 1
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert "'plate', which is not in the scene" in last and "objects are: mug" in last
    assert "found no relation" not in last
