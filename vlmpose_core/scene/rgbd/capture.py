"""An RGB-D frame on disk: colour, depth, ``camera.json`` and masks, read and written.

A frame folder holds

- ``color.png`` or ``color.jpg`` (RGB or RGBA, 8 bit),
- ``depth.png`` (16-bit, ``depth_scale`` units per metre, default 1000 = millimetres) or
  ``depth.npy`` (float metres); 0, NaN and inf mean "no depth",
- ``camera.json``: ``{"fx", "fy", "cx", "cy"}`` in pixels (OpenCV convention: the pixel in
  row r, column c is centred at (u, v) = (c, r)), optional ``"width"``/``"height"`` and an
  optional 4x4 ``"camera_to_world"`` (OpenCV camera axes: x right, y down, z forward),
- optional masks: ``masks/<name>.png`` (one binary PNG per object, nonzero = object) or
  ``labels.png`` (integer ids, 0 = background) + ``labels.json`` (``{"<id>": "<name>"}``).

:func:`read_frame` reads and checks them into an :class:`RGBDFrame`; :func:`write_frame`
writes one (e.g. from a rendered view).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Mapping

import numpy as np

from vlmpose_core.errors import SceneError


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels (OpenCV: pixel (r, c) centred at (u, v) = (c, r))."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def to_json(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width, "height": self.height}


@dataclass
class RGBDFrame:
    """One RGB-D observation.

    rgb : (H, W, 3) uint8.
    depth : (H, W) float32 metres along the camera z; 0 where there is no depth.
    intrinsics : :class:`Intrinsics` of the image size.
    camera_to_world : (4, 4) float64 OpenCV camera -> world, or None (world from the table).
    masks : name -> (H, W) bool, or None (segment by plane + clustering).
    """

    rgb: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics
    camera_to_world: np.ndarray | None = None
    masks: dict[str, np.ndarray] | None = None
    source: Path | None = None


def read_frame(folder: str | Path, *, depth_scale: float = 1000.0) -> RGBDFrame:
    """Read colour, depth, camera and masks of a frame folder and check they agree."""
    folder = Path(folder)
    color_path = next((folder / n for n in ("color.png", "color.jpg", "color.jpeg") if (folder / n).is_file()), None)
    if color_path is None:
        raise SceneError(f"{folder} has no color.png or color.jpg")
    rgb = read_color(color_path)
    depth = read_depth(folder, depth_scale=depth_scale)
    if depth.shape != rgb.shape[:2]:
        raise SceneError(
            f"colour {color_path.name} is {size_text(rgb)} but depth is {size_text(depth)} (width x height); "
            "they must be the same size (register depth to colour first)"
        )
    intrinsics, c2w = read_camera(folder / "camera.json", rgb.shape[1], rgb.shape[0])
    masks = read_masks(folder, rgb.shape[:2])
    return RGBDFrame(rgb=rgb, depth=depth, intrinsics=intrinsics, camera_to_world=c2w, masks=masks, source=folder)


def read_color(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an image file."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"), dtype=np.uint8).copy()
    except OSError as exc:
        raise SceneError(f"cannot read colour image {path}: {exc}") from None


def read_depth(folder: Path, *, depth_scale: float = 1000.0) -> np.ndarray:
    """(H, W) float32 metres from depth.npy (metres) or depth.png (16-bit, ``depth_scale`` per metre)."""
    npy, png = folder / "depth.npy", folder / "depth.png"
    if npy.is_file():
        try:
            raw = np.load(npy, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise SceneError(f"cannot read {npy}: {exc}") from None
        raw = np.squeeze(raw)
        if raw.ndim != 2 or not np.issubdtype(raw.dtype, np.number):
            raise SceneError(f"{npy} must hold an (H, W) array of metres, got shape {raw.shape} dtype {raw.dtype}")
        depth = raw.astype(np.float32)
    elif png.is_file():
        import cv2

        raw = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise SceneError(f"cannot read depth image {png}")
        if raw.ndim != 2 or raw.dtype != np.uint16:
            raise SceneError(
                f"{png} must be a single-channel 16-bit PNG, got {raw.dtype} with shape {raw.shape}; "
                "save depth as uint16 (e.g. millimetres) or as depth.npy in metres"
            )
        if not (isinstance(depth_scale, (int, float)) and depth_scale > 0):
            raise SceneError(f"depth_scale must be a positive number of units per metre, got {depth_scale!r}")
        depth = raw.astype(np.float32) / float(depth_scale)
    else:
        raise SceneError(f"{folder} has no depth.png (16-bit) or depth.npy (metres)")
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
    if not depth.any():
        raise SceneError(f"depth in {folder} has no valid pixel (all zero, negative, NaN or inf); check the depth file")
    return depth


def read_camera(path: Path, width: int, height: int) -> tuple[Intrinsics, np.ndarray | None]:
    """Intrinsics (and camera_to_world or None) from camera.json, checked against the image size."""
    if not path.is_file():
        raise SceneError(
            f'{path.parent} has no camera.json; write {{"fx": ..., "fy": ..., "cx": ..., "cy": ...}} in pixels'
        )
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise SceneError(f"cannot read {path}: {exc}") from None
    if not isinstance(data, dict):
        raise SceneError(f"{path} must hold a JSON object with fx, fy, cx, cy")
    if "K" in data and not all(k in data for k in ("fx", "fy", "cx", "cy")):
        K = np.asarray(data["K"], dtype=float).reshape(-1)
        if K.size == 9:
            data = {**data, "fx": K[0], "fy": K[4], "cx": K[2], "cy": K[5]}
    try:
        fx, fy, cx, cy = (float(data[k]) for k in ("fx", "fy", "cx", "cy"))
    except KeyError as exc:
        raise SceneError(f"{path} is missing {exc.args[0]!r}; it needs fx, fy, cx, cy in pixels") from None
    except (TypeError, ValueError):
        raise SceneError(f"{path}: fx, fy, cx, cy must be numbers (pixels)") from None
    if not all(math.isfinite(v) for v in (fx, fy, cx, cy)) or fx <= 0 or fy <= 0:
        raise SceneError(f"{path}: focal lengths must be positive and finite, got fx={fx}, fy={fy}")
    w, h = data.get("width"), data.get("height")
    if (w is not None and int(w) != width) or (h is not None and int(h) != height):
        raise SceneError(
            f"{path} says the image is {w}x{h} but color/depth are {width}x{height}; "
            "fix camera.json or give images of that size"
        )
    c2w = None
    if data.get("camera_to_world") is not None:
        c2w = np.asarray(data["camera_to_world"], dtype=float)
        if c2w.shape != (4, 4) or not np.isfinite(c2w).all():
            raise SceneError(f"{path}: camera_to_world must be a finite 4x4 matrix, got shape {c2w.shape}")
        R = c2w[:3, :3]
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
            raise SceneError(f"{path}: camera_to_world must be a rigid transform (rotation + translation, no scale)")
    return Intrinsics(fx, fy, cx, cy, int(width), int(height)), c2w


def read_masks(folder: Path, shape: tuple[int, int]) -> dict[str, np.ndarray] | None:
    """name -> (H, W) bool from masks/*.png or labels.png + labels.json; None when there are none."""
    from PIL import Image

    mask_dir = folder / "masks"
    masks: dict[str, np.ndarray] = {}
    if mask_dir.is_dir():
        files = sorted(p for p in mask_dir.iterdir() if p.suffix.lower() == ".png")
        for p in files:
            with Image.open(p) as im:
                m = np.asarray(im.convert("L")) > 0
            if m.shape != tuple(shape):
                raise SceneError(
                    f"mask {p.relative_to(folder)} is {size_text(m)} but the image is {shape[1]}x{shape[0]}; "
                    "masks must be the size of the colour image"
                )
            if not m.any():
                raise SceneError(
                    f"mask {p.relative_to(folder)} is empty (no nonzero pixel); draw the object or delete the file"
                )
            masks[p.stem] = m
        if not files:
            raise SceneError(f"{mask_dir} has no .png masks; add masks/<name>.png or remove the folder")
    labels_png = folder / "labels.png"
    if labels_png.is_file():
        if masks:
            raise SceneError(f"{folder} has both masks/ and labels.png; keep one of them")
        labels_json = folder / "labels.json"
        if not labels_json.is_file():
            raise SceneError(f'{folder} has labels.png but no labels.json; write {{"1": "mug", ...}} (id -> name)')
        try:
            names = {int(k): str(v) for k, v in json.loads(labels_json.read_text()).items()}
        except (ValueError, AttributeError, TypeError) as exc:
            raise SceneError(f'{labels_json} must map integer ids to names, e.g. {{"1": "mug"}}: {exc}') from None
        with Image.open(labels_png) as im:
            ids = np.asarray(im)
        if ids.ndim == 3:
            ids = ids[..., 0]
        if ids.shape != tuple(shape):
            raise SceneError(
                f"labels.png is {size_text(ids)} but the image is {shape[1]}x{shape[0]}; it must be the same size"
            )
        for i, name in sorted(names.items()):
            if i == 0:
                continue
            m = ids == i
            if not m.any():
                raise SceneError(
                    f"labels.json names id {i} ('{name}') but labels.png has no pixel with that id; "
                    "remove it from labels.json or fix labels.png"
                )
            masks[name] = m
        unnamed = sorted(set(np.unique(ids).tolist()) - set(names) - {0})
        for i in unnamed:
            masks[f"object_{i}"] = ids == i
    return masks or None


def write_frame(
    folder: str | Path,
    rgb: np.ndarray,
    depth: np.ndarray,
    camera,
    *,
    masks: Mapping[str, np.ndarray] | None = None,
    depth_format: Literal["png", "npy"] = "png",
    with_pose: bool = False,
) -> Path:
    """Write an RGB-D frame folder that :func:`vlmpose_core.scene.rgbd.load_rgbd` reads (e.g. from a rendered view).

    rgb : (H, W, 3) uint8.  depth : (H, W) float metres along the camera z, 0 = none.
    camera : a :class:`vlmpose_core.geometry.camera.Camera` (or anything with width, height, fx, fy,
        cx, cy and cam_to_world).  masks : name -> (H, W) bool, written as masks/<name>.png.
    depth_format : ``"png"`` (uint16 millimetres) or ``"npy"`` (float32 metres).
    with_pose : also write the camera's ``camera_to_world``.
    """
    from PIL import Image

    d = Path(folder)
    d.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.asarray(rgb, dtype=np.uint8)).save(d / "color.png")
    z = np.asarray(depth, dtype=np.float32)
    if depth_format == "png":
        Image.fromarray(np.round(np.clip(z, 0, 65.535) * 1000).astype(np.uint16)).save(d / "depth.png")
    else:
        np.save(d / "depth.npy", z)
    info = {
        "fx": float(camera.fx),
        "fy": float(camera.fy),
        "cx": float(camera.cx),
        "cy": float(camera.cy),
        "width": int(camera.width),
        "height": int(camera.height),
    }
    if with_pose:
        info["camera_to_world"] = np.asarray(camera.cam_to_world, dtype=float).tolist()
    (d / "camera.json").write_text(json.dumps(info, indent=2))
    if masks:
        (d / "masks").mkdir(exist_ok=True)
        for name, m in masks.items():
            Image.fromarray(np.asarray(m, dtype=bool).astype(np.uint8) * 255).save(d / "masks" / f"{name}.png")
    return d


def size_text(a: np.ndarray) -> str:
    """``"WxH"`` of an (H, W, ...) image array, for messages."""
    return f"{a.shape[1]}x{a.shape[0]}"
