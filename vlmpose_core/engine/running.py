"""Running steps: the pending step, one step (its model call abandonable from any thread), streams.

A part of :class:`vlmpose_core.engine.engine.Engine` (a mixin); it uses the engine's state and lock.
"""

from __future__ import annotations

import dataclasses
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, Iterator, Mapping

import numpy as np

from vlmpose_core.engine import events as ev
from vlmpose_core.engine.agent import CallCancelled, CallProgress
from vlmpose_core.engine.answers import AnswerLimits, AnyAnswer, EulerProposal, Proposal, build
from vlmpose_core.engine.records import LoopResult, Override, StepRecord
from vlmpose_core.engine.steps import InFlight, PendingStep, StepAbandoned, locked
from vlmpose_core.engine.steps import attempt_json as _attempt_json
from vlmpose_core.engine.steps import mat as _mat
from vlmpose_core.engine.steps import to_answer as _to_answer
from vlmpose_core.engine.vocab import answer_kind
from vlmpose_core.errors import VlmposeError
from vlmpose_core.geometry.pose import action_delta, action_for_delta

_IMAGE_READERS = ThreadPoolExecutor(max_workers=2, thread_name_prefix="vlmpose-images")
"""Two threads (started on first use), shared by every engine of the process, that decode recorded images."""


class StepRunner:
    """Running steps: the pending step, one step (its model call abandonable from any thread), streams."""

    on_progress: Callable[[CallProgress], None] | None = None
    """Called (on the model call's thread) with each partial answer of a streaming agent's call in flight."""

    @locked
    def pending(self) -> PendingStep | None:
        """The next step with its inputs (rendered images, filled prompt), or None when the run ended."""
        if self._pending is not None and self._pending[0] == self._version:
            return self._pending[1]
        st = self.state()
        nxt = self._next_kind(st)
        started = time.perf_counter()
        pending = None if nxt is None else self._prepare(st, *nxt)
        if pending is not None:
            pending = dataclasses.replace(pending, render_seconds=time.perf_counter() - started)
        self._pending = (self._version, pending)
        return pending

    def step(self, answer: AnyAnswer | Mapping[str, Any] | str | None = None, *, by: str = "person",
             templates: Mapping[str, str] | None = None) -> StepRecord:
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
        flight = InFlight()
        with self._flight_lock:
            if self._inflight is not None:
                raise VlmposeError("a step is already running; wait for it or stop it")
            self._inflight = flight
        try:
            return self._step(flight, answer, by, templates)
        finally:
            with self._flight_lock:
                if self._inflight is flight:
                    self._inflight = None

    def _step(self, flight: InFlight, answer, by: str, templates) -> StepRecord:
        with self._lock:
            if templates is not None:
                self.set_step_templates(templates)
            pending = self.pending()
            if pending is None:
                raise VlmposeError(f"the run has ended ({self.status}); rewind to an earlier step to continue")
            started = time.time()
            rec = StepRecord(index=pending.index, kind=pending.kind, branch=self.branch, parent=self.head,
                             iteration=pending.iteration, role=pending.role, model=pending.model,
                             pose_before=_mat(pending.pose_before), started_at=started,
                             templates=dict(pending.templates), prompt_versions=dict(pending.prompt_versions))
            st = self.state()
            rec.target, rec.related = st.target, list(st.related)
            agent = None
            if pending.kind == "apply":
                action = pending.action
                if answer is not None:
                    kind = answer_kind("proposer", euler=self.config.euler)
                    given = _to_answer(kind, answer, AnswerLimits())
                    rec.override = Override(by=by, answer=given, replaced=action)
                    action = given
                rec.answer = action
                rec.pose_after = _mat(self.pose_after(st.target, st.pose, action))
            else:
                limits = pending.request.limits
                given = None if answer is None else _to_answer(pending.request.kind, answer, limits)  # bad: raise now
                if given is None and pending.waits_for_person:
                    raise VlmposeError(f"the {pending.kind} step waits for a person's answer "
                                       f"(model 'human'); give it with step(answer=...)")
                if given is None:
                    agent = self.agent(pending.role)  # cannot be made (routing to confirm ...): nothing written
                self._fill_inputs(rec, pending)
                if given is not None:
                    rec.model, rec.answer = by, given
                    rec.override = Override(by=by, answer=given)
        if agent is not None:  # the model call, outside the lock; a stop request abandons it (and ends its stream)
            request = dataclasses.replace(pending.request, on_progress=self._progress_of(flight),
                                          on_cancel=flight.on_abandon)
            try:
                reply = flight.call(lambda: agent.answer(request))
                answered = _to_answer(pending.request.kind, reply.answer, limits)
                rec.raw, rec.answer, rec.model_answer = reply.raw, answered, answered
                rec.model = reply.model or pending.model
                rec.attempts = [_attempt_json(a) for a in reply.attempts]
                _note_render_time(rec.attempts, pending.render_seconds)
            except StepAbandoned:
                self._abandoned(rec, flight, pending.prompt_texts)
                raise
            except VlmposeError as exc:
                rec.error = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                rec.attempts = [_attempt_json(a) for a in getattr(exc, "attempts", None) or []]
                _note_render_time(rec.attempts, pending.render_seconds)
            except Exception as exc:  # a bug in an agent still ends the run cleanly, recorded
                first = str(exc).splitlines()[0] if str(exc) else ""
                rec.error = f"the {pending.role} agent failed unexpectedly: {type(exc).__name__}: {first}"
        with self._lock:
            if pending.kind != "apply":
                if rec.error is None:
                    rec.take_selection()
                rec.pose_after = rec.pose_before
            rec.seconds = time.time() - started
            self.fill_truth(rec)
            # recording rewrites result.json when the run ended with this step, before anyone is told
            self._record(*self._template_text_events(pending.prompt_texts), ev.StepEvent(record=rec))
            rec = self.steps[rec.index]  # the record as stored (what a key-shaped string became)
            with self._flight_lock:  # from here on a stop request finds no step in flight (it returns False)
                self._inflight = None
                stop_after = flight.abandoned
            if stop_after:  # the stop came after the answer: the step counts, the branch stops after it
                self._stop_here(flight.reason)
        return rec

    def _progress_of(self, flight: InFlight) -> Callable[[CallProgress], None]:
        """The ``on_progress`` of a step's request: the partial answer goes to :attr:`on_progress` (if set);
        once the step is abandoned the agent's stream is ended (CallCancelled)."""

        def progress(update: CallProgress) -> None:
            if flight.abandoned:
                raise CallCancelled(flight.reason)
            listener = self.on_progress
            if listener is not None:
                listener(update)

        return progress

    def _abandoned(self, rec: StepRecord, flight: InFlight, texts: Mapping[str, str]) -> None:
        """Record an abandoned step (an "abandoned" event, not a step) and stop the branch before it."""
        with self._lock:
            rec.error = f"abandoned: {flight.reason} while the model call was in flight"
            rec.seconds = time.time() - rec.started_at
            self._record(*self._template_text_events(texts), ev.AbandonedEvent(step=rec.to_json()))
            self._stop_here(flight.reason)

    def _template_text_events(self, texts: Mapping[str, str]) -> list[ev.TemplateTextEvent]:
        """A ``template_text`` event for each template text (name -> text) this session has not kept yet
        (written in the same line batch as the step that used it)."""
        from vlmpose_core.engine.prompts import template_version

        new: dict[str, ev.TemplateTextEvent] = {}
        for name, text in texts.items():
            version = template_version(text)
            if version not in self._log_state.template_texts and version not in new:
                new[version] = ev.TemplateTextEvent(version=version, name=name, text=text)
        return list(new.values())

    def _refuse_while_running(self) -> None:
        if self._inflight is not None:
            raise VlmposeError("a step is running; wait for it to finish or stop it first")

    def request_stop(self, reason: str = "stopped by the user") -> bool:
        """Abandon the step in flight now (any thread; its late answer is dropped). False if none runs."""
        with self._flight_lock:
            if self._inflight is None:
                return False
            self._inflight.abandon(reason)
            return True

    @property
    def running(self) -> bool:
        """True while :meth:`step` runs (on any thread)."""
        return self._inflight is not None

    def _fill_inputs(self, rec: StepRecord, pending: PendingStep) -> None:
        req = pending.request
        rec.system, rec.user = req.system, req.user
        rec.memory = [{"role": m.role, "text": m.text} for m in req.memory]
        rec.cameras = [c.to_json() for c in pending.cameras]
        rec.labels = dict(pending.labels)
        stem = f"step{rec.index:04d}"
        if self.session is not None:  # a step abandoned at this index keeps its images: take a fresh stem
            tries = 1
            while (self.session.root / "images" / f"{stem}_1.png").exists():
                stem, tries = f"step{rec.index:04d}-{tries}", tries + 1
        for im in req.images:
            name = f"{stem}_{im.number}.png"
            if self.session is not None:
                self.session.write_image(name, im.pixels)
            rec.image_files.append(name)

    def pose_after(self, target: str, pose: np.ndarray, action: Proposal | EulerProposal) -> np.ndarray:
        """(4, 4) pose of ``target`` after one action from ``pose`` (Eq. 5 about the centre of its AABB at
        ``pose``, translation L * t-hat); the viewer's ghosts use this too."""
        box = self.scene[target].world_aabb(pose)
        center = (box[0] + box[1]) / 2.0
        length = self.axis_length_of(target)  # not self.axis_length, which walks the chain each call
        if isinstance(action, EulerProposal):
            delta = action_delta(action.translation, length, center, euler_deg=action.rotation)
        else:
            delta = action_delta(action.translation, length, center,
                                 axis=action.dominant_rotation_axis, angle_deg=action.angle)
        return delta @ np.asarray(pose, dtype=float)

    @locked
    def action_to(self, new_pose: np.ndarray, *, reasoning: str = "") -> Proposal | EulerProposal:
        """The action that moves the target from its current pose to ``new_pose`` (the inverse of Eq. 5).

        In single-axis mode the rotation is reduced to its dominant world axis, so the result is
        the closest action a proposer could have given; the viewer turns a gizmo drag into one.
        """
        st = self.state()
        if st.target is None or st.pose is None:
            raise VlmposeError("no target yet: step until the target is selected before moving it")
        box = self.scene[st.target].world_aabb(st.pose)
        delta = np.asarray(new_pose, dtype=float) @ np.linalg.inv(st.pose)
        t_hat, axis, angle, euler = action_for_delta(delta, self.axis_length, (box[0] + box[1]) / 2.0,
                                                     euler=self.config.euler)
        translation = tuple(float(x) for x in t_hat)
        if euler is not None:
            return build("proposer_euler", translation=translation, rotation=euler, reasoning=reasoning)
        return build("proposer", translation=translation, dominant_rotation_axis=axis, angle=angle, reasoning=reasoning)


    def answer_as_person(self, answer: AnyAnswer | Mapping[str, Any] | str, *, kind: str,
                         by: str = "person") -> list[StepRecord]:
        """A person's answer for the ``kind`` step in front of them (the viewer's Override tab); the records made.

        If that step waits for a person, the answer is the step's answer. Otherwise it overrides the
        last answer of that kind before it takes effect, and a person's action is applied at once
        (the proposer's was about to be). VlmposeError when no ``kind`` answer can be given now.
        """
        pending = self.pending()
        if pending is not None and pending.waits_for_person and pending.kind == kind:
            return [self.step(answer=answer, by=by)]
        head = self.steps[self.head] if self.head is not None else None
        if head is None or head.kind != kind:
            who = "the proposer answers" if kind == "propose" else "the evaluator answers"
            raise VlmposeError(f"there is no {kind} answer to override now; step until {who}")
        self.override(answer, by=by)
        nxt = self.pending()
        if kind == "propose" and nxt is not None and nxt.kind == "apply":
            return [self.step()]
        return []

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
        if self.session is None:
            raise VlmposeError("this engine has no session folder, so recorded images are not kept")
        return list(_IMAGE_READERS.map(self.session.read_image, record.image_files))


def _note_render_time(attempts: list[dict[str, Any]], seconds: float) -> None:
    """The first attempt's timing (an agent that records one) starts with the step's render time."""
    if attempts and isinstance(attempts[0].get("timing"), dict):
        attempts[0]["timing"] = {"render_s": seconds, **attempts[0]["timing"]}
