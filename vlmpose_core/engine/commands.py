"""The commands that change an engine between steps; each records one event (and nothing else).

A part of :class:`vlmpose_core.engine.engine.Engine` (``engine._commands``), handed the
:class:`~vlmpose_core.engine.log.EngineLog` it reads, the engine's ``record`` (the one way to change it),
the :class:`~vlmpose_core.engine.chain.Chain`, the :class:`~vlmpose_core.engine.roles.Roles` and the
step in flight (:class:`~vlmpose_core.engine.steps.Flights`).
"""

from __future__ import annotations

import re
from typing import Any, Callable, Mapping, cast

from vlmpose_core.engine import events as ev
from vlmpose_core.engine.agent import Agent, agent_name
from vlmpose_core.engine.answers import AnswerLimits, AnyAnswer
from vlmpose_core.engine.chain import Chain
from vlmpose_core.engine.inputs import prompts_with
from vlmpose_core.engine.log import EngineLog
from vlmpose_core.engine.records import LoopConfig, StepRecord
from vlmpose_core.engine.roles import Roles
from vlmpose_core.engine.session_header import agent_options_for_disk
from vlmpose_core.engine.steps import STOPPED_BY_USER, Flights, locked
from vlmpose_core.engine.steps import to_answer as _to_answer
from vlmpose_core.engine.vocab import ROLES, Role
from vlmpose_core.errors import VlmposeError


class EngineCommands:
    """The commands that change an engine between steps; each records one event (and nothing else)."""

    def __init__(
        self, log: EngineLog, record: Callable[..., None], chain: Chain, roles: Roles, flights: Flights
    ) -> None:
        self._log = log
        self._record = record
        self._chain = chain
        self._roles = roles
        self._flights = flights
        self._lock = log.lock

    @locked
    def set_agent(self, role: str, agent: Agent | str, **options: Any) -> None:
        """Change the model of one role (or ``"all"``) between steps; recorded in the session.

        ``options`` are merged into the role's options; an option given as None is removed (e.g. an
        API base cleared in the viewer).
        """
        if role != "all" and role not in ROLES:
            raise VlmposeError(f"unknown role '{role}'; roles are: {', '.join(ROLES)}, all")
        roles: tuple[Role, ...] = ROLES if role == "all" else (cast(Role, role),)
        for r in roles:
            if isinstance(agent, str):
                name, merged = agent, {**self._roles.options(r), **options}
            else:
                name, merged = agent_name(agent), dict(options)
            merged = {key: value for key, value in merged.items() if value is not None}
            self._record(ev.SetAgentEvent(role=r, model=name, options=agent_options_for_disk(merged)))
            # what is not recorded (a key, an object) stays in this process; the caller chose this role's routing
            self._roles.chosen(r, None if isinstance(agent, str) else agent, merged)

    @locked
    def template(self, name: str) -> str:
        """The text of template ``name`` in use (an edit set with :meth:`set_template`, else the file)."""
        return self._log.state.prompts.text(name, self._log.state.config.preset)

    @locked
    def set_template(self, name: str, text: str | None) -> None:
        """Replace a prompt template by ``text`` (None: back to the file); checked before use."""
        self._log.state.prompts.check_override(name, text)
        self._record(ev.SetTemplateEvent(name=name, text=text))

    @locked
    def add_note(self, step: int, text: str = "", score: int | None = None, *, by: str = "person") -> ev.NoteEvent:
        """Record a person's note on step ``step``: a comment and/or a score (``events.NOTE_SCORES``); the note.

        Allowed at any time (a note changes nothing of the run); an empty note, an unknown step, a score out
        of range or a comment over ``events.NOTE_TEXT_CHARS`` characters is refused in one line."""
        import time

        text = str(text or "").strip()
        steps = self._log.state.steps
        if not 0 <= int(step) < len(steps):
            raise VlmposeError(f"there is no step {step} to note; steps are 0 to {len(steps) - 1}")
        if not text and score is None:
            raise VlmposeError("a note needs a comment or a score")
        low, high = ev.NOTE_SCORES
        if score is not None and (isinstance(score, bool) or not isinstance(score, int) or not low <= score <= high):
            raise VlmposeError(f"a note's score is a whole number from {low} to {high}, got {score!r}")
        if len(text) > ev.NOTE_TEXT_CHARS:
            raise VlmposeError(f"a note holds at most {ev.NOTE_TEXT_CHARS} characters, got {len(text)}; shorten it")
        note = ev.NoteEvent(step=int(step), text=text, score=score, by=str(by)[:80], at=time.time())
        self._record(note)
        return note

    @locked
    def set_config(self, **changes: Any) -> None:
        """Change LoopConfig fields between steps (e.g. ``max_iterations=8``); recorded."""
        config = self._log.state.config
        unknown = sorted(set(changes) - set(config.to_json()))
        if unknown:
            raise VlmposeError(f"unknown loop settings: {', '.join(unknown)}; they are: {', '.join(config.to_json())}")
        checked = LoopConfig.from_json({**config.to_json(), **changes})  # types checked: VlmposeError
        self._record(ev.ConfigEvent(changes={k: getattr(checked, k) for k in changes}))

    @locked
    def set_step_templates(self, templates: Mapping[str, str | None] | None) -> dict[str, str]:
        """Use ``templates`` (name -> text) for the next step only, at the current position; recorded.

        The templates in use (:meth:`set_template`) do not change; the step's record keeps the
        texts in ``templates``. Texts equal to the one in use are dropped; None or {} clears.
        Returns the templates that will apply.
        """
        log = self._log.state
        clean = {
            str(k): str(v)
            for k, v in (templates or {}).items()
            if v is not None and str(v) != log.prompts.text(str(k), log.config.preset)
        }
        prompts_with(log.prompts, clean)  # unknown template or field: TemplateError now
        self._record(ev.StepTemplatesEvent(branch=log.branch, head=log.head, templates=clean))
        return clean

    @locked
    def override(self, answer: AnyAnswer | Mapping[str, Any] | str, *, by: str = "person") -> StepRecord:
        """Replace the answer of the last step (a verdict, an action ...) before it takes effect."""
        self._flights.refuse_while_running()
        if self._log.state.head is None:
            raise VlmposeError("there is no finished step to override yet")
        rec = self._log.state.steps[self._log.state.head]
        if rec.kind == "apply" or rec.error is not None or rec.answer is None:
            raise VlmposeError(
                f"step {rec.index} ({rec.kind}) cannot be overridden; only a model answer "
                "that has not taken effect yet can (override the action before it is applied)"
            )
        given = _to_answer(
            rec.answer_kind,
            answer,
            AnswerLimits(n_images=len(rec.image_files) or None, n_labels=len(rec.labels) or None),
        )
        self._record(ev.OverrideEvent(step=rec.index, by=by, answer=given.to_wire()))
        return self._log.state.steps[rec.index]  # the record with the override (the reducer makes a new one)

    @locked
    def rewind(self, step: int) -> int:
        """Continue from the state just before ``step`` as a new branch; returns the branch id."""
        self._flights.refuse_while_running()
        steps = self._log.state.steps
        if not 0 <= int(step) < len(steps):
            raise VlmposeError(f"there is no step {step}; steps are 0 to {len(steps) - 1}")
        base = steps[int(step)].parent
        branch = len(self._log.state.branches)
        self._record(ev.BranchEvent(branch=branch, base=base, from_step=int(step)))
        return branch

    @locked
    def rewind_to_iteration(self, iteration: int) -> int:
        """New branch starting again at the evaluation of ``iteration`` (1-based) on the current chain."""
        for rec in self._chain.chain():
            if rec.iteration == int(iteration) and rec.kind == "evaluate":
                return self.rewind(rec.index)
        raise VlmposeError(f"iteration {iteration} has no evaluation on this branch")

    @locked
    def checkout(self, branch: int) -> None:
        """Make an existing branch current again (its head is its latest step)."""
        self._flights.refuse_while_running()
        branches = self._log.state.branches
        if not 0 <= int(branch) < len(branches):
            raise VlmposeError(f"there is no branch {branch}; branches are 0 to {len(branches) - 1}")
        self._record(ev.CheckoutEvent(branch=int(branch), head=self._log.state.latest_on(int(branch))))

    @locked
    def stop(self, reason: str = STOPPED_BY_USER) -> None:
        """End the current branch here (status "stopped"); rewinding opens a new branch.

        While a step runs, its model call is abandoned instead (:meth:`request_stop`): the branch
        then stops just before that step.
        """
        if self._flights.request_stop(reason):
            return
        self.stop_here(reason)

    def stop_here(self, reason: str) -> None:
        """Record a stop of the current branch at its head."""
        self._record(ev.StopEvent(branch=self._log.state.branch, head=self._log.state.head, reason=reason))

    @locked
    def resume(self) -> bool:
        """Continue a branch that was stopped at its head (e.g. after an abandoned step); False if not stopped."""
        log = self._log.state
        if log.position not in log.stops:
            return False
        self._record(ev.ResumeEvent(branch=log.branch, head=log.head))
        return True

    @locked
    def rename_object(self, old: str, new: str) -> None:
        """Rename a scene object (e.g. rgbd's ``object_1``) before the first step; kept in the session.

        The name is what prompts, labels, the timeline and ``result.json`` use (:attr:`scene` has it); the
        scene given to the engine keeps its names.
        """
        new = str(new).strip()
        if self._log.state.steps:
            raise VlmposeError("objects can be renamed only before the first step; start a new run (Reset) first")
        scene = self._log.scene
        scene[old]  # an unknown name: VlmposeError naming the objects
        if not re.fullmatch(r"[A-Za-z0-9][\w\- ]*", new):
            raise VlmposeError(f"'{new}' is not a usable object name; use letters, digits, '_', '-' or spaces")
        if new != old and new in scene:
            raise VlmposeError(f"there is already an object named '{new}'; choose another name")
        self._record(ev.RenameEvent(old=old, new=new))
