"""Segmenting lifted RGB-D points: the support plane (RANSAC), objects (DBSCAN) and outliers.

:class:`SegmentOptions` holds every knob (metres, counts). :func:`fit_plane` finds the
support plane (Open3D ``segment_plane``), :func:`plane_band` how thick its layer is,
:func:`cluster_points` groups what is above it (Open3D ``cluster_dbscan`` on a voxel grid),
:func:`merge_minor_clusters` folds slivers into their objects and :func:`inlier_mask` removes
each object's outliers (statistical and/or radius filter).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Literal, Mapping

import numpy as np

from vlmpose_core.errors import VlmposeError

_IGNORED_OPTIONS = {"split"}  # scene arguments that mean nothing for an RGB-D frame
_NULLABLE = {"max_depth", "max_pixels"}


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
        for name in (
            "plane_distance",
            "voxel_size",
            "dbscan_eps",
            "merge_distance",
            "max_height",
            "radius",
            "std_ratio",
        ):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise VlmposeError(f"RGB-D option {name} must be a positive number of metres, got {value!r}")
        if self.max_pixels is not None and int(self.max_pixels) < 1000:
            raise VlmposeError(
                f"RGB-D option max_pixels must be at least 1000 (or None for every pixel), got {self.max_pixels!r}"
            )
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


def fit_plane(
    points: np.ndarray, options: SegmentOptions, *, up_hint: np.ndarray | None = None, max_tilt_deg: float = 30.0
) -> np.ndarray | None:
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
    labels = np.asarray(
        _o3d_cloud(centres).cluster_dbscan(options.dbscan_eps, options.dbscan_min_points), dtype=np.int64
    )
    return labels[inverse]


def merge_minor_clusters(
    points: np.ndarray, groups: list[np.ndarray], options: SegmentOptions, min_points: int
) -> tuple[list[np.ndarray], int]:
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


def plane_band(height: np.ndarray, opts: SegmentOptions) -> float:
    """Half-thickness (metres) of the table layer: 3 robust sigmas of the plane's residuals,
    between 3 mm and ``plane_distance`` (thin objects such as cutlery stay objects on clean depth)."""
    near = np.abs(height) < opts.plane_distance
    if near.sum() < 100:
        return opts.plane_distance
    r = height[near]
    sigma = 1.4826 * float(np.median(np.abs(r - np.median(r))))
    return float(np.clip(3.0 * sigma, min(0.003, opts.plane_distance), opts.plane_distance))
