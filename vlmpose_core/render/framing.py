"""Cameras that frame a scene's objects: the orbit views the VLM's images are rendered from."""

from __future__ import annotations

import dataclasses
from typing import Iterable

import numpy as np

from vlmpose_core.errors import VlmposeError
from vlmpose_core.geometry.camera import Camera, aabb_corners, intrinsics_from_lens
from vlmpose_core.scene.model import Poses, Scene

VIEWS = 10
"""Orbit views of a scene by default (the method's K), the loop's default too."""
SIZE_PX = 1024
"""Side of a square view in pixels by default, the loop's default too."""
ELEVATION_DEG = 20.0
"""Orbit cameras' elevation above the scene's horizontal plane by default (degrees), the loop's default too."""


def orbit_cameras(
    scene: Scene,
    focus_names: Iterable[str] | None = None,
    *,
    poses: Poses | None = None,
    n_views: int = VIEWS,
    size: int = SIZE_PX,
    elevation_deg: float = ELEVATION_DEG,
    lens_mm: float = 70.0,
    sensor_mm: float = 36.0,
    distance_factor: float = 2.0,
    azimuth0_deg: float = 0.0,
    margin_px: float = 2.0,
) -> list[Camera]:
    """``n_views`` cameras equally spaced on a circle around the AABB centre of the focus objects.

    The circle lies in the scene's world frame: elevation is measured from the plane
    normal to ``scene.frame.up``, view 1 (azimuth ``azimuth0_deg``) looks from the frame's
    front, and later views go round toward the right. The distance is
    ``distance_factor`` x the AABB diagonal, increased until every focus object's
    projected AABB corners lie at least ``margin_px`` inside every image.
    ``focus_names`` None or empty means all non-scenery objects (all objects if none).
    """
    if n_views < 1:
        raise VlmposeError(f"the number of views must be at least 1, got {n_views}")
    if size < 16:
        raise VlmposeError(f"image size must be at least 16 pixels, got {size}")
    names = list(focus_names or []) or scene.movable_names or scene.names
    scene.check_names(names)
    boxes = [scene[n].world_aabb(scene.pose_of(n, poses)) for n in names]
    corners = np.concatenate([aabb_corners(b) for b in boxes])
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    centre = (lo + hi) / 2.0
    diag = max(float(np.linalg.norm(hi - lo)), 1e-3)
    up, front, right = scene.frame.up_vec, scene.frame.front_vec, scene.frame.right_vec
    el = np.deg2rad(elevation_deg)
    fx, fy, cx, cy = intrinsics_from_lens(lens_mm, sensor_mm, size, size)
    cams: list[Camera] = []
    for k in range(n_views):
        az = np.deg2rad(azimuth0_deg + 360.0 * k / n_views)
        direction = np.cos(el) * (np.cos(az) * front + np.sin(az) * right) + np.sin(el) * up
        dist = distance_factor * diag
        for _ in range(60):
            cam = Camera.look_at(
                centre + dist * direction, centre, up, width=size, height=size, fx=fx, fy=fy, cx=cx, cy=cy
            )
            uv, z = cam.project(corners)
            inside = (
                (z > 0).all()
                and (uv >= margin_px).all()
                and (uv[:, 0] <= size - 1 - margin_px).all()
                and (uv[:, 1] <= size - 1 - margin_px).all()
            )
            if inside:
                break
            dist *= 1.08
        cams.append(cam)
    return cams


def pull_back_to_fit(camera: Camera, points: np.ndarray, margin_px: float) -> Camera:
    """``camera`` moved back along its own optical axis (same direction, same image centre line)
    until every world point of ``points`` (N, 3) projects at least ``margin_px`` inside the image;
    ``camera`` itself when they already do."""
    forward = camera.cam_to_world[:3, 2]
    step = max(float(np.linalg.norm(points - camera.position, axis=1).max()), 1e-3) * 0.08
    out = camera
    for _ in range(80):
        uv, z = out.project(points)
        if (
            (z > 0).all()
            and (uv >= margin_px).all()
            and (uv[:, 0] <= out.width - 1 - margin_px).all()
            and (uv[:, 1] <= out.height - 1 - margin_px).all()
        ):
            return out
        pose = out.cam_to_world.copy()
        pose[:3, 3] -= forward * step
        out = Camera(width=out.width, height=out.height, fx=out.fx, fy=out.fy, cx=out.cx, cy=out.cy, cam_to_world=pose)
    return out


def _fits(camera: Camera, points: np.ndarray, margin_px: float, corner: tuple[float, float]) -> bool:
    uv, z = camera.project(points)
    under_corner = (uv[:, 0] < corner[0] + margin_px) & (uv[:, 1] < corner[1] + margin_px)
    return bool(
        (z > 0).all()
        and (uv >= margin_px).all()
        and not under_corner.any()
        and (uv[:, 0] <= camera.width - 1 - margin_px).all()
        and (uv[:, 1] <= camera.height - 1 - margin_px).all()
    )


def close_up(camera: Camera, points: np.ndarray, margin_px: float, corner: tuple[float, float] = (0.0, 0.0)) -> Camera:
    """A camera looking the same way as ``camera`` at the centre of ``points`` (N, 3), as close as it can
    be with every point at least ``margin_px`` inside the image and away from the top-left ``corner``
    (right, bottom pixel: where the caption is): the close-up of a target and its arrows."""
    forward = camera.cam_to_world[:3, 2]
    lo, hi = points.min(axis=0), points.max(axis=0)
    centre = (lo + hi) / 2.0

    def at(distance: float) -> Camera:
        pose = camera.cam_to_world.copy()
        pose[:3, 3] = centre - forward * distance
        return dataclasses.replace(camera, cam_to_world=pose)

    near, far = 1e-4, max(float(np.linalg.norm(hi - lo)), 1e-3)
    while not _fits(at(far), points, margin_px, corner):
        far *= 2.0
        if far > 1e6:
            return camera
    for _ in range(40):
        mid = (near + far) / 2.0
        near, far = (near, mid) if _fits(at(mid), points, margin_px, corner) else (mid, far)
    return at(far)


def top_camera(
    scene: Scene,
    focus_names: Iterable[str],
    *,
    poses: Poses | None = None,
    size: int = SIZE_PX,
    lens_mm: float = 70.0,
    sensor_mm: float = 36.0,
    margin_px: float = 2.0,
) -> Camera:
    """A camera straight above the focus objects looking down, the scene's front at the bottom of the
    image and its right on the right, as close as fits every focus object's box (the top-down view)."""
    names = list(focus_names) or scene.movable_names or scene.names
    corners = np.concatenate([aabb_corners(scene[n].world_aabb(scene.pose_of(n, poses))) for n in names])
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    centre = (lo + hi) / 2.0
    diag = max(float(np.linalg.norm(hi - lo)), 1e-3)
    up, front = scene.frame.up_vec, scene.frame.front_vec
    fx, fy, cx, cy = intrinsics_from_lens(lens_mm, sensor_mm, size, size)
    cam = Camera.look_at(centre + up * diag, centre, -front, width=size, height=size, fx=fx, fy=fy, cx=cx, cy=cy)
    return pull_back_to_fit(cam, corners, margin_px)
