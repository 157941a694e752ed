"""What the chain of steps from the root to the current head implies: target, pose, status, next step.

A part of :class:`vlmpose_core.engine.engine.Engine` (``engine._chain``); it reads the recorded state
from the :class:`~vlmpose_core.engine.log.EngineLog` it is handed, and who plays each role from its
:class:`~vlmpose_core.engine.roles.Roles`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from vlmpose_core.engine.agent import MemoryTurn
from vlmpose_core.engine.answers import EulerProposal, Proposal
from vlmpose_core.engine.log import EngineLog
from vlmpose_core.engine.records import Status, StepKind, StepRecord
from vlmpose_core.engine.roles import Roles
from vlmpose_core.engine.steps import locked
from vlmpose_core.engine.vocab import STEP_ROLE
from vlmpose_core.geometry.pose import action_delta
from vlmpose_core.geometry.pose import axis_length as eq4_axis_length


@dataclass
class ChainSummary:
    """What the chain from root to head implies (see :meth:`Chain.state`)."""

    chain: list[StepRecord]
    target: str | None
    related: list[str]
    pose: np.ndarray | None
    iterations: int
    selection_camera: Any = None


class Chain:
    """What the chain of steps from the root to the current head implies: target, pose, status, next step."""

    def __init__(self, log: EngineLog, roles: Roles) -> None:
        self._log = log
        self._roles = roles
        self._lock = log.lock
        self._axis_lengths: dict[str, float] = {}

    def forget_names(self) -> None:
        """Objects were renamed: what is cached by name goes."""
        self._axis_lengths.clear()

    @locked
    def chain(self, head: int | None = ...) -> list[StepRecord]:  # type: ignore[assignment]
        """Records from the root to ``head`` (default: the current head), oldest first."""
        steps = self._log.state.steps
        index = self._log.state.head if head is ... else head
        out: list[StepRecord] = []
        while index is not None:
            rec = steps[index]
            out.append(rec)
            index = rec.parent
        return out[::-1]

    @locked
    def state(self) -> ChainSummary:
        log = self._log.state
        chain = self.chain()
        target, related = log.given_target, list(log.given_related)
        pose = None
        camera = None
        for rec in chain:
            if rec.kind == "select_view" and rec.answer is not None and rec.cameras:
                camera = rec.cameras[rec.answer.image_number - 1]
            if rec.target is not None:
                target, related = rec.target, list(rec.related)
            if rec.pose_after is not None:
                pose = np.asarray(rec.pose_after, dtype=float)
        if target is not None and pose is None:
            pose = np.asarray(self._log.scene[target].pose, dtype=float)
        iterations = sum(1 for rec in chain if rec.kind == "apply" and rec.error is None)
        return ChainSummary(chain, target, related, pose, iterations, camera)

    @locked
    def axis_length(self) -> float | None:
        """L (Eq. 4) from the target's AABB at its initial pose; None before selection."""
        target = self.state().target
        return None if target is None else self.axis_length_of(target)

    @locked
    def axis_length_of(self, target: str) -> float:
        """L (Eq. 4) of object ``target`` from its AABB at its initial pose (cached; no walk of the chain)."""
        if target not in self._axis_lengths:
            obj = self._log.scene[target]
            box = obj.world_aabb(obj.pose)
            self._axis_lengths[target] = eq4_axis_length(box[1] - box[0])
        return self._axis_lengths[target]

    @locked
    def poses(self) -> dict[str, np.ndarray]:
        """Current object->world poses of all objects (the target's from the chain)."""
        st = self.state()
        poses = self._log.scene.initial_poses()
        if st.target is not None and st.pose is not None:
            poses[st.target] = st.pose
        return poses

    def pose_after(self, target: str, pose: np.ndarray, action: Proposal | EulerProposal) -> np.ndarray:
        """(4, 4) pose of ``target`` after one action from ``pose`` (Eq. 5 about the centre of its AABB at
        ``pose``, translation L * t-hat); the viewer's ghosts use this too."""
        box = self._log.scene[target].world_aabb(pose)
        center = (box[0] + box[1]) / 2.0
        length = self.axis_length_of(target)  # not axis_length(), which walks the chain each call
        if isinstance(action, EulerProposal):
            delta = action_delta(np.asarray(action.translation, dtype=float), length, center, euler_deg=action.rotation)
        else:
            delta = action_delta(
                np.asarray(action.translation, dtype=float),
                length,
                center,
                axis=action.dominant_rotation_axis,
                angle_deg=action.angle,
            )
        return delta @ np.asarray(pose, dtype=float)

    @locked
    def memory(self, frame) -> tuple[MemoryTurn, ...]:
        """Context turns from the current chain (what the next request would get, memory on)."""
        from vlmpose_core.engine.prompts import memory_turns

        return memory_turns(self.state().chain, self._log.state.prompts, frame)

    def next_kind(self, st: ChainSummary) -> tuple[StepKind, int] | None:
        """(kind, iteration) of the step after the chain ``st`` (None: the run has ended there)."""
        log = self._log.state
        if log.position in log.stops:
            return None
        last = st.chain[-1] if st.chain else None
        if last is not None and last.error is not None:
            return None
        if st.target is None:
            return ("select_target", 0) if last is not None and last.kind == "select_view" else ("select_view", 0)
        n = st.iterations
        if last is None or last.kind in ("select_target", "select_view", "apply"):
            if n < log.config.max_iterations:
                return "evaluate", n + 1
            if log.config.final_check and n > 0 and last is not None and last.kind == "apply":
                return "evaluate", n + 1
            return None
        if last.kind == "evaluate":
            if last.faithful or n >= log.config.max_iterations:
                return None
            return "propose", n + 1
        if last.kind == "propose":
            return "apply", n + 1
        return None

    @locked
    def status(self) -> Status:
        """How the run stands (found without preparing the next step: no rendering)."""
        st = self.state()
        if self.next_kind(st) is not None:
            return "waiting" if self.waiting_for_person() else "running"
        last = st.chain[-1] if st.chain else None
        if last is not None and last.error is not None:
            return "error"
        if self._log.state.position in self._log.state.stops:
            return "stopped"
        if last is not None and last.kind == "evaluate" and last.faithful:
            return "faithful"
        return "max_iterations"

    @locked
    def waiting_for_person(self) -> bool:
        """True when the next step waits for a person's answer (found without preparing the step)."""
        nxt = self.next_kind(self.state())
        role = None if nxt is None else STEP_ROLE[nxt[0]]
        return role is not None and self._roles.waits_for_person(role)

    @locked
    def error(self) -> str | None:
        chain = self.chain()
        if chain and chain[-1].error:
            return chain[-1].error
        return self._log.state.stops.get(self._log.state.position)

    @locked
    def next_step(self) -> tuple[StepKind, int, str | None] | None:
        """(kind, iteration, model) of the next step without preparing it (no rendering); None at the end."""
        nxt = self.next_kind(self.state())
        if nxt is None:
            return None
        role = STEP_ROLE[nxt[0]]
        return nxt[0], nxt[1], None if role is None else self._log.state.models[role].model

    @locked
    def branch_heads(self) -> dict[int, int | None]:
        """Branch id -> index of its latest step (its base when it has none yet)."""
        heads = {b.branch: b.base for b in self._log.state.branches}
        for rec in self._log.state.steps:
            heads[rec.branch] = rec.index
        return heads
