"""Orientation goals as semantic-axis constraints, and how far a pose is from each (degrees)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vlmpose_core.truth.geometry import SceneGeometry
from vlmpose_core.truth.instructions import Orientation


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
    d = geo.boxes[ref].mean(axis=1) - geo.boxes[geo.target].mean(axis=1)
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
