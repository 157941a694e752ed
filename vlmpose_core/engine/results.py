"""How a run ended: the result.json record, the models called, and its one writer.

A part of :class:`vlmpose_core.engine.engine.Engine` (a mixin); it uses the engine's state and lock.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vlmpose_core.engine.records import LoopResult, Status, StepRecord
from vlmpose_core.engine.steps import locked
from vlmpose_core.engine.vocab import ROLES


class EngineResults:
    """How a run ended: the result.json record, the models called, and its one writer."""

    @locked
    def result(self) -> LoopResult:
        st = self.state()
        calls = []
        for rec in st.chain:
            if not rec.attempts:
                continue
            use = rec.usage()
            calls.append({"role": rec.role, "model": rec.model, "seconds": float(use["seconds"] or rec.seconds),
                          "prompt_tokens": use["prompt_tokens"], "completion_tokens": use["completion_tokens"],
                          "cost_usd": use["cost_usd"]})
        called = self.models_called(st.chain)
        names = sorted({name for role_names in called.values() for name in role_names}) or \
            sorted({spec["model"] for spec in self.models.values()})
        model = names[0] if len(names) == 1 else ", ".join(
            f"{role}={'+'.join(called.get(role) or [self.models[role]['model']])}" for role in ROLES)
        initial = None if st.target is None else np.asarray(self.scene[st.target].pose, dtype=float)
        status, error = self.status, self.error
        if status in ("running", "waiting"):  # exported mid-run: result.json only knows four statuses
            pending = self.pending()
            status, error = "stopped", f"not finished; the next step would be {pending.kind}"
        return LoopResult(status=status, error=error if status in ("error", "stopped") else None,
                          instruction=self.instruction, model=model, target=st.target, related=st.related,
                          iterations=st.iterations, initial_pose=initial, final_pose=st.pose,
                          axis_length=self.axis_length, calls=calls, models=called)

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
        if self.session is None:
            return None
        data = self.result().to_json()
        if status is not None:
            data["status"], data["error"] = status, error
        return self.session.write_json("result.json", data)

