"""The engine thread: the only thread that changes the :class:`vlmpose_core.engine.engine.Engine`
(the page's threads only read it, through the engine's locked accessors).

UI callbacks call :meth:`EngineWorker.post` (a queue put, never blocking); the worker runs
commands and steps one at a time and reports what happened through ``on_event(kind, data)``.
Stop is the exception: it abandons a model call in flight at once (``Engine.request_stop``,
thread-safe), the step is not recorded and the branch stops before it; Step or Run resumes it.
Pause still lets the step in flight finish. Events:

- ``("busy", {"what": str, "model": str|None, "started": float, "auto": bool})`` a step started; while its
  answer streams in, ``activity["partial"]`` is the latest ``CallProgress`` and ``on_partial(progress)``
  is called with each (on the model call's thread; the listener throttles what it draws)
- ``("idle", {"auto": bool})`` nothing is running
- ``("record", StepRecord)`` a step finished (or a rewind/override changed the timeline)
- ``("timeline", None)`` the set of records or the branch head changed
- ``("done", dict)`` the run ended (the result.json dict)
- ``("notice", {"title", "body", "error": bool})`` something for a notification
- ``("engine", Engine)`` a new engine (start, Reset, reopened session)
- ``("succeeded", {"label": str, "origin": Any})`` a command from the page went through (an earlier
  error is over); ``origin`` is what the command was posted with (the asking tab), or None

A command posted with ``origin=...`` that fails reports ``("notice", {..., "origin": origin})``: a
mistake in what that tab asked for, not a problem of the run. An exception raised by ``on_event``
is printed to stderr and never stops the worker.

The next step is prepared (its views rendered) only when nothing else is queued and the page has
drawn what happened (:meth:`EngineWorker.prepare_next`, called by the viewer's redraw): a redraw
never waits behind a render, and a Step pressed later finds its views ready.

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

EventSink = Callable[[str, Any], None]


class EngineWorker:
    """One background thread that owns the engine; commands are handled in order."""

    def __init__(self, make_engine: Callable[[], Any], on_event: EventSink,
                 on_partial: Callable[[Any], None] | None = None) -> None:
        self._make_engine = make_engine
        self._on_event = on_event
        self._on_partial = on_partial
        self._queue: queue.Queue[tuple[str, dict[str, Any]]] = queue.Queue()
        self._auto = False
        self._quit = threading.Event()
        self._stop_pending = threading.Event()  # Stop pressed while no model call was in flight yet
        self.engine: Any = None
        self.activity: dict[str, Any] | None = None  # what runs now (the "busy" event's data), None when idle
        self.paused = False  # Pause ended an auto-run (until the next Step, Run or Reset)
        self._stopping = threading.Event()  # Stop pressed while something runs
        self._prepare = threading.Event()  # set: prepare (render) the next step once nothing else is to do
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

    def start(self) -> None:
        self._thread.start()

    def post(self, name: str, /, **kwargs: Any) -> None:
        """Queue a command (``step``, ``run``, ``pause``, ``stop``, ``reset``, ``override_action`` ...)."""
        if name == "pause" and (self._auto or (self.activity or {}).get("auto")):
            self.paused = True
        if name in ("step", "run", "reset"):
            self.paused = False
        if name in ("pause", "stop"):  # Pause: after the step in flight, even during auto-run
            self._auto = False
        if name == "stop" and self.activity is not None:
            self._stopping.set()
        if name == "stop" and self.engine is not None and self.engine.request_stop():
            return  # the step in flight is abandoned now; _step reports it
        if name == "stop":  # e.g. the next step's views are still rendering: its model call must not start
            self._stop_pending.set()
        self._queue.put((name, kwargs))

    def prepare_next(self) -> None:
        """Prepare (render) the next step when the worker has nothing else to do, so a Step does not wait for
        its views; called once the page shows the latest step (a redraw never waits for a render)."""
        self._prepare.set()

    def close(self, timeout: float = 5.0) -> None:
        self._quit.set()
        if self.engine is not None:
            self.engine.request_stop("the viewer was closed")  # do not wait for a model call in flight
        self._queue.put(("quit", {}))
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
    def _emit(self, kind: str, data: Any) -> None:
        """Report an event; a bug in the listener is printed and the worker carries on."""
        self._prepare.clear()  # the page has something new to draw first (prepare_next says when it has)
        try:
            self._on_event(kind, data)
        except Exception:  # noqa: BLE001 - the engine thread serves every tab: it must survive
            traceback.print_exc()

    def _main(self) -> None:
        try:
            self.engine = self._watched(self._make_engine())
            self._emit("engine", self.engine)
        except VlmposeError as exc:
            self._emit("notice", {"title": "Could not start the loop", "body": str(exc), "error": True})
        except Exception as exc:  # noqa: BLE001 - shown to the person, the server keeps running
            traceback.print_exc()
            self._emit("notice", {"title": "Could not start the loop", "body": _one_line(exc), "error": True})
        self._emit("idle", {"auto": False})
        while not self._quit.is_set():
            try:
                name, kwargs = self._queue.get(timeout=0.05 if not self._auto else 0.0)
            except queue.Empty:
                if self._auto:
                    self._auto_step()
                elif self._prepare.is_set():
                    self._prepare.clear()
                    self._prepare_next_step()
                continue
            try:
                if name == "quit":
                    return
                self._handle(name, kwargs)
            except StepAbandoned as exc:  # a re-run stopped while its model call was in flight
                self._abandoned(str(kwargs.get("label") or name).replace("_", " "), exc)
            except VlmposeError as exc:
                self._auto = False
                label = str(kwargs.get("label") or name).replace("_", " ").capitalize()
                self._emit("notice", {"title": f"{label} failed", "body": str(exc), "error": True,
                                      "origin": kwargs.get("origin")})
            except Exception as exc:  # noqa: BLE001 - never kill the worker
                self._auto = False
                traceback.print_exc()
                label = str(kwargs.get("label") or name).replace("_", " ").capitalize()
                self._emit("notice", {"title": f"{label} failed (internal error)", "body": _one_line(exc),
                                      "error": True, "origin": kwargs.get("origin")})
            finally:
                self._queue.task_done()
                self._end_activity()
                self._emit("idle", {"auto": self._auto})

    def _handle(self, name: str, kw: dict[str, Any]) -> None:
        if name == "reset":
            self._auto = False
            self.activity = {"what": "reset", "reset": True, "model": None, "started": time.time(), "auto": False}
            self._emit("busy", self.activity)
            factory = kw.get("factory") or self._make_engine
            self.engine = self._watched(factory())
            self._emit("engine", self.engine)
            return
        if name == "pause":
            self._auto = False
            return
        engine = self._require_engine()
        if name == "step":
            self._step(auto=False)
        elif name == "run":
            self._auto = True
        elif name == "stop":
            self._auto = False
            self._stop_pending.clear()
            if engine.pending() is None:
                self._emit("notice", {"title": "Nothing to stop", "body": "the run has already ended", "error": False})
                return
            engine.stop()
            self._emit("timeline", None)
            self._finished(engine)
        elif name == "call":
            # a generic engine call from the app: fn(engine) -> event list
            if kw.get("busy"):  # a model call (re-run): the status shows it, Stop can abandon it
                self.activity = {"what": kw["busy"], "model": None, "started": time.time(), "auto": False}
                self._emit("busy", self.activity)
            for kind, data in kw["fn"](engine) or ():
                self._emit(kind, data)
            self._emit("succeeded", {"label": kw.get("label"), "origin": kw.get("origin")})
        else:
            raise VlmposeError(f"unknown command '{name}'")

    def _auto_step(self) -> None:
        try:
            self._step(auto=True)
        except VlmposeError as exc:
            self._auto = False
            self._emit("notice", {"title": "Run stopped", "body": str(exc), "error": True})
        except Exception as exc:  # noqa: BLE001 - never kill the worker
            self._auto = False
            traceback.print_exc()
            self._emit("notice", {"title": "Run stopped (internal error)", "body": _one_line(exc), "error": True})
        finally:
            self._end_activity()
            self._emit("idle", {"auto": self._auto})

    def _prepare_next_step(self) -> None:
        engine = self.engine
        if engine is None or self._stop_pending.is_set():
            return
        try:
            engine.pending()  # the engine keeps it for the step
        except VlmposeError:
            pass  # the step meets it again and says so
        except Exception:  # noqa: BLE001 - never kill the worker
            traceback.print_exc()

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

    def _abandoned(self, what: str, exc: BaseException) -> None:
        self._auto = False
        self._emit("timeline", None)
        self._emit("notice", {"title": "Stopped", "body": f"the {what} step was abandoned while its model call was "
                              f"in flight ({exc}); a late answer is dropped. Press Step or Run to run it again.",
                              "error": False})
        self._finished(self.engine)

    def _finished(self, engine: Any) -> None:
        self._auto = False
        engine.write_result()
        self._emit("done", engine.result().to_json())

    def _require_engine(self) -> Any:
        if self.engine is None:
            raise VlmposeError("the loop is not running: fix the problem above, then press Reset")
        return self.engine

    def _step(self, *, auto: bool) -> None:
        engine = self._require_engine()
        note = engine.continue_run()  # after an error: retry on a new branch; after a stop: resume
        if note is not None:
            self._emit("timeline", None)
            self._emit("notice", {"title": "Continuing", "body": note, "error": False})
        pending = engine.pending()
        if pending is None:  # Step (or Run) after the run ended by itself: say so, do nothing else
            self._emit("notice", {"title": "The run has ended",
                                  "body": f"it ended {engine.status}; select an earlier step and press "
                                          "Redo from this step to continue from there (a new branch)", "error": False})
            self._finished(engine)
            return
        if pending.waits_for_person:
            self._auto = False
            self._emit("waiting", pending)
            return
        if self._stop_pending.is_set():  # Stop came while this step was being prepared: the queued stop ends it
            return
        if auto and not self._auto:  # Pause came while this step was being prepared: no new model call
            return
        what = pending.kind.replace("_", " ")
        self.activity = {"what": what, "model": pending.model, "started": time.time(), "auto": auto,
                         "pending": pending}
        self._emit("busy", self.activity)
        try:
            record = engine.step()
        except StepAbandoned as exc:
            self.activity = None
            self._abandoned(what, exc)
            return
        except VlmposeError as exc:
            self._auto = False
            self._emit("notice", {"title": f"The {what} step failed",
                                  "body": f"{exc} — check the model settings, then press Step to retry.",
                                  "error": True})
            self._emit("timeline", None)
            return
        finally:
            self.activity = None
        self._emit("record", record)
        if record.error:
            self._auto = False
            self._emit("notice", {"title": f"The {what} step failed",
                                  "body": f"{record.error} — {_advice(record.error)}", "error": True})
        if engine.next_step() is None:  # read without preparing the next step: the page redraws first
            self._finished(engine)
        elif engine.waiting_for_person:
            self._auto = False
            self._emit("waiting", engine.pending())


def _advice(error: str) -> str:
    """What the person can do about a failed step, by its cause."""
    if "cannot interpret the instruction" in error or "the instruction moves" in error:
        return "change the instruction in Run setup, then press Reset."
    return "change the model (Model tab) or the prompt, then press Step to retry it on a new branch."


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"
