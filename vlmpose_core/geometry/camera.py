"""Pinhole cameras: intrinsics, extrinsics, projection (scene-free camera maths).

Cameras follow the OpenCV convention: camera x right, y down, z forward; ``cam_to_world``
is (4, 4) float64 in metres; intrinsics are in pixels, and the pixel in row ``r``,
column ``c`` is centred at ``(u, v) = (c, r)``, so ``round(uv)`` picks the pixel a point
falls in. ``cameras.json`` stores a list of :meth:`Camera.to_json` dicts. The cameras that
frame a scene's objects (the orbit views) are built by the render layer.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np
from numpy.typing import ArrayLike

from vlmpose_core.errors import VlmposeError


def intrinsics_from_lens(
    lens_mm: float = 70.0, sensor_mm: float = 36.0, width: int = 1024, height: int = 1024
) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) in pixels for a 35 mm-style camera: focal length from lens and sensor width.

    Square pixels; the principal point is the image centre, ``((W - 1) / 2, (H - 1) / 2)``.
    """
    if lens_mm <= 0 or sensor_mm <= 0 or width <= 0 or height <= 0:
        raise VlmposeError(f"lens {lens_mm} mm, sensor {sensor_mm} mm and image {width}x{height} must all be positive")
    f = float(lens_mm) / float(sensor_mm) * float(width)
    return f, f, (width - 1) / 2.0, (height - 1) / 2.0


@dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole camera; ``cam_to_world`` (4, 4) float64, OpenCV axes (x right, y down, z forward)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    cam_to_world: np.ndarray

    def __post_init__(self) -> None:
        m = np.array(self.cam_to_world, dtype=float)
        if m.shape != (4, 4) or not np.isfinite(m).all():
            raise VlmposeError(f"camera cam_to_world must be a finite 4x4 matrix, got shape {m.shape}")
        m.setflags(write=False)
        object.__setattr__(self, "cam_to_world", m)
        if self.width <= 0 or self.height <= 0 or self.fx <= 0 or self.fy <= 0:
            raise VlmposeError(
                f"camera size {self.width}x{self.height} and focal lengths {self.fx}, {self.fy} must be positive"
            )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Camera):
            return NotImplemented
        return self.to_json() == other.to_json()

    def __hash__(self) -> int:
        return hash((self.width, self.height, self.fx, self.fy, self.cx, self.cy, self.cam_to_world.tobytes()))

    @property
    def position(self) -> np.ndarray:
        """(3,) camera centre in world metres."""
        return self.cam_to_world[:3, 3].copy()

    @property
    def world_to_cam(self) -> np.ndarray:
        """(4, 4) float64 inverse of ``cam_to_world``."""
        return np.linalg.inv(self.cam_to_world)

    @property
    def K(self) -> np.ndarray:
        """(3, 3) intrinsic matrix in pixels."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points to pixels.

        points_world : (N, 3) float, world metres.
        Returns ``uv`` (N, 2) float64 pixels (u right, v down; pixel (r, c) centred at (c, r))
        and ``depth`` (N,) float64 metres along the camera z (<= 0 means behind the camera).
        """
        p = np.asarray(points_world, dtype=float).reshape(-1, 3)
        w2c = self.world_to_cam
        pc = p @ w2c[:3, :3].T + w2c[:3, 3]
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            safe = np.where(np.abs(z) < 1e-12, 1e-12, z)
            uv = np.stack([self.fx * pc[:, 0] / safe + self.cx, self.fy * pc[:, 1] / safe + self.cy], axis=1)
        return uv, z

    def to_json(self) -> dict:
        return {
            "width": int(self.width),
            "height": int(self.height),
            "fx": float(self.fx),
            "fy": float(self.fy),
            "cx": float(self.cx),
            "cy": float(self.cy),
            "cam_to_world": self.cam_to_world.tolist(),
        }

    @classmethod
    def from_json(cls, data: Mapping) -> "Camera":
        try:
            return cls(
                int(data["width"]),
                int(data["height"]),
                float(data["fx"]),
                float(data["fy"]),
                float(data["cx"]),
                float(data["cy"]),
                np.asarray(data["cam_to_world"], dtype=float),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise VlmposeError(
                f"camera entry is not valid (needs width, height, fx, fy, cx, cy, cam_to_world): {exc}"
            ) from None

    @classmethod
    def look_at(
        cls,
        eye: ArrayLike,
        target: ArrayLike,
        up: ArrayLike = (0.0, 1.0, 0.0),
        *,
        width: int = 1024,
        height: int = 1024,
        lens_mm: float = 70.0,
        sensor_mm: float = 36.0,
        fx: float | None = None,
        fy: float | None = None,
        cx: float | None = None,
        cy: float | None = None,
        hfov_deg: float | None = None,
    ) -> "Camera":
        """Camera at ``eye`` (3,) looking at ``target`` (3,), image-up along world ``up`` (3,).

        Intrinsics come from ``fx``/``fy``/``cx``/``cy`` when given, else from a horizontal
        field of view ``hfov_deg``, else from ``lens_mm`` and ``sensor_mm``.
        """
        eye_v, target_v, up_v = (np.asarray(a, dtype=float).reshape(3) for a in (eye, target, up))
        z = target_v - eye_v
        if np.linalg.norm(z) < 1e-12:
            raise VlmposeError("camera eye and target are the same point")
        z /= np.linalg.norm(z)
        x = np.cross(z, up_v)
        if np.linalg.norm(x) < 1e-9:  # looking along up: pick any perpendicular
            x = np.cross(z, np.roll(up_v, 1))
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, eye_v
        if hfov_deg is not None:
            f0 = (width / 2.0) / np.tan(np.deg2rad(hfov_deg) / 2.0)
            dfx, dfy, dcx, dcy = f0, f0, (width - 1) / 2.0, (height - 1) / 2.0
        else:
            dfx, dfy, dcx, dcy = intrinsics_from_lens(lens_mm, sensor_mm, width, height)
        return cls(
            int(width),
            int(height),
            float(fx or dfx),
            float(fy or fx or dfy),
            float(dcx if cx is None else cx),
            float(dcy if cy is None else cy),
            m,
        )


def aabb_corners(box: np.ndarray) -> np.ndarray:
    """The 8 corners of an axis-aligned box: (2, 3) [min, max] -> (8, 3), same units."""
    lo, hi = box
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
