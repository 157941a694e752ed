"""RGB-D input: one colour + depth frame lifted to an editable scene of point-cloud objects.

A frame folder holds

- ``color.png`` or ``color.jpg`` (RGB or RGBA, 8 bit),
- ``depth.png`` (16-bit, ``depth_scale`` units per metre, default 1000 = millimetres) or
  ``depth.npy`` (float metres); 0, NaN and inf mean "no depth",
- ``camera.json``: ``{"fx", "fy", "cx", "cy"}`` in pixels (OpenCV convention: the pixel in
  row r, column c is centred at (u, v) = (c, r)), optional ``"width"``/``"height"`` and an
  optional 4x4 ``"camera_to_world"`` (OpenCV camera axes: x right, y down, z forward),
- optional masks: ``masks/<name>.png`` (one binary PNG per object, nonzero = object) or
  ``labels.png`` (integer ids, 0 = background) + ``labels.json`` (``{"<id>": "<name>"}``).

:func:`load_rgbd` lifts every pixel with valid depth through the intrinsics, fits the
support plane (RANSAC, Open3D ``segment_plane``), keeps it as a scenery points object
``table``, and takes the objects from the masks or, without masks, by clustering what is
above the plane (DBSCAN, Open3D ``cluster_dbscan``), named ``object_1``, ``object_2`` ... from
left to right. Each object loses its outliers (statistical and/or radius filter) and is
stored in its own frame: points centred on their centroid, pose = a pure translation.

World frame: ``camera_to_world`` when camera.json gives one (up: ``up=`` or the world axis
nearest to the fitted table normal); otherwise the camera frame turned so that the table
normal is ``up`` and the camera looks toward ``-front``, with the origin on the table under
the centroid of its visible part (y-up by default: +x right, +y up, +z toward the camera).

Open6DOR V2 task folders (``task_config_new5.json``) are delegated to
:func:`vlmpose_core.open6dor.task.load_task`.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Literal, Mapping

import numpy as np

from vlmpose_core.errors import SceneError, VlmposeError
from vlmpose_core.geometry.frame import WorldFrame
from vlmpose_core.scene.model import Scene, SceneObject

PLAUSIBLE_DEPTH_M = (0.1, 10.0)
"""Median valid depth outside this range (metres) triggers a wrong-unit warning."""
SUPPORT_NAME = "table"
_IGNORED_OPTIONS = {"split"}  # scene arguments that mean nothing for an RGB-D frame
_NULLABLE = {"max_depth", "max_pixels"}


# ----------------------------------------------------------------------------- data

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


@dataclass(frozen=True)
class SegmentOptions:
    """Knobs of lifting, plane fitting, clustering and outlier removal (metres, counts).

    plane_distance : RANSAC inlier distance of the support plane, and the most the table layer
        may be thick (it is 3 robust sigmas of the plane residuals, at least 3 mm).
    plane_iterations : RANSAC iterations.
    voxel_size : grid used for plane fitting and clustering only (objects keep every point).
    dbscan_eps, dbscan_min_points : DBSCAN neighbourhood radius and core size, on that grid
        (the radius grows to 3 pixel footprints at the median depth when that is larger).
    merge_distance : small clusters this close to a big one are part of it (see
        :func:`merge_minor_clusters`).
    min_object_points : clusters with fewer lifted points are dropped (noise, specks).
    max_height : points farther than this above the plane are not objects (walls, people).
    max_depth : pixels deeper than this (metres) are ignored; None keeps all.
    max_pixels : larger frames are lifted on a regular pixel grid (every k-th row and column)
        so at most about this many points come out; mask pixels are always all kept.
        ``min_object_points`` is divided by k squared. None lifts every pixel.
    outlier : per-object filter: ``"statistical"``, ``"radius"``, ``"both"`` or ``"none"``.
    nb_neighbors, std_ratio : statistical filter (Open3D ``remove_statistical_outlier``).
    radius, min_neighbors : radius filter (Open3D ``remove_radius_outlier``).
    """

    plane_distance: float = 0.008
    plane_iterations: int = 1000
    voxel_size: float = 0.005
    dbscan_eps: float = 0.015
    dbscan_min_points: int = 4
    merge_distance: float = 0.03
    min_object_points: int = 150
    max_height: float = 1.0
    max_depth: float | None = None
    max_pixels: int | None = 400_000
    outlier: Literal["statistical", "radius", "both", "none"] = "statistical"
    nb_neighbors: int = 20
    std_ratio: float = 2.0
    radius: float = 0.01
    min_neighbors: int = 4

    def __post_init__(self) -> None:
        if self.outlier not in ("statistical", "radius", "both", "none"):
            raise VlmposeError(f"outlier filter '{self.outlier}' is not one of statistical, radius, both, none")
        for name in ("plane_distance", "voxel_size", "dbscan_eps", "merge_distance", "max_height", "radius", "std_ratio"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise VlmposeError(f"RGB-D option {name} must be a positive number of metres, got {value!r}")
        if self.max_pixels is not None and int(self.max_pixels) < 1000:
            raise VlmposeError(f"RGB-D option max_pixels must be at least 1000 (or None for every pixel), got {self.max_pixels!r}")
        for name in ("plane_iterations", "dbscan_min_points", "min_object_points", "nb_neighbors", "min_neighbors"):
            if int(getattr(self, name)) < 1:
                raise VlmposeError(f"RGB-D option {name} must be a positive count, got {getattr(self, name)!r}")

    @classmethod
    def from_options(cls, options: Mapping) -> "SegmentOptions":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(options) - known - _IGNORED_OPTIONS)
        if unknown:
            raise VlmposeError(f"unknown RGB-D option(s) {', '.join(unknown)}; valid ones: {', '.join(sorted(known))}")
        # None means "not given" except where it is a value of its own (no limit)
        return cls(**{k: v for k, v in options.items() if k in known and (v is not None or k in _NULLABLE)})


# ----------------------------------------------------------------------------- entry point

def load_rgbd(path: str | Path, *, up: str | None = None, front: str | None = None, depth_scale: float = 1000.0,
              **options) -> Scene:
    """Scene of point-cloud objects from an RGB-D frame folder (or an Open6DOR V2 task folder).

    path : folder (see the module docstring for its files).
    up, front : world axes (``"+z"`` ...); see the module docstring for the defaults.
    depth_scale : units per metre of ``depth.png`` (1000 = millimetres); unused for depth.npy.
    options : :class:`SegmentOptions` fields (``outlier="both"``, ``dbscan_eps=0.02`` ...).
    Raises :class:`SceneError` with one line naming the file and the problem.
    """
    folder = Path(path)
    if folder.is_file() and folder.name == "task_config_new5.json":
        folder = folder.parent
    if not folder.is_dir():
        raise SceneError(f"RGB-D input {folder} is not a folder; give a folder with color.png, depth.png|npy and camera.json")
    if (folder / "task_config_new5.json").is_file():
        from vlmpose_core.open6dor.task import load_task

        return load_task(folder, up=up, front=front, **options)
    opts = SegmentOptions.from_options(options)
    frame = read_frame(folder, depth_scale=depth_scale)
    return scene_from_frame(frame, up=up, front=front, options=opts)


# ----------------------------------------------------------------------------- reading

def read_frame(folder: str | Path, *, depth_scale: float = 1000.0) -> RGBDFrame:
    """Read colour, depth, camera and masks of a frame folder and check they agree."""
    folder = Path(folder)
    color_path = next((folder / n for n in ("color.png", "color.jpg", "color.jpeg") if (folder / n).is_file()), None)
    if color_path is None:
        raise SceneError(f"{folder} has no color.png or color.jpg")
    rgb = read_color(color_path)
    depth = read_depth(folder, depth_scale=depth_scale)
    if depth.shape != rgb.shape[:2]:
        raise SceneError(f"colour {color_path.name} is {_size(rgb)} but depth is {_size(depth)} (width x height); "
                         "they must be the same size (register depth to colour first)")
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
            raise SceneError(f"{png} must be a single-channel 16-bit PNG, got {raw.dtype} with shape {raw.shape}; "
                             "save depth as uint16 (e.g. millimetres) or as depth.npy in metres")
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
        raise SceneError(f"{path.parent} has no camera.json; write {{\"fx\": ..., \"fy\": ..., \"cx\": ..., \"cy\": ...}} in pixels")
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
        raise SceneError(f"{path} says the image is {w}x{h} but color/depth are {width}x{height}; "
                         "fix camera.json or give images of that size")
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
                raise SceneError(f"mask {p.relative_to(folder)} is {_size(m)} but the image is {shape[1]}x{shape[0]}; "
                                 "masks must be the size of the colour image")
            if not m.any():
                raise SceneError(f"mask {p.relative_to(folder)} is empty (no nonzero pixel); draw the object or delete the file")
            masks[p.stem] = m
        if not files:
            raise SceneError(f"{mask_dir} has no .png masks; add masks/<name>.png or remove the folder")
    labels_png = folder / "labels.png"
    if labels_png.is_file():
        if masks:
            raise SceneError(f"{folder} has both masks/ and labels.png; keep one of them")
        labels_json = folder / "labels.json"
        if not labels_json.is_file():
            raise SceneError(f"{folder} has labels.png but no labels.json; write {{\"1\": \"mug\", ...}} (id -> name)")
        try:
            names = {int(k): str(v) for k, v in json.loads(labels_json.read_text()).items()}
        except (ValueError, AttributeError, TypeError) as exc:
            raise SceneError(f"{labels_json} must map integer ids to names, e.g. {{\"1\": \"mug\"}}: {exc}") from None
        with Image.open(labels_png) as im:
            ids = np.asarray(im)
        if ids.ndim == 3:
            ids = ids[..., 0]
        if ids.shape != tuple(shape):
            raise SceneError(f"labels.png is {_size(ids)} but the image is {shape[1]}x{shape[0]}; it must be the same size")
        for i, name in sorted(names.items()):
            if i == 0:
                continue
            m = ids == i
            if not m.any():
                raise SceneError(f"labels.json names id {i} ('{name}') but labels.png has no pixel with that id; "
                                 "remove it from labels.json or fix labels.png")
            masks[name] = m
        unnamed = sorted(set(np.unique(ids).tolist()) - set(names) - {0})
        for i in unnamed:
            masks[f"object_{i}"] = ids == i
    return masks or None


def write_frame(folder: str | Path, rgb: np.ndarray, depth: np.ndarray, camera, *,
                masks: Mapping[str, np.ndarray] | None = None, depth_format: Literal["png", "npy"] = "png",
                with_pose: bool = False) -> Path:
    """Write an RGB-D frame folder that :func:`load_rgbd` reads (e.g. from a rendered view).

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
    info = {"fx": float(camera.fx), "fy": float(camera.fy), "cx": float(camera.cx), "cy": float(camera.cy),
            "width": int(camera.width), "height": int(camera.height)}
    if with_pose:
        info["camera_to_world"] = np.asarray(camera.cam_to_world, dtype=float).tolist()
    (d / "camera.json").write_text(json.dumps(info, indent=2))
    if masks:
        (d / "masks").mkdir(exist_ok=True)
        for name, m in masks.items():
            Image.fromarray(np.asarray(m, dtype=bool).astype(np.uint8) * 255).save(d / "masks" / f"{name}.png")
    return d


# ----------------------------------------------------------------------------- geometry

def lift_depth(depth: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """Back-project a depth map to camera-frame points.

    depth : (H, W) float metres along the camera z (0 = none).
    Returns (H, W, 3) float32 OpenCV camera coordinates (x right, y down, z forward), metres;
    pixels without depth give (0, 0, 0).
    """
    d = np.asarray(depth, dtype=np.float32)
    H, W = d.shape
    u = (np.arange(W, dtype=np.float32) - np.float32(intrinsics.cx)) / np.float32(intrinsics.fx)
    v = (np.arange(H, dtype=np.float32) - np.float32(intrinsics.cy)) / np.float32(intrinsics.fy)
    out = np.empty((H, W, 3), dtype=np.float32)
    out[..., 0] = d * u[None, :]
    out[..., 1] = d * v[:, None]
    out[..., 2] = d
    return out


def _o3d_cloud(points: np.ndarray):
    import open3d as o3d

    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64))
    return pc


def voxel_groups(points: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """Group points on a grid.

    points : (N, 3) float metres.  voxel : cell edge, metres.
    Returns ``centres`` (M, 3) float64 (mean of each occupied cell, in first-seen order of the
    sorted cell keys) and ``inverse`` (N,) int64 cell index of every point.
    """
    p = np.asarray(points, dtype=np.float64)
    cells = np.floor(p / voxel).astype(np.int64)
    cells -= cells.min(axis=0)
    dims = cells.max(axis=0) + 1
    key = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
    _, inverse = np.unique(key, return_inverse=True)
    counts = np.bincount(inverse).astype(np.float64)
    centres = np.stack([np.bincount(inverse, weights=p[:, k]) / counts for k in range(3)], axis=1)
    return centres, inverse


def fit_plane(points: np.ndarray, options: SegmentOptions, *, up_hint: np.ndarray | None = None,
              max_tilt_deg: float = 30.0) -> np.ndarray | None:
    """Support plane ``(a, b, c, d)`` with ``a x + b y + c z + d = 0``, unit normal, or None.

    points : (N, 3) float, any frame.  Without ``up_hint`` the largest plane (RANSAC) wins.
    With ``up_hint`` (3,) up to three RANSAC rounds (each removing the last plane's inliers)
    collect planes whose normal is within ``max_tilt_deg`` of it, and the highest along
    ``up_hint`` among those holding at least 15 % as many of ``points`` as the best-supported
    one wins (a table above a floor). Planes are refined by least squares on their inliers, normals along
    ``up_hint`` when given (else the sign is left to the caller).
    """
    import open3d as o3d

    centres, _ = voxel_groups(points, options.voxel_size)
    rest = centres
    found: list[tuple[np.ndarray, int]] = []
    for _ in range(3 if up_hint is not None else 1):
        if len(rest) < 50:
            break
        o3d.utility.random.seed(0)
        model, inliers = _o3d_cloud(rest).segment_plane(options.plane_distance, 3, options.plane_iterations)
        inliers = np.asarray(inliers, dtype=np.int64)
        if len(inliers) < 30:
            break
        plane = _refine_plane(rest[inliers], np.asarray(model, dtype=float))
        if up_hint is None:
            return plane
        if abs(float(plane[:3] @ up_hint)) >= math.cos(math.radians(max_tilt_deg)):
            found.append((plane if plane[:3] @ up_hint > 0 else -plane, len(inliers)))
        keep = np.ones(len(rest), bool)
        keep[inliers] = False
        rest = rest[keep]
    if not found:
        return None
    # support in lifted points (pixels), not grid cells: a far floor covers many cells, few pixels
    pts = np.asarray(points, dtype=np.float64)
    found = [(pl, int((np.abs(pts @ pl[:3] + pl[3]) < options.plane_distance).sum())) for pl, _ in found]
    biggest = max(n for _, n in found)
    # height of a plane along up: the point on it nearest the origin, projected on up_hint
    return max((pl for pl, n in found if n >= 0.15 * biggest), key=lambda pl: float(-pl[3] * (pl[:3] @ up_hint)))


def _refine_plane(points: np.ndarray, model: np.ndarray) -> np.ndarray:
    centre = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - centre, full_matrices=False)
    n = vt[2]
    if n @ model[:3] < 0:
        n = -n
    return np.array([*n, -float(n @ centre)])


def cluster_points(points: np.ndarray, options: SegmentOptions) -> np.ndarray:
    """DBSCAN labels (N,) int64 (-1 = noise) of ``points`` (N, 3) metres, clustered on the voxel grid."""
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    centres, inverse = voxel_groups(points, options.voxel_size)
    labels = np.asarray(_o3d_cloud(centres).cluster_dbscan(options.dbscan_eps, options.dbscan_min_points), dtype=np.int64)
    return labels[inverse]


def merge_minor_clusters(points: np.ndarray, groups: list[np.ndarray], options: SegmentOptions,
                         min_points: int) -> tuple[list[np.ndarray], int]:
    """Fold slivers into the object they belong to; returns (clusters, number dropped).

    points : (N, 3) float metres; groups : index arrays into ``points``, one per DBSCAN label.
    A group is minor when it has fewer than ``min_points`` points or under 3 % of the largest
    group's; a minor group joins the nearest major one if any of its points lies within
    ``merge_distance`` of it (e.g. a box side seen at a grazing angle), else a minor group
    under ``min_points`` is dropped and a larger one stays an object of its own.
    """
    from scipy.spatial import cKDTree

    if not groups:
        return [], 0
    largest = max(len(g) for g in groups)
    major = [g for g in groups if len(g) >= min_points and len(g) >= 0.03 * largest]
    minor = [g for g in groups if not (len(g) >= min_points and len(g) >= 0.03 * largest)]
    if not major:
        return [], len(minor)
    owner = np.concatenate([np.full(len(g), i) for i, g in enumerate(major)])
    tree = cKDTree(points[np.concatenate(major)])
    merged = [list([g]) for g in major]
    dropped = 0
    for g in minor:
        dist, idx = tree.query(points[g], k=1, distance_upper_bound=options.merge_distance)
        near = np.isfinite(dist)
        if near.any():
            merged[int(owner[idx[near][np.argmin(dist[near])]])].append(g)
        elif len(g) >= min_points:
            merged.append([g])
        else:
            dropped += 1
    return [np.sort(np.concatenate(parts)) for parts in merged], dropped


def inlier_mask(points: np.ndarray, options: SegmentOptions) -> np.ndarray:
    """(N,) bool: points kept by the configured outlier filter(s) (``points`` (N, 3) metres)."""
    keep = np.ones(len(points), dtype=bool)
    if options.outlier == "none" or len(points) < max(options.nb_neighbors, options.min_neighbors) + 1:
        return keep
    idx = np.arange(len(points))
    if options.outlier in ("statistical", "both"):
        _, ind = _o3d_cloud(points).remove_statistical_outlier(options.nb_neighbors, options.std_ratio)
        sel = np.zeros(len(points), bool)
        sel[np.asarray(ind, dtype=np.int64)] = True
        keep &= sel
    if options.outlier in ("radius", "both"):
        sub = idx[keep]
        _, ind = _o3d_cloud(points[sub]).remove_radius_outlier(options.min_neighbors, options.radius)
        sel = np.zeros(len(points), bool)
        sel[sub[np.asarray(ind, dtype=np.int64)]] = True
        keep &= sel
    return keep


def _rotation_to_frame(up_cam: np.ndarray, front_cam: np.ndarray, frame: WorldFrame) -> np.ndarray:
    """(3, 3) rotation taking camera coordinates to world: up_cam -> frame.up, front_cam -> frame.front."""
    right_cam = np.cross(up_cam, front_cam)
    src = np.stack([right_cam, up_cam, front_cam])          # rows: camera-frame basis
    dst = np.stack([frame.right_vec, frame.up_vec, frame.front_vec], axis=1)  # columns: world axes
    return dst @ src


def table_frame_transform(plane_cam: np.ndarray | None, frame: WorldFrame, origin_cam: np.ndarray) -> np.ndarray:
    """(4, 4) OpenCV camera -> world when no camera_to_world is given.

    plane_cam : (4,) plane in camera coordinates (normal toward the camera) or None (no table:
        the camera's -y is up).  origin_cam : (3,) camera-frame point that becomes the origin
        (projected onto the plane when there is one).
    """
    if plane_cam is None:
        up_cam = np.array([0.0, -1.0, 0.0])
    else:
        up_cam = plane_cam[:3] / np.linalg.norm(plane_cam[:3])
    forward = np.array([0.0, 0.0, 1.0])
    front_cam = -(forward - (forward @ up_cam) * up_cam)
    if np.linalg.norm(front_cam) < 1e-6:  # looking straight down: the image bottom is front
        front_cam = np.array([0.0, 1.0, 0.0]) - (np.array([0.0, 1.0, 0.0]) @ up_cam) * up_cam
    front_cam /= np.linalg.norm(front_cam)
    o = np.asarray(origin_cam, dtype=float)
    if plane_cam is not None:
        o = o - (plane_cam[:3] @ o + plane_cam[3]) * up_cam
    R = _rotation_to_frame(up_cam, front_cam, frame)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ o
    return T


# ----------------------------------------------------------------------------- the scene

def scene_from_frame(frame: RGBDFrame, *, up: str | None = None, front: str | None = None,
                     options: SegmentOptions | None = None, warnings: list[str] | None = None) -> Scene:
    """Lift, segment and clean an :class:`RGBDFrame` into a :class:`Scene` of points objects.

    up, front : world axes; see the module docstring for the defaults.
    warnings : messages to carry into ``scene.warnings`` (e.g. from the caller's reading).
    """
    opts = options or SegmentOptions()
    warn: list[str] = list(warnings or [])
    depth = frame.depth
    valid = depth > 0
    if opts.max_depth is not None:
        valid &= depth <= opts.max_depth
    if not valid.any():
        raise SceneError(f"no pixel of {frame.source or 'the frame'} has valid depth within max_depth={opts.max_depth} m")
    d = depth[valid]
    lo, med, hi = float(d.min()), float(np.median(d)), float(d.max())
    if not PLAUSIBLE_DEPTH_M[0] <= med <= PLAUSIBLE_DEPTH_M[1]:
        warn.append(f"depth looks like the wrong unit: valid depth ranges {lo:.4g}-{hi:.4g} m (median {med:.4g} m), "
                    f"expected a median within {PLAUSIBLE_DEPTH_M[0]}-{PLAUSIBLE_DEPTH_M[1]} m; depth.npy must be metres, "
                    "depth.png uses depth_scale units per metre (1000 = mm)")
    cam_pts = lift_depth(depth, frame.intrinsics)
    masks = frame.masks
    if masks:
        for name, m in masks.items():
            if m.shape != depth.shape:
                raise SceneError(f"mask '{name}' is {_size(m)} but the depth is {_size(depth)}")
            if not (m & valid).any():
                raise SceneError(f"mask '{name}' covers no pixel with valid depth; check the mask and the depth map")
    stride = 1
    if opts.max_pixels and depth.size > opts.max_pixels:
        stride = int(math.ceil(math.sqrt(depth.size / opts.max_pixels)))
        keep_px = np.zeros_like(valid)
        keep_px[::stride, ::stride] = True
        for m in (masks or {}).values():
            keep_px |= m
        valid &= keep_px
    min_points = max(10, opts.min_object_points // (stride * stride))
    world_frame, to_world, pts_all, plane = _place_in_world(frame, cam_pts[valid], masks, valid, up, front, opts, warn)
    colors = frame.rgb[valid]
    height = pts_all @ plane[:3] + plane[3] if plane is not None else None
    band = _plane_band(height, opts) if height is not None else opts.plane_distance

    objects: list[SceneObject] = []
    if masks:
        mask_ids = {name: m[valid] for name, m in masks.items()}
        in_any = np.zeros(len(pts_all), bool)
        for name, sel in mask_ids.items():
            in_any |= sel
        for name in sorted(mask_ids):
            sel = np.flatnonzero(mask_ids[name])
            obj = _make_object(name, pts_all[sel], colors[sel], opts, source=f"mask:{name}")
            if obj is None:
                raise SceneError(f"mask '{name}' has too few points with valid depth after outlier removal; "
                                 "check the mask and the depth map")
            objects.append(obj)
        support_sel = (~in_any) & (np.abs(height) < band) if height is not None else None
    else:
        if height is None:
            candidates = np.arange(len(pts_all))
            warn.append("without a support plane the whole frame is clustered into objects")
        else:
            candidates = np.flatnonzero((height > band) & (height < opts.max_height))
        # DBSCAN radius: never below 3 pixel footprints at the median depth (coarse or strided frames)
        footprint = med * stride / min(frame.intrinsics.fx, frame.intrinsics.fy)
        cluster_opts = replace(opts, dbscan_eps=max(opts.dbscan_eps, 3.0 * footprint))
        labels = cluster_points(pts_all[candidates], cluster_opts)
        groups = [candidates[labels == lab] for lab in range(int(labels.max()) + 1 if len(labels) else 0)]
        clusters, dropped = merge_minor_clusters(pts_all, groups, opts, min_points)
        if not clusters:
            warn.append("no object was found above the support plane; try a larger dbscan_eps or a smaller "
                        "min_object_points, or give masks")
        order = _left_to_right(pts_all, clusters, world_frame)
        for k, i in enumerate(order, start=1):
            sel = clusters[i]
            obj = _make_object(f"object_{k}", pts_all[sel], colors[sel], opts, source="cluster")
            if obj is not None:
                objects.append(obj)
        if dropped:
            warn.append(f"{dropped} small cluster(s) under {min_points} points were dropped as noise")
        support_sel = np.abs(height) < band if height is not None else None
    if support_sel is not None and support_sel.any():
        name = SUPPORT_NAME if SUPPORT_NAME not in {o.name for o in objects} else "support_plane"
        sel = np.flatnonzero(support_sel)
        centre = pts_all[sel].mean(axis=0)
        objects.append(SceneObject(name=name, kind="points", pose=_translation(centre),
                                   points=(pts_all[sel] - centre).astype(np.float32),
                                   point_colors=colors[sel].astype(np.uint8), scenery=True,
                                   extras={"source": "plane", "plane": plane.tolist()}))
    if not any(not o.scenery for o in objects):
        warn.append("the scene has no movable object")
    scene = Scene(objects=objects, frame=world_frame, source=frame.source, warnings=warn)
    scene.metadata["rgbd"] = {
        "intrinsics": frame.intrinsics.to_json(),
        "camera_to_world": to_world.tolist(),
        "camera": {**frame.intrinsics.to_json(), "cam_to_world": to_world.tolist()},
        "plane": None if plane is None else [float(x) for x in plane],
        "segmentation": "masks" if masks else "plane+dbscan",
        "depth_range_m": [lo, hi],
        "pixel_stride": stride,
        "table_band_m": band,
        "options": asdict(opts),
    }
    return scene


def _place_in_world(frame: RGBDFrame, cam_valid: np.ndarray, masks, valid: np.ndarray, up, front,
                    opts: SegmentOptions, warn: list[str]):
    """World frame, camera->world (4, 4), world points (N, 3) and support plane (4,) | None.

    The plane is fitted on the pixels outside every mask; its normal points toward the camera.
    """
    c2w = frame.camera_to_world
    if c2w is not None:
        world_frame = WorldFrame.from_spec(up, front) if (up or front) else None
        pts_all = _apply(c2w, cam_valid)
        cam_centre = c2w[:3, 3]
        hint = world_frame.up_vec if world_frame else None
        fit_src = pts_all if not masks else pts_all[~_any_mask(masks, valid)]
        plane = fit_plane(fit_src, opts, up_hint=hint) if len(fit_src) >= 50 else None
        if plane is not None and plane[:3] @ cam_centre + plane[3] < 0:  # normal toward the camera
            plane = -plane
        if world_frame is None:
            i = int(np.argmax(np.abs(plane[:3]))) if plane is not None else 2
            if plane is not None and abs(plane[i]) > math.cos(math.radians(30)):
                world_frame = WorldFrame.from_spec(("+" if plane[i] > 0 else "-") + "xyz"[i], None)
            else:
                world_frame = WorldFrame.from_spec("+z")
                warn.append("no table plane aligned with a world axis was found; assuming +z is up")
        to_world = np.array(c2w, dtype=float)
    else:
        world_frame = WorldFrame.from_spec(up, front)
        fit_src = cam_valid if not masks else cam_valid[~_any_mask(masks, valid)]
        plane_cam = fit_plane(fit_src, opts) if len(fit_src) >= 50 else None
        if plane_cam is not None and plane_cam[3] < 0:  # camera (origin) on the positive side
            plane_cam = -plane_cam
        if plane_cam is None:
            warn.append("no support plane was found; the world up is the camera's image-up direction")
            origin = np.median(cam_valid, axis=0)
        else:
            near = np.abs(fit_src @ plane_cam[:3] + plane_cam[3]) < opts.plane_distance
            origin = fit_src[near].mean(axis=0) if near.any() else np.median(fit_src, axis=0)
        to_world = table_frame_transform(plane_cam, world_frame, origin)
        pts_all = _apply(to_world, cam_valid)
        cam_centre = to_world[:3, 3]
        plane = None if plane_cam is None else _transform_plane(plane_cam, to_world)
    if plane is not None and plane[:3] @ cam_centre + plane[3] < 0:
        plane = -plane
    return world_frame, to_world, pts_all, plane


def camera_of(scene: Scene):
    """The :class:`vlmpose_core.geometry.camera.Camera` of an RGB-D scene's input frame (its original view)."""
    from vlmpose_core.geometry.camera import Camera

    if "rgbd" not in scene.metadata:
        raise VlmposeError("this scene did not come from an RGB-D frame; it has no input camera")
    return Camera.from_json(scene.metadata["rgbd"]["camera"])


def _plane_band(height: np.ndarray, opts: SegmentOptions) -> float:
    """Half-thickness (metres) of the table layer: 3 robust sigmas of the plane's residuals,
    between 3 mm and ``plane_distance`` (thin objects such as cutlery stay objects on clean depth)."""
    near = np.abs(height) < opts.plane_distance
    if near.sum() < 100:
        return opts.plane_distance
    r = height[near]
    sigma = 1.4826 * float(np.median(np.abs(r - np.median(r))))
    return float(np.clip(3.0 * sigma, min(0.003, opts.plane_distance), opts.plane_distance))


def _make_object(name: str, points: np.ndarray, colors: np.ndarray, opts: SegmentOptions, *,
                 source: str) -> SceneObject | None:
    keep = inlier_mask(points, opts)
    pts, cols = points[keep], colors[keep]
    if len(pts) < 3:
        return None
    centre = pts.mean(axis=0)
    return SceneObject(name=name, kind="points", pose=_translation(centre), points=(pts - centre).astype(np.float32),
                       point_colors=np.asarray(cols, dtype=np.uint8), scenery=False,
                       extras={"source": source, "outliers_removed": int((~keep).sum())})


def _left_to_right(points: np.ndarray, clusters: list[np.ndarray], frame: WorldFrame) -> list[int]:
    """Cluster indices sorted by world 'right' coordinate of their centroids, then by 'front'."""
    keys = []
    for i, sel in enumerate(clusters):
        c = points[sel].mean(axis=0)
        keys.append((round(float(c @ frame.right_vec), 4), round(float(c @ frame.front_vec), 4), i))
    return [k[2] for k in sorted(keys)]


def _any_mask(masks: Mapping[str, np.ndarray], valid: np.ndarray) -> np.ndarray:
    out = np.zeros(int(valid.sum()), bool)
    for m in masks.values():
        out |= m[valid]
    return out


def _apply(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    return (np.asarray(pts, dtype=np.float64) @ T[:3, :3].T + T[:3, 3])


def _transform_plane(plane: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Plane (4,) in frame A -> frame B for the rigid ``T`` (A -> B)."""
    n = T[:3, :3] @ plane[:3]
    point = -plane[3] * plane[:3]
    point_b = T[:3, :3] @ point + T[:3, 3]
    return np.array([*n, -float(n @ point_b)])


def _translation(t: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = t
    return m


def _size(a: np.ndarray) -> str:
    return f"{a.shape[1]}x{a.shape[0]}"

