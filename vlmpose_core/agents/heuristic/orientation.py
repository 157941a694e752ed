"""Orientation goals of the heuristic agent: semantic-axis constraints and the one capped
world-axis rotation per action.

The rotation is chosen as the one that brings the pose closest (geodesic angle) to the
nearest orientation meeting every constraint, so each action strictly improves and the
loop never oscillates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vlmpose_core.agents.heuristic.geometry import SceneGeometry
from vlmpose_core.agents.heuristic.instructions import Orientation
from vlmpose_core.geometry.pose import rotation_about_axis

AXES = ("x", "y", "z")


@dataclass
class Constraint:
    """A semantic axis ``local`` (object frame) that must align with ``world`` ("align") or be
    horizontal ("perp")."""

    label: str
    local: np.ndarray
    world: np.ndarray
    mode: str


def constraints(geo: SceneGeometry) -> list[Constraint]:
    up_w, out = geo.frame.up_vec, []
    up_l = geo.up_local()
    orientations = list(geo.goal.orientations)
    for rel in geo.goal.relations:
        if rel.kind == "pour" and not any(o.kind == "facing" and o.part == "spout" for o in orientations):
            orientations.append(Orientation("facing", part="spout", toward=rel.refs[0]))
    for rel in geo.goal.relations:
        if rel.kind == "inside" and not orientations:
            long_axis = stand_for(geo, rel.refs[0])
            if long_axis is not None:
                out.append(Constraint(f"long side up to fit the {rel.refs[0]}", long_axis, up_w, "align"))
    for o in orientations:
        if o.kind == "upright":
            out.append(Constraint("upright", up_l, up_w, "align"))
        elif o.kind == "upside_down":
            out.append(Constraint("upside down", up_l, -up_w, "align"))
        elif o.kind == "lying":
            out.append(Constraint("lying flat", up_l, up_w, "perp"))
        else:
            part_l = np.asarray(geo.obj.semantic_axes[o.part], dtype=float)
            part_l = part_l / np.linalg.norm(part_l)
            if o.toward is not None:
                d = toward(geo, o.toward)
                label = f"{o.part} toward the {o.toward}"
            else:
                d, label = geo.frame.direction(o.direction), f"{o.part} facing {o.direction}"
            horizontal = abs(float(d @ up_w)) < 1e-6
            if horizontal and abs(float(part_l @ up_l)) < 0.95 and o.part != "up":
                # the part's heading in the object's own horizontal plane, kept upright
                flat = part_l - (part_l @ up_l) / (up_l @ up_l) * up_l
                out.append(Constraint(label, flat / np.linalg.norm(flat), d, "align"))
                out.append(Constraint("kept upright", up_l, up_w, "align"))
            else:
                out.append(Constraint(label, part_l, d, "align"))
    return out


def stand_for(geo: SceneGeometry, ref: str) -> np.ndarray | None:
    """Object-frame longest axis (signed to point up now) when the target is too wide to fit
    into ``ref`` lying as it is; None when it fits."""
    T, R = geo.boxes[geo.target], geo.boxes[ref]
    if np.max(T[:2, 1] - T[:2, 0]) <= 0.9 * np.min(R[:2, 1] - R[:2, 0]):
        return None
    ext = np.ptp(geo.obj.local_vertices(), axis=0)
    e = np.eye(3)[int(np.argmax(ext))]
    Rp = geo.poses[geo.target][:3, :3]
    return e if (Rp @ e) @ geo.frame.up_vec >= 0 else -e


def toward(geo: SceneGeometry, ref: str) -> np.ndarray:
    d = (geo.boxes[ref].mean(axis=1) - geo.boxes[geo.target].mean(axis=1))
    d[2] = 0.0
    if np.linalg.norm(d) < 1e-9:
        d = np.array([1.0, 0.0, 0.0])
    return geo.A.T @ (d / np.linalg.norm(d))


def orientation_errors(geo: SceneGeometry, cons: list[Constraint], R_world: np.ndarray) -> np.ndarray:
    """(K, C) angle errors in degrees for K candidate world rotations (K, 3, 3) applied to the current pose."""
    Rp = geo.poses[geo.target][:3, :3]
    up = geo.frame.up_vec
    out = np.zeros((R_world.shape[0], len(cons)))
    for j, c in enumerate(cons):
        v = R_world @ (Rp @ c.local)  # (K, 3)
        v = v / np.linalg.norm(v, axis=1, keepdims=True)
        if c.mode == "align":
            out[:, j] = np.degrees(np.arccos(np.clip(v @ c.world, -1, 1)))
        else:  # perp: horizontal
            out[:, j] = np.abs(np.degrees(np.arcsin(np.clip(v @ up, -1, 1))))
    return out


def goal_rotation(geo: SceneGeometry, cons: list[Constraint]) -> np.ndarray:
    """(3, 3) world rotation from the current pose to the nearest orientation meeting ``cons``."""
    Rp = geo.poses[geo.target][:3, :3]
    up = geo.frame.up_vec
    src, dst, w = [], [], []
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
        src.append(a), dst.append(b), w.append(0.5 if c.label == "kept upright" else 1.0)
    src, dst = np.asarray(src), np.asarray(dst)
    if len(cons) > 1 and np.linalg.matrix_rank(src, tol=1e-3) > 1:
        H = (src * np.asarray(w)[:, None]).T @ dst
        U, _, Vt = np.linalg.svd(H)
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
        return Vt.T @ D @ U.T
    first = next((i for i, c in enumerate(cons) if c.mode == "align"), 0)  # an exact direction beats 'horizontal'
    return _minimal_rotation(src[first], dst[first], up)


def choose_rotation(geo: SceneGeometry) -> tuple[str, float, str]:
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
    cap = geo.agent.max_angle_deg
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
    return axis, angle, (f"Rotating {angle:+.0f} degrees about world {axis} (right-hand rule): "
                         f"{_fmt_errors(cons, now)} -> {_fmt_errors(cons, after)}.")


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
