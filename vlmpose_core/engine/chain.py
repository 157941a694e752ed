"""What the chain of steps from the root to the current head implies: target, pose, status, next step.

A part of :class:`vlmpose_core.engine.engine.Engine` (a mixin); it uses the engine's state and lock.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from vlmpose_core.engine.agent import MemoryTurn
from vlmpose_core.engine.records import Status, StepKind, StepRecord
from vlmpose_core.engine.steps import locked
from vlmpose_core.engine.vocab import STEP_ROLE
from vlmpose_core.geometry.pose import axis_length as eq4_axis_length


@dataclass
class ChainSummary:
    """What the chain from root to head implies (see :meth:`ChainState.state`)."""

    chain: list[StepRecord]
    target: str | None
    related: list[str]
    pose: np.ndarray | None
    iterations: int
    selection_camera: Any = None


class ChainState:
    """What the chain of steps from the root to the current head implies: target, pose, status, next step."""

    @locked
    def chain(self, head: int | None = ...) -> list[StepRecord]:  # type: ignore[assignment]
        """Records from the root to ``head`` (default: the current head), oldest first."""
        index = self.head if head is ... else head
        out: list[StepRecord] = []
        while index is not None:
            rec = self.steps[index]
            out.append(rec)
            index = rec.parent
        return out[::-1]

    @locked
    def state(self) -> ChainSummary:
        chain = self.chain()
        target, related = self.given_target, list(self.given_related)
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
            pose = np.asarray(self.scene[target].pose, dtype=float)
        iterations = sum(1 for rec in chain if rec.kind == "apply" and rec.error is None)
        return ChainSummary(chain, target, related, pose, iterations, camera)

    @property
    @locked
    def target(self) -> str | None:
        return self.state().target

    @property
    @locked
    def related(self) -> list[str]:
        return self.state().related

    @property
    @locked
    def axis_length(self) -> float | None:
        """L (Eq. 4) from the target's AABB at its initial pose; None before selection."""
        target = self.state().target
        return None if target is None else self.axis_length_of(target)

    @locked
    def axis_length_of(self, target: str) -> float:
        """L (Eq. 4) of object ``target`` from its AABB at its initial pose (cached; no walk of the chain)."""
        if target not in self._axis_lengths:
            box = self.scene[target].world_aabb(self.scene[target].pose)
            self._axis_lengths[target] = eq4_axis_length(box[1] - box[0])
        return self._axis_lengths[target]

    @property
    @locked
    def poses(self) -> dict[str, np.ndarray]:
        """Current object->world poses of all objects (the target's from the chain)."""
        st = self.state()
        poses = self.scene.initial_poses()
        if st.target is not None and st.pose is not None:
            poses[st.target] = st.pose
        return poses

    @property
    @locked
    def pose(self) -> np.ndarray | None:
        """(4, 4) current pose of the target (None before selection)."""
        return self.state().pose

    @property
    @locked
    def iterations(self) -> int:
        return self.state().iterations

    @locked
    def memory(self) -> tuple[MemoryTurn, ...]:
        """Context turns from the current chain (what the next request would get, memory on)."""
        from vlmpose_core.engine.prompts import memory_turns

        return memory_turns(self.state().chain, self.prompts, self.frame)

    def _next_kind(self, st: ChainSummary) -> tuple[StepKind, int] | None:
        if self._log_state.position in self._log_state.stops:
            return None
        last = st.chain[-1] if st.chain else None
        if last is not None and last.error is not None:
            return None
        if st.target is None:
            return ("select_target", 0) if last is not None and last.kind == "select_view" else ("select_view", 0)
        n = st.iterations
        if last is None or last.kind in ("select_target", "select_view", "apply"):
            if n < self.config.max_iterations:
                return "evaluate", n + 1
            if self.config.final_check and n > 0 and last is not None and last.kind == "apply":
                return "evaluate", n + 1
            return None
        if last.kind == "evaluate":
            if last.faithful or n >= self.config.max_iterations:
                return None
            return "propose", n + 1
        if last.kind == "propose":
            return "apply", n + 1
        return None

    @property
    @locked
    def status(self) -> Status:
        """How the run stands (found without preparing the next step: no rendering)."""
        st = self.state()
        if self._next_kind(st) is not None:
            return "waiting" if self.waiting_for_person else "running"
        last = st.chain[-1] if st.chain else None
        if last is not None and last.error is not None:
            return "error"
        if self._log_state.position in self._log_state.stops:
            return "stopped"
        if last is not None and last.kind == "evaluate" and last.faithful:
            return "faithful"
        return "max_iterations"

    @property
    @locked
    def waiting_for_person(self) -> bool:
        """True when the next step waits for a person's answer (found without preparing the step)."""
        nxt = self._next_kind(self.state())
        role = None if nxt is None else STEP_ROLE[nxt[0]]
        if role is None:
            return False
        return self.models[role]["model"] == "human" or bool(getattr(self._agents.get(role), "waits_for_person", False))

    @property
    @locked
    def done(self) -> bool:
        return self.pending() is None

    @property
    @locked
    def error(self) -> str | None:
        chain = self.chain()
        if chain and chain[-1].error:
            return chain[-1].error
        return self._log_state.stops.get(self._log_state.position)

    @locked
    def next_step(self) -> tuple[StepKind, int, str | None] | None:
        """(kind, iteration, model) of the next step without preparing it (no rendering); None at the end."""
        nxt = self._next_kind(self.state())
        if nxt is None:
            return None
        role = STEP_ROLE[nxt[0]]
        return nxt[0], nxt[1], None if role is None else self.models[role]["model"]

    @locked
    def records(self) -> list[StepRecord]:
        """A copy of every recorded step (all branches), by index."""
        return list(self.steps)

    @locked
    def branch_heads(self) -> dict[int, int | None]:
        """Branch id -> index of its latest step (its base when it has none yet)."""
        heads = {b.branch: b.base for b in self.branches}
        for rec in self.steps:
            heads[rec.branch] = rec.index
        return heads

