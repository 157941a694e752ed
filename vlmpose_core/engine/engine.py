"""The closed-loop engine (paper Sec. 3): selection once, then evaluate -> propose -> apply.

The engine advances in explicit steps, each one model call or one pose update::

    select_view -> select_target -> (evaluate -> propose -> apply)*

A caller (``vlmpose run``, the viewer, the benchmark) drives it either step by step::

    engine = Engine.create(scene, "put the mug left of the plate", model="heuristic",
                           session_dir="out/session")
    while (pending := engine.pending()) is not None:
        pending.images, pending.request.user      # inspect inputs before the call
        record = engine.step()                    # or engine.step(answer={...}) to answer for the model
    engine.result()                               # a LoopResult; .to_json() is result.json (docs/contracts.md)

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

import threading
from pathlib import Path
from typing import Any, ClassVar, Collection, Mapping

from vlmpose_core.engine import events as ev
from vlmpose_core.engine.agent import NO_AGENT_FACTORY, Agent, AgentFactory, agent_name
from vlmpose_core.engine.chain import ChainState
from vlmpose_core.engine.commands import EngineCommands
from vlmpose_core.engine.events import LogState, ModelSpec, apply_event
from vlmpose_core.engine.inputs import StepInputs
from vlmpose_core.engine.records import LoopConfig, StepRecord, pose_reach
from vlmpose_core.engine.results import EngineResults
from vlmpose_core.engine.running import StepRunner
from vlmpose_core.engine.session_header import agent_options_for_disk, routing_not_given, scene_spec_json
from vlmpose_core.engine.session_scene import check_session_scene, load_session_scene, scene_reference
from vlmpose_core.engine.steps import InFlight, PendingStep, locked
from vlmpose_core.engine.vocab import ROLES
from vlmpose_core.errors import VlmposeError
from vlmpose_core.secrets import redact_deep
from vlmpose_core.truth.state import TruthJudge

__all__ = ["Engine"]


class Engine(ChainState, EngineCommands, StepRunner, EngineResults, StepInputs):
    """One session of the closed loop; see the module docstring for the protocol.

    scene : vlmpose_core.scene.model.Scene.  instruction : the text c.
    agents : role -> Agent (roles: ``ROLES``); missing roles are made lazily from ``models``.
    models : role -> ``{"model": name, "options": {...}}`` (what the session records).
    target, related : given names skip selection (checked against the scene).
    session : a :class:`vlmpose_core.engine.session.Session` to write to (None: in memory only).
    agent_factory : makes the agents of model names (default: the class's :attr:`agent_factory`).
    loaded_names : current object name -> the name the scene's file gives it, for objects renamed before
        the session starts; the given target and related objects are recorded under those names (the
        rename events then rename them, as they rename the scene).
    """

    agent_factory: ClassVar[AgentFactory] = NO_AGENT_FACTORY
    """The factory of engines given none; this class makes no agents (``vlmpose_core.Engine`` makes the
    built-in ones and litellm's)."""

    def __init__(self, scene, instruction: str, *, models: Mapping[str, Mapping[str, Any]],
                 agents: Mapping[str, Agent] | None = None, config: LoopConfig | None = None,
                 target: str | None = None, related: list[str] | tuple[str, ...] = (),
                 session=None, prompts=None, agent_factory: AgentFactory | None = None,
                 loaded_names: Mapping[str, str] | None = None) -> None:
        from vlmpose_core.engine.prompts import PromptSet

        if not str(instruction).strip():
            raise VlmposeError("the instruction is empty; pass `instruction` (the text of the task)")
        self.scene = scene
        self.frame = scene.frame
        self.instruction = str(instruction)
        self.session = session
        self._agent_factory = agent_factory or type(self).agent_factory
        self._agents: dict[str, Agent] = dict(agents or {})
        self._given_agents = dict(agents or {})  # the caller's agent objects; a replayed set_agent keeps them
        self._runtime_options: dict[str, dict[str, Any]] = {}  # role -> options not recorded (a key, an object)
        self._routing_to_confirm: dict[str, dict[str, Any]] = {}  # role -> recorded routing this process lacks
        specs: dict[str, ModelSpec] = {}
        for role in ROLES:
            spec = models.get(role) or models.get("all") or {"model": "heuristic"}
            name = agent_name(self._agents[role]) if role in self._agents else str(spec["model"])
            options = dict(spec.get("options") or {})
            specs[role] = ModelSpec(model=name, options=agent_options_for_disk(options))
            self._runtime_options[role] = options
        given_target, given_related = None, []
        if target is not None:
            given_target = scene.check_names([target])[0]
            if scene[target].scenery:
                raise VlmposeError(f"'{target}' is scenery (a support), not an object to move; choose one of: "
                                   f"{', '.join(scene.movable_names)}")
            given_related = scene.check_names(list(related))
        elif related:
            raise VlmposeError("`related` needs `target` too (or give neither and let the model select)")
        loaded = dict(loaded_names or {})
        self._log_state = LogState(models=specs, prompts=prompts or PromptSet(), config=config or LoopConfig(),
                                   given_target=loaded.get(given_target, given_target) if given_target else None,
                                   given_related=[loaded.get(n, n) for n in given_related])
        self._version = 0
        self._pending: tuple[int, PendingStep | None] | None = None
        self._renderer = None
        self._axis_lengths: dict[str, float] = {}
        self._judge = TruthJudge(scene, self.instruction)
        self._result_written: dict[str, Any] | None = None  # what this engine last wrote to result.json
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
    def routing_to_confirm(self) -> dict[str, dict[str, Any]]:
        """Role -> {option: recorded value} of the recorded routing (API base, router file, key variable,
        cache folder) a reopened session's roles used and this process was not given: such a role makes
        no agent (so no call) until :meth:`set_agent` chooses its model again (a copy)."""
        return {role: dict(options) for role, options in self._routing_to_confirm.items()}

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

    @property
    def template_texts(self) -> dict[str, str]:
        """Template version -> text, for every version this session's steps used (recorded once each;
        empty for sessions written before texts were kept)."""
        return dict(self._log_state.template_texts)

    @property
    def notes(self) -> list[Any]:
        """The people's notes on steps (``events.NoteEvent``: ``step``, ``text``, ``score``, ``by``, ``at``),
        oldest first; :meth:`add_note` writes one."""
        return list(self._log_state.notes)

    def _record(self, *events) -> None:
        """Write ``events`` to the session, then apply them: every change of the recorded state goes here.

        Several events go in one write (one fsync), in order. What is applied is what is written: a
        key-shaped string is redacted in both, so the live state and the state of a reopened session
        are the same.
        """
        pairs = [(event, data, redact_deep(data)) for event in events for data in [event.to_json()]]
        if self.session is not None:
            self.session.append(*(written for _, _, written in pairs), redacted=True)
        for event, data, written in pairs:
            self._apply(event if written == data else ev.parse_event(written))
        self.refresh_result()

    def _apply(self, event) -> None:
        """Apply one event (live or replayed) and follow it where the world outside the log must change."""
        apply_event(self._log_state, event)
        if isinstance(event, ev.SetAgentEvent):
            self._agents.pop(event.role, None)
            self._runtime_options.pop(event.role, None)
        elif isinstance(event, ev.RenameEvent):
            self._rename_in_scene(event.old, event.new)
        self._version += 1

    # ------------------------------------------------------------------ construction
    @classmethod
    def create(cls, scene, instruction: str, *, model: str = "heuristic",
               role_models: Mapping[str, str] | None = None, agent_options: Mapping[str, Any] | None = None,
               agents: Mapping[str, Agent] | None = None, config: LoopConfig | None = None,
               target: str | None = None, related: list[str] | tuple[str, ...] = (),
               session_dir: str | Path | None = None, scene_args: Any = None,
               prompt_dir: str | Path | None = None, agent_factory: AgentFactory | None = None) -> "Engine":
        """New engine (and a new session folder when ``session_dir`` is given).

        model : model name for every role; ``role_models`` overrides per role.
        agent_options : passed to the agent factory (api_base, api_key_env, timeout, ...).
        scene_args : how to load the scene again (a ``SceneSpec`` or its fields), for reopening.
        """
        from vlmpose_core.engine.prompts import PromptSet
        from vlmpose_core.engine.session import Session

        options = dict(agent_options or {})
        models = {role: {"model": (role_models or {}).get(role, model), "options": options} for role in ROLES}
        prompts = PromptSet(directory=prompt_dir)
        renamed = {obj.loaded_name: obj.name for obj in scene.objects  # e.g. by the viewer before a Reset
                   if obj.loaded_name is not None and obj.loaded_name != obj.name} if session_dir is not None else {}
        engine = cls(scene, instruction, models=models, agents=agents, config=config, target=target,
                     related=related, prompts=prompts, agent_factory=agent_factory,
                     loaded_names={new: old for old, new in renamed.items()})
        if session_dir is not None:
            engine.session = Session.create(Path(session_dir), engine._session_header(scene_args, prompt_dir,
                                                                                      Path(session_dir)))
            for event in ev.legacy_rename_events(renamed):  # recorded, so the folder reopens on a fresh load
                engine._record(event)
        return engine

    @classmethod
    def open(cls, session_dir: str | Path, *, scene=None, agents: Mapping[str, Agent] | None = None,
             agent_options: Mapping[str, Any] | None = None, prompt_dir: str | Path | None = None,
             agent_factory: AgentFactory | None = None, named_models: Collection[str] = ()) -> "Engine":
        """Reopen a session folder: same state, same branches; a step in flight at a crash is pending again.

        scene : the loaded scene (default: loaded again from the recorded scene arguments); objects
            renamed in the session (:meth:`rename_object`) are renamed in it.
        agent_options : this process's options, merged into every recorded role's options (e.g. a
            timeout). The recorded routing (:data:`ROUTING_OPTIONS`: API base, router file, key
            variable, cache folder) is never used: it comes from here, and a role whose recorded routing
            is not given here makes no agent until :meth:`set_agent` chooses it
            (:attr:`routing_to_confirm`).
        prompt_dir : this process's prompt folder (the recorded ``prompt_dir`` is never read).
        named_models : model names this process names itself; a recorded model that reads a folder
            (``replay:DIR``) is used only when named here, else it waits like recorded routing.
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
        renamed = [originals.get(obj.loaded_name or obj.name, obj.loaded_name or obj.name)  # renamed in place
                   for obj in scene.objects]
        if recorded and recorded not in (list(scene.names), renamed):
            raise VlmposeError(f"session {session.root} was recorded on a scene with the objects "
                               f"{', '.join(recorded)}, not this one; pass the same scene or another `session_dir`")
        if renamed != list(scene.names):  # bring the scene back to the recorded names; the events rename it again
            for obj in scene.objects:
                obj.name = originals.get(obj.loaded_name or obj.name, obj.loaded_name or obj.name)
        models = {role: {"model": spec["model"], "options": dict(spec.get("options") or {})}
                  for role, spec in head["models"].items()}
        target = head.get("target")
        engine = cls(scene, head["instruction"], models=models, agents=agents,
                     config=LoopConfig.from_json(head["config"]), target=originals.get(target, target),
                     related=[originals.get(n, n) for n in head.get("related") or []], session=None,
                     prompts=PromptSet(directory=prompt_dir), agent_factory=agent_factory)
        for event in legacy:
            engine._apply(event)
        reach = pose_reach(scene)
        for line, data in session.numbered_events():
            try:
                event = ev.parse_event(data)
                if isinstance(event, ev.StepEvent):
                    event.record.check_poses(reach)  # finite, rigid, within the scene's scale
                if event is not None:  # an event type this version does not know: skipped
                    engine._apply(event)
            except VlmposeError as exc:
                raise VlmposeError(f"{session.root / 'steps.jsonl'} line {line}: {exc}; the session is damaged "
                                   "(restore the file, or remove that line and the ones after it)") from None
        engine._agents.update(engine._given_agents)
        for role in ROLES:  # e.g. a longer timeout for this process; never recorded
            engine._runtime_options[role] = dict(agent_options or {})
        engine._routing_to_confirm = {role: options for role, options in
                                      routing_not_given(engine.models, agent_options or {},
                                                        engine._agent_factory.is_builtin, named_models).items()
                                      if role not in engine._given_agents}
        engine.session = session
        return engine

    def _session_header(self, scene_args, prompt_dir, root: Path) -> dict[str, Any]:
        """The header of a new session: the scene's objects under the names its file gives them."""
        source = None if self.scene.source is None else str(Path(self.scene.source).resolve())
        loaded, spec = {obj.name: obj.loaded_name or obj.name for obj in self.scene.objects}, scene_spec_json(scene_args)
        return {"instruction": self.instruction, "frame": self.frame.to_json(), "scene_path": source,
                "scene": {"source": source, "spec": spec, "objects": list(loaded.values()),
                          "ref": scene_reference(self.scene.source, spec, root)},
                "config": self.config.to_json(), "target": self.given_target,  # loaded names until the renames
                "related": self.given_related,
                "models": {role: {"model": spec["model"], "options": agent_options_for_disk(spec["options"])}
                           for role, spec in self.models.items()},
                "prompt_dir": None if prompt_dir is None else str(Path(prompt_dir).resolve())}

    # ------------------------------------------------------------------ state


    @property
    def session_dir(self) -> Path | None:
        """The session folder (None for an in-memory engine)."""
        return None if self.session is None else self.session.root


    # ------------------------------------------------------------------ branches, stop, streaming


    @locked
    def close(self) -> None:
        """Free the renderer and the session's write lock (the engine may still be used; both come back)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self.session is not None:
            self.session.close()

