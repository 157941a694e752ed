"""The pose-update equations (paper Eq. 4 and Eq. 5); the only place they live.

Poses are (4, 4) float64 object->world matrices in metres. Angles are degrees only in
the action types that come from a model; everything here converts immediately.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

AxisName = Literal["x", "y", "z"]


def axis_length(extents: np.ndarray) -> float:
    """Unit length L of the overlay axes (Eq. 4).

    extents : (3,) float
        Edge lengths B of the target's world AABB at the start of the session, metres.

    ``L = min(B)`` if ``2 min(B) <= max(B)``, else ``min(B) / 2``.

    A flat object (an edge below ``FLAT_RATIO`` x the longest, e.g. a sheet of paper) has
    that edge left out of ``min(B)``, so L stays a usable step. ValueError when no edge
    is positive or one is not finite.
    """
    b = np.asarray(extents, dtype=float).reshape(3)
    edge, half = axis_length_edge(b)
    return float(b[edge]) / 2.0 if half else float(b[edge])


def axis_length_edge(extents: np.ndarray) -> tuple[int, bool]:
    """Which AABB edge Eq. 4 measures L by (its world axis index) and whether L is half of it (a
    cube-like box: the shortest edge more than half the longest). ValueError as :func:`axis_length`."""
    b = np.asarray(extents, dtype=float).reshape(3)
    hi = float(b.max())
    if not np.isfinite(b).all() or hi <= 0:
        raise ValueError(f"AABB extents must be finite with one positive, got {b.tolist()}")
    edge = int(np.argmin(np.where(b > FLAT_RATIO * hi, b, np.inf)))
    return edge, 2.0 * float(b[edge]) > hi


FLAT_RATIO = 1e-6
"""An AABB edge shorter than this fraction of the longest one counts as flat (zero) in :func:`axis_length`."""


def rotation_about_axis(axis: AxisName, degrees: float) -> np.ndarray:
    """(3, 3) rotation about a world axis by ``degrees``, right-hand rule."""
    theta = np.deg2rad(float(degrees))
    c, s = np.cos(theta), np.sin(theta)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    if axis == "z":
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    raise ValueError(f"rotation axis must be 'x', 'y' or 'z', got {axis!r}")


def euler_xyz(rx: float, ry: float, rz: float) -> np.ndarray:
    """(3, 3) rotation for the Euler ablation: x, then y, then z: ``Rz(rz) @ Ry(ry) @ Rx(rx)``."""
    return rotation_about_axis("z", rz) @ rotation_about_axis("y", ry) @ rotation_about_axis("x", rx)


def world_delta(rotation: np.ndarray, translation: np.ndarray, center: np.ndarray) -> np.ndarray:
    """(4, 4) world-frame update of Eq. 5: ``v' = R (v - b) + b + t``.

    A pose P becomes ``world_delta(...) @ P``: ``R' = R R_tgt``, ``t' = R (t_tgt - b) + b + t``.

    rotation : (3, 3) float, R_i
    translation : (3,) float, t_i in metres (already scaled by L)
    center : (3,) float, b_i, centre of the target's current world AABB
    """
    R = np.asarray(rotation, dtype=float).reshape(3, 3)
    t = np.asarray(translation, dtype=float).reshape(3)
    b = np.asarray(center, dtype=float).reshape(3)
    delta = np.eye(4)
    delta[:3, :3] = R
    delta[:3, 3] = b - R @ b + t
    return delta


def action_delta(
    translation_units: np.ndarray,
    axis_length_m: float,
    center: np.ndarray,
    *,
    axis: AxisName | None = None,
    angle_deg: float = 0.0,
    euler_deg: tuple[float, float, float] | None = None,
) -> np.ndarray:
    """(4, 4) world delta of one proposer action.

    translation_units : (3,) float, t-hat in axis units (world x, y, z).
    axis_length_m : L in metres.
    center : (3,) float, current AABB centre of the target, world metres.
    Either ``axis`` + ``angle_deg`` (single-axis mode) or ``euler_deg`` (Euler ablation).
    """
    if euler_deg is not None:
        R = euler_xyz(*euler_deg)
    elif axis is not None:
        R = rotation_about_axis(axis, angle_deg)
    else:
        R = np.eye(3)
    t = float(axis_length_m) * np.asarray(translation_units, dtype=float).reshape(3)
    return world_delta(R, t, center)


def transform_points(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) transform to (N, 3) points -> (N, 3) float64."""
    m = np.asarray(matrix, dtype=float).reshape(4, 4)
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    return p @ m[:3, :3].T + m[:3, 3]


def action_for_delta(
    delta: np.ndarray, axis_length_m: float, center: np.ndarray, *, euler: bool
) -> tuple[np.ndarray, AxisName | None, float, tuple[float, float, float] | None]:
    """The inverse of Eq. 5: the action that best gives the world delta ``delta`` (e.g. a gizmo drag).

    delta : (4, 4) float, world-frame change of the target pose (new = delta @ old).
    axis_length_m : L in metres.  center : (3,) float, b, the current AABB centre (world metres).
    euler : True for the Euler ablation (rotation as x-y-z Euler angles, degrees).

    Returns ``(t_hat (3,) axis units, axis, angle_deg, euler_deg)``: ``axis``/``angle_deg`` in
    single-axis mode (the rotation reduced to its dominant world axis), ``euler_deg`` otherwise.
    t-hat is the move of the centre b in units of L, so Eq. 5 puts b exactly where ``delta`` does.
    """
    from scipy.spatial.transform import Rotation

    d = np.asarray(delta, dtype=float).reshape(4, 4)
    b = np.asarray(center, dtype=float).reshape(3)
    t_hat = (d[:3, :3] @ b + d[:3, 3] - b) / float(axis_length_m)
    rot = Rotation.from_matrix(d[:3, :3])
    if euler:
        rx, ry, rz = (float(a) for a in rot.as_euler("xyz", degrees=True))
        return t_hat, None, 0.0, (rx, ry, rz)
    rv = rot.as_rotvec(degrees=True)
    i = int(np.argmax(np.abs(rv)))
    return t_hat, ("x", "y", "z")[i], float(rv[i]), None
