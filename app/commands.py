"""What a person can ask of the engine from the page: one small frozen dataclass per action.

A panel control builds the command with the values its tab shows and posts it
(:meth:`.tab.Tab.post` -> :meth:`.server.ViewerApp.post` -> :meth:`.worker.EngineWorker.post`); the
engine worker runs it, in order, on the engine thread: :meth:`Command.run` acts on the engine and
returns the notices it causes (:mod:`.events`); the worker then says what changed (``Changed``).

The loop's own controls (:class:`Step`, :class:`Run`, :class:`Pause`, :class:`Stop`, :class:`Reset`)
are :class:`LoopControl` commands: the worker carries them out itself, driving the loop through the
engine's own policy (``Engine.stream``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, ClassVar

from vlmpose_core.engine.answers import build
from vlmpose_core.errors import VlmposeError

from .events import Exported, Notice, Renamed, RerunCompared, WaitingForPerson

PERSON_REASONING = "set by a person in the viewer"
"""The reasoning recorded with an action or verdict typed in the page."""


@dataclass(frozen=True)
class Command:
    """One action on the engine; ``label`` names it in the page's notices ("<label> failed")."""

    label: ClassVar[str] = "command"

    def run(self, engine: Any) -> list:
        """Act on ``engine`` (engine thread only); the notices it causes (:mod:`.events`)."""
        raise NotImplementedError

    @property
    def words(self) -> str:
        """``label`` as the page says it ("set model")."""
        return self.label.replace("_", " ")

    @property
    def busy(self) -> str | None:
        """What the status line says while it runs, when it calls a model (Stop can abandon it); else None."""
        return None


# ---- the loop's controls (the worker carries them out) --------------------------------------


@dataclass(frozen=True)
class LoopControl(Command):
    """A control of the loop itself; :class:`.worker.EngineWorker` carries it out (it has no ``run`` of its own)."""


@dataclass(frozen=True)
class Step(LoopControl):
    """Run exactly one step (after an error: again on a new branch; after a stop: the stopped step)."""

    label: ClassVar[str] = "step"


@dataclass(frozen=True)
class Run(LoopControl):
    """Run steps until the engine's policy ends the run (the end, an error, a step waiting for a person)."""

    label: ClassVar[str] = "run"


@dataclass(frozen=True)
class Pause(LoopControl):
    """End an auto-run after the step in flight."""

    label: ClassVar[str] = "pause"


@dataclass(frozen=True)
class Stop(LoopControl):
    """Stop now: a model call in flight is abandoned; otherwise the branch stops here."""

    label: ClassVar[str] = "stop"


@dataclass(frozen=True)
class Reset(LoopControl):
    """A new run: ``factory`` makes its engine (None: the one the viewer started with)."""

    factory: Callable[[], Any] | None = None
    label: ClassVar[str] = "reset"


# ---- commands the page posts with the values it shows ----------------------------------------


@dataclass(frozen=True)
class SetModel(Command):
    role: str
    name: str
    api_base: str = ""
    label: ClassVar[str] = "set_model"

    def run(self, engine: Any) -> list:
        from vlmpose_core.agents.registry import check_model_name

        from .state import LOCAL_MODEL_PRESET

        name, api_base = self.name, self.api_base
        if not name:
            raise VlmposeError("type a model name (or pick a preset) first")
        if name == LOCAL_MODEL_PRESET and not api_base:
            raise VlmposeError(
                "'openai/<served-name>' needs the API base of your local server, e.g. http://127.0.0.1:1234/v1"
            )
        check_model_name(name)  # no network call
        roles = "all" if self.role == "all roles" else self.role
        engine.set_agent(roles, name, api_base=api_base or None)  # an empty field clears the old API base
        return [Notice("Model changed", f"{roles}: {name} (from the next step)")]


def person_action(engine: Any, *, translation: Any, axis: str, angle: float, euler: Any = None) -> Any:
    """The typed proposer action the override fields give (Euler angles when the engine's config uses
    them, else an axis and an angle); translation in axis units, angles in degrees."""
    t_hat = tuple(float(x) for x in translation)
    if engine.config.euler:
        rotation = tuple(float(x) for x in (euler if euler is not None else (0.0, 0.0, 0.0)))
        return build("proposer_euler", translation=t_hat, rotation=rotation, reasoning=PERSON_REASONING)
    return build(
        "proposer", translation=t_hat, dominant_rotation_axis=axis, angle=float(angle), reasoning=PERSON_REASONING
    )


def _answer_as_person(engine: Any, answer: Any, kind: str) -> list:
    """A person's answer through the engine's policy (``Engine.answer_as_person``); the notices after it."""
    records = engine.answer_as_person(answer, kind=kind, by="person")
    return _after_person_step(engine) if records else []


def _after_person_step(engine: Any) -> list:
    """What the page is told after a person's step: the run ended (result.json written) or waits for them again."""
    nxt = engine.pending()
    if nxt is None:
        engine.write_result()
        return []
    return [WaitingForPerson(nxt.kind)] if nxt.waits_for_person else []


@dataclass(frozen=True)
class OverrideAction(Command):
    """The proposer action the override fields hold (translation in axis units, angles in degrees)."""

    translation: tuple[float, ...]
    axis: str
    angle: float
    euler: tuple[float, ...] | None = None
    label: ClassVar[str] = "override_action"

    def run(self, engine: Any) -> list:
        action = person_action(engine, translation=self.translation, axis=self.axis, angle=self.angle, euler=self.euler)
        return _answer_as_person(engine, action, "propose")


@dataclass(frozen=True)
class OverrideVerdict(Command):
    faithful: bool
    view: int
    label: ClassVar[str] = "override_verdict"

    def run(self, engine: Any) -> list:
        verdict = build(
            "evaluator",
            faithfulness="Yes" if self.faithful else "No",
            image_number=int(self.view),
            reasoning=PERSON_REASONING,
        )
        return _answer_as_person(engine, verdict, "evaluate")


@dataclass(frozen=True)
class SendAnswer(Command):
    text: str
    label: ClassVar[str] = "send_answer"

    def run(self, engine: Any) -> list:
        pending = engine.pending()
        if pending is None or not pending.waits_for_person:
            raise VlmposeError("no step is waiting for a person's answer")
        engine.step(answer=self.text, by="person")
        return _after_person_step(engine)


def _step_index(index: int | None) -> int:
    """The selected step's index (the worker refuses a command of :data:`NEEDS_SELECTION` without one)."""
    if index is None:
        raise VlmposeError("select a step first")
    return index


@dataclass(frozen=True)
class Rewind(Command):
    """Redo from step ``index`` (None: no step selected) as a new branch."""

    index: int | None
    label: ClassVar[str] = "rewind"

    def run(self, engine: Any) -> list:
        branch = engine.rewind(_step_index(self.index))
        return [Notice("New branch", f"branch {branch} continues from just before step #{self.index}")]


@dataclass(frozen=True)
class SwitchBranch(Command):
    branch: int
    label: ClassVar[str] = "switch_branch"

    def run(self, engine: Any) -> list:
        if int(self.branch) != int(engine.branch):
            engine.checkout(int(self.branch))
        return []


@dataclass(frozen=True)
class SetTemplate(Command):
    role: str
    text: str
    label: ClassVar[str] = "set_template"

    def run(self, engine: Any) -> list:
        engine.set_template(self.role, self.text)
        return [Notice("Template in use", f"the edited {self.role} template is used from the next step")]


@dataclass(frozen=True)
class ResetTemplate(Command):
    """The shipped ``role`` template again (the asking tab shows it once this succeeded)."""

    role: str
    label: ClassVar[str] = "reset_template"

    def run(self, engine: Any) -> list:
        engine.set_template(self.role, None)
        return [Notice("Template reset", f"{self.role} is the shipped template again")]


@dataclass(frozen=True)
class Rerun(Command):
    """Ask step ``index`` (None: no step selected) again with the edited ``role`` template, as a new branch."""

    index: int | None
    role: str
    text: str
    label: ClassVar[str] = "rerun"

    def run(self, engine: Any) -> list:
        from vlmpose_core.engine.prompts import PromptSet

        index, role, text = _step_index(self.index), self.role, self.text
        old = engine.records()[index]
        if old.kind == "apply":
            raise VlmposeError("an apply step has no prompt; select an evaluation or a proposal to re-run")
        if text.strip():  # check the edit before opening a branch
            PromptSet(overrides={role: text})
        was_on = int(engine.branch)
        engine.rewind(index)
        nxt = engine.next_step()
        if nxt is None or nxt[0] != old.kind:  # back where the run was, with no edited template left behind
            engine.checkout(was_on)
            raise VlmposeError(
                f"step #{index} cannot be re-run from here (the next step would be {nxt[0] if nxt else 'none'})"
            )
        engine.set_step_templates({role: text} if text.strip() else None)  # this step only
        pending = engine.pending()
        if pending.waits_for_person:
            return [WaitingForPerson(pending.kind)]
        return [RerunCompared(old, engine.step())]

    @property
    def busy(self) -> str | None:
        return f"re-run of step #{self.index}"


@dataclass(frozen=True)
class RenameObject(Command):
    """Rename a scene object (before the first step); every tab re-labels it."""

    old: str
    new: str
    label: ClassVar[str] = "rename_object"

    def run(self, engine: Any) -> list:
        old, new = self.old, str(self.new).strip()
        if not old or not new:
            raise VlmposeError("choose an object and type its new name first")
        engine.rename_object(old, new)
        return [Renamed(old, new), Notice("Object renamed", f"'{old}' is now '{new}' in the prompts and the timeline")]


@dataclass(frozen=True)
class ExportGlb(Command):
    """Write the final scene (``final_scene.glb`` in the session folder) and send it to the tab of viser
    client ``client_id``."""

    client_id: Any = None
    label: ClassVar[str] = "export_glb"

    def run(self, engine: Any) -> list:
        from vlmpose_core.scene.io import save_scene_glb

        if engine.session_dir is None:
            raise VlmposeError("this run has no session folder to write final_scene.glb to")
        path = Path(save_scene_glb(engine.scene, Path(engine.session_dir) / "final_scene.glb", engine.poses))
        return [
            Exported(
                self.client_id,
                path.name,
                path.read_bytes(),
                f"Final scene written to `{path}` and sent to your browser as a download",
            )
        ]


@dataclass(frozen=True)
class ExportResult(Command):
    """Write result.json, copy the scene into the session (so the folder reopens anywhere) and send the file
    to the tab of viser client ``client_id``."""

    client_id: Any = None
    label: ClassVar[str] = "export_result"

    def run(self, engine: Any) -> list:
        from vlmpose_core.engine.session_scene import embed_scene

        if engine.session is None:
            raise VlmposeError("this run has no session folder to write result.json to")
        note = ""
        if engine.scene.source is not None:
            embed_scene(engine.session, engine.scene.source)
            note = "; the scene is copied into the session folder, so the folder alone reopens on another machine"
        status = engine.result().to_json()["status"]
        path = Path(engine.write_result())
        return [
            Exported(
                self.client_id,
                "result.json",
                path.read_bytes(),
                f"`result.json` ({status}) written to `{path}` and sent to your browser as a download{note}",
            )
        ]


@dataclass(frozen=True)
class AddNote(Command):
    """A person's note on step ``index`` (None: no step selected): a comment and/or a score (the step list and
    the exported recording show it)."""

    index: int | None
    text: str
    score: int | None = None
    label: ClassVar[str] = "add_note"

    def run(self, engine: Any) -> list:
        engine.add_note(self.index, self.text, self.score)
        return [Notice("Note added", f"on step #{self.index}")]


NEEDS_SELECTION = (Rewind, Rerun, AddNote)
"""Commands that act on the selected step (refused with a note when none is selected)."""
