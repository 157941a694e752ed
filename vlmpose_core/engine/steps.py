"""Step types of the engine (:mod:`vlmpose_core.engine.engine`): the pending step and the in-flight model call
that a stop request may abandon (the record of a finished step is :class:`vlmpose_core.engine.records.StepRecord`).
"""

from __future__ import annotations

import dataclasses
import functools
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

from vlmpose_core.engine.agent import AgentRequest, Attempt, CallCancelled
from vlmpose_core.engine.answers import AnswerLimits, AnyAnswer, from_wire
from vlmpose_core.errors import VlmposeError

from vlmpose_core.engine.vocab import Role, StepKind

STOPPED_BY_USER = "stopped by the user"
"""Why a branch ended or a step was abandoned when the person (or a caller) stopped it without a reason."""


class StepAbandoned(VlmposeError):
    """The step was stopped while its model call was in flight; nothing was recorded as a step.

    The branch is stopped just before the abandoned step (``Engine.resume`` runs it again); the
    session keeps an ``"abandoned"`` event with the step's inputs and how long it had run.
    """


@dataclass
class PendingStep:
    """The next step, with its inputs prepared but not yet run.

    index : the index the record will get. kind, iteration, branch, role as in StepRecord.
    model : name of the agent that would answer (None for apply).
    request : the filled request (prompt, numbered images, memory); None for apply.
    cameras : the cameras of ``request.images`` (render.Camera objects).
    labels : selection labels for select_target.
    waits_for_person : True when the role's agent is ``human``: :meth:`Engine.step` needs ``answer=``.
    action : for apply, the proposer's (typed) answer that will be applied.
    pose_before : (4, 4) current target pose (None before selection).
    templates : templates edited for this step only (see :attr:`StepRecord.templates`).
    prompt_texts : template name -> the text of each template the request was filled from
        (:attr:`prompt_versions` names their versions).
    render_seconds : how long preparing it took (rendering its views, filling its prompt).
    """

    index: int
    kind: StepKind
    iteration: int
    branch: int
    role: Role | None
    model: str | None
    request: AgentRequest | None
    cameras: tuple[Any, ...] = ()
    labels: Mapping[int, str] = field(default_factory=dict)
    waits_for_person: bool = False
    action: AnyAnswer | None = None
    pose_before: np.ndarray | None = None
    templates: Mapping[str, str] = field(default_factory=dict)
    prompt_texts: Mapping[str, str] = field(default_factory=dict)
    render_seconds: float = 0.0

    @property
    def prompt_versions(self) -> dict[str, str]:
        """Template name -> :func:`~vlmpose_core.engine.prompts.template_version` of its text."""
        from vlmpose_core.engine.prompts import template_version

        return {name: template_version(text) for name, text in self.prompt_texts.items()}

    @property
    def images(self) -> list[np.ndarray]:
        """(H, W, 3) uint8 images the model will see, 1-based image n = images[n-1]."""
        return [] if self.request is None else [im.pixels for im in self.request.images]

    @property
    def prompt(self) -> str:
        """System and user text as one string, for display."""
        if self.request is None:
            return ""
        return (self.request.system + "\n\n" + self.request.user).strip()

    @property
    def answer_kind(self) -> str | None:
        """``answers.ANSWER_TYPES`` key the answer must match (None for apply)."""
        return None if self.request is None else self.request.kind


class InFlight:
    """One step being run: the model call runs on its own thread so a stop request can abandon it.

    :meth:`call` returns the call's value (or raises its exception), or raises
    :class:`StepAbandoned` as soon as :meth:`abandon` is called from any thread; a late answer
    is then dropped.
    """

    POLL_SECONDS = 0.05

    def __init__(self) -> None:
        self.started = time.time()
        self._abandon = threading.Event()
        self.reason = STOPPED_BY_USER
        self._enders: list[Callable[[], None]] = []

    @property
    def abandoned(self) -> bool:
        return self._abandon.is_set()

    def abandon(self, reason: str) -> None:
        self.reason = reason
        self._abandon.set()
        for end in list(self._enders):
            _quietly(end)

    def on_abandon(self, end: Callable[[], None]) -> None:
        """Call ``end`` (it ends the model call in flight) when the step is abandoned, now if it already is."""
        self._enders.append(end)
        if self.abandoned:
            _quietly(end)

    def call(self, fn: Callable[[], Any]) -> Any:
        if self.abandoned:
            raise StepAbandoned(self.reason)
        box: dict[str, Any] = {}
        done = threading.Event()

        def run() -> None:
            try:
                box["value"] = fn()
            except BaseException as exc:  # noqa: BLE001 - re-raised on the engine's thread
                box["error"] = exc
            finally:
                done.set()

        threading.Thread(target=run, name="vlmpose-model-call", daemon=True).start()
        while not done.wait(self.POLL_SECONDS):
            if self.abandoned:
                raise StepAbandoned(self.reason)
        if "error" in box:
            if isinstance(box["error"], CallCancelled):  # the abandon ended the call before this loop saw it
                raise StepAbandoned(self.reason)
            raise box["error"]
        return box["value"]


class Flights:
    """The step in flight of one engine (at most one): what a stop request from any thread abandons."""

    def __init__(self) -> None:
        self.current: InFlight | None = None
        self._lock = threading.Lock()

    def start(self) -> InFlight:
        """A new step in flight; VlmposeError while another one runs."""
        flight = InFlight()
        with self._lock:
            if self.current is not None:
                raise VlmposeError("a step is already running; wait for it or stop it")
            self.current = flight
        return flight

    def end(self, flight: InFlight) -> bool:
        """``flight`` is no longer in flight (a stop request then finds none); whether it was abandoned."""
        with self._lock:
            if self.current is flight:
                self.current = None
            return flight.abandoned

    def request_stop(self, reason: str) -> bool:
        """Abandon the step in flight now (any thread); False if none runs."""
        with self._lock:
            if self.current is None:
                return False
            self.current.abandon(reason)
            return True

    @property
    def running(self) -> bool:
        return self.current is not None

    def refuse_while_running(self) -> None:
        if self.current is not None:
            raise VlmposeError("a step is running; wait for it to finish or stop it first")


def _quietly(end: Callable[[], None]) -> None:
    try:
        end()
    except Exception:  # noqa: BLE001 - ending a call that already ended
        pass


def mat(m: np.ndarray | None) -> list[list[float]] | None:
    return None if m is None else np.asarray(m, dtype=float).tolist()


def attempt_json(a: Attempt) -> dict[str, Any]:
    return dataclasses.asdict(a) if dataclasses.is_dataclass(a) else dict(a)


def to_answer(kind: str, answer: Any, limits: AnswerLimits) -> AnyAnswer:
    """Validate an answer (an answers.* model, a wire dict or raw text) for ``kind`` -> typed answer."""
    return from_wire(kind, answer, limits)


def locked(fn):
    """Run an Engine method under the engine's lock (reads from other threads see whole changes)."""

    @functools.wraps(fn)
    def wrapper(self, *args, **kwargs):
        with self._lock:
            return fn(self, *args, **kwargs)

    return wrapper
