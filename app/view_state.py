"""What every tab shows the same, read once per redraw: :class:`AppView`.

The redraw thread takes one :class:`AppView` (:meth:`.server.ViewerApp.view_state`) and draws each
stale tab from it (:meth:`.tab.Tab.refresh`), so the worker's state, the step waiting for a person
and how the run ended are read once per redraw, not once per tab and property. It also holds the
text derived from them: the status line, the session folder and the "Model:" line.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

from . import live_call
from .state import markdown_safe, people_text

SPINNER = "◐◓◑◒"
MARKS = {"ready": "●", "paused": "❚❚", "stopped": "■", "error": "✖"}
"""The status line's marks: characters the fonts of a plain Linux desktop (DejaVu) have, so none is drawn as
an empty box (⏸, U+23F8, is in no font there)."""


@dataclass(frozen=True)
class AppView:
    """The app's state at one moment (:meth:`of`).

    version : the app's version drawn from it (the worker's latest ``Changed``)
    busy : what the worker runs (its ``activity``: ``what``, ``model``, ``started``, ``auto``), or None
    auto, paused, stopping : an auto-run goes on; a Pause ended one; Stop was pressed while a step runs
    waiting : the pending step when it waits for a person's answer (and nothing runs), else None
    done : how the run ended (``status``, ``iterations``, ``error``), None while it goes on; not read while the worker
      runs something (None then), so a redraw during a step never waits on the engine's lock for it
    """

    version: int
    engine: Any
    busy: dict[str, Any] | None
    auto: bool
    paused: bool
    stopping: bool
    waiting: Any
    done: dict[str, Any] | None
    last_error: str | None
    read_only: str | None
    engines: int
    opening: bool
    reset_note: str | None
    model: str
    model_note: str
    agent_options: dict
    session_dir: Path
    export_note: str

    @classmethod
    def of(cls, app: Any) -> "AppView":
        """Read ``app`` (a :class:`.server.ViewerApp`, under its lock) once."""
        worker, engine = app.worker, app.engine
        busy = worker.activity
        waiting = done = None
        if busy is None:  # while a step runs, the status line says so: neither is shown
            if engine is not None and engine.waiting_for_person:
                waiting = engine.pending()
            done = run_ended(engine)
        return cls(
            version=app.version,
            engine=engine,
            busy=busy,
            auto=bool(worker.auto),
            paused=bool(worker.paused),
            stopping=bool(worker.stopping),
            waiting=waiting,
            done=done,
            last_error=app.last_error,
            read_only=app.read_only,
            engines=app.engines,
            opening=bool(app.reopen),
            reset_note=app.reset_note,
            model=app.model,
            model_note=app.model_note,
            agent_options=dict(app.agent_options),
            session_dir=app.session_dir,
            export_note=app.export_note,
        )

    @property
    def idle(self) -> bool:
        return self.busy is None

    @cached_property
    def steps_in_chain(self) -> int:
        return len(self.engine.chain()) if self.engine is not None else 0

    @cached_property
    def models_markdown(self) -> str:
        """The Model tab's table of the models in use ('' before an engine exists)."""
        from .model_view import models_markdown

        return models_markdown(self.engine, self.agent_options) if self.engine is not None else ""

    def session_markdown(self) -> str:
        note = (
            "\n\n_Reset started this new folder; the previous run stays in its own folder._" if self.engines > 1 else ""
        )
        return f"**Session folder** (saved as it goes):\n\n`{self.session_dir}`{note}"

    def model_header(self) -> str:
        """The "Model:" line under the status, from the engine's models in use now."""
        if self.engine is None:
            return self.model_note
        names = sorted({spec["model"] for spec in self.engine.models.values()})
        if names == [self.model] and f"**{self.model}**" in (self.model_note or ""):
            return self.model_note  # the start-up note (it says why this model) is still true
        if len(names) == 1:
            return f"Model: **{names[0]}** (change it in the Model tab)"
        return "Models: " + ", ".join(f"**{n}**" for n in names) + " (per role; see the Model tab)"

    def status_text(self, frame: int = 0) -> str:
        """The one status line: the engine's state and what the worker does now, and why nothing happens."""
        busy, engine = self.busy, self.engine
        if self.read_only is not None and engine is not None:
            text = f"**Read-only** — {self.steps_in_chain} step(s) shown; {markdown_safe(self.read_only)}"
        elif busy is not None and busy.get("reset"):
            text = f"{SPINNER[frame % len(SPINNER)]} **Resetting**: starting a new run in a new session folder…"
        elif busy is not None:
            elapsed = time.time() - busy["started"]
            model = f" with `{busy['model']}`" if busy.get("model") else ""
            so_far = live_call.status_markdown(busy.get("partial"))  # a streaming answer's first words
            running = f"**Running {busy['what']}**{model} — {elapsed:.0f} s{so_far}"
            if self.stopping:
                text = f"{MARKS['stopped']} **Stopping**: abandoning the {busy['what']} call ({running})"
            elif busy.get("auto") and not self.auto:
                text = (
                    f"{MARKS['paused']} **Pausing**: the run pauses when this {busy['what']} step finishes (a "
                    f"large model may take a minute); press **Stop** to abandon the call now\n\n"
                    f"{SPINNER[frame % 4]} {running}"
                )
            elif busy.get("auto"):
                text = f"{SPINNER[frame % 4]} {running} (auto-run: Pause waits for this step; Stop abandons it)"
            else:
                text = f"{SPINNER[frame % 4]} {running} (Stop abandons it)"
        elif (waiting := self.waiting) is not None:
            text = f"**Waiting for you**: answer the {waiting.kind.replace('_', ' ')} step in the Override tab"
        elif (done := self.done) is not None:
            st = done.get("status")
            if st == "stopped":
                text = (
                    f"{MARKS['stopped']} **Stopped** after {done.get('iterations', 0)} action(s) — press Step or "
                    "Run to continue it"
                )
            elif st == "error":
                text = (
                    f"{MARKS['error']} **Error**: the run is at a failed step after {done.get('iterations', 0)} "
                    "action(s) — press Step to run it again on a new branch (change the model or prompt first)"
                )
            else:
                text = f"{MARKS['stopped']} **Finished: {st}** after {done.get('iterations', 0)} action(s)"
                if done.get("error") and not self.last_error:
                    text += f" — {markdown_safe(people_text(done['error']))}"  # else the Error line says it
                text += " (Step does nothing now; Redo from an earlier step continues on a new branch)"
        elif engine is None and self.engines == 0 and not self.last_error:
            text = "**Starting…** (opening the session)" if self.opening else "**Starting…**"
        elif engine is None:
            text = "**Not running** — see the error below"
        elif self.last_error:
            text = (
                f"{MARKS['error']} **Error** — {self.steps_in_chain} step(s); fix what the error says, then press "
                "Step or Reset"
            )
        elif self.paused:
            text = (
                f"{MARKS['paused']} **Paused** — {self.steps_in_chain} step(s); press Run to go on or Step for one step"
            )
        else:
            text = f"{MARKS['ready']} **Ready** — {self.steps_in_chain} step(s); press Step or Run"
        if busy is None and self.last_error:
            text += f"\n\n**Error: {markdown_safe(self.last_error)}**"
        if engine is not None:
            head = f" at step #{engine.head}" if engine.head is not None else ""
            text += f"\n\nInstruction: *{engine.instruction}* · the run continues branch **{engine.branch}**{head}"
        if self.reset_note:
            text += f"\n\n{self.reset_note}"
        return text


def run_ended(engine: Any) -> dict[str, Any] | None:
    """How the run ended (result.json's ``status``, ``iterations`` and ``error``), else None while it goes on.
    Read from the engine's state, not from ``Engine.result()``, which judges the geometry of the whole chain
    as well (about 1 s at 300 steps, on every redraw of a finished run)."""
    if engine is None or engine.next_step() is not None:
        return None
    status = engine.status
    return {
        "status": status,
        "iterations": engine.iterations,
        "error": engine.error if status in ("error", "stopped") else None,
    }
