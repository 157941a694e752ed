"""What a person can ask of the engine from the page: one small frozen dataclass per action.

A panel control builds the command with the values its tab shows and posts it
(:meth:`.tab.Tab.post` -> :meth:`.server.ViewerApp.post`); the engine worker runs it, in order,
on the engine thread (:meth:`Command.run`, which returns the page events it causes). The loop's
own controls (Step, Run, Pause, Stop, Reset) are not commands of this kind: the worker drives
the loop itself (:mod:`.worker`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from . import engine_ops


@dataclass(frozen=True)
class Command:
    """One action on the engine; ``label`` names it in the page's notices ("<label> failed")."""

    label: ClassVar[str] = "command"

    def run(self, app: Any, engine: Any) -> list:
        """Act on ``engine`` (engine thread only); the page events it causes, as ``(kind, data)``."""
        raise NotImplementedError

    @property
    def busy(self) -> str | None:
        """What the status line says while it runs, when it calls a model (Stop can abandon it); else None."""
        return None


@dataclass(frozen=True)
class SetModel(Command):
    role: str
    name: str
    api_base: str = ""
    label: ClassVar[str] = "set_model"

    def run(self, app: Any, engine: Any) -> list:
        return engine_ops.set_model(app, engine, role=self.role, name=self.name, api_base=self.api_base)


@dataclass(frozen=True)
class OverrideAction(Command):
    """The proposer action the override fields hold (translation in axis units, angles in degrees)."""

    translation: tuple[float, ...]
    axis: str
    angle: float
    euler: tuple[float, ...] | None = None
    label: ClassVar[str] = "override_action"

    def run(self, app: Any, engine: Any) -> list:
        return engine_ops.override_action(app, engine, translation=self.translation, axis=self.axis,
                                          angle=self.angle, euler=self.euler)


@dataclass(frozen=True)
class OverrideVerdict(Command):
    faithful: bool
    view: int
    label: ClassVar[str] = "override_verdict"

    def run(self, app: Any, engine: Any) -> list:
        return engine_ops.override_verdict(app, engine, faithful=self.faithful, view=self.view)


@dataclass(frozen=True)
class SendAnswer(Command):
    text: str
    label: ClassVar[str] = "send_answer"

    def run(self, app: Any, engine: Any) -> list:
        return engine_ops.send_answer(app, engine, text=self.text)


@dataclass(frozen=True)
class Rewind(Command):
    """Redo from step ``index`` (None: no step selected) as a new branch."""

    index: int | None
    label: ClassVar[str] = "rewind"

    def run(self, app: Any, engine: Any) -> list:
        return engine_ops.rewind(app, engine, index=self.index)


@dataclass(frozen=True)
class SwitchBranch(Command):
    branch: int
    label: ClassVar[str] = "switch_branch"

    def run(self, app: Any, engine: Any) -> list:
        return engine_ops.switch_branch(app, engine, branch=self.branch)


@dataclass(frozen=True)
class SetTemplate(Command):
    role: str
    text: str
    label: ClassVar[str] = "set_template"

    def run(self, app: Any, engine: Any) -> list:
        return engine_ops.set_template(app, engine, role=self.role, text=self.text)


@dataclass(frozen=True)
class ResetTemplate(Command):
    role: str
    label: ClassVar[str] = "reset_template"

    def run(self, app: Any, engine: Any) -> list:
        return engine_ops.reset_template(app, engine, role=self.role)


@dataclass(frozen=True)
class Rerun(Command):
    """Ask step ``index`` (None: no step selected) again with the edited ``role`` template, as a new branch."""

    index: int | None
    role: str
    text: str
    label: ClassVar[str] = "rerun"

    def run(self, app: Any, engine: Any) -> list:
        return engine_ops.rerun(app, engine, index=self.index, role=self.role, text=self.text)

    @property
    def busy(self) -> str | None:
        return f"re-run of step #{self.index}"


@dataclass(frozen=True)
class RenameObject(Command):
    old: str
    new: str
    label: ClassVar[str] = "rename_object"

    def run(self, app: Any, engine: Any) -> list:
        return engine_ops.rename_object(app, engine, old=self.old, new=self.new)


@dataclass(frozen=True)
class ExportGlb(Command):
    """Write the final scene and send it to the tab of viser client ``client_id``."""

    client_id: Any = None
    label: ClassVar[str] = "export_glb"

    def run(self, app: Any, engine: Any) -> list:
        return engine_ops.export_glb(app, engine, client_id=self.client_id)


@dataclass(frozen=True)
class ExportResult(Command):
    """Write result.json and send it to the tab of viser client ``client_id``."""

    client_id: Any = None
    label: ClassVar[str] = "export_result"

    def run(self, app: Any, engine: Any) -> list:
        return engine_ops.export_result(app, engine, client_id=self.client_id)


@dataclass(frozen=True)
class AddNote(Command):
    """A person's note on step ``index`` (None: no step selected): a comment and/or a score."""

    index: int | None
    text: str
    score: int | None = None
    label: ClassVar[str] = "add_note"

    def run(self, app: Any, engine: Any) -> list:
        return engine_ops.add_note(app, engine, index=self.index, text=self.text, score=self.score)


NEEDS_SELECTION = (Rewind, Rerun, AddNote)
"""Commands that act on the selected step (refused with a note when none is selected)."""
