"""Open6DOR V2 task folders read as a scene (an RGB-D frame with a known camera).

A task folder (the public Open6DOR V2 release used by SoFar) holds::

    task_config_new5.json          instruction, init_obj_pos (reference first, target last), ...
    isaac_render-rgb-0-<k>.png     colour of view k
    isaac_render-depth-0-<k>.npy   depth of view k (Isaac Gym: negative view-space z, metres;
                                   -inf or < -1e4 where nothing was hit)

View 1 is rendered from a fixed simulator camera: 60 degree horizontal field of view,
square pixels, principal point at the image centre, at ``[1, 0, 1.2]`` looking at
``[0.5, 0, 0.15]`` with +z up. The world is the benchmark's: z up, +x front (toward the
camera), +y right, metres.

:func:`load_task` lifts view 1 to a scene of point-cloud objects in that world frame. The
clusters are named after ``selected_obj_names`` by matching their centres to ``init_obj_pos``
(the names an instruction uses; pass ``names="generic"`` for ``object_1``...), and
``scene.metadata["open6dor_task"]`` is set so a run writes the prediction (the Open6DOR layer's
``predictions``, which also scores it).
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np

from vlmpose_core.errors import SceneError, VlmposeError
from vlmpose_core.scene.model import Scene
from vlmpose_core.scene.rgbd.capture import Intrinsics, RGBDFrame, read_color
from vlmpose_core.scene.rgbd.lift import scene_from_frame
from vlmpose_core.scene.rgbd.segment import SegmentOptions

CONFIG_NAME = "task_config_new5.json"
HFOV_DEG = 60.0
IMAGE_SIZE = (2160, 1440)
"""(width, height) of the simulator's images."""
CAMERA_EYE = (1.0, 0.0, 1.2)
CAMERA_TARGET = (0.5, 0.0, 0.15)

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
        if m is None:
            continue
        depth = task_dir / f"isaac_render-depth-0-{m.group(1)}.npy"
        if depth.is_file():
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


def load_task(
    task_dir: str | Path,
    *,
    view: int | None = None,
    names: str = "config",
    up: str | None = None,
    front: str | None = None,
    **options,
) -> Scene:
    """Scene of an Open6DOR V2 task folder in the benchmark's world frame (z up, +x front).

    view : image index k to lift (default 1, the view with the known camera).
    names : ``"config"`` (match clusters to ``init_obj_pos`` and name them after
        ``selected_obj_names``) or ``"generic"`` (``object_1``... left to right).
    up, front : ignored unless they contradict the benchmark frame (then an error).
    options : :class:`vlmpose_core.scene.rgbd.SegmentOptions` fields.
    """
    d = Path(task_dir)
    if (up and up != "+z") or (front and front != "+x"):
        raise VlmposeError(
            f"Open6DOR tasks use the benchmark's frame (+z up, +x front); drop `up`/`front` "
            f"(got up={up}, front={front})"
        )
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
        raise SceneError(
            f"{rgb_path.name} is {rgb.shape[1]}x{rgb.shape[0]} but {depth_path.name} is "
            f"{depth.shape[1]}x{depth.shape[0]}; they must be the same size"
        )
    aspect = rgb.shape[1] / rgb.shape[0]
    if abs(aspect - IMAGE_SIZE[0] / IMAGE_SIZE[1]) > 0.015:
        warnings.append(
            f"{rgb_path.name} is {rgb.shape[1]}x{rgb.shape[0]} (aspect {aspect:.3f}), not the simulator's 3:2; "
            "the fixed camera's 60 degree horizontal field of view is assumed"
        )
    frame = RGBDFrame(
        rgb=rgb,
        depth=depth,
        intrinsics=intrinsics(rgb.shape[1], rgb.shape[0]),
        camera_to_world=camera_to_world(),
        source=d,
    )
    opts = SegmentOptions.from_options(options)
    scene = scene_from_frame(frame, up="+z", front="+x", options=opts, warnings=warnings)
    target = _name_objects(scene, config) if names == "config" else None
    instruction = str(config.get("instruction") or "").strip()
    target_words = str(config.get("target_obj_name") or "").strip()
    if target_words and target_words.lower() not in instruction.lower():
        instruction = f"Pick the {target_words}. {instruction}".strip()
    scene.metadata["open6dor_task"] = str(d)
    scene.metadata["instruction"] = instruction
    scene.metadata["open6dor"] = {
        "view": k,
        "target": target,
        "position_tag": config.get("position_tag"),
        "target_obj_name": config.get("target_obj_name"),
        "naming": names,
    }
    return scene


def _config_names(config: dict) -> list[str]:
    n = len(config["init_obj_pos"])
    raw = config.get("selected_obj_names")
    if not isinstance(raw, list) or len(raw) != n:
        raw = [f"object_{i + 1}" for i in range(n)]
        if config.get("target_obj_name"):
            raw[-1] = str(config["target_obj_name"])
    out: list[str] = []
    seen: dict[str, int] = {}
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
        scene.warnings.append(
            f"no point cluster was found for {', '.join(missing)} (within {max_distance} m of its "
            "init_obj_pos); those objects are not in the scene"
        )
    return target
