"""Open6DOR-compatible success criteria, on centres and rotations (no meshes needed).

Position (the reference evaluator of SoFar / Open6DOR V2, generalised to any world frame):
the target's *final* centre is compared with the reference objects' *initial* centres.

- ``left`` / ``right`` / ``front`` / ``behind``: strictly on that side along the relation's
  world axis (``(target - ref) . direction > 0``; equal is a failure).
- ``top``: not below (``(target - ref) . up >= 0``; equal is a success).
- ``between``: strictly inside the two references' range along the frame's right axis *or*
  along its front axis.
- ``center``: strictly inside the range of all other objects along the right axis *and*
  along the front axis.

Rotation: a goal is one or more constraints, each an object-frame axis (a semantic axis
such as ``up`` or ``handle``) and a goal world axis; the axis carried by the final
rotation must be within 45 degrees of the goal axis (free spin about it). A
``perpendicular`` constraint ("lying on its side") wants the carried axis at 90 degrees
from the goal axis instead; a ``toward`` constraint ("spout toward the cup") aims its goal
axis from the target's *final* centre at the other object. The deviation of a goal is the largest deviation of its
constraints; success is ``deviation <= 45``.

A 6-DoF goal succeeds when both its position and its rotation goal succeed.
Every vector here is a (3,) float in world metres unless said otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Sequence

import numpy as np

from vlmpose_core.errors import VlmposeError
from vlmpose_core.geometry.frame import WorldFrame

ROTATION_THRESHOLD_DEG = 45.0
"""A rotation goal succeeds when its deviation is at most this many degrees."""

SIDE_RELATIONS = ("left", "right", "front", "behind", "top")
"""Relations against one reference object (Open6DOR position level 0)."""
MULTI_RELATIONS = ("between", "center")
"""Relations against several objects (Open6DOR position level 1)."""
RELATIONS = SIDE_RELATIONS + MULTI_RELATIONS

SIDE_WORD = {"left": "left", "right": "right", "front": "front", "behind": "back", "back": "back", "top": "up"}
"""Side relation -> the frame direction (:meth:`Frame.direction` name) the target must lie along from its reference."""


def _vec3(value, what: str) -> np.ndarray:
    v = np.asarray(value, dtype=float).reshape(-1)
    if v.shape != (3,) or not np.isfinite(v).all():
        raise VlmposeError(f"{what} must be 3 finite numbers, got {np.asarray(value).tolist()}")
    return v


def position_success(relation: str, target_center, reference_centers: Sequence, frame: WorldFrame) -> bool:
    """Open6DOR position criterion.

    relation : one of :data:`RELATIONS` (``back`` is accepted for ``behind``).
    target_center : (3,) final centre of the target, world metres.
    reference_centers : initial centres of the references, each (3,): one for the side
        relations, two for ``between``, all other objects for ``center``.
    frame : the scene's world frame (which axis is right, front, up).
    """
    rel = relation.strip().lower()
    t = _vec3(target_center, "target centre")
    refs = [_vec3(r, "reference centre") for r in reference_centers]
    if rel in SIDE_WORD:
        if not refs:
            raise VlmposeError(f"relation '{relation}' needs one reference object, got none")
        d = float((t - refs[0]) @ frame.direction(SIDE_WORD[rel]))
        return d >= 0.0 if rel == "top" else d > 0.0
    horizontal = (frame.right_vec, frame.front_vec)
    if rel == "between":
        if len(refs) < 2:
            raise VlmposeError(f"relation 'between' needs two reference objects, got {len(refs)}")
        return any(_strictly_inside(t, refs[:2], axis) for axis in horizontal)
    if rel == "center":
        if len(refs) < 2:
            raise VlmposeError(f"relation 'center' needs at least two other objects, got {len(refs)}")
        return all(_strictly_inside(t, refs, axis) for axis in horizontal)
    raise VlmposeError(f"unknown position relation '{relation}'; use one of {', '.join(RELATIONS)}")


def _strictly_inside(t: np.ndarray, refs: Sequence[np.ndarray], axis: np.ndarray) -> bool:
    coords = [float(r @ axis) for r in refs]
    return min(coords) < float(t @ axis) < max(coords)


def angle_between_deg(a, b) -> float:
    """Angle in degrees between two (3,) vectors (any lengths > 0)."""
    a, b = _vec3(a, "vector"), _vec3(b, "vector")
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na == 0 or nb == 0:
        raise VlmposeError("cannot measure the angle of a zero-length axis")
    return float(np.degrees(np.arccos(np.clip((a @ b) / (na * nb), -1.0, 1.0))))


@dataclass(frozen=True)
class RotationConstraint:
    """One axis condition: ``R_final @ object_axis`` against ``world_axis``.

    part : name of the semantic axis (``up``, ``handle``, ``spout``, ``cap`` ...).
    object_axis : (3,) object-frame unit vector of that part.
    world_axis : (3,) goal world direction.
    mode : ``align`` (within 45 deg of the goal) or ``perpendicular`` (at 90 deg +- 45).
    """

    part: str
    object_axis: tuple[float, float, float]
    world_axis: tuple[float, float, float]
    mode: Literal["align", "perpendicular"] = "align"
    toward: str | None = None
    """Object name for "toward" goals: ``world_axis`` is then re-aimed, at scoring, along the
    horizontal direction from the target's final centre to that object (see ``RotationGoal.aimed``)."""

    def deviation_deg(self, rotation: np.ndarray) -> float:
        """Deviation in degrees for a (3, 3) object->world rotation."""
        R = np.asarray(rotation, dtype=float).reshape(3, 3)
        angle = angle_between_deg(R @ np.asarray(self.object_axis, dtype=float), self.world_axis)
        return abs(90.0 - angle) if self.mode == "perpendicular" else angle

    def to_json(self) -> dict:
        data = {
            "part": self.part,
            "object_axis": list(self.object_axis),
            "world_axis": list(self.world_axis),
            "mode": self.mode,
        }
        if self.toward is not None:
            data["toward"] = self.toward
        return data

    @classmethod
    def from_json(cls, data: dict) -> "RotationConstraint":
        mode = data.get("mode", "align")
        if mode not in ("align", "perpendicular"):
            raise VlmposeError(f"rotation constraint mode must be 'align' or 'perpendicular', got {mode!r}")
        toward = data.get("toward")
        return cls(
            str(data["part"]),
            tuple(_vec3(data["object_axis"], "object_axis")),
            tuple(_vec3(data["world_axis"], "world_axis")),
            mode,
            None if toward is None else str(toward),
        )


@dataclass(frozen=True)
class PositionGoal:
    """``relation`` of the target to ``references`` (object names; for ``center``: all others)."""

    relation: str
    references: tuple[str, ...]

    def to_json(self) -> dict:
        return {"relation": self.relation, "references": list(self.references)}

    @classmethod
    def from_json(cls, data: dict) -> "PositionGoal":
        rel = str(data["relation"]).lower()
        if rel not in RELATIONS:
            raise VlmposeError(f"unknown position relation '{rel}'; use one of {', '.join(RELATIONS)}")
        return cls(rel, tuple(str(r) for r in data["references"]))


@dataclass(frozen=True)
class RotationGoal:
    """``label`` (e.g. ``handle left``) and the constraints that must all hold."""

    label: str
    constraints: tuple[RotationConstraint, ...] = field(default_factory=tuple)

    def deviation_deg(self, rotation: np.ndarray) -> float:
        """Largest constraint deviation, degrees, for a (3, 3) object->world rotation."""
        if not self.constraints:
            raise VlmposeError(f"rotation goal '{self.label}' has no constraints")
        return max(c.deviation_deg(rotation) for c in self.constraints)

    def aimed(self, frame: WorldFrame, target_center, centers: dict) -> "RotationGoal":
        """Copy with every ``toward`` constraint aimed from ``target_center`` (3,) at
        ``centers[toward]`` (3,), along the horizontal plane of ``frame``."""
        out = []
        for c in self.constraints:
            if c.toward is not None and c.toward in centers:
                d = _vec3(centers[c.toward], "centre") - _vec3(target_center, "target centre")
                d = d - (d @ frame.up_vec) * frame.up_vec
                if np.linalg.norm(d) > 1e-9:
                    c = RotationConstraint(
                        c.part, c.object_axis, tuple((d / np.linalg.norm(d)).tolist()), c.mode, c.toward
                    )
            out.append(c)
        return RotationGoal(self.label, tuple(out))

    def to_json(self) -> dict:
        return {"label": self.label, "constraints": [c.to_json() for c in self.constraints]}

    @classmethod
    def from_json(cls, data: dict) -> "RotationGoal":
        return cls(str(data.get("label", "")), tuple(RotationConstraint.from_json(c) for c in data["constraints"]))


def rotation_success(deviation_deg: float) -> bool:
    """Open6DOR rotation criterion on a deviation in degrees (at most 45 passes)."""
    return float(deviation_deg) <= ROTATION_THRESHOLD_DEG


@dataclass
class Score:
    """Open6DOR-style outcome of one task; ``None`` where a part does not apply."""

    position_success: bool | None
    rotation_success: bool | None
    rotation_deviation_deg: float | None

    @property
    def success(self) -> bool:
        parts = [p for p in (self.position_success, self.rotation_success) if p is not None]
        return bool(parts) and all(parts)

    def to_json(self) -> dict:
        dev = None if self.rotation_deviation_deg is None else round(float(self.rotation_deviation_deg), 4)
        return {
            "position_success": self.position_success,
            "rotation_success": self.rotation_success,
            "success": self.success,
            "rotation_deviation_deg": dev,
        }


def score_goal(
    position: PositionGoal | None,
    rotation: RotationGoal | None,
    *,
    frame: WorldFrame,
    target_center,
    reference_centers: Sequence,
    final_rotation,
) -> Score:
    """Score one goal from geometry.

    target_center : (3,) final centre of the target; reference_centers : initial centres in
    ``position.references`` order; final_rotation : (3, 3) final object->world rotation.
    """
    pos = None if position is None else position_success(position.relation, target_center, reference_centers, frame)
    dev = None if rotation is None else rotation.deviation_deg(final_rotation)
    return Score(pos, None if dev is None else rotation_success(dev), dev)
