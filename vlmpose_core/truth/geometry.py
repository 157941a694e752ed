"""A scene state in the frame's own words: boxes, supports, contacts (the truth's and the heuristic's view).

Geometry works in the frame's own words: every box is expressed in (right, front, up)
coordinates from :class:`WorldFrame`, so +y-up and +z-up scenes behave the same. A box is
(3, 2) ``[[r_lo, r_hi], [f_lo, f_hi], [u_lo, u_hi]]`` in metres. Tolerances scale with the
Eq. 4 axis length ``L`` of the target.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from vlmpose_core.geometry.pose import axis_length as eq4_axis_length
from vlmpose_core.truth.strictness import REST_L, REST_MIN_M, SIDE_OVERLAP_L, SIDE_OVERLAP_MIN_M, tolerance_m
from vlmpose_core.truth.instructions import Goal, InstructionError

ANGLE_TOLERANCE_DEG = 20.0
"""An orientation constraint holds within this many degrees (stricter than the benchmark's 45)."""


class SceneGeometry:
    """Boxes in (right, front, up) coordinates of one scene state and its goal.

    scene : the Scene; poses : name -> (4, 4) pose (objects not named keep their initial pose);
    axis_length : L of the target in metres (None: Eq. 4 on its initial box).
    The checks (:mod:`.checks`) read this, and the heuristic agent's rotations and moves too.
    """

    def __init__(
        self,
        scene,
        poses: Mapping[str, np.ndarray],
        goal: Goal,
        *,
        axis_length: float | None = None,
        angle_tolerance_deg: float = ANGLE_TOLERANCE_DEG,
    ) -> None:
        self.goal, self.scene, self.frame = goal, scene, scene.frame
        self.angle_tolerance_deg = float(angle_tolerance_deg)
        self.target = goal.target
        self.poses = {n: self.scene.pose_of(n, poses) for n in self.scene.names}
        self.A = np.stack([self.frame.right_vec, self.frame.front_vec, self.frame.up_vec])  # world -> (r, f, u)
        self.obj = self.scene[self.target]
        self.L = float(axis_length) if axis_length else eq4_axis_length(np.ptp(self.obj.world_aabb(), axis=0))
        self.tol_rest = tolerance_m(REST_L, REST_MIN_M, self.L)
        self.tol_pen = tolerance_m(SIDE_OVERLAP_L, SIDE_OVERLAP_MIN_M, self.L)
        self.gap = max(0.01, 0.5 * self.L)
        self.clear = max(0.004, 0.1 * self.L)
        self.others = [o.name for o in self.scene.objects if not o.scenery and o.name != self.target]
        self.boxes = {n: self.box(n) for n in self.scene.names}
        self.support = self._support()
        self.allowed = {r: "skip" for rel in goal.relations if rel.kind in ("inside", "pour") for r in rel.refs}
        self.allowed.update({r: "touch" for rel in goal.relations if rel.kind == "on" for r in rel.refs})
        if any(rel.kind == "pour" for rel in goal.relations) and "spout" not in self.obj.semantic_axes:
            raise InstructionError(
                f"cannot interpret the instruction: it asks to pour with the {self.target}, "
                f"which has no 'spout' axis in the scene metadata"
            )

    def to_rfu(self, aabb: np.ndarray) -> np.ndarray:
        """World AABB (2, 3) [min, max] -> box (3, 2) in (right, front, up)."""
        a, b = self.A @ aabb[0], self.A @ aabb[1]
        return np.stack([np.minimum(a, b), np.maximum(a, b)], axis=1)

    def box(self, name: str, pose: np.ndarray | None = None) -> np.ndarray:
        """(3, 2) box of object ``name`` at ``pose`` (default: its pose in the request)."""
        return self.to_rfu(self.scene[name].world_aabb(self.poses[name] if pose is None else pose))

    def _support(self) -> str | None:
        """The scenery object under the target now (highest top below its centre), if any."""
        t = self.boxes[self.target]
        c = t.mean(axis=1)
        best, top = None, -np.inf
        for o in self.scene.objects:
            if not o.scenery:
                continue
            b = self.boxes[o.name]
            if (
                b[0, 0] <= c[0] <= b[0, 1]
                and b[1, 0] <= c[1] <= b[1, 1]
                and b[2, 1] <= t[2, 0] + 5 * self.tol_rest
                and b[2, 1] > top
            ):
                best, top = o.name, b[2, 1]
        if best is None:  # off or below every support: the widest one (the table) brings it back
            area = {
                o.name: float(np.prod(np.ptp(self.boxes[o.name][:2], axis=1))) for o in self.scene.objects if o.scenery
            }
            best = max(area, key=area.__getitem__) if area else None
        return best

    def floor(self) -> float:
        if self.support is not None:
            return float(self.boxes[self.support][2, 1])
        return float(min(self.to_rfu(o.world_aabb())[2, 0] for o in self.scene.objects))

    def surface_under(self, ref: str, box: np.ndarray) -> float | None:
        """Highest surface height of ``ref`` under the footprint of ``box`` (vertical rays)."""
        o = self.scene[ref]
        pts = [
            (box[0].mean() + dr * (box[0, 1] - box[0, 0]) * 0.4, box[1].mean() + df * (box[1, 1] - box[1, 0]) * 0.4)
            for dr in (-1, 0, 1)
            for df in (-1, 0, 1)
        ]
        q = np.asarray(pts)
        v = o.world_vertices(self.poses[ref]) @ self.A.T
        if o.kind != "mesh":
            inside = (v[:, 0] >= box[0, 0]) & (v[:, 0] <= box[0, 1]) & (v[:, 1] >= box[1, 0]) & (v[:, 1] <= box[1, 1])
            return float(v[inside, 2].max()) if inside.any() else None
        tri = v[np.asarray(o.mesh.faces)]  # (T, 3, 3) in r, f, u
        a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
        v0, v1 = (b - a)[:, :2], (c - a)[:, :2]
        den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
        good = np.abs(den) > 1e-12
        a, v0, v1, den, tri = a[good], v0[good], v1[good], den[good], tri[good]
        heights = []
        for p in q:
            w = p - a[:, :2]
            s = (w[:, 0] * v1[:, 1] - v1[:, 0] * w[:, 1]) / den
            t = (v0[:, 0] * w[:, 1] - w[:, 0] * v0[:, 1]) / den
            hit = (s >= -1e-9) & (t >= -1e-9) & (s + t <= 1 + 1e-9)
            if hit.any():
                h = (
                    tri[hit, 0, 2]
                    + s[hit] * (tri[hit, 1, 2] - tri[hit, 0, 2])
                    + t[hit] * (tri[hit, 2, 2] - tri[hit, 0, 2])
                )
                heights.append(float(h.max()))
        return max(heights) if heights else None

    def up_local(self) -> np.ndarray:
        axes = self.obj.semantic_axes
        return np.asarray(axes["up"] if "up" in axes else self.frame.up_vec, dtype=float)

    def tip(self, pose: np.ndarray) -> np.ndarray:
        """(3,) r, f, u of the target vertex farthest along its spout axis at ``pose``."""
        v = self.obj.world_vertices(pose) @ self.A.T
        s = self.A @ self.obj.world_axis("spout", pose)
        return v[int(np.argmax(v @ s))]

    def collisions(self, T: np.ndarray, strict: bool) -> list[str]:
        """Names whose AABB the target box ``T`` interpenetrates (beyond tolerance; ``strict`` keeps clearance)."""
        return [
            n
            for n, depth in self.penetrations(T).items()
            if depth > (-self.clear if strict and self.allowed.get(n) != "touch" else self.tol_pen)
        ]

    def penetrations(self, T: np.ndarray) -> dict[str, float]:
        """Name -> how deep (m; the smallest overlap of the two AABBs, negative: the gap) the target box
        ``T`` reaches into each other object it may not enter."""
        depths = {}
        for n in self.others:
            if self.allowed.get(n) == "skip":
                continue
            O = self.boxes[n]
            depths[n] = float((np.minimum(T[:, 1], O[:, 1]) - np.maximum(T[:, 0], O[:, 0])).min())
        return depths

    def rest_height(self, T: np.ndarray, pose: np.ndarray) -> tuple[float, str]:
        """Height the target's AABB bottom should rest at for box ``T`` and what it rests on."""
        for rel in self.goal.relations:
            R = self.boxes[rel.refs[0]] if rel.refs else None
            c = T.mean(axis=1)
            over = R is not None and R[0, 0] <= c[0] <= R[0, 1] and R[1, 0] <= c[1] <= R[1, 1]
            if rel.kind in ("on", "inside") and not over:
                continue
            if rel.kind == "on":
                return float(self.boxes[rel.refs[0]][2, 1]), f"the top of the {rel.refs[0]}"
            if rel.kind == "inside":
                h = self.surface_under(rel.refs[0], T)
                R = self.boxes[rel.refs[0]]
                base = R[2, 0] + 0.1 * (R[2, 1] - R[2, 0])
                h = base if h is None else min(max(h, R[2, 0]), R[2, 1] - 0.15 * (R[2, 1] - R[2, 0]))
                return float(h), f"the inside of the {rel.refs[0]}"
            if rel.kind == "pour":
                floor = self.floor()
                tip_u = self.tip(pose)[2] - T[2, 0] + floor
                need = self.boxes[rel.refs[0]][2, 1] + self.tol_rest
                lift = max(0.0, need - tip_u)
                return floor + lift, ("the table" if lift == 0 else "held above the table so the spout clears the rim")
        return self.floor(), f"the {self.support}" if self.support else "the floor"

    @staticmethod
    def moved(T: np.ndarray, centre_rf: np.ndarray) -> np.ndarray:
        """Box ``T`` moved horizontally so its centre is at ``centre_rf`` (2,)."""
        out = T.copy()
        out[:2] += (np.asarray(centre_rf) - T[:2].mean(axis=1))[:, None]
        return out

    def shifted(self, pose: np.ndarray, shift_rfu: np.ndarray) -> np.ndarray:
        """(4, 4) ``pose`` translated by ``shift_rfu`` (3,) metres in (right, front, up)."""
        out = np.array(pose, dtype=float)
        out[:3, 3] += self.A.T @ shift_rfu
        return out
