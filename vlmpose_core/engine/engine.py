"""The closed-loop engine (paper Sec. 3): selection once, then evaluate -> propose -> apply.

The engine advances in explicit steps, each one model call or one pose update::

    select_view -> select_target -> (evaluate -> propose -> apply)*

A caller (``vlmpose run``, the viewer, the benchmark) drives it either step by step::

    engine = Engine.create(scene, "put the mug left of the plate", model="heuristic",
                           session_dir="out/session")
    while (pending := engine.pending()) is not None:
        pending.images, pending.request.user      # inspect inputs before the call
        record = engine.step()                    # or engine.step(answer={...}) to answer for the model
    engine.result()                               # the DESIGN.md result.json dict

or by draining the generator ``engine.stream()`` (``engine.run()`` does that), which
yields one :class:`StepRecord` per finished step. Between steps a caller may
:meth:`Engine.override` the last answer (before it is applied), :meth:`Engine.set_agent`
for a role, :meth:`Engine.set_template` (the template in use) or
:meth:`Engine.set_step_templates` (texts for the next step only, kept in its record),
:meth:`Engine.rewind` to an earlier step (a new branch; earlier branches stay),
:meth:`Engine.stop` / :meth:`Engine.resume`, or (before the first step)
:meth:`Engine.rename_object`.

Threads: one thread drives the engine; any thread may read it (``state``, ``chain``,
``records``, ``pose`` ... take the engine's lock) and call :meth:`Engine.request_stop`, which
abandons a model call in flight at once: :meth:`Engine.step` raises :class:`StepAbandoned`,
nothing is recorded as a step (the session gets an ``"abandoned"`` event), the branch is
stopped just before it, and :meth:`Engine.resume` runs it again. The model call itself runs
on its own thread without the lock, so reads never wait for a model.

State is a pure function of the chain of steps from the current branch head back to the
root, so reopening a session (:meth:`Engine.open`) rebuilds exactly the same state; a step
that was in flight when the process died is simply pending again.

Iteration protocol (authors'): one evaluation, then, if not faithful, one action; after the
``max_iterations``-th action the loop ends without another evaluation unless
``final_check`` is on. ``iterations`` in the result = actions applied.
"""

from __future__ import annotations

import dataclasses
import functools
import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np

from vlmpose_core.engine.agent import Agent, MemoryTurn, agent_name, make_agent
from vlmpose_core.engine.answers import AnswerLimits, AnyAnswer, EulerProposal, Proposal, build
from vlmpose_core.errors import VlmposeError
from vlmpose_core.engine import events as ev
from vlmpose_core.engine.events import LogState, ModelSpec, apply_event
from vlmpose_core.geometry.pose import action_delta, action_for_delta, axis_length as eq4_axis_length
from vlmpose_core.engine.records import STEP_KINDS, LoopConfig, LoopResult, Status, StepKind, StepRecord  # noqa: F401  (re-exported)
from vlmpose_core.engine.session import (agent_options_for_disk, check_session_scene, jsonable_scene_args, load_session_scene,
                      scene_reference)
from vlmpose_core.engine.inputs import StepInputs
from vlmpose_core.engine.steps import InFlight, PendingStep, StepAbandoned  # noqa: F401  (re-exported)
from vlmpose_core.engine.records import Override
from vlmpose_core.engine.steps import attempt_json as _attempt_json, mat as _mat, to_answer as _to_answer
from vlmpose_core.engine.vocab import ROLES, STEP_ROLE, Role, answer_kind

__all__ = ["Engine", "PendingStep", "LoopConfig", "LoopResult", "StepRecord", "StepAbandoned", "StepKind", "Status",
           "LOOP_ROLES", "STEP_KINDS", "agent_options_for_disk"]

LOOP_ROLES: tuple[Role, ...] = ROLES


def _locked(fn):
    """Run an Engine method under the engine's lock (reads from other threads see whole changes)."""
    @functools.wraps(fn)
    def wrapper(self, *args, **kwargs):
        with self._lock:
            return fn(self, *args, **kwargs)
    return wrapper


@dataclass
class _State:
    """What the chain from root to head implies (see :meth:`Engine.state`)."""

    chain: list[StepRecord]
    target: str | None
    related: list[str]
    pose: np.ndarray | None
    iterations: int
    selection_camera: Any = None


class Engine(StepInputs):
    """One session of the closed loop; see the module docstring for the protocol.

    scene : vlmpose_core.scene.model.Scene.  instruction : the text c.
    agents : role -> Agent (roles: ``LOOP_ROLES``); missing roles are made lazily from ``models``.
    models : role -> ``{"model": name, "options": {...}}`` (what the session records).
    target, related : given names skip selection (checked against the scene).
    session : a :class:`vlmpose_core.engine.session.Session` to write to (None: in memory only).
    """

    def __init__(self, scene, instruction: str, *, models: Mapping[str, Mapping[str, Any]],
                 agents: Mapping[str, Agent] | None = None, config: LoopConfig | None = None,
                 target: str | None = None, related: list[str] | tuple[str, ...] = (),
                 session=None, prompts=None) -> None:
        from vlmpose_core.engine.prompts import PromptSet

        if not str(instruction).strip():
            raise VlmposeError("the instruction is empty; pass --instruction TEXT")
        self.scene = scene
        self.frame = scene.frame
        self.instruction = str(instruction)
        self.session = session
        self._agents: dict[str, Agent] = dict(agents or {})
        specs: dict[str, ModelSpec] = {}
        for role in LOOP_ROLES:
            spec = models.get(role) or models.get("all") or {"model": "heuristic"}
            name = agent_name(self._agents[role]) if role in self._agents else str(spec["model"])
            specs[role] = ModelSpec(model=name, options=dict(spec.get("options") or {}))
        given_target, given_related = None, []
        if target is not None:
            given_target = scene.check_names([target])[0]
            if scene[target].scenery:
                raise VlmposeError(f"'{target}' is scenery (a support), not an object to move; choose one of: "
                                   f"{', '.join(scene.movable_names)}")
            given_related = scene.check_names(list(related))
        elif related:
            raise VlmposeError("--related needs --target too (or give neither and let the model select)")
        self._log_state = LogState(models=specs, prompts=prompts or PromptSet(), config=config or LoopConfig(),
                                   given_target=given_target, given_related=given_related)
        self._version = 0
        self._pending: tuple[int, PendingStep | None] | None = None
        self._renderer = None
        self._axis_lengths: dict[str, float] = {}
        self._lock = threading.RLock()  # state changes and the read accessors (the viewer reads from other threads)
        self._flight_lock = threading.Lock()
        self._inflight: InFlight | None = None

    # ------------------------------------------------------------------ the recorded state (read-only views)
    @property
    def steps(self) -> list[StepRecord]:
        """Every recorded step (all branches), by index (the engine's own list: do not change it)."""
        return self._log_state.steps

    @property
    def branches(self) -> list[ev.Branch]:
        return self._log_state.branches

    @property
    def branch(self) -> int:
        return self._log_state.branch

    @property
    def head(self) -> int | None:
        return self._log_state.head

    @property
    def config(self) -> LoopConfig:
        return self._log_state.config

    @property
    def prompts(self):
        return self._log_state.prompts

    @property
    def models(self) -> dict[str, dict[str, Any]]:
        """Role -> ``{"model": name, "options": {...}}`` in use now (a copy)."""
        return {role: {"model": spec.model, "options": dict(spec.options)}
                for role, spec in self._log_state.models.items()}

    @property
    def given_target(self) -> str | None:
        return self._log_state.given_target

    @property
    def given_related(self) -> list[str]:
        return list(self._log_state.given_related)

    @property
    def abandoned(self) -> list[StepRecord]:
        """Steps a stop abandoned while their model call was in flight (part of no chain)."""
        return list(self._log_state.abandoned)

    def _record(self, event) -> None:
        """Write ``event`` to the session, then apply it: every change of the recorded state goes here."""
        if self.session is not None:
            self.session.append(event.to_json())
        self._apply(event)

    def _apply(self, event) -> None:
        """Apply one event (live or replayed) and follow it where the world outside the log must change."""
        apply_event(self._log_state, event)
        if isinstance(event, ev.SetAgentEvent):
            self._agents.pop(event.role, None)
        elif isinstance(event, ev.RenameEvent):
            self._rename_in_scene(event.old, event.new)
        self._version += 1

    # ------------------------------------------------------------------ construction
    @classmethod
    def create(cls, scene, instruction: str, *, model: str = "heuristic",
               role_models: Mapping[str, str] | None = None, agent_options: Mapping[str, Any] | None = None,
               agents: Mapping[str, Agent] | None = None, config: LoopConfig | None = None,
               target: str | None = None, related: list[str] | tuple[str, ...] = (),
               session_dir: str | Path | None = None, scene_args: Mapping[str, Any] | None = None,
               prompt_dir: str | Path | None = None) -> "Engine":
        """New engine (and a new session folder when ``session_dir`` is given).

        model : model name for every role; ``role_models`` overrides per role.
        agent_options : passed to ``make_agent`` (api_base, api_key_env, timeout, ...).
        scene_args : how to load the scene again (``loaders.add_scene_arguments`` dests), for reopening.
        """
        from vlmpose_core.engine.prompts import PromptSet
        from vlmpose_core.engine.session import Session

        options = dict(agent_options or {})
        models = {role: {"model": (role_models or {}).get(role, model), "options": options} for role in LOOP_ROLES}
        prompts = PromptSet(directory=prompt_dir)
        engine = cls(scene, instruction, models=models, agents=agents, config=config, target=target,
                     related=related, prompts=prompts)
        if session_dir is not None:
            engine.session = Session.create(Path(session_dir), engine._session_header(scene_args, prompt_dir,
                                                                                      Path(session_dir)))
        return engine

    @classmethod
    def open(cls, session_dir: str | Path, *, scene=None, agents: Mapping[str, Agent] | None = None,
             agent_options: Mapping[str, Any] | None = None) -> "Engine":
        """Reopen a session folder: same state, same branches; a step in flight at a crash is pending again.

        scene : the loaded scene (default: loaded again from the recorded scene arguments); objects
            renamed in the session (:meth:`rename_object`) are renamed in it.
        agent_options : extra options merged into every recorded role's options (e.g. a timeout).
        """
        from vlmpose_core.engine.prompts import PromptSet
        from vlmpose_core.engine.session import Session

        session = Session.open(Path(session_dir))
        head = session.header
        if scene is None:
            scene = load_session_scene(head, session.root)
        else:
            check_session_scene(head, session.root, scene.source)
        legacy = ev.legacy_rename_events(head.get("renames") or {}) if head.get("version") == 1 else []
        originals = {new: old for old, new in (head.get("renames") or {}).items()}  # version 1 headers: renamed names
        recorded = [originals.get(n, n) for n in (head.get("scene") or {}).get("objects") or []]
        renamed = [originals.get(n, n) for n in scene.names]  # a scene renamed in place by an earlier engine
        if recorded and recorded not in (list(scene.names), renamed):
            raise VlmposeError(f"session {session.root} was recorded on a scene with the objects "
                               f"{', '.join(recorded)}, not this one; pass the same scene or another --out")
        if renamed != list(scene.names):  # bring the scene back to the recorded names; the events rename it again
            for obj in scene.objects:
                obj.name = originals.get(obj.name, obj.name)
        models = {role: {"model": spec["model"], "options": {**spec.get("options", {}), **(agent_options or {})}}
                  for role, spec in head["models"].items()}
        target = head.get("target")
        engine = cls(scene, head["instruction"], models=models, agents=agents,
                     config=LoopConfig.from_json(head["config"]), target=originals.get(target, target),
                     related=[originals.get(n, n) for n in head.get("related") or []], session=None,
                     prompts=PromptSet(directory=head.get("prompt_dir")))
        for event in legacy:
            engine._apply(event)
        for line, data in session.numbered_events():
            try:
                event = ev.parse_event(data)
                if event is not None:  # an event type this version does not know: skipped
                    engine._apply(event)
            except VlmposeError as exc:
                raise VlmposeError(f"{session.root / 'steps.jsonl'} line {line}: {exc}; the session is damaged "
                                   "(restore the file, or remove that line and the ones after it)") from None
        engine.session = session
        return engine

    def _session_header(self, scene_args: Mapping[str, Any] | None, prompt_dir, root: Path) -> dict[str, Any]:
        source = None if self.scene.source is None else str(Path(self.scene.source).resolve())
        return {"instruction": self.instruction, "frame": self.frame.to_json(), "scene_path": source,
                "scene": {"source": source, "args": jsonable_scene_args(scene_args), "objects": list(self.scene.names),
                          "ref": scene_reference(self.scene.source, scene_args, root)},
                "config": self.config.to_json(), "target": self.given_target, "related": self.given_related,
                "models": {role: {"model": spec["model"], "options": agent_options_for_disk(spec["options"])}
                           for role, spec in self.models.items()},
                "prompt_dir": None if prompt_dir is None else str(Path(prompt_dir).resolve())}

    # ------------------------------------------------------------------ state
    @_locked
    def chain(self, head: int | None = ...) -> list[StepRecord]:  # type: ignore[assignment]
        """Records from the root to ``head`` (default: the current head), oldest first."""
        index = self.head if head is ... else head
        out: list[StepRecord] = []
        while index is not None:
            rec = self.steps[index]
            out.append(rec)
            index = rec.parent
        return out[::-1]

    @_locked
    def state(self) -> _State:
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
        return _State(chain, target, related, pose, iterations, camera)

    @property
    @_locked
    def target(self) -> str | None:
        return self.state().target

    @property
    @_locked
    def related(self) -> list[str]:
        return self.state().related

    @property
    @_locked
    def axis_length(self) -> float | None:
        """L (Eq. 4) from the target's AABB at its initial pose; None before selection."""
        target = self.state().target
        if target is None:
            return None
        if target not in self._axis_lengths:
            box = self.scene[target].world_aabb(self.scene[target].pose)
            self._axis_lengths[target] = eq4_axis_length(box[1] - box[0])
        return self._axis_lengths[target]

    @property
    @_locked
    def poses(self) -> dict[str, np.ndarray]:
        """Current object->world poses of all objects (the target's from the chain)."""
        st = self.state()
        poses = self.scene.initial_poses()
        if st.target is not None and st.pose is not None:
            poses[st.target] = st.pose
        return poses

    @property
    @_locked
    def pose(self) -> np.ndarray | None:
        """(4, 4) current pose of the target (None before selection)."""
        return self.state().pose

    @property
    @_locked
    def iterations(self) -> int:
        return self.state().iterations

    @property
    def session_dir(self) -> Path | None:
        """The session folder (None for an in-memory engine)."""
        return None if self.session is None else self.session.root

    def step_images(self, record: StepRecord) -> list[np.ndarray]:
        """(H, W, 3) uint8 images a recorded step showed the model, read back from the session."""
        if self.session is None:
            raise VlmposeError("this engine has no session folder, so recorded images are not kept")
        return [self.session.read_image(name) for name in record.image_files]

    @_locked
    def memory(self) -> tuple[MemoryTurn, ...]:
        """Context turns from the current chain (what the next request would get, memory on)."""
        from vlmpose_core.engine.prompts import memory_turns

        return memory_turns(self.state().chain, self.prompts, self.frame)

    def _next_kind(self, st: _State) -> tuple[StepKind, int] | None:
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
    @_locked
    def status(self) -> Status:
        pending = self.pending()
        if pending is not None:
            return "waiting" if pending.waits_for_person else "running"
        st = self.state()
        last = st.chain[-1] if st.chain else None
        if last is not None and last.error is not None:
            return "error"
        if self._log_state.position in self._log_state.stops:
            return "stopped"
        if last is not None and last.kind == "evaluate" and last.faithful:
            return "faithful"
        return "max_iterations"

    @property
    @_locked
    def waiting_for_person(self) -> bool:
        """True when the next step waits for a person's answer (found without preparing the step)."""
        nxt = self._next_kind(self.state())
        role = None if nxt is None else STEP_ROLE[nxt[0]]
        if role is None:
            return False
        return self.models[role]["model"] == "human" or bool(getattr(self._agents.get(role), "waits_for_person", False))

    @property
    @_locked
    def done(self) -> bool:
        return self.pending() is None

    @property
    @_locked
    def error(self) -> str | None:
        chain = self.chain()
        if chain and chain[-1].error:
            return chain[-1].error
        return self._log_state.stops.get(self._log_state.position)

    # ------------------------------------------------------------------ agents, templates, config
    @_locked
    def agent(self, role: str) -> Agent:
        """The agent playing ``role`` (made from ``models`` on first use)."""
        if role not in self._agents:
            spec = self.models[role]
            self._agents[role] = make_agent(spec["model"], **spec["options"])
        return self._agents[role]

    @_locked
    def set_agent(self, role: str, agent: Agent | str, **options: Any) -> None:
        """Change the model of one role (or ``"all"``) between steps; recorded in the session."""
        roles = LOOP_ROLES if role == "all" else (role,)
        for r in roles:
            if r not in LOOP_ROLES:
                raise VlmposeError(f"unknown role '{role}'; roles are: {', '.join(LOOP_ROLES)}, all")
        for r in roles:
            if isinstance(agent, str):
                name, merged = agent, {**self._log_state.models[r].options, **options}
            else:
                name, merged = agent_name(agent), dict(options)
            self._record(ev.SetAgentEvent(role=r, model=name, options=agent_options_for_disk(merged)))
            self._log_state.models[r] = ModelSpec(model=name, options=merged)  # in memory, options may hold more
            if not isinstance(agent, str):
                self._agents[r] = agent

    @_locked
    def template(self, name: str) -> str:
        """The text of template ``name`` in use (an edit set with :meth:`set_template`, else the file)."""
        return self.prompts.text(name)

    @_locked
    def set_template(self, name: str, text: str | None) -> None:
        """Replace a prompt template by ``text`` (None: back to the file); checked before use."""
        self.prompts.check_override(name, text)
        self._record(ev.SetTemplateEvent(name=name, text=text))

    @_locked
    def set_config(self, **changes: Any) -> None:
        """Change LoopConfig fields between steps (e.g. ``max_iterations=8``); recorded."""
        dataclasses.replace(self.config, **changes)  # a bad value: VlmposeError before anything is recorded
        self._record(ev.ConfigEvent(changes=changes))

    # ------------------------------------------------------------------ pending step
    @_locked
    def pending(self) -> PendingStep | None:
        """The next step with its inputs (rendered images, filled prompt), or None when the run ended."""
        if self._pending is not None and self._pending[0] == self._version:
            return self._pending[1]
        st = self.state()
        nxt = self._next_kind(st)
        pending = None if nxt is None else self._prepare(st, *nxt)
        self._pending = (self._version, pending)
        return pending

    @_locked
    def next_step(self) -> tuple[StepKind, int, str | None] | None:
        """(kind, iteration, model) of the next step without preparing it (no rendering); None at the end."""
        nxt = self._next_kind(self.state())
        if nxt is None:
            return None
        role = STEP_ROLE[nxt[0]]
        return nxt[0], nxt[1], None if role is None else self.models[role]["model"]

    def _prompts_with(self, templates: Mapping[str, str]):
        """The templates in use, with ``templates`` (name -> text) on top (checked)."""
        if not templates:
            return self.prompts
        from vlmpose_core.engine.prompts import PromptSet

        return PromptSet(directory=self.prompts.directory, overrides={**self.prompts.overrides, **templates})

    @_locked
    def set_step_templates(self, templates: Mapping[str, str | None] | None) -> dict[str, str]:
        """Use ``templates`` (name -> text) for the next step only, at the current position; recorded.

        The templates in use (:meth:`set_template`) do not change; the step's record keeps the
        texts in ``templates``. Texts equal to the one in use are dropped; None or {} clears.
        Returns the templates that will apply.
        """
        clean = {str(k): str(v) for k, v in (templates or {}).items()
                 if v is not None and str(v) != self.prompts.text(str(k))}
        self._prompts_with(clean)  # unknown template or field: TemplateError now
        self._record(ev.StepTemplatesEvent(branch=self.branch, head=self.head, templates=clean))
        return clean

    # ------------------------------------------------------------------ running steps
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
                             templates=dict(pending.templates))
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
                rec.pose_after = _mat(self._apply_action(st, action))
            else:
                limits = pending.request.limits
                given = None if answer is None else _to_answer(pending.request.kind, answer, limits)  # bad: raise now
                if given is None and pending.waits_for_person:
                    raise VlmposeError(f"the {pending.kind} step waits for a person's answer "
                                       f"(model 'human'); give it with step(answer=...)")
                self._fill_inputs(rec, pending)
                if given is not None:
                    rec.model, rec.answer = by, given
                    rec.override = Override(by=by, answer=given)
                else:
                    agent = self.agent(pending.role)
        if agent is not None:  # the model call, outside the lock; a stop request abandons it
            try:
                reply = flight.call(lambda: agent.answer(pending.request))
                answered = _to_answer(pending.request.kind, reply.answer, limits)
                rec.raw, rec.answer, rec.model_answer = reply.raw, answered, answered
                rec.model = reply.model or pending.model
                rec.attempts = [_attempt_json(a) for a in reply.attempts]
            except StepAbandoned:
                self._abandoned(rec, flight)
                raise
            except VlmposeError as exc:
                rec.error = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                rec.attempts = [_attempt_json(a) for a in getattr(exc, "attempts", None) or []]
            except Exception as exc:  # a bug in an agent still ends the run cleanly, recorded
                first = str(exc).splitlines()[0] if str(exc) else ""
                rec.error = f"the {pending.role} agent failed unexpectedly: {type(exc).__name__}: {first}"
        with self._lock:
            if pending.kind != "apply":
                if rec.error is None:
                    rec.take_selection()
                rec.pose_after = rec.pose_before
            rec.seconds = time.time() - started
            self._record(ev.StepEvent(record=rec))
            with self._flight_lock:  # from here on a stop request finds no step in flight (it returns False)
                self._inflight = None
                stop_after = flight.abandoned
            if stop_after:  # the stop came after the answer: the step counts, the branch stops after it
                self.stop(flight.reason)
        return rec

    def _abandoned(self, rec: StepRecord, flight: InFlight) -> None:
        """Record an abandoned step (an "abandoned" event, not a step) and stop the branch before it."""
        with self._lock:
            rec.error = f"abandoned: {flight.reason} while the model call was in flight"
            rec.seconds = time.time() - rec.started_at
            self._record(ev.AbandonedEvent(step=rec.to_json()))
            self.stop(flight.reason)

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

    @_locked
    def resume(self) -> bool:
        """Continue a branch that was stopped at its head (e.g. after an abandoned step); False if not stopped."""
        if self._log_state.position not in self._log_state.stops:
            return False
        self._record(ev.ResumeEvent(branch=self.branch, head=self.head))
        return True

    @_locked
    def records(self) -> list[StepRecord]:
        """A copy of every recorded step (all branches), by index."""
        return list(self.steps)

    @_locked
    def rename_object(self, old: str, new: str) -> None:
        """Rename a scene object (e.g. rgbd's ``object_1``) before the first step; kept in the session.

        The name is what prompts, labels, the timeline and ``result.json`` use. The scene object is
        renamed in place (callers sharing the scene see it).
        """
        new = str(new).strip()
        if self.steps:
            raise VlmposeError("objects can be renamed only before the first step; start a new run (Reset) first")
        self.scene[old]  # an unknown name: VlmposeError naming the objects
        if not re.fullmatch(r"[A-Za-z0-9][\w\- ]*", new):
            raise VlmposeError(f"'{new}' is not a usable object name; use letters, digits, '_', '-' or spaces")
        if new != old and new in self.scene:
            raise VlmposeError(f"there is already an object named '{new}'; choose another name")
        self._record(ev.RenameEvent(old=old, new=new))

    def _rename_in_scene(self, old: str, new: str) -> None:
        """Follow a rename event: the scene object (shared with callers) and what caches its name."""
        if old in self.scene and new not in self.scene:
            self.scene[old].name = new
        self._axis_lengths.pop(old, None)
        if self._renderer is not None:  # it keeps object names
            self._renderer.close()
            self._renderer = None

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

    def _apply_action(self, st: _State, action: Mapping[str, Any]) -> np.ndarray:
        return self.pose_after(st.target, st.pose, action)

    def pose_after(self, target: str, pose: np.ndarray, action: Proposal | EulerProposal) -> np.ndarray:
        """(4, 4) pose of ``target`` after one action from ``pose`` (Eq. 5 about the centre of its AABB at
        ``pose``, translation L * t-hat); the viewer's ghosts use this too."""
        box = self.scene[target].world_aabb(pose)
        center = (box[0] + box[1]) / 2.0
        if isinstance(action, EulerProposal):
            delta = action_delta(action.translation, self.axis_length, center, euler_deg=action.rotation)
        else:
            delta = action_delta(action.translation, self.axis_length, center,
                                 axis=action.dominant_rotation_axis, angle_deg=action.angle)
        return delta @ np.asarray(pose, dtype=float)

    @_locked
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

    @_locked
    def override(self, answer: AnyAnswer | Mapping[str, Any] | str, *, by: str = "person") -> StepRecord:
        """Replace the answer of the last step (a verdict, an action ...) before it takes effect."""
        self._refuse_while_running()
        if self.head is None:
            raise VlmposeError("there is no finished step to override yet")
        rec = self.steps[self.head]
        if rec.kind == "apply" or rec.error is not None or rec.answer is None:
            raise VlmposeError(f"step {rec.index} ({rec.kind}) cannot be overridden; only a model answer "
                               "that has not taken effect yet can (override the action before it is applied)")
        given = _to_answer(rec.answer_kind, answer, AnswerLimits(n_images=len(rec.image_files) or None,
                                                                 n_labels=len(rec.labels) or None))
        self._record(ev.OverrideEvent(step=rec.index, by=by, answer=given.to_wire()))
        return rec

    # ------------------------------------------------------------------ branches, stop, streaming
    @_locked
    def rewind(self, step: int) -> int:
        """Continue from the state just before ``step`` as a new branch; returns the branch id."""
        self._refuse_while_running()
        if not 0 <= int(step) < len(self.steps):
            raise VlmposeError(f"there is no step {step}; steps are 0 to {len(self.steps) - 1}")
        base = self.steps[int(step)].parent
        branch = len(self.branches)
        self._record(ev.BranchEvent(branch=branch, base=base, from_step=int(step)))
        return branch

    @_locked
    def rewind_to_iteration(self, iteration: int) -> int:
        """New branch starting again at the evaluation of ``iteration`` (1-based) on the current chain."""
        for rec in self.chain():
            if rec.iteration == int(iteration) and rec.kind == "evaluate":
                return self.rewind(rec.index)
        raise VlmposeError(f"iteration {iteration} has no evaluation on this branch")

    @_locked
    def checkout(self, branch: int) -> None:
        """Make an existing branch current again (its head is its latest step)."""
        self._refuse_while_running()
        if not 0 <= int(branch) < len(self.branches):
            raise VlmposeError(f"there is no branch {branch}; branches are 0 to {len(self.branches) - 1}")
        self._record(ev.CheckoutEvent(branch=int(branch), head=self._log_state.latest_on(int(branch))))

    @_locked
    def branch_heads(self) -> dict[int, int | None]:
        """Branch id -> index of its latest step (its base when it has none yet)."""
        heads = {b.branch: b.base for b in self.branches}
        for rec in self.steps:
            heads[rec.branch] = rec.index
        return heads

    @_locked
    def stop(self, reason: str = "stopped by the user") -> None:
        """End the current branch here (status "stopped"); rewinding opens a new branch."""
        self._record(ev.StopEvent(branch=self.branch, head=self.head, reason=reason))

    def stream(self) -> Iterator[StepRecord]:
        """Run steps until the end (or a step that waits for a person), yielding each record."""
        while True:
            pending = self.pending()
            if pending is None or pending.waits_for_person:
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

    @_locked
    def result(self) -> LoopResult:
        st = self.state()
        calls = []
        for rec in st.chain:
            if not rec.attempts:
                continue
            def total(key: str):
                vals = [a.get(key) for a in rec.attempts if a.get(key) is not None]
                return sum(vals) if vals else None
            calls.append({"role": rec.role, "model": rec.model, "seconds": float(total("seconds") or rec.seconds),
                          "prompt_tokens": total("prompt_tokens"), "completion_tokens": total("completion_tokens"),
                          "cost_usd": total("cost_usd")})
        called = self.models_called(st.chain)
        names = sorted({name for role_names in called.values() for name in role_names}) or \
            sorted({spec["model"] for spec in self.models.values()})
        model = names[0] if len(names) == 1 else ", ".join(
            f"{role}={'+'.join(called.get(role) or [self.models[role]['model']])}" for role in LOOP_ROLES)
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

    @_locked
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

    @_locked
    def continue_run(self) -> str | None:
        """Make an ended run go on, as Step does: the loop's one policy for it. Returns what it did, or None.

        After a failed step, that step runs again on a new branch (with the models in use now);
        after a stop (Stop, Ctrl-C, a closed viewer), the branch resumes. A run that ended by
        itself (faithful, or out of iterations) stays ended: :meth:`step` then says so.
        """
        if self._inflight is not None or self.pending() is not None:
            return None
        chain = self.chain()
        if chain and chain[-1].error is not None:
            failed = chain[-1]
            self.rewind(failed.index)
            return (f"step #{failed.index} failed before; it runs again on a new branch with the current "
                    "model settings")
        if self.resume():
            return "the stopped run continues from its last step"
        return None

    @_locked
    def close(self) -> None:
        """Free the renderer and the session's write lock (the engine may still be used; both come back)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self.session is not None:
            self.session.close()

