"""Running steps: the pending step, one step (its model call abandonable from any thread), streams.

A part of :class:`vlmpose_core.engine.engine.Engine` (``engine._runner``), handed the
:class:`~vlmpose_core.engine.log.EngineLog`, the engine's ``record`` and the other parts it runs steps with.
"""

from __future__ import annotations

import dataclasses
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, Iterator, Mapping, cast

import numpy as np

from vlmpose_core.engine import events as ev
from vlmpose_core.engine.agent import CallCancelled, CallProgress
from vlmpose_core.engine.answers import AnswerLimits, AnyAnswer, EulerProposal, Proposal, build
from vlmpose_core.engine.chain import Chain
from vlmpose_core.engine.commands import EngineCommands
from vlmpose_core.engine.inputs import StepInputs
from vlmpose_core.engine.log import EngineLog
from vlmpose_core.engine.records import LoopResult, Override, StepRecord
from vlmpose_core.engine.results import EngineResults
from vlmpose_core.engine.roles import Roles
from vlmpose_core.engine.steps import Flights, InFlight, PendingStep, StepAbandoned, locked
from vlmpose_core.engine.steps import attempt_json as _attempt_json
from vlmpose_core.engine.steps import mat as _mat
from vlmpose_core.engine.steps import to_answer as _to_answer
from vlmpose_core.engine.vocab import answer_kind
from vlmpose_core.errors import VlmposeError
from vlmpose_core.geometry.pose import action_for_delta

_IMAGE_READERS = ThreadPoolExecutor(max_workers=2, thread_name_prefix="vlmpose-images")
"""Two threads (started on first use), shared by every engine of the process, that decode recorded images."""


class StepRunner:
    """Running steps: the pending step, one step (its model call abandonable from any thread), streams.

    listener : gives the engine's ``on_progress`` (None: nobody listens) when a partial answer comes.
    """

    def __init__(
        self,
        log: EngineLog,
        record: Callable[..., None],
        *,
        chain: Chain,
        inputs: StepInputs,
        results: EngineResults,
        roles: Roles,
        commands: EngineCommands,
        flights: Flights,
        listener: Callable[[], Callable[[CallProgress], None] | None],
    ) -> None:
        self._log = log
        self._record = record
        self._chain = chain
        self._inputs = inputs
        self._results = results
        self._roles = roles
        self._commands = commands
        self._flights = flights
        self._listener = listener
        self._lock = log.lock
        self._pending: tuple[int, PendingStep | None] | None = None
        self.result = results.result  # what run() returns

    @locked
    def pending(self) -> PendingStep | None:
        """The next step with its inputs (rendered images, filled prompt), or None when the run ended."""
        if self._pending is not None and self._pending[0] == self._log.version:
            return self._pending[1]
        st = self._chain.state()
        nxt = self._chain.next_kind(st)
        started = time.perf_counter()
        pending = None if nxt is None else self._inputs.prepare(st, *nxt)
        if pending is not None:
            pending = dataclasses.replace(pending, render_seconds=time.perf_counter() - started)
        self._pending = (self._log.version, pending)
        return pending

    def step(
        self,
        answer: AnyAnswer | Mapping[str, Any] | str | None = None,
        *,
        by: str = "person",
        templates: Mapping[str, str] | None = None,
    ) -> StepRecord:
        """Run the pending step and record it.

        answer : answer the step instead of the model (an answers.* model, a wire dict or raw JSON);
            recorded as an override ``by`` whoever gave it. Needed when the step waits for a person.
            For an apply step it replaces the action about to be applied.
        templates : template texts for this step only (:meth:`set_step_templates`).
        Returns the record; a failed model call gives a record with ``error`` set (status "error").
        Raises :class:`StepAbandoned` when :meth:`request_stop` came while the model call was in
        flight: nothing is recorded as a step, the branch is stopped just before it.
        The model call runs without the engine's lock, so other threads can read the state meanwhile.
        """
        flight = self._flights.start()
        try:
            return self._step(flight, answer, by, templates)
        finally:
            self._flights.end(flight)

    def _step(self, flight: InFlight, answer, by: str, templates) -> StepRecord:
        with self._lock:
            if templates is not None:
                self._commands.set_step_templates(templates)
            pending = self.pending()
            if pending is None:
                raise VlmposeError(f"the run has ended ({self._chain.status()}); rewind to an earlier step to continue")
            started = time.time()
            st = self._chain.state()
            fields: dict[str, Any] = dict(  # the record's fields, made into the (frozen) record once known
                index=pending.index,
                kind=pending.kind,
                branch=self._log.state.branch,
                parent=self._log.state.head,
                iteration=pending.iteration,
                role=pending.role,
                model=pending.model,
                pose_before=_mat(pending.pose_before),
                started_at=started,
                templates=dict(pending.templates),
                prompt_versions=dict(pending.prompt_versions),
                target=st.target,
                related=list(st.related),
            )
            agent = None
            if pending.kind == "apply":
                action = cast("Proposal | EulerProposal", pending.action)  # the proposer's answer
                if answer is not None:
                    kind = answer_kind("proposer", euler=self._log.state.config.euler)
                    instead = cast("Proposal | EulerProposal", _to_answer(kind, answer, AnswerLimits()))
                    fields["override"] = Override(by=by, answer=instead, replaced=action)
                    action = instead
                fields["answer"] = action
                fields["pose_after"] = _mat(self._chain.pose_after(st.target, st.pose, action))
            else:
                limits = pending.request.limits
                given = None if answer is None else _to_answer(pending.request.kind, answer, limits)  # bad: raise now
                if given is None and pending.waits_for_person:
                    raise VlmposeError(
                        f"the {pending.kind} step waits for a person's answer "
                        f"(model 'human'); give it with step(answer=...)"
                    )
                if given is None:
                    agent = self._roles.agent(pending.role)  # cannot be made (routing to confirm ...): nothing written
                fields.update(self._inputs_of(pending))
                if given is not None:
                    fields.update(model=by, answer=given, override=Override(by=by, answer=given))
        if agent is not None:  # the model call, outside the lock; a stop request abandons it (and ends its stream)
            request = dataclasses.replace(
                pending.request, on_progress=self._progress_of(flight), on_cancel=flight.on_abandon
            )
            try:
                reply = flight.call(lambda: agent.answer(request))
                answered = _to_answer(pending.request.kind, reply.answer, limits)
                fields.update(
                    raw=reply.raw,
                    answer=answered,
                    model_answer=answered,
                    model=reply.model or pending.model,
                    attempts=_attempts_json(reply.attempts, pending.render_seconds),
                )
            except StepAbandoned:
                self._abandoned(fields, flight, pending.prompt_texts)
                raise
            except VlmposeError as exc:
                fields["error"] = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                fields["attempts"] = _attempts_json(getattr(exc, "attempts", None) or [], pending.render_seconds)
            except Exception as exc:  # a bug in an agent still ends the run cleanly, recorded
                first = str(exc).splitlines()[0] if str(exc) else ""
                fields["error"] = f"the {pending.role} agent failed unexpectedly: {type(exc).__name__}: {first}"
        with self._lock:
            if pending.kind != "apply":
                fields["pose_after"] = fields["pose_before"]
            rec = StepRecord(**fields, seconds=time.time() - started)
            if pending.kind != "apply" and rec.error is None:
                rec = rec.with_selection()
            rec = self._results.with_truth(rec)
            # recording rewrites result.json when the run ended with this step, before anyone is told
            self._record(*self._template_text_events(pending.prompt_texts), ev.StepEvent(record=rec))
            rec = self._log.state.steps[rec.index]  # the record as stored (what a key-shaped string became)
            stop_after = self._flights.end(flight)  # from here on a stop request finds no step in flight
            if stop_after:  # the stop came after the answer: the step counts, the branch stops after it
                self._commands.stop_here(flight.reason)
        return rec

    def _progress_of(self, flight: InFlight) -> Callable[[CallProgress], None]:
        """The ``on_progress`` of a step's request: the partial answer goes to :attr:`on_progress` (if set);
        once the step is abandoned the agent's stream is ended (CallCancelled)."""

        def progress(update: CallProgress) -> None:
            if flight.abandoned:
                raise CallCancelled(flight.reason)
            listener = self._listener()
            if listener is not None:
                listener(update)

        return progress

    def _abandoned(self, fields: Mapping[str, Any], flight: InFlight, texts: Mapping[str, str]) -> None:
        """Record an abandoned step (an "abandoned" event, not a step) and stop the branch before it."""
        with self._lock:
            rec = StepRecord(
                **fields,
                error=f"abandoned: {flight.reason} while the model call was in flight",
                seconds=time.time() - fields["started_at"],
            )
            self._record(*self._template_text_events(texts), ev.AbandonedEvent(step=rec.to_json()))
            self._commands.stop_here(flight.reason)

    def _template_text_events(self, texts: Mapping[str, str]) -> list[ev.TemplateTextEvent]:
        """A ``template_text`` event for each template text (name -> text) this session has not kept yet
        (written in the same line batch as the step that used it)."""
        from vlmpose_core.engine.prompts import template_version

        new: dict[str, ev.TemplateTextEvent] = {}
        for name, text in texts.items():
            version = template_version(text)
            if version not in self._log.state.template_texts and version not in new:
                new[version] = ev.TemplateTextEvent(version=version, name=name, text=text)
        return list(new.values())

    def _inputs_of(self, pending: PendingStep) -> dict[str, Any]:
        """The record fields of a step's inputs (prompt texts, memory, cameras, labels), its images written."""
        req = pending.request
        assert req is not None, "an apply step has no inputs"
        stem = f"step{pending.index:04d}"
        session = self._log.session
        if session is not None:  # a step abandoned at this index keeps its images: take a fresh stem
            tries = 1
            while (session.root / "images" / f"{stem}_1.png").exists():
                stem, tries = f"step{pending.index:04d}-{tries}", tries + 1
        image_files = []
        for im in req.images:
            name = f"{stem}_{im.number}.png"
            if session is not None:
                session.write_image(name, im.pixels)
            image_files.append(name)
        return dict(
            system=req.system,
            user=req.user,
            memory=[{"role": m.role, "text": m.text} for m in req.memory],
            cameras=[c.to_json() for c in pending.cameras],
            labels=dict(pending.labels),
            image_files=image_files,
        )

    @locked
    def action_to(self, new_pose: np.ndarray, *, reasoning: str = "") -> Proposal | EulerProposal:
        """The action that moves the target from its current pose to ``new_pose`` (the inverse of Eq. 5).

        In single-axis mode the rotation is reduced to its dominant world axis, so the result is
        the closest action a proposer could have given; the viewer turns a gizmo drag into one.
        """
        st = self._chain.state()
        if st.target is None or st.pose is None:
            raise VlmposeError("no target yet: step until the target is selected before moving it")
        box = self._log.scene[st.target].world_aabb(st.pose)
        delta = np.asarray(new_pose, dtype=float) @ np.linalg.inv(st.pose)
        t_hat, axis, angle, euler = action_for_delta(
            delta, self._chain.axis_length(), (box[0] + box[1]) / 2.0, euler=self._log.state.config.euler
        )
        translation = tuple(float(x) for x in t_hat)
        if euler is not None:
            return cast(
                EulerProposal, build("proposer_euler", translation=translation, rotation=euler, reasoning=reasoning)
            )
        return cast(
            Proposal,
            build("proposer", translation=translation, dominant_rotation_axis=axis, angle=angle, reasoning=reasoning),
        )

    def answer_as_person(
        self, answer: AnyAnswer | Mapping[str, Any] | str, *, kind: str, by: str = "person"
    ) -> list[StepRecord]:
        """A person's answer for the ``kind`` step in front of them (the viewer's Override tab); the records made.

        If that step waits for a person, the answer is the step's answer. Otherwise it overrides the
        last answer of that kind before it takes effect, and a person's action is applied at once
        (the proposer's was about to be). VlmposeError when no ``kind`` answer can be given now.
        """
        pending = self.pending()
        if pending is not None and pending.waits_for_person and pending.kind == kind:
            return [self.step(answer=answer, by=by)]
        log = self._log.state
        head = log.steps[log.head] if log.head is not None else None
        if head is None or head.kind != kind:
            who = "the proposer answers" if kind == "propose" else "the evaluator answers"
            raise VlmposeError(f"there is no {kind} answer to override now; step until {who}")
        self._commands.override(answer, by=by)
        nxt = self.pending()
        if kind == "propose" and nxt is not None and nxt.kind == "apply":
            return [self.step()]
        return []

    @locked
    def continue_run(self) -> str | None:
        """Make an ended run go on, as Step does: the loop's one policy for it. Returns what it did, or None.

        After a failed step, that step runs again on a new branch (with the models in use now);
        after a stop (Stop, Ctrl-C, a closed viewer), the branch resumes. A run that ended by
        itself (faithful, or out of iterations) stays ended: :meth:`step` then says so.
        """
        if self._flights.running or self.pending() is not None:
            return None
        chain = self._chain.chain()
        if chain and chain[-1].error is not None:
            failed = chain[-1]
            self._commands.rewind(failed.index)
            return f"step #{failed.index} failed before; it runs again on a new branch with the current model settings"
        if self._commands.resume():
            return "the stopped run continues from its last step"
        return None

    def stream(self, should_continue: Callable[[PendingStep], bool] | None = None) -> Iterator[StepRecord]:
        """Run steps until the end (or a step that waits for a person, a failed or an abandoned step), yielding
        each record. ``should_continue(pending)``, when given, is asked before each step runs (its inputs
        prepared): False ends the stream there, the step not run (e.g. the viewer's Pause)."""
        while True:
            pending = self.pending()
            if pending is None or pending.waits_for_person:
                return
            if should_continue is not None and not should_continue(pending):
                return
            try:
                rec = self.step()
            except StepAbandoned:
                return
            yield rec
            if rec.error is not None:
                return

    def run(self) -> LoopResult:
        """Drain :meth:`stream` and return the result."""
        for _ in self.stream():
            pass
        return self.result()

    def step_images(self, record: StepRecord) -> list[np.ndarray]:
        """(H, W, 3) uint8 images a recorded step showed the model, read back from the session (decoded side
        by side: PNG decoding lets go of the GIL, so ten views of 1024 px take half the time on two cores)."""
        session = self._log.session
        if session is None:
            raise VlmposeError("this engine has no session folder, so recorded images are not kept")
        return list(_IMAGE_READERS.map(session.read_image, record.image_files))


def _attempts_json(attempts, render_seconds: float) -> list[dict[str, Any]]:
    """The recorded attempts of a model call; the first one's timing (an agent that records one) starts with
    the step's render time."""
    out = [_attempt_json(a) for a in attempts]
    if out and isinstance(out[0].get("timing"), dict):
        out[0]["timing"] = {"render_s": render_seconds, **out[0]["timing"]}
    return out
