"""How a run ended: the result.json record, its truth and failure class, the models called, and its one writer.

A part of :class:`vlmpose_core.engine.engine.Engine` (``engine._results``), handed the
:class:`~vlmpose_core.engine.log.EngineLog` (the state, the scene, the session) and the
:class:`~vlmpose_core.engine.chain.Chain`.
The truth of a scene state (:mod:`vlmpose_core.truth.state`) is recorded on each evaluate, propose
and apply step (:meth:`EngineResults.with_truth`); ``result.json`` is rewritten after every event
that changes it (:meth:`EngineResults.refresh_result`), a verdict flip included.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from vlmpose_core.engine.answers import EulerProposal, Proposal
from vlmpose_core.engine.chain import Chain
from vlmpose_core.engine.log import EngineLog
from vlmpose_core.engine.records import Failure, LoopResult, Status, StepRecord
from vlmpose_core.engine.steps import locked
from vlmpose_core.engine.vocab import ROLES
from vlmpose_core.truth.state import SceneTruth, TruthJudge

REVISIT_UNITS = 0.25
"""Oscillation: the target comes back within this many axis lengths ..."""
REVISIT_DEG = 10.0
"""... and this many degrees of a pose it held two or more actions before, having left it."""
DISTANCE_EPS = 1e-6


class EngineResults:
    """How a run ended: the result.json record, the models called, and its one writer."""

    def __init__(self, log: EngineLog, chain: Chain, instruction: str) -> None:
        self._log = log
        self._chain = chain
        self._lock = log.lock
        self.instruction = instruction
        self._judge = TruthJudge(log.scene, instruction)
        self._written: dict | None = None  # what this engine last wrote to result.json

    def forget_names(self) -> None:
        """Objects were renamed: the instruction is judged against the names in use."""
        self._judge = TruthJudge(self._log.scene, self.instruction)

    @locked
    def result(self) -> LoopResult:
        chain = self._chain
        st = chain.state()
        calls = []
        for rec in st.chain:
            if not rec.attempts:
                continue
            use = rec.usage()
            calls.append(
                {
                    "role": rec.role,
                    "model": rec.model,
                    "seconds": float(use["seconds"] or rec.seconds),
                    "prompt_tokens": use["prompt_tokens"],
                    "completion_tokens": use["completion_tokens"],
                    "cost_usd": use["cost_usd"],
                }
            )
        called = self.models_called(st.chain)
        models = self._log.state.models
        names = sorted({name for role_names in called.values() for name in role_names}) or sorted(
            {spec.model for spec in models.values()}
        )
        model = (
            names[0]
            if len(names) == 1
            else ", ".join(f"{role}={'+'.join(called.get(role) or [models[role].model])}" for role in ROLES)
        )
        initial = None if st.target is None else np.asarray(self._log.scene[st.target].pose, dtype=float)
        status, error = chain.status(), chain.error()
        if status in ("running", "waiting"):  # exported mid-run: result.json only knows four statuses
            status, error = "stopped", f"not finished; the next step would be {chain.next_step()[0]}"
        truth = self.truth_at(st.target, st.pose)
        return LoopResult(
            status=status,
            error=error if status in ("error", "stopped") else None,
            instruction=self.instruction,
            model=model,
            target=st.target,
            related=st.related,
            iterations=st.iterations,
            initial_pose=initial,
            final_pose=st.pose,
            axis_length=chain.axis_length(),
            calls=calls,
            models=called,
            truth=truth,
            failure=self.failure_of(st.chain, status, truth),
        )

    # ------------------------------------------------------------------ truth
    def truth_at(self, target: str | None, pose) -> SceneTruth:
        """The geometric truth of the scene with ``target`` at ``pose`` (the others where they began)."""
        return self._judge.truth(target, pose, None if target is None else self._chain.axis_length_of(target))

    def instruction_goal(self, target: str):
        """The instruction's parsed goal with ``target`` moving (a ``truth.instructions.Goal``), or why it
        cannot be parsed (a str)."""
        return self._judge.goal(target)

    def step_truth(self, rec: StepRecord) -> SceneTruth:
        """The truth of the state step ``rec`` saw: as recorded, or computed for a step recorded without it."""
        return rec.truth if rec.truth is not None else self.truth_at(rec.target, rec.pose_before)

    def with_truth(self, rec: StepRecord) -> StepRecord:
        """``rec`` with its ``truth`` (evaluate, propose, apply) and ``distance_after`` (propose: after the
        proposed action; apply: after the applied one); ``rec`` itself for other steps."""
        if rec.kind not in ("evaluate", "propose", "apply") or rec.target is None or rec.pose_before is None:
            return rec
        after: Any = None
        if rec.kind == "apply":
            after = rec.pose_after
        elif isinstance(rec.answer, (Proposal, EulerProposal)):
            after = self._chain.pose_after(rec.target, np.asarray(rec.pose_before, dtype=float), rec.answer)
        return dataclasses.replace(
            rec,
            truth=self.truth_at(rec.target, rec.pose_before),
            distance_after=None if after is None else self.truth_at(rec.target, after).distance,
        )

    def failure_of(self, chain: Sequence[StepRecord], status: Status, truth: SceneTruth) -> Failure | None:
        """Why the run on ``chain`` did not end faithful and true (None when it did, or cannot be told).

        ``error``: it ended on an error. ``false_yes``: it stopped on a Yes the geometry refutes.
        ``false_no``: an evaluator said No to a scene the geometry finds faithful. ``oscillation``: the
        target came back to a pose it had left. ``regress``: the actions left it farther from the goal
        than it began. ``iteration_limit``: the actions ran out otherwise. A run still going (or
        stopped by a person) gets one of the first four that applies, else None.
        """
        if status == "error":
            return "error"
        if status == "faithful":
            return "false_yes" if truth.faithful is False else None
        if any(
            rec.kind == "evaluate" and rec.faithful is False and self.step_truth(rec).faithful is True for rec in chain
        ):
            return "false_no"
        applies = [rec for rec in chain if rec.kind == "apply" and rec.pose_before is not None]
        if applies and self._revisits(applies):
            return "oscillation"
        start = self.step_truth(applies[0]).distance if applies else None
        if start is not None and truth.distance is not None and truth.distance > start + DISTANCE_EPS:
            return "regress"
        return "iteration_limit" if status == "max_iterations" else None

    def _revisits(self, applies: Sequence[StepRecord]) -> bool:
        """Whether the target returns near a pose it held two or more actions before, having left it."""
        poses = np.stack(
            [np.asarray(applies[0].pose_before, dtype=float)]
            + [np.asarray(rec.pose_after, dtype=float) for rec in applies if rec.pose_after is not None]
        )
        return revisits(poses, REVISIT_UNITS * self._chain.axis_length_of(applies[0].target), REVISIT_DEG)

    @staticmethod
    def models_called(chain: list[StepRecord]) -> dict[str, list[str]]:
        """Role -> the models (or ``person``) that answered its steps on ``chain``, in order of first use."""
        called: dict[str, list[str]] = {}
        for rec in chain:
            if rec.role is not None and rec.model and (rec.attempts or rec.override or rec.answer is not None):
                names = called.setdefault(rec.role, [])
                if rec.model not in names:
                    names.append(rec.model)
        return called

    @locked
    def write_result(self, *, status: Status | None = None, error: str | None = None) -> Path | None:
        """Write ``<session>/result.json`` (atomically) from :meth:`result`: the one writer of that file.

        status, error : how the caller ended the run when the log cannot say (an interrupt, a crash
        outside any step). Returns the path, or None for an engine without a session folder.
        """
        session = self._log.session
        if session is None:
            return None
        data = self.result().to_json()
        if status is not None:
            data["status"], data["error"] = status, error
        path = session.write_json("result.json", data)
        self._written = data
        return path

    @locked
    def refresh_result(self) -> None:
        """Rewrite ``result.json`` when what it would say changed: after each event, once the run has ended
        or the file is there (a verdict flip, a rewind or the next step after the end make it stale)."""
        session = self._log.session
        if session is None or not self._log.state.steps:  # nothing has run (e.g. the renames of a new session)
            return
        if (
            self._written is None
            and self._chain.next_step() is not None
            and not (session.root / "result.json").exists()
        ):
            return
        if self.result().to_json() != self._written:
            self.write_result()


def revisits(poses: np.ndarray, radius_m: float, turn_deg: float) -> bool:
    """Whether a pose sequence comes back: some pose ``j`` is near pose ``i <= j - 2`` (within ``radius_m``
    metres and ``turn_deg`` degrees) while a pose between them is not near ``i``.

    poses : (N, 4, 4) object->world, in order. O(N^2) in numpy (a run's applies, re-judged on every
    result.json write)."""
    n = len(poses)
    if n < 3:
        return False
    t, rot = poses[:, :3, 3], poses[:, :3, :3]
    apart = np.linalg.norm(t[:, None, :] - t[None, :, :], axis=-1)
    cos = (np.einsum("akl,bkl->ab", rot, rot) - 1.0) / 2.0  # trace(Ra^T Rb) = 1 + 2 cos(angle)
    near = (apart <= radius_m) & (np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) <= turn_deg)
    i, j = np.arange(n)[:, None], np.arange(n)[None, :]
    left = ~near & (j > i)  # pose j (after i) is not near pose i
    first_left = np.where(left.any(axis=1), left.argmax(axis=1), n)
    return bool(np.any(near & (j >= i + 2) & (first_left[:, None] < j)))
