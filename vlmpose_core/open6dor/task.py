"""Open6DOR V2 task folders: load one as an RGB-D scene, write the prediction, make test folders.

A task folder (the public Open6DOR V2 release used by SoFar) holds::

    task_config_new5.json          instruction, init_obj_pos (reference first, target last), ...
    isaac_render-rgb-0-<k>.png     colour of view k
    isaac_render-depth-0-<k>.npy   depth of view k (Isaac Gym: negative view-space z, metres;
                                   -inf or < -1e4 where nothing was hit)

View 1 is rendered from a fixed simulator camera: 60 degree horizontal field of view,
square pixels, principal point at the image centre, at ``[1, 0, 1.2]`` looking at
``[0.5, 0, 0.15]`` with +z up. The world is the benchmark's: z up, +x front (toward the
camera), +y right, metres.

- :func:`load_task` lifts view 1 to a scene of point-cloud objects in that world frame.
  The clusters are named after ``selected_obj_names`` by matching their centres to
  ``init_obj_pos`` (the names an instruction uses; pass ``names="generic"`` for
  ``object_1``...), and ``scene.metadata["open6dor_task"]`` is set so ``vlmpose run`` writes
  the prediction.
- :func:`write_prediction` writes ``<task>/output/result.json`` (``target_position``,
  ``transform_matrix``) from a vlmpose ``result.json`` dict.
- :func:`make_task_folder` renders a scene with our renderer from that camera and writes
  the same layout, for tests and demos (the real dataset is not needed).
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from vlmpose_core.errors import SceneError, VlmposeError
from vlmpose_core.geometry.frame import WorldFrame
from vlmpose_core.scene.rgbd import Intrinsics, RGBDFrame, SegmentOptions, read_color, scene_from_frame
from vlmpose_core.scene.model import Scene, SceneObject

CONFIG_NAME = "task_config_new5.json"
HFOV_DEG = 60.0
IMAGE_SIZE = (2160, 1440)
"""(width, height) of the simulator's images."""
CAMERA_EYE = (1.0, 0.0, 1.2)
CAMERA_TARGET = (0.5, 0.0, 0.15)
TABLE_TOP_Z = 0.3
"""Height of the table top used by :func:`make_task_folder`, metres."""
POSITION_PHRASES = {"left": "to the left of the {ref}", "right": "to the right of the {ref}",
                    "front": "in front of the {ref}", "behind": "behind the {ref}", "top": "on top of the {ref}",
                    "between": "between the {ref} and the {ref2}", "center": "at the center of all the objects"}


# ----------------------------------------------------------------------------- camera

def camera_to_world() -> np.ndarray:
    """(4, 4) float64 OpenCV camera (x right, y down, z forward) -> world of the fixed view."""
    eye, target = np.array(CAMERA_EYE), np.array(CAMERA_TARGET)
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, eye
    return m


def intrinsics(width: int = IMAGE_SIZE[0], height: int = IMAGE_SIZE[1]) -> Intrinsics:
    """Intrinsics of the fixed view at an image size: 60 degree horizontal FOV, square pixels,
    principal point (W/2, H/2) as the Isaac Gym deprojection uses it."""
    f = (width / 2.0) / math.tan(math.radians(HFOV_DEG) / 2.0)
    return Intrinsics(f, f, width / 2.0, height / 2.0, int(width), int(height))


def render_camera(width: int = IMAGE_SIZE[0], height: int = IMAGE_SIZE[1]):
    """The fixed view as a :class:`vlmpose_core.geometry.camera.Camera`."""
    from vlmpose_core.geometry.camera import Camera

    k = intrinsics(width, height)
    return Camera(k.width, k.height, k.fx, k.fy, k.cx, k.cy, camera_to_world())


# ----------------------------------------------------------------------------- loading

def read_config(task_dir: str | Path) -> dict:
    """The task's ``task_config_new5.json`` as a dict (checked for ``init_obj_pos``)."""
    path = Path(task_dir) / CONFIG_NAME
    try:
        config = json.loads(path.read_text())
    except FileNotFoundError:
        raise SceneError(f"{task_dir} is not an Open6DOR V2 task folder: it has no {CONFIG_NAME}") from None
    except (OSError, ValueError) as exc:
        raise SceneError(f"cannot read {path}: {exc}") from None
    rows = config.get("init_obj_pos") if isinstance(config, dict) else None
    if not isinstance(rows, list) or not rows or not all(isinstance(r, list) and len(r) >= 7 for r in rows):
        raise SceneError(f"{path}: init_obj_pos must be a list of [x, y, z, qx, qy, qz, qw, ...] rows, one per object")
    return config


def _views(task_dir: Path) -> dict[int, tuple[Path, Path]]:
    found = {}
    for rgb in task_dir.glob("isaac_render-rgb-0-*.png"):
        m = re.fullmatch(r"isaac_render-rgb-0-(\d+)\.png", rgb.name)
        depth = task_dir / f"isaac_render-depth-0-{m.group(1)}.npy" if m else None
        if depth is not None and depth.is_file():
            found[int(m.group(1))] = (rgb, depth)
    return found


def read_isaac_depth(path: Path) -> np.ndarray:
    """(H, W) float32 metres along the camera z from an Isaac Gym depth .npy (0 = no hit).

    Accepts the simulator's negative view-space depth and plain positive depth alike;
    values that are not finite or deeper than 100 m (the -1e4 'no hit' fill) count as no hit.
    """
    try:
        raw = np.squeeze(np.load(path, allow_pickle=False)).astype(np.float64)
    except (OSError, ValueError) as exc:
        raise SceneError(f"cannot read {path}: {exc}") from None
    if raw.ndim != 2:
        raise SceneError(f"{path} must hold an (H, W) depth array, got shape {raw.shape}")
    finite = np.isfinite(raw) & (raw != 0) & (np.abs(raw) < 100.0)
    if not finite.any():
        raise SceneError(f"{path} has no valid depth (all zero, NaN, inf or the no-hit fill)")
    sign = -1.0 if np.median(raw[finite]) < 0 else 1.0
    d = np.where(finite, raw * sign, 0.0)
    return np.where(d > 0, d, 0.0).astype(np.float32)


def load_task(task_dir: str | Path, *, view: int | None = None, names: str = "config", up: str | None = None,
              front: str | None = None, **options) -> Scene:
    """Scene of an Open6DOR V2 task folder in the benchmark's world frame (z up, +x front).

    view : image index k to lift (default 1, the view with the known camera).
    names : ``"config"`` (match clusters to ``init_obj_pos`` and name them after
        ``selected_obj_names``) or ``"generic"`` (``object_1``... left to right).
    up, front : ignored unless they contradict the benchmark frame (then an error).
    options : :class:`vlmpose_core.scene.rgbd.SegmentOptions` fields.
    """
    d = Path(task_dir)
    if (up and up != "+z") or (front and front != "+x"):
        raise VlmposeError(f"Open6DOR tasks use the benchmark's frame (+z up, +x front); drop --up/--front "
                           f"(got up={up}, front={front})")
    if names not in ("config", "generic"):
        raise VlmposeError(f"names must be 'config' or 'generic', got {names!r}")
    config = read_config(d)
    views = _views(d)
    if not views:
        raise SceneError(f"{d} has no isaac_render-rgb-0-<k>.png with a matching isaac_render-depth-0-<k>.npy")
    warnings: list[str] = []
    k = view if view is not None else (1 if 1 in views else min(views))
    if k not in views:
        raise SceneError(f"{d} has no view {k}; it has views {', '.join(map(str, sorted(views)))}")
    if k != 1:
        warnings.append(f"view {k} is lifted with the fixed camera of view 1; its world positions may be wrong")
    rgb_path, depth_path = views[k]
    rgb = read_color(rgb_path)
    depth = read_isaac_depth(depth_path)
    if depth.shape != rgb.shape[:2]:
        raise SceneError(f"{rgb_path.name} is {rgb.shape[1]}x{rgb.shape[0]} but {depth_path.name} is "
                         f"{depth.shape[1]}x{depth.shape[0]}; they must be the same size")
    aspect = rgb.shape[1] / rgb.shape[0]
    if abs(aspect - IMAGE_SIZE[0] / IMAGE_SIZE[1]) > 0.015:
        warnings.append(f"{rgb_path.name} is {rgb.shape[1]}x{rgb.shape[0]} (aspect {aspect:.3f}), not the simulator's 3:2; "
                        "the fixed camera's 60 degree horizontal field of view is assumed")
    frame = RGBDFrame(rgb=rgb, depth=depth, intrinsics=intrinsics(rgb.shape[1], rgb.shape[0]),
                      camera_to_world=camera_to_world(), source=d)
    opts = SegmentOptions.from_options(options)
    scene = scene_from_frame(frame, up="+z", front="+x", options=opts, warnings=warnings)
    target = _name_objects(scene, config) if names == "config" else None
    instruction = str(config.get("instruction") or "").strip()
    target_words = str(config.get("target_obj_name") or "").strip()
    if target_words and target_words.lower() not in instruction.lower():
        instruction = f"Pick the {target_words}. {instruction}".strip()
    scene.metadata["open6dor_task"] = str(d)
    scene.metadata["instruction"] = instruction
    scene.metadata["open6dor"] = {"view": k, "target": target, "position_tag": config.get("position_tag"),
                                  "target_obj_name": config.get("target_obj_name"),
                                  "naming": names}
    return scene


def _config_names(config: dict) -> list[str]:
    n = len(config["init_obj_pos"])
    raw = config.get("selected_obj_names")
    if not isinstance(raw, list) or len(raw) != n:
        raw = [f"object_{i + 1}" for i in range(n)]
        if config.get("target_obj_name"):
            raw[-1] = str(config["target_obj_name"])
    out, seen = [], {}
    for name in raw:
        base = re.sub(r"\s+", "_", str(name).strip().lower()) or "object"
        seen[base] = seen.get(base, 0) + 1
        out.append(base if seen[base] == 1 else f"{base}_{seen[base]}")
    return out


def _name_objects(scene: Scene, config: dict, max_distance: float = 0.15) -> str | None:
    """Rename clusters after the config's objects (nearest init position); returns the target's name."""
    from scipy.optimize import linear_sum_assignment

    movable = [o for o in scene.objects if not o.scenery]
    if not movable:
        return None
    names = _config_names(config)
    init = np.array([r[:3] for r in config["init_obj_pos"]], dtype=float)
    centres = np.array([o.pose[:3, 3] for o in movable])
    cost = np.linalg.norm(centres[:, None, :] - init[None, :, :], axis=2)
    rows, cols = linear_sum_assignment(cost)
    taken = {o.name for o in scene.objects if o.scenery}
    target = None
    renamed: dict[int, str] = {}
    for r, c in zip(rows, cols):
        if cost[r, c] <= max_distance:
            renamed[r] = names[c]
            if c == len(names) - 1:
                target = names[c]
    unmatched = [i for i in range(len(movable)) if i not in renamed]
    for i, obj in enumerate(movable):
        if i in renamed:
            obj.name = renamed[i]
    counter = 1
    for i in unmatched:
        while f"object_{counter}" in taken | set(renamed.values()):
            counter += 1
        movable[i].name = f"object_{counter}"
        taken.add(movable[i].name)
    matched = {names[c] for r, c in zip(rows, cols) if cost[r, c] <= max_distance}
    missing = [n for n in names if n not in matched]
    if missing:
        scene.warnings.append(f"no point cluster was found for {', '.join(missing)} (within {max_distance} m of its "
                              "init_obj_pos); those objects are not in the scene")
    return target


# ----------------------------------------------------------------------------- prediction

def write_prediction(task_dir: str | Path, result: Mapping) -> Path | None:
    """Write ``<task>/output/result.json`` from a vlmpose result dict (docs/contracts.md).

    target_position : (3,) world xyz of the target's final centre (its points' centroid:
        the object frame origin of a lifted object), ``final_pose`` translation.
    transform_matrix : (3, 3) delta rotation, ``delta[:3, :3]`` (final = it @ initial).
    Also ``init_position``, ``delta_position`` and a ``vlmpose`` block (status, target,
    iterations, model). Returns the path, or None when the result has no poses (an error
    before any pose existed); nothing is written then.
    """
    d = Path(task_dir)
    if result.get("final_pose") is None or result.get("initial_pose") is None:
        return None
    try:
        final = np.asarray(result["final_pose"], dtype=float).reshape(4, 4)
        initial = np.asarray(result["initial_pose"], dtype=float).reshape(4, 4)
        delta = np.asarray(result.get("delta") if result.get("delta") is not None
                           else final @ np.linalg.inv(initial), dtype=float).reshape(4, 4)
    except (TypeError, ValueError) as exc:
        raise VlmposeError(f"result poses must be 4x4 matrices: {exc}") from None
    u, _, vt = np.linalg.svd(delta[:3, :3])
    rot = u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt
    init_pos, target_pos = initial[:3, 3], final[:3, 3]
    out = {
        "init_position": [round(float(x), 6) for x in init_pos],
        "target_position": [round(float(x), 6) for x in target_pos],
        "delta_position": [round(float(x), 6) for x in target_pos - init_pos],
        "transform_matrix": [[round(float(x), 9) for x in row] for row in rot],
        "vlmpose": {k: result.get(k) for k in ("status", "target", "related", "iterations", "model", "instruction")},
    }
    path = d / "output" / "result.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(out, indent=2))
    tmp.replace(path)
    return path


# ----------------------------------------------------------------------------- test folders

def to_benchmark_world(scene: Scene, *, table_top: float = TABLE_TOP_Z,
                       center_xy: Sequence[float] = (CAMERA_TARGET[0], CAMERA_TARGET[1])) -> Scene:
    """Copy of ``scene`` moved into the benchmark's world: its up -> +z, its front -> +x, the
    movable objects' AABB centre over ``center_xy`` and the support top (or their lowest
    point) at ``table_top``. Adds a table box when the scene has no scenery. Geometry is shared."""
    import trimesh

    z_up = WorldFrame.z_up()
    src = scene.frame
    R = np.stack([z_up.right_vec, z_up.up_vec, z_up.front_vec], axis=1) @ np.stack([src.right_vec, src.up_vec, src.front_vec])
    M = np.eye(4)
    M[:3, :3] = R
    movable = scene.movable_names or scene.names
    box = scene.aabb(movable)
    corners = np.array([[x, y, z] for x in box[:, 0] for y in box[:, 1] for z in box[:, 2]]) @ R.T
    centre = (corners.min(axis=0) + corners.max(axis=0)) / 2
    bottom = corners[:, 2].min()
    M[:3, 3] = [center_xy[0] - centre[0], center_xy[1] - centre[1], table_top - bottom]
    objects = [SceneObject(name=o.name, kind=o.kind, pose=M @ o.pose, mesh=o.mesh, points=o.points,
                           point_colors=o.point_colors, semantic_axes=dict(o.semantic_axes), scenery=o.scenery,
                           extras=dict(o.extras)) for o in scene.objects]
    if not any(o.scenery for o in objects):
        span = corners.max(axis=0) - corners.min(axis=0)
        ext = [max(0.8, span[0] + 0.4), max(1.0, span[1] + 0.4), 0.04]
        slab = trimesh.creation.box(extents=ext)
        slab.visual = trimesh.visual.ColorVisuals(slab, vertex_colors=np.tile([150, 110, 70, 255], (len(slab.vertices), 1)))
        pose = np.eye(4)
        pose[:3, 3] = [center_xy[0], center_xy[1], table_top - ext[2] / 2]
        objects.insert(0, SceneObject(name="table", kind="mesh", pose=pose, mesh=slab, scenery=True))
    return Scene(objects=objects, frame=z_up, source=scene.source, metadata=dict(scene.metadata))


def make_task_folder(task_dir: str | Path, scene: Scene, *, target: str, references: Sequence[str] = (),
                     position_tag: str | None, instruction: str | None = None, rotation_instruction: str = "",
                     goal_quat: Sequence[float] | None = None, axis: str = "z", size: tuple[int, int] = (720, 480),
                     views: Sequence[int] = (1,), table_top: float = TABLE_TOP_Z) -> Path:
    """Render ``scene`` from the fixed Open6DOR camera and write an Open6DOR V2 task folder.

    scene : any vlmpose scene (moved into the benchmark world by :func:`to_benchmark_world`).
    target, references : object names; ``init_obj_pos`` lists the references first, the other
        movable objects next and the target last (each row: AABB centre, quaternion x, y, z, w
        of the pose, six zero velocities).
    position_tag : ``left|right|front|behind|top|between|center``, or None for a rotation-only task.
    goal_quat : (4,) x, y, z, w goal orientation of the target for the rotation annotation
        (default: its current one, so the identity rotation passes); ``axis`` its
        evaluation axis (``x|y|z|n``).
    size : (width, height) of the images (the simulator uses 2160x1440; keep the 3:2 aspect).
    Returns the folder. Depth is written the Isaac Gym way (negative, -inf on no hit).
    """
    from PIL import Image

    from vlmpose_core.render.renderer import Renderer

    if position_tag is not None and position_tag not in POSITION_PHRASES:
        raise VlmposeError(f"position_tag '{position_tag}' is not one of {', '.join(POSITION_PHRASES)} (or None)")
    if position_tag is not None and not references and position_tag != "center":
        raise VlmposeError(f"position_tag '{position_tag}' needs at least one reference object")
    world = to_benchmark_world(scene, table_top=table_top)
    world.check_names([target, *references])
    d = Path(task_dir)
    d.mkdir(parents=True, exist_ok=True)
    cam = render_camera(*size)
    with Renderer(world) as renderer:
        view = renderer.render([cam], number_views=False)[0]
    for k in views:
        Image.fromarray(view.rgb).save(d / f"isaac_render-rgb-0-{k}.png")
        np.save(d / f"isaac_render-depth-0-{k}.npy", np.where(view.depth > 0, -view.depth, -np.inf).astype(np.float32))
    order = [*references, *[n for n in world.movable_names if n != target and n not in references], target]
    rows = []
    for name in order:
        obj = world[name]
        box = obj.world_aabb()
        rows.append([*((box[0] + box[1]) / 2).tolist(), *_matrix_to_quat(obj.pose[:3, :3]), *[0.0] * 6])
    ref_words = [r.replace("_", " ") for r in references] + ["", ""]
    position_instruction = "" if position_tag is None else (
        f"Place the {target.replace('_', ' ')} "
        + POSITION_PHRASES[position_tag].format(ref=ref_words[0], ref2=ref_words[1]) + " on the table. ")
    goal = list(goal_quat) if goal_quat is not None else rows[-1][3:7]
    rot_text = rotation_instruction or ""
    config = {
        "position_tag": position_tag,
        "rotation": "None" if not rotation_instruction else rotation_instruction,
        "selected_obj_names": [n.replace("_", " ") for n in order],
        "target_obj_name": target.replace("_", " "),
        "instruction": instruction or (position_instruction + rot_text).strip() or f"Pick the {target.replace('_', ' ')}.",
        "position_instruction": position_instruction,
        "rotation_instruction": rot_text,
        "rotation_instruction_label": "custom" if rot_text else "None",
        "rot_tag_level": 0,
        "init_obj_pos": rows,
        "anno_target": {"category": target.replace("_", " "),
                        "annotation": {rot_text: {"quat": [goal], "axis": axis, "stage": 1}}},
        "vlmpose_synthetic": {"camera_to_world": camera_to_world().tolist(), "size": list(size), "hfov_deg": HFOV_DEG},
    }
    (d / CONFIG_NAME).write_text(json.dumps(config, indent=2))
    return d


def _matrix_to_quat(R: np.ndarray) -> list[float]:
    """(3, 3) rotation -> [x, y, z, w] (scipy / Isaac Gym order)."""
    from scipy.spatial.transform import Rotation

    return [float(x) for x in Rotation.from_matrix(np.asarray(R, dtype=float)).as_quat()]


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m vlmpose_core.open6dor.task OUT --scene S --target T --reference R --tag left``: make a task folder."""
    import argparse
    import sys

    from vlmpose_core.scene.io import load_scene

    parser = argparse.ArgumentParser(prog="python -m vlmpose_core.open6dor.task",
                                     description="Render a scene as an Open6DOR V2 task folder (for demos and tests).")
    parser.add_argument("out", help="task folder to write (put task_refine_pos|rot|6dof in its path to set the track)")
    parser.add_argument("--scene", required=True, help="scene file (.glb ...)")
    parser.add_argument("--target", required=True)
    parser.add_argument("--reference", nargs="*", default=[], help="reference object(s), first in init_obj_pos")
    parser.add_argument("--tag", default=None, choices=sorted(POSITION_PHRASES), help="position_tag (none: rotation task)")
    parser.add_argument("--rotation-instruction", default="", help="rotation goal text (annotated with the current orientation)")
    parser.add_argument("--size", default="1080x720", help="WIDTHxHEIGHT (3:2; the simulator uses 2160x1440)")
    args = parser.parse_args(argv)
    try:
        w, h = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        print(f"{parser.prog}: error: --size must look like 1080x720, got {args.size!r}", file=sys.stderr)
        return 2
    try:
        d = make_task_folder(args.out, load_scene(args.scene), target=args.target, references=args.reference,
                             position_tag=args.tag, rotation_instruction=args.rotation_instruction, size=(w, h))
    except VlmposeError as exc:
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return 1
    print(d)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
