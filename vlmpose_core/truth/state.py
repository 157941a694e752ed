"""The geometric truth of one scene state against the instruction: per constraint, what holds and by how much.

One implementation for every reader: the engine records it on each evaluator and proposer/apply
step and in ``result.json``, the prompt lab scores free sessions with it, and the heuristic agent's
evaluator answers from the same checks (:func:`vlmpose_core.truth.checks.evaluator_checks`).

Units: the checks measure in metres and degrees; a :class:`ConstraintTruth` gives lengths in
centimetres (``clearance_cm``, ``depth_cm`` ...), as the reports and prompts do. ``distance`` is
how far the state is from meeting every constraint: the failing checks' shortfalls in axis units
(metres / L) plus their orientation shortfalls in units of 45 degrees; 0 exactly when all pass.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from vlmpose_core.truth.checks import CheckKind, evaluator_checks
from vlmpose_core.truth.geometry import ANGLE_TOLERANCE_DEG, SceneGeometry
from vlmpose_core.truth.instructions import Goal, InstructionError, parse_instruction

DEGREES_PER_UNIT = 45.0
"""An orientation shortfall of this many degrees counts as one axis unit of distance."""


class ConstraintTruth(BaseModel):
    """One constraint of the goal at one scene state.

    values : measurements by name, lengths in centimetres (``clearance_cm``, ``offset_cm``,
    ``depth_cm``, ``height_cm``, ``overhang_cm``), angles in degrees (``error_deg``), shares as
    fractions (``offset_ratio``, ``fraction``).
    """

    model_config = ConfigDict(extra="ignore")

    kind: CheckKind
    name: str
    ok: bool
    text: str
    values: dict[str, float] = Field(default_factory=dict)
    objects: list[str] = Field(default_factory=list)


class SceneTruth(BaseModel):
    """Whether a scene state meets the instruction, per constraint.

    faithful : every constraint holds (None: unknown, ``reason`` says why).
    reason : why the truth is unknown, or the first constraint that fails (None when faithful).
    distance : how far from meeting every constraint (axis units; None when unknown).
    """

    model_config = ConfigDict(extra="ignore")

    faithful: bool | None
    reason: str | None = None
    constraints: list[ConstraintTruth] = Field(default_factory=list)
    distance: float | None = None

    @classmethod
    def unknown(cls, reason: str) -> "SceneTruth":
        return cls(faithful=None, reason=reason)

    def summary(self) -> str:
        """One line: the verdict and the reason (``no: left of the plate: no (clearance -3.1 cm ...)``)."""
        if self.faithful is None:
            return f"unknown: {self.reason}"
        if self.faithful:
            return "yes"
        failing = [c.text for c in self.constraints if not c.ok]
        return "no: " + "; ".join(failing)


def _boundary_values(values: Mapping[str, float]) -> dict[str, float]:
    """Metres (``*_m``) as centimetres (``*_cm``), rounded; other values rounded as they are."""
    out = {}
    for key, value in values.items():
        if key.endswith("_m"):
            out[key[:-2] + "_cm"] = round(float(value) * 100.0, 2)
        else:
            out[key] = round(float(value), 3 if key.endswith("ratio") or key == "fraction" else 2)
    return out


def goal_of(scene, instruction: str, target: str | None) -> Goal:
    """The parsed instruction for ``scene`` (InstructionError, one line, when it cannot be parsed)."""
    return parse_instruction(
        instruction,
        scene.movable_names,
        scenery=[o.name for o in scene.objects if o.scenery],
        parts={o.name: list(o.semantic_axes) for o in scene.objects},
        target=target,
    )


def truth_of_goal(
    scene,
    goal: Goal,
    poses: Mapping[str, np.ndarray],
    *,
    axis_length: float | None = None,
    angle_tolerance_deg: float = ANGLE_TOLERANCE_DEG,
) -> SceneTruth:
    """The truth of ``poses`` (name -> (4, 4); others at their initial poses) against ``goal``."""
    try:
        geo = SceneGeometry(scene, poses, goal, axis_length=axis_length, angle_tolerance_deg=angle_tolerance_deg)
        checks = evaluator_checks(geo)
    except InstructionError as exc:
        return SceneTruth.unknown(str(exc).splitlines()[0])
    distance = sum(c.shortfall / (DEGREES_PER_UNIT if c.kind == "orientation" else geo.L) for c in checks if not c.ok)
    failing = next((c.text for c in checks if not c.ok), None)
    return SceneTruth(
        faithful=failing is None,
        reason=failing,
        distance=round(float(distance), 4),
        constraints=[
            ConstraintTruth(
                kind=c.kind,
                name=c.name,
                ok=c.ok,
                text=c.text,
                values=_boundary_values(c.values),
                objects=list(c.objects),
            )
            for c in checks
        ],
    )


class TruthJudge:
    """The truth of a scene's states against one instruction, with the parse and each state's truth kept.

    ``truth(target, pose)`` is what the engine records: the target at ``pose``, the other objects at
    their initial poses. Cached by the target, the scene's names (a rename parses again) and the pose.
    """

    MAX_CACHED = 4096

    def __init__(self, scene, instruction: str) -> None:
        self.scene, self.instruction = scene, instruction
        self._goals: dict[tuple, Goal | str] = {}
        self._truths: dict[tuple, SceneTruth] = {}

    def goal(self, target: str) -> Goal | str:
        """The parsed goal with ``target`` as the target, or why the instruction does not parse."""
        key = (target, tuple(self.scene.names))
        if key not in self._goals:
            try:
                self._goals[key] = goal_of(self.scene, self.instruction, target)
            except InstructionError as exc:
                self._goals[key] = f"the instruction cannot be checked: {str(exc).splitlines()[0]}"
        return self._goals[key]

    def truth(self, target: str | None, pose, axis_length: float | None = None) -> SceneTruth:
        if target is None or pose is None:
            return SceneTruth.unknown("no target is selected yet")
        pose = np.asarray(pose, dtype=float)
        key = (target, tuple(self.scene.names), pose.tobytes(), axis_length)
        if key not in self._truths:
            goal = self.goal(target)
            if len(self._truths) >= self.MAX_CACHED:
                self._truths.clear()
            self._truths[key] = (
                SceneTruth.unknown(goal)
                if isinstance(goal, str)
                else truth_of_goal(self.scene, goal, {target: pose}, axis_length=axis_length)
            )
        return self._truths[key]
