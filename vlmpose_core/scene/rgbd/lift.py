"""From an RGB-D frame to a scene: depth to camera points, the world frame, the objects.

:func:`lift_depth` back-projects the depth through the intrinsics. :func:`scene_from_frame`
places the points in a world frame, takes the support plane as a scenery points object
``table`` and the objects from the masks or, without masks, by clustering what is above the
plane (named ``object_1``, ``object_2`` ... from left to right); each object loses its
outliers and is stored in its own frame: points centred on their centroid, pose = a pure
translation. Table points that are an object's bottom rim go to the object, and the table is
filled where the objects hid it (:mod:`.fill`), so a moved object leaves table behind.

World frame: ``camera_to_world`` when camera.json gives one (up: ``up=`` or the world axis
nearest to the fitted table normal); otherwise the camera frame turned so that the table
normal is ``up`` and the camera looks toward ``-front``, with the origin on the table under
the centroid of its visible part (y-up by default: +x right, +y up, +z toward the camera).
"""

from __future__ import annotations

import math
from dataclasses import asdict, replace
from typing import Mapping

import numpy as np

from vlmpose_core.errors import SceneError, VlmposeError
from vlmpose_core.geometry.camera import Camera
from vlmpose_core.geometry.frame import WorldFrame
from vlmpose_core.scene.model import Scene, SceneObject
from vlmpose_core.scene.rgbd.capture import Intrinsics, RGBDFrame, size_text
from vlmpose_core.scene.rgbd.fill import claim_rim_points, fill_hidden_plane, plane_grid
from vlmpose_core.scene.rgbd.segment import (
    SegmentOptions,
    cluster_points,
    fit_plane,
    inlier_mask,
    merge_minor_clusters,
    plane_band,
)

PLAUSIBLE_DEPTH_M = (0.1, 10.0)
"""Median valid depth outside this range (metres) triggers a wrong-unit warning."""
SUPPORT_NAME = "table"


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


def _rotation_to_frame(up_cam: np.ndarray, front_cam: np.ndarray, frame: WorldFrame) -> np.ndarray:
    """(3, 3) rotation taking camera coordinates to world: up_cam -> frame.up, front_cam -> frame.front."""
    right_cam = np.cross(up_cam, front_cam)
    src = np.stack([right_cam, up_cam, front_cam])  # rows: camera-frame basis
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


def scene_from_frame(
    frame: RGBDFrame,
    *,
    up: str | None = None,
    front: str | None = None,
    options: SegmentOptions | None = None,
    warnings: list[str] | None = None,
) -> Scene:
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
        raise SceneError(
            f"no pixel of {frame.source or 'the frame'} has valid depth within max_depth={opts.max_depth} m"
        )
    d = depth[valid]
    lo, med, hi = float(d.min()), float(np.median(d)), float(d.max())
    if not PLAUSIBLE_DEPTH_M[0] <= med <= PLAUSIBLE_DEPTH_M[1]:
        warn.append(
            f"depth looks like the wrong unit: valid depth ranges {lo:.4g}-{hi:.4g} m (median {med:.4g} m), "
            f"expected a median within {PLAUSIBLE_DEPTH_M[0]}-{PLAUSIBLE_DEPTH_M[1]} m; depth.npy must be metres, "
            "depth.png uses depth_scale units per metre (1000 = mm)"
        )
    cam_pts = lift_depth(depth, frame.intrinsics)
    masks = frame.masks
    if masks:
        for name, m in masks.items():
            if m.shape != depth.shape:
                raise SceneError(f"mask '{name}' is {size_text(m)} but the depth is {size_text(depth)}")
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
    band = plane_band(height, opts) if height is not None else opts.plane_distance

    footprint = med * stride / min(frame.intrinsics.fx, frame.intrinsics.fy)  # metres between lifted pixels
    groups: list[tuple[str, np.ndarray, str]] = []  # (name, point indices, source) of each object
    if masks:
        mask_ids = {name: m[valid] for name, m in masks.items()}
        in_any = np.zeros(len(pts_all), bool)
        for name, sel in mask_ids.items():
            in_any |= sel
        groups = [(name, np.flatnonzero(mask_ids[name]), f"mask:{name}") for name in sorted(mask_ids)]
        support_sel = (~in_any) & (np.abs(height) < band) if height is not None else None
    else:
        if height is None:
            candidates = np.arange(len(pts_all))
            warn.append("without a support plane the whole frame is clustered into objects")
        else:
            candidates = np.flatnonzero((height > band) & (height < opts.max_height))
        # DBSCAN radius: never below 3 pixel footprints at the median depth (coarse or strided frames)
        cluster_opts = replace(opts, dbscan_eps=max(opts.dbscan_eps, 3.0 * footprint))
        labels = cluster_points(pts_all[candidates], cluster_opts)
        clusters_found = [candidates[labels == lab] for lab in range(int(labels.max()) + 1 if len(labels) else 0)]
        clusters, dropped = merge_minor_clusters(pts_all, clusters_found, opts, min_points)
        if not clusters:
            warn.append(
                "no object was found above the support plane; try a larger dbscan_eps or a smaller "
                "min_object_points, or give masks"
            )
        groups = [
            (f"object_{k}", clusters[i], "cluster")
            for k, i in enumerate(_left_to_right(pts_all, clusters, world_frame), start=1)
        ]
        if dropped:
            warn.append(f"{dropped} small cluster(s) under {min_points} points were dropped as noise")
        support_sel = np.abs(height) < band if height is not None else None
    support = np.flatnonzero(support_sel) if support_sel is not None else np.zeros(0, int)
    fill_pts, fill_cols = np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    if plane is not None and len(support) >= 3:
        grid = plane_grid(plane, pts_all[support], 1.5 * footprint)
        claimed, support = claim_rim_points(pts_all, colors, [sel for _, sel, _ in groups], support, grid)
        groups = [(name, sel, source) for (name, _, source), sel in zip(groups, claimed)]
        fill_pts, fill_cols = fill_hidden_plane(pts_all, colors, support, claimed, grid)
    objects: list[SceneObject] = []
    for name, sel, source in groups:
        obj = _make_object(name, pts_all[sel], colors[sel], opts, source=source)
        if obj is None and masks:
            raise SceneError(
                f"mask '{name}' has too few points with valid depth after outlier removal; "
                "check the mask and the depth map"
            )
        if obj is not None:
            objects.append(obj)
    if len(support):
        name = SUPPORT_NAME if SUPPORT_NAME not in {o.name for o in objects} else "support_plane"
        table_pts = np.concatenate([pts_all[support], fill_pts])
        centre = table_pts.mean(axis=0)
        objects.append(
            SceneObject(
                name=name,
                kind="points",
                pose=_translation(centre),
                points=(table_pts - centre).astype(np.float32),
                point_colors=np.concatenate([colors[support], fill_cols]).astype(np.uint8),
                scenery=True,
                extras={"source": "plane", "plane": plane.tolist(), "hidden_points_filled": int(len(fill_pts))},
            )
        )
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


def _place_in_world(
    frame: RGBDFrame, cam_valid: np.ndarray, masks, valid: np.ndarray, up, front, opts: SegmentOptions, warn: list[str]
):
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


def camera_of(scene: Scene) -> Camera:
    """The :class:`~vlmpose_core.geometry.camera.Camera` of an RGB-D scene's input frame (its original view)."""
    if "rgbd" not in scene.metadata:
        raise VlmposeError("this scene did not come from an RGB-D frame; it has no input camera")
    return Camera.from_json(scene.metadata["rgbd"]["camera"])


def _make_object(
    name: str, points: np.ndarray, colors: np.ndarray, opts: SegmentOptions, *, source: str
) -> SceneObject | None:
    keep = inlier_mask(points, opts)
    pts, cols = points[keep], colors[keep]
    if len(pts) < 3:
        return None
    centre = pts.mean(axis=0)
    return SceneObject(
        name=name,
        kind="points",
        pose=_translation(centre),
        points=(pts - centre).astype(np.float32),
        point_colors=np.asarray(cols, dtype=np.uint8),
        scenery=False,
        extras={"source": source, "outliers_removed": int((~keep).sum())},
    )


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
    return np.asarray(pts, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]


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
