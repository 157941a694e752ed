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
from typing import Any, Callable, ClassVar, Collection, Iterator, Mapping, Sequence

import numpy as np

from vlmpose_core.engine import events as ev
from vlmpose_core.engine.agent import NO_AGENT_FACTORY, Agent, AgentFactory, CallProgress, MemoryTurn, agent_name
from vlmpose_core.engine.answers import AnyAnswer, EulerProposal, Proposal
from vlmpose_core.engine.chain import Chain, ChainSummary
from vlmpose_core.engine.commands import EngineCommands
from vlmpose_core.engine.events import LogState, ModelSpec
from vlmpose_core.engine.inputs import StepInputs
from vlmpose_core.engine.log import EngineLog
from vlmpose_core.engine.records import Failure, LoopConfig, LoopResult, Status, StepKind, StepRecord, pose_reach
from vlmpose_core.engine.results import EngineResults
from vlmpose_core.engine.roles import Roles
from vlmpose_core.engine.running import StepRunner
from vlmpose_core.engine.session_header import agent_options_for_disk, scene_spec_json
from vlmpose_core.engine.session_scene import check_session_scene, load_session_scene, scene_reference
from vlmpose_core.engine.steps import STOPPED_BY_USER, Flights, PendingStep, locked
from vlmpose_core.engine.vocab import ROLES
from vlmpose_core.errors import VlmposeError
from vlmpose_core.secrets import redact_deep
from vlmpose_core.truth.state import SceneTruth

__all__ = ["Engine"]


class Engine:
    """One session of the closed loop; see the module docstring for the protocol.

    Made of parts, each a small class handed what it shares (the :class:`EngineLog`: the log state,
    the scene, the session; the :class:`Roles`: the agents): ``_chain`` (what the chain implies),
    ``_roles`` (the agents), ``_inputs`` (a step's views and prompt), ``_commands`` (each records one
    event), ``_runner`` (steps, stop, stream), ``_results`` (``result()``, truth, ``result.json``). Its
    methods and properties hand each call to its part.

    scene : vlmpose_core.scene.model.Scene.  instruction : the text c.
    agents : role -> Agent (roles: ``ROLES``); missing roles are made lazily from ``models``.
    models : role -> ``{"model": name, "options": {...}}`` (what the session records).
    target, related : given names skip selection (checked against the scene).
    session : a :class:`vlmpose_core.engine.session.Session` to write to (None: in memory only).
    agent_factory : makes the agents of model names (default: the class's :attr:`agent_factory`).
    loaded_names : current object name -> the name the scene's file gives it, for objects renamed before
        the session starts; the given target and related objects are recorded under those names (the
        rename events then rename them, as they rename :attr:`scene`).

    A rename never changes ``scene``: the log state's name map (original name -> name in use) gives
    :attr:`scene`, a copy of it under the names in use, which every prompt, label, truth and result
    reads.
    """

    agent_factory: ClassVar[AgentFactory] = NO_AGENT_FACTORY
    """The factory of engines given none; this class makes no agents (``vlmpose_core.Engine`` makes the
    built-in ones and litellm's)."""

    def __init__(
        self,
        scene,
        instruction: str,
        *,
        models: Mapping[str, Mapping[str, Any]],
        agents: Mapping[str, Agent] | None = None,
        config: LoopConfig | None = None,
        target: str | None = None,
        related: list[str] | tuple[str, ...] = (),
        session=None,
        prompts=None,
        agent_factory: AgentFactory | None = None,
        loaded_names: Mapping[str, str] | None = None,
    ) -> None:
        from vlmpose_core.engine.prompts import PromptSet

        if not str(instruction).strip():
            raise VlmposeError("the instruction is empty; pass `instruction` (the text of the task)")
        self.frame = scene.frame
        self.instruction = str(instruction)
        given = dict(agents or {})  # the caller's agent objects; a replayed set_agent keeps them
        runtime_options: dict[str, dict[str, Any]] = {}  # role -> options not recorded (a key, an object)
        specs: dict[str, ModelSpec] = {}
        for role in ROLES:
            spec = models.get(role) or models.get("all") or {"model": "heuristic"}
            name = agent_name(given[role]) if role in given else str(spec["model"])
            options = dict(spec.get("options") or {})
            specs[role] = ModelSpec(model=name, options=agent_options_for_disk(options))
            runtime_options[role] = options
        given_target: str | None = None
        given_related: list[str] = []
        if target is not None:
            given_target = scene.check_names([target])[0]
            if scene[target].scenery:
                raise VlmposeError(
                    f"'{target}' is scenery (a support), not an object to move; choose one of: "
                    f"{', '.join(scene.movable_names)}"
                )
            given_related = scene.check_names(list(related))
        elif related:
            raise VlmposeError("`related` needs `target` too (or give neither and let the model select)")
        loaded = dict(loaded_names or {})
        state = LogState(
            models=specs,
            prompts=prompts or PromptSet(),
            config=config or LoopConfig(),
            given_target=loaded.get(given_target, given_target) if given_target else None,
            given_related=[loaded.get(n, n) for n in given_related],
        )
        self._lock = threading.RLock()  # state changes and the read accessors (the viewer reads from other threads)
        # the scene under its file's names (a rename never changes it); the log's scene has the names in use
        self._log = EngineLog(state, scene.renamed(loaded), self._lock)
        self._log.session = session
        self._roles = Roles(self._log, agent_factory or type(self).agent_factory, given)
        self._roles.runtime_options.update(runtime_options)
        self._chain = Chain(self._log, self._roles)
        self._inputs = StepInputs(self._log, self._chain, self.instruction)
        self._results = EngineResults(self._log, self._chain, self.instruction)
        self._flights = Flights()
        self._commands = EngineCommands(self._log, self._record, self._chain, self._roles, self._flights)
        self._runner = StepRunner(
            self._log,
            self._record,
            chain=self._chain,
            inputs=self._inputs,
            results=self._results,
            roles=self._roles,
            commands=self._commands,
            flights=self._flights,
            listener=lambda: self.on_progress,
        )

    # ------------------------------------------------------------------ the recorded state (read-only views)
    @property
    def _log_state(self) -> LogState:
        """The log state the reducer made last (each event replaces it)."""
        return self._log.state

    @property
    def session(self):
        """The :class:`~vlmpose_core.engine.session.Session` written to (None: in memory only)."""
        return self._log.session

    @session.setter
    def session(self, session) -> None:
        self._log.session = session

    @property
    def scene(self):
        """The scene under the names in use: the scene given, with the session's renames applied to a copy
        (the renamed objects are copies sharing its geometry; the scene given is never changed)."""
        return self._log.scene

    @property
    def renamed_objects(self) -> dict[str, str]:
        """Name in use -> the scene object's own name, for each object renamed in this session (a copy)."""
        return {new: old for old, new in self._log.state.renames.items()}

    @property
    def steps(self) -> list[StepRecord]:
        """Every recorded step (all branches), by index (the engine's own list: do not change it)."""
        return self._log.state.steps

    @property
    def branches(self) -> list[ev.Branch]:
        return self._log.state.branches

    @property
    def branch(self) -> int:
        return self._log.state.branch

    @property
    def head(self) -> int | None:
        return self._log.state.head

    @property
    def config(self) -> LoopConfig:
        return self._log.state.config

    @property
    def prompts(self):
        return self._log.state.prompts

    @property
    def models(self) -> dict[str, dict[str, Any]]:
        """Role -> ``{"model": name, "options": {...}}`` in use now (a copy)."""
        return {
            role: {"model": spec.model, "options": dict(spec.options)} for role, spec in self._log.state.models.items()
        }

    @property
    def routing_to_confirm(self) -> dict[str, dict[str, Any]]:
        """Role -> {option: recorded value} of the recorded routing (API base, router file, key variable,
        cache folder) a reopened session's roles used and this process was not given: such a role makes
        no agent (so no call) until :meth:`set_agent` chooses its model again (a copy)."""
        return {role: dict(options) for role, options in self._roles.routing_to_confirm.items()}

    @property
    def given_target(self) -> str | None:
        return self._log.state.given_target

    @property
    def given_related(self) -> list[str]:
        return list(self._log.state.given_related)

    @property
    def abandoned(self) -> list[StepRecord]:
        """Steps a stop abandoned while their model call was in flight (part of no chain)."""
        return list(self._log.state.abandoned)

    @property
    def template_texts(self) -> dict[str, str]:
        """Template version -> text, for every version this session's steps used (recorded once each;
        empty for sessions written before texts were kept)."""
        return dict(self._log.state.template_texts)

    @property
    def notes(self) -> list[Any]:
        """The people's notes on steps (``events.NoteEvent``: ``step``, ``text``, ``score``, ``by``, ``at``),
        oldest first; :meth:`add_note` writes one."""
        return list(self._log.state.notes)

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
        self._results.refresh_result()

    def _apply(self, event) -> None:
        """Apply one event (live or replayed) and follow it where the world outside the log must change."""
        self._log.apply(event)
        if isinstance(event, ev.SetAgentEvent):
            self._roles.forget(event.role)
        elif isinstance(event, ev.RenameEvent):  # what keeps object names
            self._chain.forget_names()
            self._results.forget_names()
            self._inputs.close()

    # ------------------------------------------------------------------ construction
    @classmethod
    def create(
        cls,
        scene,
        instruction: str,
        *,
        model: str = "heuristic",
        role_models: Mapping[str, str] | None = None,
        agent_options: Mapping[str, Any] | None = None,
        agents: Mapping[str, Agent] | None = None,
        config: LoopConfig | None = None,
        target: str | None = None,
        related: list[str] | tuple[str, ...] = (),
        session_dir: str | Path | None = None,
        scene_args: Any = None,
        prompt_dir: str | Path | None = None,
        agent_factory: AgentFactory | None = None,
    ) -> "Engine":
        """New engine (and a new session folder when ``session_dir`` is given).

        model : model name for every role; ``role_models`` overrides per role.
        agent_options : passed to the agent factory (api_base, api_key_env, timeout, ...).
        scene_args : how to load the scene again (a ``SceneSpec`` or its fields), for reopening.
        """
        from vlmpose_core.engine.prompts import PromptSet
        from vlmpose_core.engine.session import Session

        options = dict(agent_options or {})
        models: dict[str, dict[str, Any]] = {
            role: {"model": (role_models or {}).get(role, model), "options": options} for role in ROLES
        }
        prompts = PromptSet(directory=prompt_dir)
        renamed = (
            {
                obj.loaded_name: obj.name
                for obj in scene.objects  # e.g. by the viewer before a Reset
                if obj.loaded_name is not None and obj.loaded_name != obj.name
            }
            if session_dir is not None
            else {}
        )
        engine = cls(
            scene,
            instruction,
            models=models,
            agents=agents,
            config=config,
            target=target,
            related=related,
            prompts=prompts,
            agent_factory=agent_factory,
            loaded_names={new: old for old, new in renamed.items()},
        )
        if session_dir is not None:
            engine.session = Session.create(
                Path(session_dir), engine._session_header(scene_args, prompt_dir, Path(session_dir))
            )
            for event in ev.legacy_rename_events(renamed):  # recorded, so the folder reopens on a fresh load
                engine._record(event)
        return engine

    @classmethod
    def open(
        cls,
        session_dir: str | Path,
        *,
        scene=None,
        agents: Mapping[str, Agent] | None = None,
        agent_options: Mapping[str, Any] | None = None,
        prompt_dir: str | Path | None = None,
        agent_factory: AgentFactory | None = None,
        named_models: Collection[str] = (),
    ) -> "Engine":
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
        renamed = [
            originals.get(obj.loaded_name or obj.name, obj.loaded_name or obj.name)  # renamed in place
            for obj in scene.objects
        ]
        if recorded and recorded not in (list(scene.names), renamed):
            raise VlmposeError(
                f"session {session.root} was recorded on a scene with the objects "
                f"{', '.join(recorded)}, not this one; pass the same scene or another `session_dir`"
            )
        if renamed != list(scene.names):  # a copy under the recorded names; the events rename it again
            scene = scene.renamed(dict(zip(scene.names, renamed)))
        models = {
            role: {"model": spec["model"], "options": dict(spec.get("options") or {})}
            for role, spec in head["models"].items()
        }
        target = head.get("target")
        engine = cls(
            scene,
            head["instruction"],
            models=models,
            agents=agents,
            config=LoopConfig.from_json(head["config"]),
            target=originals.get(target, target),
            related=[originals.get(n, n) for n in head.get("related") or []],
            session=None,
            prompts=PromptSet(directory=prompt_dir),
            agent_factory=agent_factory,
        )
        for rename in legacy:
            engine._apply(rename)
        reach = pose_reach(scene)
        for line, data in session.numbered_events():
            try:
                event = ev.parse_event(data)
                if isinstance(event, ev.StepEvent):
                    event.record.check_poses(reach)  # finite, rigid, within the scene's scale
                if event is not None:  # an event type this version does not know: skipped
                    engine._apply(event)
            except VlmposeError as exc:
                raise VlmposeError(
                    f"{session.root / 'steps.jsonl'} line {line}: {exc}; the session is damaged "
                    "(restore the file, or remove that line and the ones after it)"
                ) from None
        engine._roles.reopened(agent_options or {}, named_models)  # e.g. a longer timeout; never recorded
        engine.session = session
        return engine

    def _session_header(self, scene_args, prompt_dir, root: Path) -> dict[str, Any]:
        """The header of a new session: the scene's objects under the names its file gives them."""
        source = None if self.scene.source is None else str(Path(self.scene.source).resolve())
        loaded, spec = (
            {obj.name: obj.loaded_name or obj.name for obj in self.scene.objects},
            scene_spec_json(scene_args),
        )
        return {
            "instruction": self.instruction,
            "frame": self.frame.to_json(),
            "scene_path": source,
            "scene": {
                "source": source,
                "spec": spec,
                "objects": list(loaded.values()),
                "ref": scene_reference(self.scene.source, spec, root),
            },
            "config": self.config.to_json(),
            "target": self.given_target,  # loaded names until the renames
            "related": self.given_related,
            "models": {
                role: {"model": spec["model"], "options": agent_options_for_disk(spec["options"])}
                for role, spec in self.models.items()
            },
            "prompt_dir": None if prompt_dir is None else str(Path(prompt_dir).resolve()),
        }

    @property
    def session_dir(self) -> Path | None:
        """The session folder (None for an in-memory engine)."""
        return None if self.session is None else self.session.root

    @locked
    def close(self) -> None:
        """Free the renderer and the session's write lock (the engine may still be used; both come back)."""
        self._inputs.close()
        if self.session is not None:
            self.session.close()

    # ------------------------------------------------------------------ the chain (engine._chain)
    def chain(self, head: int | None = ...) -> list[StepRecord]:  # type: ignore[assignment]
        return self._chain.chain(head)

    def state(self) -> ChainSummary:
        return self._chain.state()

    @property
    def target(self) -> str | None:
        return self._chain.state().target

    @property
    def related(self) -> list[str]:
        return self._chain.state().related

    @property
    def axis_length(self) -> float | None:
        return self._chain.axis_length()

    def axis_length_of(self, target: str) -> float:
        return self._chain.axis_length_of(target)

    @property
    def poses(self) -> dict[str, np.ndarray]:
        return self._chain.poses()

    @property
    def pose(self) -> np.ndarray | None:
        """(4, 4) current pose of the target (None before selection)."""
        return self._chain.state().pose

    @property
    def iterations(self) -> int:
        return self._chain.state().iterations

    def pose_after(self, target: str, pose: np.ndarray, action: Proposal | EulerProposal) -> np.ndarray:
        return self._chain.pose_after(target, pose, action)

    def memory(self) -> tuple[MemoryTurn, ...]:
        return self._chain.memory(self.frame)

    @property
    def status(self) -> Status:
        return self._chain.status()

    @property
    def waiting_for_person(self) -> bool:
        return self._chain.waiting_for_person()

    @property
    def done(self) -> bool:
        """True when the run has ended (no step is pending)."""
        return self._runner.pending() is None

    @property
    def error(self) -> str | None:
        """Why the run on the current branch ended with an error or a stop (None otherwise)."""
        return self._chain.error()

    def next_step(self) -> tuple[StepKind, int, str | None] | None:
        return self._chain.next_step()

    @locked
    def records(self) -> list[StepRecord]:
        """A copy of every recorded step (all branches), by index."""
        return list(self._log.state.steps)

    def branch_heads(self) -> dict[int, int | None]:
        return self._chain.branch_heads()

    # ------------------------------------------------------------------ the agents (engine._roles)
    def agent(self, role: str) -> Agent:
        return self._roles.agent(role)

    def check_routing(self, role: str) -> None:
        self._roles.check_routing(role)

    @locked
    def agent_options(self, role: str) -> dict[str, Any]:
        """The options ``role``'s agent is made with in this process (a copy; routing only from this process)."""
        return self._roles.options(role)

    # ------------------------------------------------------------------ commands (engine._commands)
    def set_agent(self, role: str, agent: Agent | str, **options: Any) -> None:
        self._commands.set_agent(role, agent, **options)

    def template(self, name: str) -> str:
        return self._commands.template(name)

    def set_template(self, name: str, text: str | None) -> None:
        self._commands.set_template(name, text)

    def add_note(self, step: int, text: str = "", score: int | None = None, *, by: str = "person") -> ev.NoteEvent:
        return self._commands.add_note(step, text, score, by=by)

    def set_config(self, **changes: Any) -> None:
        self._commands.set_config(**changes)

    def set_step_templates(self, templates: Mapping[str, str | None] | None) -> dict[str, str]:
        return self._commands.set_step_templates(templates)

    def override(self, answer: AnyAnswer | Mapping[str, Any] | str, *, by: str = "person") -> StepRecord:
        return self._commands.override(answer, by=by)

    def rewind(self, step: int) -> int:
        return self._commands.rewind(step)

    def rewind_to_iteration(self, iteration: int) -> int:
        return self._commands.rewind_to_iteration(iteration)

    def checkout(self, branch: int) -> None:
        self._commands.checkout(branch)

    def stop(self, reason: str = STOPPED_BY_USER) -> None:
        self._commands.stop(reason)

    def resume(self) -> bool:
        return self._commands.resume()

    def rename_object(self, old: str, new: str) -> None:
        self._commands.rename_object(old, new)

    # ------------------------------------------------------------------ running steps (engine._runner)
    on_progress: Callable[[CallProgress], None] | None = None
    """Called (on the model call's thread) with each partial answer of a streaming agent's call in flight."""

    def pending(self) -> PendingStep | None:
        return self._runner.pending()

    def step(
        self,
        answer: AnyAnswer | Mapping[str, Any] | str | None = None,
        *,
        by: str = "person",
        templates: Mapping[str, str] | None = None,
    ) -> StepRecord:
        return self._runner.step(answer, by=by, templates=templates)

    def request_stop(self, reason: str = STOPPED_BY_USER) -> bool:
        """Abandon the step in flight now (any thread; its late answer is dropped). False if none runs."""
        return self._flights.request_stop(reason)

    @property
    def running(self) -> bool:
        """True while :meth:`step` runs (on any thread)."""
        return self._flights.running

    def action_to(self, new_pose: np.ndarray, *, reasoning: str = "") -> Proposal | EulerProposal:
        return self._runner.action_to(new_pose, reasoning=reasoning)

    def answer_as_person(
        self, answer: AnyAnswer | Mapping[str, Any] | str, *, kind: str, by: str = "person"
    ) -> list[StepRecord]:
        return self._runner.answer_as_person(answer, kind=kind, by=by)

    def continue_run(self) -> str | None:
        return self._runner.continue_run()

    def stream(self, should_continue: Callable[[PendingStep], bool] | None = None) -> Iterator[StepRecord]:
        return self._runner.stream(should_continue)

    def run(self) -> LoopResult:
        return self._runner.run()

    def step_images(self, record: StepRecord) -> list[np.ndarray]:
        return self._runner.step_images(record)

    # ------------------------------------------------------------------ results (engine._results)
    def result(self) -> LoopResult:
        return self._results.result()

    def truth_at(self, target: str | None, pose) -> SceneTruth:
        return self._results.truth_at(target, pose)

    def instruction_goal(self, target: str):
        return self._results.instruction_goal(target)

    def step_truth(self, rec: StepRecord) -> SceneTruth:
        return self._results.step_truth(rec)

    def failure_of(self, chain: Sequence[StepRecord], status: Status, truth: SceneTruth) -> Failure | None:
        return self._results.failure_of(chain, status, truth)

    models_called = staticmethod(EngineResults.models_called)

    def write_result(self, *, status: Status | None = None, error: str | None = None) -> Path | None:
        return self._results.write_result(status=status, error=error)

    def refresh_result(self) -> None:
        self._results.refresh_result()


def _documented_as_parts() -> None:
    """Each thin method of :class:`Engine` without a docstring of its own shows its part's."""
    parts = (Chain, Roles, EngineCommands, StepRunner, EngineResults)
    for name, member in list(vars(Engine).items()):
        fn = member.fget if isinstance(member, property) else member
        if name.startswith("__") or not callable(fn) or getattr(fn, "__doc__", None):
            continue
        part_name = {"agent_options": "options"}.get(name, name)
        for part in parts:
            source = getattr(part, part_name, None)
            source = source.fget if isinstance(source, property) else source
            if source is not None and getattr(source, "__doc__", None):
                fn.__doc__ = source.__doc__
                break


_documented_as_parts()
