"""The commands that change an engine between steps; each records one event (and nothing else).

A part of :class:`vlmpose_core.engine.engine.Engine` (a mixin); it uses the engine's state and lock.
"""

from __future__ import annotations

import re
from typing import Any, Mapping

from vlmpose_core.engine import events as ev
from vlmpose_core.engine.agent import Agent, agent_name
from vlmpose_core.engine.answers import AnswerLimits, AnyAnswer
from vlmpose_core.engine.records import LoopConfig, StepRecord
from vlmpose_core.engine.session_header import agent_options_for_disk, routing_words, without_routing
from vlmpose_core.engine.steps import locked
from vlmpose_core.engine.steps import to_answer as _to_answer
from vlmpose_core.engine.vocab import ROLES
from vlmpose_core.errors import VlmposeError


class EngineCommands:
    """The commands that change an engine between steps; each records one event (and nothing else)."""

    @locked
    def agent(self, role: str) -> Agent:
        """The agent playing ``role`` (made from the model in use on first use)."""
        if role not in self._agents:
            self.check_routing(role)
            model = self._log_state.models[role].model
            try:
                self._agents[role] = self._agent_factory.make(model, **self._agent_options(role))
            except VlmposeError as exc:  # e.g. a session recorded with --retries 100000
                raise VlmposeError(f"the {role} model {model} cannot be made with its options ({exc}); options "
                                   "this command line does not give come from the session: give them on the "
                                   "command line") from None
        return self._agents[role]

    @locked
    def check_routing(self, role: str) -> None:
        """Raise VlmposeError (one line) while ``role`` has recorded routing this process was not given
        (:attr:`routing_to_confirm`): a session's files never choose where requests go."""
        if role in self._routing_to_confirm:
            raise VlmposeError(f"the session's {role} model {self._log_state.models[role].model} was recorded "
                               f"with {routing_words({role: self._routing_to_confirm[role]})}, and a session's "
                               "files never choose where requests go: give the option on the command line "
                               "(or confirm the model in the viewer's Model tab)")

    def _agent_options(self, role: str) -> dict[str, Any]:
        """The options the role's agent is made with: the recorded ones but their routing
        (:data:`~vlmpose_core.engine.session_header.ROUTING_OPTIONS`), then those this process has."""
        return {**without_routing(self._log_state.models[role].options), **self._runtime_options.get(role, {})}

    @locked
    def agent_options(self, role: str) -> dict[str, Any]:
        """The options ``role``'s agent is made with in this process (a copy; routing only from this process)."""
        return self._agent_options(role)

    @locked
    def set_agent(self, role: str, agent: Agent | str, **options: Any) -> None:
        """Change the model of one role (or ``"all"``) between steps; recorded in the session.

        ``options`` are merged into the role's options; an option given as None is removed (e.g. an
        API base cleared in the viewer).
        """
        roles = ROLES if role == "all" else (role,)
        for r in roles:
            if r not in ROLES:
                raise VlmposeError(f"unknown role '{role}'; roles are: {', '.join(ROLES)}, all")
        for r in roles:
            if isinstance(agent, str):
                name, merged = agent, {**self._agent_options(r), **options}
            else:
                name, merged = agent_name(agent), dict(options)
            merged = {key: value for key, value in merged.items() if value is not None}
            self._record(ev.SetAgentEvent(role=r, model=name, options=agent_options_for_disk(merged)))
            self._runtime_options[r] = merged  # what is not recorded (a key, an object) stays in this process
            self._routing_to_confirm.pop(r, None)  # the caller chose this role's routing
            if not isinstance(agent, str):
                self._agents[r] = agent

    @locked
    def template(self, name: str) -> str:
        """The text of template ``name`` in use (an edit set with :meth:`set_template`, else the file)."""
        return self.prompts.text(name, self.config.preset)

    @locked
    def set_template(self, name: str, text: str | None) -> None:
        """Replace a prompt template by ``text`` (None: back to the file); checked before use."""
        self.prompts.check_override(name, text)
        self._record(ev.SetTemplateEvent(name=name, text=text))

    @locked
    def add_note(self, step: int, text: str = "", score: int | None = None, *, by: str = "person") -> ev.NoteEvent:
        """Record a person's note on step ``step``: a comment and/or a score (``events.NOTE_SCORES``); the note.

        Allowed at any time (a note changes nothing of the run); an empty note, an unknown step, a score out
        of range or a comment over ``events.NOTE_TEXT_CHARS`` characters is refused in one line."""
        import time

        text = str(text or "").strip()
        if not 0 <= int(step) < len(self.steps):
            raise VlmposeError(f"there is no step {step} to note; steps are 0 to {len(self.steps) - 1}")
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
        unknown = sorted(set(changes) - set(self.config.to_json()))
        if unknown:
            raise VlmposeError(f"unknown loop settings: {', '.join(unknown)}; they are: {', '.join(self.config.to_json())}")
        checked = LoopConfig.from_json({**self.config.to_json(), **changes})  # types checked: VlmposeError
        self._record(ev.ConfigEvent(changes={k: getattr(checked, k) for k in changes}))

    def _prompts_with(self, templates: Mapping[str, str]):
        """The templates in use, with ``templates`` (name -> text) on top (checked)."""
        if not templates:
            return self.prompts
        from vlmpose_core.engine.prompts import PromptSet

        return PromptSet(directory=self.prompts.directory, overrides={**self.prompts.overrides, **templates})

    @locked
    def set_step_templates(self, templates: Mapping[str, str | None] | None) -> dict[str, str]:
        """Use ``templates`` (name -> text) for the next step only, at the current position; recorded.

        The templates in use (:meth:`set_template`) do not change; the step's record keeps the
        texts in ``templates``. Texts equal to the one in use are dropped; None or {} clears.
        Returns the templates that will apply.
        """
        clean = {str(k): str(v) for k, v in (templates or {}).items()
                 if v is not None and str(v) != self.prompts.text(str(k), self.config.preset)}
        self._prompts_with(clean)  # unknown template or field: TemplateError now
        self._record(ev.StepTemplatesEvent(branch=self.branch, head=self.head, templates=clean))
        return clean

    @locked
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
        return self.steps[rec.index]  # the record with the override (the reducer makes a new one)

    @locked
    def rewind(self, step: int) -> int:
        """Continue from the state just before ``step`` as a new branch; returns the branch id."""
        self._refuse_while_running()
        if not 0 <= int(step) < len(self.steps):
            raise VlmposeError(f"there is no step {step}; steps are 0 to {len(self.steps) - 1}")
        base = self.steps[int(step)].parent
        branch = len(self.branches)
        self._record(ev.BranchEvent(branch=branch, base=base, from_step=int(step)))
        return branch

    @locked
    def rewind_to_iteration(self, iteration: int) -> int:
        """New branch starting again at the evaluation of ``iteration`` (1-based) on the current chain."""
        for rec in self.chain():
            if rec.iteration == int(iteration) and rec.kind == "evaluate":
                return self.rewind(rec.index)
        raise VlmposeError(f"iteration {iteration} has no evaluation on this branch")

    @locked
    def checkout(self, branch: int) -> None:
        """Make an existing branch current again (its head is its latest step)."""
        self._refuse_while_running()
        if not 0 <= int(branch) < len(self.branches):
            raise VlmposeError(f"there is no branch {branch}; branches are 0 to {len(self.branches) - 1}")
        self._record(ev.CheckoutEvent(branch=int(branch), head=self._log_state.latest_on(int(branch))))

    @locked
    def stop(self, reason: str = "stopped by the user") -> None:
        """End the current branch here (status "stopped"); rewinding opens a new branch.

        While a step runs, its model call is abandoned instead (:meth:`request_stop`): the branch
        then stops just before that step.
        """
        if self.request_stop(reason):
            return
        self._stop_here(reason)

    def _stop_here(self, reason: str) -> None:
        self._record(ev.StopEvent(branch=self.branch, head=self.head, reason=reason))

    @locked
    def resume(self) -> bool:
        """Continue a branch that was stopped at its head (e.g. after an abandoned step); False if not stopped."""
        if self._log_state.position not in self._log_state.stops:
            return False
        self._record(ev.ResumeEvent(branch=self.branch, head=self.head))
        return True

    @locked
    def rename_object(self, old: str, new: str) -> None:
        """Rename a scene object (e.g. rgbd's ``object_1``) before the first step; kept in the session.

        The name is what prompts, labels, the timeline and ``result.json`` use (:attr:`scene` has it); the
        scene given to the engine keeps its names.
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

    def _follow_renames(self) -> None:
        """Follow a rename event: the scene under the names in use, and what keeps object names."""
        from vlmpose_core.truth.state import TruthJudge

        self._scene = self._loaded_scene.renamed(self._log_state.renames)
        self._judge = TruthJudge(self._scene, self.instruction)
        self._axis_lengths.clear()
        if self._renderer is not None:  # it keeps object names
            self._renderer.close()
            self._renderer = None

    @locked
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

