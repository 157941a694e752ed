"""The synthetic Open6DOR-style task suite: tabletop scenes, instructions, checkable goals.

``generate_suite(n, seed=..., tracks=...)`` returns :class:`Task` records; the same
arguments always give the same tasks (task ``i`` draws from ``numpy`` generator
``default_rng([seed, i])``). ``write_suite(tasks, out_dir)`` writes one folder per task::

    <out>/suite.json                         # {"version", "seed", "tracks", "up", "tasks": [ids]}
    <out>/tasks/<task_id>/task.json          # Task.to_json()
    <out>/tasks/<task_id>/scene.glb          # the scene (semantic axes in node extras)

Tracks and levels (Open6DOR V2):
- ``position`` level 0: left, right, front, behind, top; level 1: between, center.
- ``rotation`` level 0: upright, upside down, lying on its side; level 1: one part facing a
  direction (handle left/right, spout toward the cup, cap facing front); level 2: combined
  (upright with the handle pointing right, lying with the cap pointing right, a knife flat
  with its blade pointing left ...).
- ``6dof``: a level-0 position relation together with a level-0/1 rotation goal; its
  ``level`` is the rotation goal's level.

Scenes hold 3-4 objects from :mod:`vlmpose_core.scene.assets` at random non-overlapping spots
and yaws on the table; the initial state never already satisfies the goal. With
``up="+z"`` every pose is turned into the z-up frame (+x front, +y right, +z up).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from vlmpose_core.scene import assets
from vlmpose_core.errors import VlmposeError, writing
from vlmpose_core.geometry.frame import WorldFrame
from vlmpose_core.scene.files import atomic_write_bytes
from vlmpose_core.scene.model import Scene
from vlmpose_core.open6dor.criteria import (
    PositionGoal,
    RotationConstraint,
    RotationGoal,
    position_success,
    rotation_success,
)

SUITE_VERSION = 1
TRACKS = ("position", "rotation", "6dof")

_MOVABLE = (
    "mug",
    "teapot",
    "teacup",
    "plate",
    "bowl",
    "bottle",
    "marker",
    "spoon",
    "knife",
    "box",
    "ball",
    "cube",
    "can",
)
_SMALL = ("mug", "teacup", "bowl", "bottle", "marker", "spoon", "knife", "ball", "cube", "can")
_TOP_TARGETS = ("cube", "ball", "spoon", "knife")
_UPRIGHT_KINDS = ("mug", "teacup", "bowl", "bottle", "can", "teapot", "box", "marker")
_SIDE_KINDS = ("bottle", "can", "marker", "mug")
_HANDLE_KINDS = ("mug", "teacup", "teapot")
_CAP_KINDS = ("bottle", "marker")
_FLAT_KINDS = {"knife": "blade", "spoon": "head"}

POSITION_TAGS = {0: ("left", "right", "front", "behind", "top"), 1: ("between", "center")}
ROTATION_TAGS = {
    0: ("upright", "upside_down", "side"),
    1: ("handle_left", "handle_right", "spout_toward", "cap_front"),
    2: ("upright_handle_right", "upright_handle_left", "lying_cap_right", "flat_pointing_left"),
}

_Y_TO_Z = np.array([[0.0, 0, 1, 0], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1]])
"""y-up world (x right, y up, z front) -> z-up world (x front, y right, z up)."""

_POSITION_PHRASES = {
    "left": (
        "Place the {t} to the left of the {a} on the table.",
        "Move the {t} so that it is left of the {a}.",
        "Put the {t} on the left side of the {a}.",
    ),
    "right": (
        "Place the {t} to the right of the {a} on the table.",
        "Move the {t} so that it is right of the {a}.",
        "Put the {t} on the right side of the {a}.",
    ),
    "front": (
        "Place the {t} in front of the {a} on the table.",
        "Move the {t} so that it is in front of the {a}.",
        "Put the {t} in front of the {a}.",
    ),
    "behind": (
        "Place the {t} behind the {a} on the table.",
        "Move the {t} so that it is behind the {a}.",
        "Put the {t} behind the {a}.",
    ),
    "top": ("Place the {t} on top of the {a}.", "Put the {t} on top of the {a}.", "Move the {t} onto the {a}."),
    "between": (
        "Place the {t} between the {a} and the {b} on the table.",
        "Put the {t} between the {a} and the {b}.",
        "Move the {t} so that it is between the {a} and the {b}.",
    ),
    "center": (
        "Place the {t} at the center of all the objects on the table.",
        "Put the {t} in the center of all the other objects.",
        "Move the {t} to the center of all the objects on the table.",
    ),
}
_ROTATION_PREFIX = ("Place the {t} on the table.", "Put the {t} on the table.", "Set the {t} down on the table.")
_ROTATION_JOIN = " We also need to specify the rotation of the object after placement: "


@dataclass
class Task:
    """One benchmark task: a scene, an instruction and a goal the evaluator checks.

    scene : the built :class:`Scene` (not serialised; ``scene_file`` names it on disk).
    position / rotation : goals (None where the track has none).
    tags : ``{"position": "left", "rotation": "handle_left"}`` style labels.
    """

    task_id: str
    track: str
    level: int
    seed: int
    instruction: str
    target: str
    related: list[str]
    position: PositionGoal | None
    rotation: RotationGoal | None
    tags: dict[str, str]
    frame: WorldFrame
    scene: Scene | None = None
    scene_file: str = "scene.glb"
    initial_centers: dict[str, list[float]] = field(default_factory=dict)

    def to_json(self) -> dict:
        return {
            "version": SUITE_VERSION,
            "task_id": self.task_id,
            "track": self.track,
            "level": self.level,
            "seed": self.seed,
            "instruction": self.instruction,
            "target": self.target,
            "related": self.related,
            "position": None if self.position is None else self.position.to_json(),
            "rotation": None if self.rotation is None else self.rotation.to_json(),
            "tags": self.tags,
            "frame": self.frame.to_json(),
            "scene": self.scene_file,
            "initial_centers": self.initial_centers,
        }

    @classmethod
    def from_json(cls, data: dict) -> "Task":
        try:
            return cls(
                task_id=str(data["task_id"]),
                track=str(data["track"]),
                level=int(data["level"]),
                seed=int(data.get("seed", 0)),
                instruction=str(data["instruction"]),
                target=str(data["target"]),
                related=[str(r) for r in data.get("related", [])],
                position=None if data.get("position") is None else PositionGoal.from_json(data["position"]),
                rotation=None if data.get("rotation") is None else RotationGoal.from_json(data["rotation"]),
                tags=dict(data.get("tags", {})),
                frame=WorldFrame.from_json(data["frame"]),
                scene_file=str(data.get("scene", "scene.glb")),
                initial_centers={k: list(v) for k, v in data.get("initial_centers", {}).items()},
            )
        except KeyError as exc:
            raise VlmposeError(f"task.json misses the field {exc}; regenerate the suite with 'vlmpose bench'") from None


def load_task(task_dir: str | Path) -> Task:
    """Read ``<task_dir>/task.json`` (the scene itself is loaded by the caller)."""
    from vlmpose_core.engine.session_files import MAX_HEADER_BYTES, json_value, read_limited

    path = Path(task_dir) / "task.json"
    if not path.exists():
        raise VlmposeError(f"{path} does not exist; a synthetic task folder holds task.json and scene.glb")
    try:  # a regular file of bounded size and nesting (a suite folder may come from elsewhere)
        data = json_value(read_limited(path, MAX_HEADER_BYTES, "the task file"))
    except ValueError as exc:
        raise VlmposeError(f"{path} is not valid JSON ({exc}); regenerate the suite") from None
    return Task.from_json(data)


# ----------------------------------------------------------------------------- generation


def suite_tracks(tracks: Sequence[str]) -> list[str]:
    """``tracks`` lower-cased, blanks dropped; a VlmposeError when none is left or one is unknown."""
    tracks = [t.strip().lower() for t in tracks if t.strip()]
    if not tracks:
        raise VlmposeError(f"no track given; use any of {', '.join(TRACKS)}, comma-separated")
    for t in tracks:
        if t not in TRACKS:
            raise VlmposeError(f"unknown track '{t}'; use any of {', '.join(TRACKS)}")
    return tracks


def check_seed(seed: int) -> int:
    """``seed`` if it can seed the suite (a whole number, 0 or more), else a VlmposeError."""
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise VlmposeError(f"the suite seed must be a whole number, 0 or more, got {seed!r}")
    return seed


def generate_suite(n: int, *, seed: int = 0, tracks: Sequence[str] = TRACKS, up: str = "+z") -> list[Task]:
    """``n`` tasks cycling over ``tracks`` and, within a track, over its tags; deterministic."""
    tracks = suite_tracks(tracks)
    check_seed(seed)
    if n < 1:
        raise VlmposeError(f"--tasks must be at least 1, got {n}")
    if up not in ("+z", "+y"):
        raise VlmposeError(f"suite up axis must be '+z' or '+y', got {up!r}")
    tasks = []
    for i in range(n):
        track = tracks[i % len(tracks)]
        k = i // len(tracks)
        rng = np.random.default_rng([seed, i])
        tasks.append(_make_task(track, k, i, seed, rng, up))
    return tasks


def _templates(track: str) -> list[tuple[int, str]]:
    if track == "position":
        return [(lvl, tag) for lvl, tags in POSITION_TAGS.items() for tag in tags]
    if track == "rotation":
        return [(lvl, tag) for lvl, tags in ROTATION_TAGS.items() for tag in tags]
    return [(lvl, tag) for lvl in (0, 1) for tag in ROTATION_TAGS[lvl]]


def _make_task(track: str, k: int, index: int, seed: int, rng: np.random.Generator, up: str) -> Task:
    templates = _templates(track)
    level, tag = templates[k % len(templates)]
    for _attempt in range(200):
        task = _try_task(track, level, tag, index, seed, rng, up)
        if task is not None:
            return task
    raise VlmposeError(f"could not lay out task {index} ({track} {tag}) without overlaps; try another --seed")


def _try_task(track, level, tag, index, seed, rng, up) -> Task | None:
    y_frame = WorldFrame.y_up()
    pos_tag = rot_tag = None
    if track == "position":
        pos_tag = tag
    elif track == "rotation":
        rot_tag = tag
    else:
        rot_tag = tag
        pos_tag = str(rng.choice([t for t in POSITION_TAGS[0] if t != "top"]))
    target_kind, rest, yaw, extra = _rotation_setup(rot_tag, rng) if rot_tag else (None, "upright", None, [])
    if pos_tag == "top":
        target_kind = str(rng.choice(_TOP_TARGETS))
    if target_kind is None:
        target_kind = str(rng.choice(_SMALL if pos_tag in ("between", "center") else _MOVABLE))
    n_refs = {"between": 2, "center": 3}.get(pos_tag or "", 1 if pos_tag else 0)
    pool = [k for k in _MOVABLE if k != target_kind and k not in extra]
    ref_kinds = ["box"] if pos_tag == "top" else [str(k) for k in rng.choice(pool, size=n_refs, replace=False)]
    others = [k for k in pool if k not in ref_kinds]
    n_distract = int(rng.integers(0, 2)) if pos_tag != "center" else 0
    if not pos_tag:
        n_distract = int(rng.integers(1, 3))
    distract = [str(k) for k in rng.choice(others, size=n_distract, replace=False)]
    kinds = [target_kind] + ref_kinds + extra + distract
    yaws = [float(rng.uniform(0, 360)) if yaw is None or j else yaw for j in range(len(kinds))]
    rests = [rest] + ["upright"] * (len(kinds) - 1)
    spots = _layout(kinds, yaws, rests, rng)
    if spots is None:
        return None
    names = _names(kinds)
    placements = [
        assets.Placement(kind, x, z, yaw_deg=yw, rest=rs, name=None)
        for kind, (x, z), yw, rs in zip(kinds, spots, yaws, rests)
    ]
    scene = assets.tabletop_scene(placements)
    target, refs = names[0], names[1 : 1 + n_refs]
    if pos_tag == "center":
        refs = names[1:]
    if pos_tag in _SIDE_AXES and not _room_beside(scene, target, refs[0], pos_tag):
        return None  # the target cannot fit between the reference and the table edge: draw again
    frame = y_frame
    if up == "+z":
        scene = _to_z_up(scene)
        frame = WorldFrame.z_up()
    centers = {o.name: o.world_aabb().mean(axis=0).tolist() for o in scene.objects if not o.scenery}

    position = PositionGoal(pos_tag, tuple(refs)) if pos_tag else None
    rotation = _rotation_goal(rot_tag, scene, target, names, frame) if rot_tag else None
    if position is not None and position_success(position.relation, centers[target], [centers[r] for r in refs], frame):
        return None  # already satisfied: draw again
    if rotation is not None and rotation_success(rotation.deviation_deg(scene[target].pose[:3, :3])):
        return None
    instruction = _instruction(target, refs, pos_tag, rot_tag, names, rng)
    related = list(refs) + [n for n in names[1 + n_refs : 1 + n_refs + len(extra)] if n not in refs]
    tags = {k: v for k, v in (("position", pos_tag), ("rotation", rot_tag)) if v}
    return Task(
        task_id=f"{track}-l{level}-{index:04d}",
        track=track,
        level=level,
        seed=seed,
        instruction=instruction,
        target=target,
        related=related,
        position=position,
        rotation=rotation,
        tags=tags,
        frame=frame,
        scene=scene,
        initial_centers={k: [round(c, 6) for c in v] for k, v in centers.items()},
    )


_SIDE_AXES = {"left": (0, -1), "right": (0, 1), "front": (2, 1), "behind": (2, -1)}
"""Side relation -> (y-up world axis index, sign) of the direction the target must go."""


def _room_beside(scene, target: str, ref: str, tag: str, margin: float = 0.01) -> bool:
    """True if the target's widest footprint fits between the reference and the table edge on side ``tag``.

    Works on the y-up layout (x right, z front), before any conversion to z-up.
    """
    axis, sign = _SIDE_AXES[tag]
    table = scene.aabb([o.name for o in scene.objects if o.scenery])
    box = scene[ref].world_aabb()
    ext = np.ptp(scene[target].world_aabb(), axis=0)
    need = max(ext[0], ext[2]) + margin
    room = table[1, axis] - box[1, axis] if sign > 0 else box[0, axis] - table[0, axis]
    return bool(room >= need)


def _names(kinds: Sequence[str]) -> list[str]:
    counts: dict[str, int] = {}
    out = []
    for k in kinds:
        counts[k] = counts.get(k, 0) + 1
        out.append(k if counts[k] == 1 else f"{k}_{counts[k]}")
    return out


def _rotation_setup(tag: str, rng) -> tuple[str, str, float | None, list[str]]:
    """(target kind, initial rest, initial yaw or None = random, extra object kinds)."""
    if tag == "upright":
        return str(rng.choice(_UPRIGHT_KINDS)), str(rng.choice(["upside_down", "side", "side_back"])), None, []
    if tag == "upside_down":
        return str(rng.choice(_UPRIGHT_KINDS)), str(rng.choice(["upright", "side", "side_back"])), None, []
    if tag == "side":
        return str(rng.choice(_SIDE_KINDS)), str(rng.choice(["upright", "upside_down"])), None, []
    if tag in ("handle_left", "handle_right"):
        return str(rng.choice(_HANDLE_KINDS)), "upright", None, []
    if tag == "spout_toward":
        return "teapot", "upright", None, [str(rng.choice(["teacup", "mug"]))]
    if tag == "cap_front":
        return str(rng.choice(_CAP_KINDS)), "upright", None, []
    if tag.startswith("upright_handle"):
        return str(rng.choice(["mug", "teacup"])), str(rng.choice(["side", "side_back", "upside_down"])), None, []
    if tag == "lying_cap_right":
        return str(rng.choice(_CAP_KINDS)), "upright", None, []
    if tag == "flat_pointing_left":
        return str(rng.choice(sorted(_FLAT_KINDS))), "upright", None, []
    raise VlmposeError(f"unknown rotation tag '{tag}'")


def _vec3(v: np.ndarray) -> tuple[float, float, float]:
    x, y, z = (float(c) for c in v)  # a direction: three numbers
    return x, y, z


def _rotation_goal(tag: str, scene: Scene, target: str, names: list[str], frame: WorldFrame) -> RotationGoal:
    obj = scene[target]
    kind = obj.extras.get("kind", target.split("_")[0])

    def axis(part: str) -> tuple[float, float, float]:
        return _vec3(obj.semantic_axes[part])

    def c(part: str, word_or_vec, mode="align", toward=None) -> RotationConstraint:
        w = frame.direction(word_or_vec) if isinstance(word_or_vec, str) else np.asarray(word_or_vec, float)
        return RotationConstraint(part, axis(part), _vec3(w), mode, toward)

    if tag == "upright":
        return RotationGoal("upright", (c("up", "up"),))
    if tag == "upside_down":
        return RotationGoal("upside down", (c("up", "down"),))
    if tag == "side":
        return RotationGoal("lying on its side", (c("up", "up", "perpendicular"),))
    if tag in ("handle_left", "handle_right"):
        word = tag.split("_")[1]
        return RotationGoal(f"handle {word}", (c("handle", word),))
    if tag == "spout_toward":
        cup = next(n for n in names if n.startswith(("teacup", "mug")))
        d = scene[cup].world_aabb().mean(axis=0) - obj.world_aabb().mean(axis=0)
        d = d - (d @ frame.up_vec) * frame.up_vec
        return RotationGoal(f"spout toward the {cup}", (c("spout", d / np.linalg.norm(d), toward=cup),))
    if tag == "cap_front":
        return RotationGoal("cap front", (c("cap", "front"),))
    if tag.startswith("upright_handle"):
        word = tag.rsplit("_", 1)[1]
        return RotationGoal(f"upright, handle {word}", (c("up", "up"), c("handle", word)))
    if tag == "lying_cap_right":
        return RotationGoal("lying, cap right", (c("cap", "right"),))
    if tag == "flat_pointing_left":
        part = _FLAT_KINDS[kind]
        return RotationGoal(f"flat, {part} left", (c("up", "up"), c(part, "left")))
    raise VlmposeError(f"unknown rotation tag '{tag}'")


def _rotation_phrase(tag: str, target: str, names: list[str], rng) -> str:
    kind = target.split("_")[0]
    if tag == "upright":
        return f"the {target} is upright."
    if tag == "upside_down":
        return f"the {target} is upside down."
    if tag == "side":
        return f"the {target} is lying on its side."
    if tag in ("handle_left", "handle_right"):
        word = tag.split("_")[1]
        return str(rng.choice([f"the handle of the {target} points {word}.", f"the {target}'s handle faces {word}."]))
    if tag == "spout_toward":
        cup = next(n for n in names if n.startswith(("teacup", "mug")))
        return f"the spout of the {target} points toward the {cup}."
    if tag == "cap_front":
        return str(rng.choice([f"the cap of the {target} faces front.", f"the {target}'s cap points to the front."]))
    if tag.startswith("upright_handle"):
        word = tag.rsplit("_", 1)[1]
        return f"the {target} stands with its top facing up and its handle pointing {word}."
    if tag == "lying_cap_right":
        return f"the {target} is lying flat with the cap pointing right."
    if tag == "flat_pointing_left":
        part = _FLAT_KINDS[kind]
        return f"the top of the {target} faces up and its {part} points left."
    raise VlmposeError(f"unknown rotation tag '{tag}'")


def _instruction(target, refs, pos_tag, rot_tag, names, rng) -> str:
    if pos_tag:
        variants = _POSITION_PHRASES[pos_tag]
        text = str(rng.choice(variants)).format(t=target, a=refs[0] if refs else "", b=refs[1] if len(refs) > 1 else "")
    else:
        text = str(rng.choice(_ROTATION_PREFIX)).format(t=target)
    if rot_tag:
        text += _ROTATION_JOIN + _rotation_phrase(rot_tag, target, names, rng)
    return text


def _layout(kinds, yaws, rests, rng, *, margin: float = 0.06, gap: float = 0.03):
    """Non-overlapping table spots (x, z) in the y-up frame; None if the draw fails."""
    half_w, half_d = assets.TABLE_SIZE[0] / 2 - margin, assets.TABLE_SIZE[1] / 2 - margin
    radii = [_footprint_radius(k, y, r) for k, y, r in zip(kinds, yaws, rests)]
    spots: list[tuple[float, float]] = []
    for r in radii:
        for _ in range(60):
            x, z = rng.uniform(-half_w + r, half_w - r), rng.uniform(-half_d + r, half_d - r)
            if all(np.hypot(x - sx, z - sz) > r + sr + gap for (sx, sz), sr in zip(spots, radii)):
                spots.append((float(x), float(z)))
                break
        else:
            return None
    return spots


_RADIUS_CACHE: dict[tuple[str, str], float] = {}


def _footprint_radius(kind: str, yaw: float, rest) -> float:
    """Radius (m) of a circle about the AABB centre covering the object's footprint on the table."""
    key = (kind, rest if isinstance(rest, str) else "custom")
    if key not in _RADIUS_CACHE:
        asset = assets.build(kind)
        pose = assets.pose_on_table(asset, 0.0, 0.0, rest=rest)
        v = np.asarray(asset.mesh.vertices) @ pose[:3, :3].T + pose[:3, 3]
        _RADIUS_CACHE[key] = float(np.hypot(v[:, 0], v[:, 2]).max())  # yaw-independent
    return _RADIUS_CACHE[key]


def _to_z_up(scene: Scene) -> Scene:
    for obj in scene.objects:
        obj.pose = _Y_TO_Z @ obj.pose
    scene.frame = WorldFrame.z_up()
    return scene


# ----------------------------------------------------------------------------- writing


def write_suite(tasks: Sequence[Task], out_dir: str | Path, *, seed: int, tracks: Sequence[str], up: str) -> list[Path]:
    """Write ``suite.json`` and one folder per task (skips folders already complete)."""
    from vlmpose_core.scene.io import save_scene_glb

    out = Path(out_dir)
    (out / "tasks").mkdir(parents=True, exist_ok=True)
    dirs = []
    for task in tasks:
        d = out / "tasks" / task.task_id
        dirs.append(d)
        if (d / "task.json").exists() and (d / task.scene_file).exists():
            continue
        assert task.scene is not None, "a task to write is a generated one, which carries its scene"
        with writing(d, SUITE_KEPT):
            d.mkdir(parents=True, exist_ok=True)
            save_scene_glb(task.scene, d / task.scene_file)
            atomic_write_bytes(d / "task.json", json.dumps(task.to_json(), indent=1).encode())
    with writing(out / "suite.json", SUITE_KEPT):
        (out / "suite.json").write_text(
            json.dumps(
                {
                    "version": SUITE_VERSION,
                    "seed": seed,
                    "tracks": list(tracks),
                    "up": up,
                    "tasks": [t.task_id for t in tasks],
                },
                indent=1,
            )
        )
    return dirs


SUITE_KEPT = "the task folders written so far are kept"
