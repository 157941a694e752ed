"""The engine thread: the only thread that changes the :class:`vlmpose_core.engine.engine.Engine`
(the page's threads only read it, through the engine's locked accessors).

UI callbacks call :meth:`EngineWorker.post` with a typed command (:mod:`.commands`; a queue put, never
blocking); the worker runs commands and steps one at a time and reports what happened through
``on_event(event)``, one of the frozen dataclasses of :mod:`.events`:

- :class:`.events.Changed` ``(version)`` what a page shows may have changed: a step was recorded, the timeline,
  a branch or the engine changed, a command or a step began or ended; :attr:`version` counts them. Every
  other event is followed by one.
- :class:`.events.Busy` a step, a re-run or a Reset started (:attr:`activity` says what, with which model, since
  when; while its answer streams in, ``activity["partial"]`` is the latest ``CallProgress`` and
  ``on_partial(progress)`` is called with each, on the model call's thread; the listener throttles what it draws)
- :class:`.events.Idle` nothing is running
- :class:`.events.EngineReplaced` a new engine (start, Reset, reopened session)
- :class:`.events.Notice` something for a notification (``origin``: the asking tab when its command failed: a
  mistake in what that tab asked for, not a problem of the run)
- :class:`.events.Succeeded` a command from the page, or a step, went through (an earlier error is over)
- :class:`.events.WaitingForPerson`, and what a command returns (:meth:`.commands.Command.run`).

An exception raised by ``on_event`` is printed to stderr and never stops the worker.

The loop runs through the engine's own policy: Step and an auto-run (Run) iterate ``Engine.stream``
(which ends at the end of the run, a step waiting for a person, a failed or an abandoned step);
the worker only ends it early, before the next step, when Pause or Stop was pressed or another command
is queued (an auto-run then goes on once that command is done). Stop abandons a model call in flight
at once (``Engine.request_stop``, thread-safe): the step is not recorded and the branch stops before
it; Step or Run resumes it. Pause lets the step in flight finish.

The next step is prepared (its views rendered) only when nothing else is queued and the page has
drawn what happened (:meth:`EngineWorker.prepare_next`, called by the viewer's redraw): a redraw
never waits behind a render, and a Step pressed later finds its views ready. :meth:`wait_idle_pass`
waits for such an idle pass.

What the worker is doing is readable at any time for the status line: :attr:`activity` (a step,
a re-run or a Reset in flight), :attr:`auto` (an auto-run goes on), :attr:`paused` (a Pause ended
the auto-run), :attr:`stopping` (Stop pressed while a step runs).
"""

from __future__ import annotations

import queue
import threading
import time
import traceback
from typing import Any, Callable

from vlmpose_core.errors import VlmposeError
from vlmpose_core.engine.steps import StepAbandoned

from .commands import Command, LoopControl, Pause, Reset, Run, Step, Stop
from .events import Busy, Changed, EngineReplaced, Event, Idle, Notice, Succeeded, WaitingForPerson

EventSink = Callable[[Event], None]
_QUIT = object()


class EngineWorker:
    """One background thread that owns the engine; commands are handled in order."""

    def __init__(
        self, make_engine: Callable[[], Any], on_event: EventSink, on_partial: Callable[[Any], None] | None = None
    ) -> None:
        self._make_engine = make_engine
        self._on_event = on_event
        self._on_partial = on_partial
        self._queue: queue.Queue[tuple[Any, Any]] = queue.Queue()  # (command, origin)
        self._auto = False
        self._quit = threading.Event()
        self._stop_pending = threading.Event()  # Stop pressed while no model call was in flight yet
        self.engine: Any = None
        self.activity: dict[str, Any] | None = None  # what runs now, None when idle
        self.paused = False  # Pause ended an auto-run (until the next Step, Run or Reset)
        self._stopping = threading.Event()  # Stop pressed while something runs
        self._prepare = threading.Event()  # set: prepare (render) the next step once nothing else is to do
        self._passes = threading.Condition()
        self._idle_passes = 0  # idle passes done so far (each: nothing queued, the page had drawn, next step prepared)
        self._version = 0
        self._thread = threading.Thread(target=self._main, name="vlmpose-engine", daemon=True)

    @property
    def busy(self) -> bool:
        return self.activity is not None

    @property
    def auto(self) -> bool:
        """An auto-run (Run) goes on after the step in flight."""
        return self._auto

    @property
    def stopping(self) -> bool:
        """Stop was pressed and the step in flight has not ended yet."""
        return self._stopping.is_set() and self.activity is not None

    @property
    def version(self) -> int:
        """How many :class:`.events.Changed` the worker has sent (the latest one's ``version``)."""
        return self._version

    @property
    def queued(self) -> int:
        """Commands posted and not yet taken up."""
        return self._queue.qsize()

    def start(self) -> None:
        self._thread.start()

    def post(self, command: Command, /, origin: Any = None) -> None:
        """Queue a command (``origin``: the tab that posted it, told when it fails or goes through).

        Pause and Stop act at once: an auto-run ends after the step in flight; Stop abandons its model call."""
        if not isinstance(command, Command):
            raise TypeError(f"post a command of vlmpose_viewer.commands, not {command!r}")
        if isinstance(command, Pause) and (self._auto or (self.activity or {}).get("auto")):
            self.paused = True
        if isinstance(command, (Step, Run, Reset)):
            self.paused = False
        if isinstance(command, (Pause, Stop)):  # Pause: after the step in flight, even during auto-run
            self._auto = False
        if isinstance(command, Stop):
            if self.activity is not None:
                self._stopping.set()
            if self.engine is not None and self.engine.request_stop():  # the engine's reason: stopped by the user
                return  # the step in flight is abandoned now; the stream it runs in ends, and says so
            self._stop_pending.set()  # e.g. the next step's views are still rendering: its model call must not start
        self._queue.put((command, origin))

    def prepare_next(self) -> None:
        """Prepare (render) the next step when the worker has nothing else to do, so a Step does not wait for
        its views; called once the page shows the latest step (a redraw never waits for a render)."""
        self._prepare.set()

    def wait_idle_pass(self, timeout: float = 30.0) -> bool:
        """Ask for an idle pass (:meth:`prepare_next`) and block until the worker has been through one; False
        when none came within ``timeout`` s (something kept it busy)."""
        with self._passes:
            seen = self._idle_passes
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.prepare_next()  # asked again: an event sent meanwhile drops the request until the page drew it
            with self._passes:
                if self._passes.wait_for(lambda: self._idle_passes > seen, 0.1):
                    return True
        return False

    def close(self, timeout: float = 5.0) -> None:
        self._quit.set()
        if self.engine is not None:
            self.engine.request_stop("the viewer was closed")  # do not wait for a model call in flight
        self._queue.put((_QUIT, None))
        self._thread.join(timeout)

    def wait_idle(self, timeout: float = 30.0) -> bool:
        """Block until the queue is drained and no step runs (for tests and scripts)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self._queue.unfinished_tasks == 0 and not self.busy and not self._auto:
                return True
            time.sleep(0.02)
        return False

    # ---- the thread ------------------------------------------------------------------
    def _emit(self, event: Event) -> None:
        """Report an event; a bug in the listener is printed and the worker carries on."""
        self._prepare.clear()  # the page has something new to draw first (prepare_next says when it has)
        try:
            self._on_event(event)
        except Exception:  # noqa: BLE001 - the engine thread serves every tab: it must survive
            traceback.print_exc()

    def _changed(self) -> None:
        """What a page shows may have changed: the next version."""
        self._version += 1
        self._emit(Changed(self._version))

    def _busy(self, what: str, *, model: str | None = None, auto: bool = False, **more: Any) -> None:
        self.activity = {"what": what, "model": model, "started": time.time(), "auto": auto, **more}
        self._emit(Busy(what, auto))
        self._changed()

    def _idle(self) -> None:
        self._end_activity()
        self._emit(Idle(self._auto))
        self._changed()

    def _main(self) -> None:
        self._start_engine()
        while not self._quit.is_set():
            try:
                command, origin = self._queue.get(timeout=0.05 if not self._auto else 0.0)
            except queue.Empty:
                if self._auto:
                    self._auto_run()
                elif self._prepare.is_set():
                    self._prepare.clear()
                    self._idle_pass()
                continue
            if command is _QUIT:
                self._queue.task_done()
                return
            try:
                self._handle(command, origin)
            except StepAbandoned as exc:  # a re-run stopped while its model call was in flight
                self._abandoned(command.words, str(exc))
            except VlmposeError as exc:
                self._auto = False
                self._emit(Notice(f"{_title(command)} failed", str(exc), error=True, origin=origin))
            except Exception as exc:  # noqa: BLE001 - never kill the worker
                self._auto = False
                traceback.print_exc()
                self._emit(
                    Notice(f"{_title(command)} failed (internal error)", _one_line(exc), error=True, origin=origin)
                )
            finally:
                self._queue.task_done()
                self._idle()

    def _start_engine(self) -> None:
        try:
            self.engine = self._watched(self._make_engine())
            self._emit(EngineReplaced(self.engine))
        except VlmposeError as exc:
            self._emit(Notice("Could not start the loop", str(exc), error=True))
        except Exception as exc:  # noqa: BLE001 - shown to the person, the server keeps running
            traceback.print_exc()
            self._emit(Notice("Could not start the loop", _one_line(exc), error=True))
        self._idle()

    def _handle(self, command: Command, origin: Any) -> None:
        match command:
            case Reset(factory=factory):
                self._auto = False
                self._busy("reset", reset=True)
                self.engine = self._watched((factory or self._make_engine)())
                self._emit(EngineReplaced(self.engine))
            case Pause():
                self._auto = False
            case Step():
                self._drive(auto=False)
            case Run():
                self._require_engine()
                self._auto = True
            case Stop():
                self._stop_pending.clear()  # this Stop is taken up now, whether or not there is a loop to stop
                self._stop(self._require_engine())
            case LoopControl():
                raise VlmposeError(f"the worker does not know the loop control '{command.label}'")
            case Command():
                self._run_command(command, origin)

    def _run_command(self, command: Command, origin: Any) -> None:
        """A command of the page, on the engine; its notices, then that it went through."""
        engine = self._require_engine()
        if command.busy:  # a model call (re-run): the status shows it, Stop can abandon it
            self._busy(command.busy)
        for event in command.run(engine) or ():
            self._emit(event)
        self._emit(Succeeded(command, origin))

    def _stop(self, engine: Any) -> None:
        self._auto = False
        if engine.pending() is None:
            self._emit(Notice("Nothing to stop", "the run has already ended"))
            return
        engine.stop()
        self._finished(engine)

    def _auto_run(self) -> None:
        try:
            self._drive(auto=True)
        except VlmposeError as exc:
            self._auto = False
            self._emit(Notice("Run stopped", str(exc), error=True))
        except Exception as exc:  # noqa: BLE001 - never kill the worker
            self._auto = False
            traceback.print_exc()
            self._emit(Notice("Run stopped (internal error)", _one_line(exc), error=True))
        finally:
            self._idle()

    def _idle_pass(self) -> None:
        """Nothing queued and the page drew the latest: prepare the next step (the engine keeps it for the step)."""
        engine = self.engine
        if engine is not None and not self._stop_pending.is_set():
            try:
                engine.pending()
            except VlmposeError:
                pass  # the step meets it again and says so
            except Exception:  # noqa: BLE001 - never kill the worker
                traceback.print_exc()
        with self._passes:
            self._idle_passes += 1
            self._passes.notify_all()

    def _watched(self, engine: Any) -> Any:
        """``engine``, its streamed partial answers reported to this worker (:meth:`_partial`)."""
        try:
            engine.on_progress = self._partial
        except AttributeError:  # an engine-like object without the hook: no partial answers
            pass
        return engine

    def _partial(self, progress: Any) -> None:
        """A streamed partial answer of the call in flight (on the model call's thread)."""
        activity = self.activity
        if activity is None:
            return
        activity["partial"] = progress
        if self._on_partial is not None:
            try:
                self._on_partial(progress)
            except Exception:  # noqa: BLE001 - a drawing bug must not end the model call
                traceback.print_exc()

    def _end_activity(self) -> None:
        self.activity = None
        self._stopping.clear()

    def _abandoned(self, what: str, reason: str) -> None:
        self._auto = False
        self._emit(
            Notice(
                "Stopped",
                f"the {what} step was abandoned while its model call was in flight ({reason}); "
                "a late answer is dropped. Press Step or Run to run it again.",
            )
        )
        self._finished(self.engine)

    def _finished(self, engine: Any) -> None:
        """The run ended (or stopped): result.json says how."""
        self._auto = False
        engine.write_result()
        self._changed()

    def _require_engine(self) -> Any:
        if self.engine is None:
            raise VlmposeError("the loop is not running: fix the problem above, then press Reset")
        return self.engine

    # ---- the loop, through the engine's policy -------------------------------------------
    def _goes_on(self, auto: bool) -> bool:
        """The worker lets the next step start: no Stop came while it was prepared, and for an auto-run no
        Pause came and no command waits (it runs first; the auto-run goes on after it)."""
        if self._stop_pending.is_set():
            return False
        return not auto or (self._auto and self._queue.empty())

    def _drive(self, *, auto: bool) -> None:
        """Step once (``auto`` False) or run on (an auto-run) through ``Engine.stream``, reporting each step."""
        engine = self._require_engine()
        note = engine.continue_run()  # after an error: retry on a new branch; after a stop: resume
        if note is not None:
            self._emit(Notice("Continuing", note))
            self._changed()
        if engine.pending() is None:  # Step (or Run) after the run ended by itself: say so, do nothing else
            self._emit(
                Notice(
                    "The run has ended",
                    f"it ended {engine.status}; select an earlier step and press "
                    "Redo from this step to continue from there (a new branch)",
                )
            )
            self._finished(engine)
            return
        started: list[str] = []  # the step let start and not recorded yet

        def should_continue(pending: Any) -> bool:
            if not self._goes_on(auto):
                return False
            what = pending.kind.replace("_", " ")
            started.append(what)
            self._busy(what, model=pending.model, auto=auto, pending=pending)
            return True

        try:
            for record in engine.stream(should_continue):
                self._recorded(record, started.pop())
                if not auto or not self._goes_on(auto):
                    break  # the next step is not prepared now: the page draws this one first; its version
                    # comes with Idle, right after (one redraw, with Step enabled again, instead of two)
                self._changed()
        except VlmposeError as exc:  # the step could not run (its agent cannot be made ...)
            if not started:
                raise
            self._auto = False
            self._emit(
                Notice(
                    f"The {started.pop()} step failed",
                    f"{exc} — check the model settings, then press Step to retry.",
                    error=True,
                )
            )
            return
        finally:
            self.activity = None
        if started:  # let start, never recorded: Stop abandoned its model call (the stream ends there)
            self._abandoned(started.pop(), engine.error or "stopped")  # the stop's reason, as recorded
            return
        if engine.next_step() is None:  # read without preparing the next step: the page redraws first
            self._finished(engine)
        elif engine.waiting_for_person:
            self._auto = False
            self._emit(WaitingForPerson(engine.next_step()[0]))

    def _recorded(self, record: Any, what: str) -> None:
        """A step the stream recorded: that it went through, or why it failed (the caller says the new version)."""
        self.activity = None
        if record.error:
            self._auto = False
            self._emit(Notice(f"The {what} step failed", f"{record.error} — {_advice(record.error)}", error=True))
        else:
            self._emit(Succeeded(Step()))


def _title(command: Command) -> str:
    return command.words.capitalize()


def _advice(error: str) -> str:
    """What the person can do about a failed step, by its cause."""
    if "cannot interpret the instruction" in error or "the instruction moves" in error:
        return "change the instruction in Run setup, then press Reset."
    return "change the model (Model tab) or the prompt, then press Step to retry it on a new branch."


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"
