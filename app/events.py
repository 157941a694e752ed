"""What the engine worker tells the page: one small frozen dataclass per kind of event.

The worker (:mod:`.worker`) reports each through its ``on_event`` callback; the app
(:meth:`.server.ViewerApp.on_event`) and each tab (:meth:`.tab.Tab.on_event`) dispatch on the type.

The page's drawing hangs on one of them, :class:`Changed`: the worker bumps a counter whenever what
a page shows may have changed (a step recorded, the timeline or branch moved, a run ended, an
engine replaced, a command or a step begun or ended) and sends it; the app keeps the latest and its
redraw thread draws each tab once for it (:meth:`.server.ViewerApp._redraw_loop`), so a burst of
changes is one redraw with the latest. Every other event is a notice about one thing that happened;
a :class:`Changed` always follows it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Changed:
    """What the page shows may have changed; ``version`` counts these (each tab redraws once per version)."""

    version: int


@dataclass(frozen=True)
class Busy:
    """A step, a re-run or a Reset started (``worker.activity`` holds what it is while it runs)."""

    what: str
    auto: bool = False


@dataclass(frozen=True)
class Idle:
    """Nothing is running; ``auto``: an auto-run goes on with its next step."""

    auto: bool = False


@dataclass(frozen=True)
class EngineReplaced:
    """A new engine (start, Reset, a reopened session)."""

    engine: Any


@dataclass(frozen=True)
class Notice:
    """Something for a notification; ``origin``: the tab whose command it answers (its mistake, shown to
    it alone), None for news of the run (every tab)."""

    title: str
    body: str
    error: bool = False
    origin: Any = None


@dataclass(frozen=True)
class Succeeded:
    """``command`` (a :class:`.commands.Command`, e.g. a Step of an auto-run) went through: an earlier error is
    over; ``origin``: the tab that posted it, or None."""

    command: Any
    origin: Any = None


@dataclass(frozen=True)
class WaitingForPerson:
    """The next step waits for a person's answer (``kind``: its kind, e.g. "propose")."""

    kind: str


@dataclass(frozen=True)
class Exported:
    """A file was written in the session folder; ``content`` goes to the tab of viser client ``client_id`` as a
    download; ``note`` says what was written (the Export tab shows it)."""

    client_id: Any
    filename: str
    content: bytes
    note: str


@dataclass(frozen=True)
class Renamed:
    """Scene object ``old`` is called ``new`` now (every tab re-labels it)."""

    old: str
    new: str


@dataclass(frozen=True)
class RerunCompared:
    """Step ``old`` was asked again as ``new`` (every tab's Prompts tab compares them)."""

    old: Any
    new: Any


Event = (
    Changed | Busy | Idle | EngineReplaced | Notice | Succeeded | WaitingForPerson | Exported | Renamed | RerunCompared
)
"""Any event the worker reports."""
