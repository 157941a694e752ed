"""The heuristic agent's one capped world-axis rotation per action, toward the orientation
the constraints (:mod:`vlmpose_core.truth.orientation`) ask for.

The rotation is chosen as the one that brings the pose closest (geodesic angle) to the
nearest orientation meeting every constraint, so each action strictly improves and the
loop never oscillates.
"""

from __future__ import annotations

import numpy as np

from vlmpose_core.geometry.pose import AxisName, rotation_about_axis
from vlmpose_core.truth.geometry import SceneGeometry
from vlmpose_core.truth.orientation import Constraint, constraints, orientation_errors

AXES: tuple[AxisName, ...] = ("x", "y", "z")


def goal_rotation(geo: SceneGeometry, cons: list[Constraint]) -> np.ndarray:
    """(3, 3) world rotation from the current pose to the nearest orientation meeting ``cons``."""
    Rp = geo.poses[geo.target][:3, :3]
    up = geo.frame.up_vec
    src: list[np.ndarray] = []
    dst: list[np.ndarray] = []
    w: list[float] = []
    for c in cons:
        a = Rp @ c.local
        a = a / np.linalg.norm(a)
        if c.mode == "perp":
            h = a - (a @ up) * up
            # lie along the projection of the current up; from standing, lie across a front/back relation
            across = any(r.kind in ("front", "back") for r in geo.goal.relations)
            fallback = geo.frame.right_vec if across else geo.frame.front_vec
            b = h / np.linalg.norm(h) if np.linalg.norm(h) > 0.2 else fallback
        else:
            b = c.world
        src.append(a)
        dst.append(b)
        w.append(0.5 if c.label == "kept upright" else 1.0)
    sources, targets = np.asarray(src), np.asarray(dst)
    if len(cons) > 1 and np.linalg.matrix_rank(sources, tol=1e-3) > 1:
        H = (sources * np.asarray(w)[:, None]).T @ targets
        U, _, Vt = np.linalg.svd(H)
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
        return Vt.T @ D @ U.T
    first = next((i for i, c in enumerate(cons) if c.mode == "align"), 0)  # an exact direction beats 'horizontal'
    return _minimal_rotation(sources[first], targets[first], up)


def choose_rotation(geo: SceneGeometry, max_angle_deg: float) -> tuple[AxisName, float, str]:
    """Single world-axis rotation (capped) that brings the pose closest to the goal orientation
    -> (axis, degrees, rationale sentence). Always strictly closer, so the loop never oscillates."""
    cons = constraints(geo)
    up_name = AXES[geo.frame.up_axis_index]
    if not cons:
        return up_name, 0.0, "No rotation is asked for."
    now = orientation_errors(geo, cons, np.eye(3)[None])[0]
    if now.max() < 1.0:
        return up_name, 0.0, "Orientation already matches (" + _fmt_errors(cons, now) + "); no rotation."
    goal = goal_rotation(geo, cons)
    cap = max_angle_deg
    best = (_angle_between(goal, np.eye(3)), up_name, 0.0)
    for axis in AXES:
        angles = np.arange(-cap, cap + 1e-9, 1.0)
        for _ in range(2):
            Rs = np.stack([rotation_about_axis(axis, a) for a in angles])
            cost = np.array([_angle_between(goal, R) for R in Rs]) + np.abs(angles) * 1e-4
            k = int(np.argmin(cost))
            if cost[k] < best[0] - 0.25:
                best = (float(cost[k]), axis, float(angles[k]))
            angles = np.linspace(max(-cap, angles[k] - 1.0), min(cap, angles[k] + 1.0), 41)
    _, axis, angle = best
    if angle == 0.0:
        return up_name, 0.0, "No single-axis rotation improves the orientation (" + _fmt_errors(cons, now) + ")."
    after = orientation_errors(geo, cons, rotation_about_axis(axis, angle)[None])[0]
    return (
        axis,
        angle,
        (
            f"Rotating {angle:+.0f} degrees about world {axis} (right-hand rule): "
            f"{_fmt_errors(cons, now)} -> {_fmt_errors(cons, after)}."
        ),
    )


def _fmt_errors(cons: list[Constraint], err: np.ndarray) -> str:
    return ", ".join(f"{c.label} {e:.0f} deg off" for c, e in zip(cons, err))


def _angle_between(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Geodesic angle in degrees between two (3, 3) rotations."""
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def _minimal_rotation(a: np.ndarray, b: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(3, 3) smallest rotation taking unit vector ``a`` to ``b``; a half turn about a horizontal axis when opposite."""
    axis = np.cross(a, b)
    s, c = float(np.linalg.norm(axis)), float(a @ b)
    if s < 1e-9:
        if c > 0:
            return np.eye(3)
        helper = np.eye(3)[int(np.argmin(np.abs(a) + 2 * np.abs(up)))]
        axis = np.cross(a, helper)
        axis, angle = axis / np.linalg.norm(axis), np.pi
    else:
        axis, angle = axis / s, np.arctan2(s, c)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K
