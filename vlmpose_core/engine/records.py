"""The engine's records: loop settings (:mod:`~vlmpose_core.engine.config`, re-exported), one finished step, and
how a run ended.

These are what sessions store (``session.json``'s ``config``, ``steps.jsonl``'s ``step``
events) and what ``result.json`` is written from; loading validates types, so a damaged file
is reported by field instead of failing later.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field
from typing import Any, Literal, Mapping

import numpy as np

from vlmpose_core.engine.config import LOOP_BOUNDS, RECORDED_BEFORE, LoopConfig, check_loop_bound  # noqa: F401 (re-exported)
from vlmpose_core.engine.config import validated
from vlmpose_core.engine.answers import (
    AnyAnswer,
    Evaluation,
    TargetSelection,
    from_wire,
    kind_of,
    recorded_kind,
    to_wire,
)
from vlmpose_core.errors import VlmposeError
from vlmpose_core.truth.state import SceneTruth
from vlmpose_core.engine.vocab import PRESETS, STEP_KINDS, Preset, StepKind  # noqa: F401  (re-exported)

Status = Literal["running", "waiting", "faithful", "max_iterations", "stopped", "error"]
"""``running``: a step is pending; ``waiting``: the pending step waits for a person's answer;
the other four are terminal and match ``result.json``'s ``status``."""

Failure = Literal["false_yes", "false_no", "regress", "oscillation", "iteration_limit", "error"]
"""Why a run did not end faithful and true (``result.json``'s ``failure``; docs/contracts.md)."""


def _amount(value: Any) -> bool:
    """Whether ``value`` can be summed as a token count, a cost or seconds: a finite number >= 0."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value >= 0


POSE_REACH_SCENES = 1000.0
"""A recorded pose's translation may reach this many scene sizes beyond the scene's box (far more than
any run of actions moves: each is at most ``MAX_TRANSLATION_UNITS`` axis lengths)."""


def pose_reach(scene) -> float:
    """How far from the world origin a recorded pose of ``scene`` may put an object (see :data:`POSE_REACH_SCENES`)."""
    box = np.asarray(scene.aabb(), dtype=float)
    size = float(np.ptp(box, axis=0).max()) if np.isfinite(box).all() else 1.0
    return float(np.abs(box).max() if np.isfinite(box).all() else 0.0) + POSE_REACH_SCENES * max(size, 1e-3)


def _check_image_name(name: str) -> None:
    """An image name of a step record is a plain file name (of ``images/``): no folder, no ``..``."""
    if not name or name in (".", "..") or "/" in name or "\\" in name or "\0" in name:
        raise VlmposeError(
            f"the step record names the image {name[:80]!r}, which is not a file name inside the "
            "session's images/ folder (an absolute name or a path leading out)"
        )


MAX_ATTEMPT_NUMBER = 1e15
"""Largest value a recorded call's seconds, token, byte or cost figure may hold."""


@functools.lru_cache(maxsize=1)
def _attempt_numbers() -> tuple[str, ...]:
    """The numeric fields of :class:`~vlmpose_core.engine.agent.Attempt` (seconds, tokens, cost, retries, bytes)."""
    from vlmpose_core.engine.agent import Attempt

    return tuple(f.name for f in dataclasses.fields(Attempt) if str(f.type).split(" |")[0] in ("int", "float"))


def _check_attempt_numbers(attempt: Mapping[str, Any]) -> None:
    """A recorded call's figures are None or finite numbers from 0 to :data:`MAX_ATTEMPT_NUMBER` (they are summed)."""
    for key in _attempt_numbers():
        value = attempt.get(key)
        if value is None:
            continue
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value <= MAX_ATTEMPT_NUMBER:
            raise VlmposeError(
                f"the step record's attempts hold {key} {str(value)[:40]!r}; it must be a number "
                f"from 0 to {MAX_ATTEMPT_NUMBER:g}"
            )


@dataclass(frozen=True)
class StepRecord:
    """One finished step, exactly as written to the session (``steps.jsonl``, ``event: "step"``).

    index : position in the session (0-based, over all branches).
    parent : index of the previous step on this step's chain (None for the first step).
    branch : branch id (0 = the first run; :meth:`Engine.rewind` opens new ones).
    iteration : 1-based iteration for evaluate/propose/apply (0 for selection steps).
    role, model : role played and the model name that answered (``"person"`` if a person did).
    system, user : the filled prompt texts; ``memory`` the context turns as dicts.
    image_files : PNG names inside the session's ``images/`` folder, 1-based image n = [n-1].
    cameras : camera dicts (ARCHITECTURE.md cameras.json entries) of those images.
    labels : selection labels (label number -> object name) for ``select_target``.
    raw : the model's raw text (None if a person answered).
    answer : the applied answer, a typed ``answers`` model (after any override); apply steps hold
        the action they applied. On disk it is the wire dict (docs/contracts.md).
    model_answer : what the model answered (typed), kept when overridden.
    override : None or an :class:`Override` (who answered instead, and what it replaced).
    attempts : one dict per model call (``Attempt`` fields).
    pose_before, pose_after : (4, 4) nested lists, target object->world (None before selection).
    target, related : the target and related objects after this step.
    error : one line when the step failed for good (the run then ends with status "error").
    templates : template name -> text used for this step instead of the one in use (the viewer's
        "re-run with edited template"); empty when the step used the templates in use.
    prompt_versions : template name -> version (:func:`vlmpose_core.engine.prompts.template_version`, a
        content hash) of every template the step's prompt was filled from; empty for apply steps and
        for steps recorded before versions were kept (step event schema 1).
    truth : the geometric truth (:class:`~vlmpose_core.truth.state.SceneTruth`) of the scene state the
        step saw (``pose_before``), for evaluate, propose and apply steps once a target is known; None for
        steps recorded before truth was kept.
    distance_after : propose and apply steps: the distance to the goal after the action (before it:
        ``truth.distance``); None where unknown.
    """

    index: int
    kind: StepKind
    branch: int
    parent: int | None
    iteration: int = 0
    role: str | None = None
    model: str | None = None
    system: str = ""
    user: str = ""
    memory: list[dict[str, str]] = field(default_factory=list)
    image_files: list[str] = field(default_factory=list)
    cameras: list[dict[str, Any]] = field(default_factory=list)
    labels: dict[int, str] = field(default_factory=dict)
    raw: str | None = None
    answer: AnyAnswer | None = None
    model_answer: AnyAnswer | None = None
    override: Override | None = None
    attempts: list[dict[str, Any]] = field(default_factory=list)
    pose_before: list[list[float]] | None = None
    pose_after: list[list[float]] | None = None
    target: str | None = None
    related: list[str] = field(default_factory=list)
    error: str | None = None
    started_at: float = 0.0
    seconds: float = 0.0
    templates: dict[str, str] = field(default_factory=dict)
    prompt_versions: dict[str, str] = field(default_factory=dict)
    truth: SceneTruth | None = None
    distance_after: float | None = None
    event: Literal["step"] = "step"

    @property
    def overridden(self) -> bool:
        return self.override is not None

    @property
    def faithful(self) -> bool | None:
        """For evaluate steps: the applied verdict; None for other kinds."""
        if not isinstance(self.answer, Evaluation):
            return None
        return self.answer.faithful

    @property
    def answer_kind(self) -> str | None:
        """The ``answers.ANSWER_TYPES`` key of this step's answer (None when it has none)."""
        return None if self.answer is None else kind_of(self.answer)

    def to_json(self) -> dict[str, Any]:
        """The record as JSON data, answers in wire form (what ``steps.jsonl`` holds)."""
        data = dataclasses.asdict(dataclasses.replace(self, answer=None, model_answer=None, override=None, truth=None))
        data["truth"] = None if self.truth is None else self.truth.model_dump()
        data["labels"] = {str(k): v for k, v in self.labels.items()}
        data["answer"], data["model_answer"] = to_wire(self.answer), to_wire(self.model_answer)
        data["override"] = None if self.override is None else self.override.to_json()
        return data

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> "StepRecord":
        """From a ``step`` event (unknown keys ignored; wrong types: VlmposeError naming the fields)."""
        names = {f.name for f in dataclasses.fields(cls)}
        kwargs = {k: v for k, v in data.items() if k in names}
        kwargs["labels"] = kwargs.get("labels") or {}
        kind = str(data.get("kind"))
        if kind not in STEP_KINDS:
            raise VlmposeError(
                f"the step record is malformed: kind must be one of {', '.join(STEP_KINDS)} (got {kind[:40]!r})"
            )
        try:
            for key in ("answer", "model_answer"):
                if kwargs.get(key) is not None:
                    kwargs[key] = recorded_answer(kind, kwargs[key])
            if kwargs.get("override") is not None:
                kwargs["override"] = Override.from_json(kind, kwargs["override"])
        except (VlmposeError, KeyError, TypeError, ValueError, AttributeError) as exc:
            raise VlmposeError(f"the step record's answer is malformed ({str(exc).splitlines()[0][:160]})") from None
        record = validated(cls, kwargs, "step record")
        for name in record.image_files:
            _check_image_name(name)
        for attempt in record.attempts:
            _check_attempt_numbers(attempt)
        return record

    def check_poses(self, reach: float) -> None:
        """Refuse (one line) a recorded pose that is not a rigid (4, 4) transform of finite numbers whose
        translation stays within ``reach`` (:func:`pose_reach` of the scene) of the world origin."""
        for name in ("pose_before", "pose_after"):
            value = getattr(self, name)
            if value is None:
                continue
            m = np.asarray(value, dtype=float)
            if m.shape != (4, 4) or not np.isfinite(m).all():
                raise VlmposeError(f"the step record's {name} is not a (4, 4) matrix of finite numbers")
            if np.abs(m[:3, :3]).max() > 1.0 + 1e-3 or np.abs(m[3] - (0, 0, 0, 1)).max() > 1e-6:
                raise VlmposeError(
                    f"the step record's {name} is not a rigid transform (rotation entries within ±1, last row 0 0 0 1)"
                )
            if np.abs(m[:3, 3]).max() > reach:
                raise VlmposeError(
                    f"the step record's {name} moves the object {np.abs(m[:3, 3]).max():.3g} from the "
                    f"origin, beyond the {reach:.3g} a scene of this size allows"
                )

    def usage(self) -> dict[str, Any]:
        """What the step's model calls cost, summed over its attempts (re-asks included).

        ``seconds`` is model time (None without a model call; the step's own ``seconds`` also
        covers writing its images), ``prompt_tokens``, ``completion_tokens``, ``cost_usd`` (None
        when no attempt reported them) and ``retries`` (extra attempts and provider retries). A value
        that cannot be a count or a cost (negative, not a finite number: a session from elsewhere) is
        left out of the sums, as if not reported.
        """

        def total(key: str):
            values = [v for v in (a.get(key) for a in self.attempts) if _amount(v)]
            return sum(values) if values else None

        retries = max(len(self.attempts) - 1, 0) + sum(int(a.get("retries") or 0) for a in self.attempts)
        return {
            "seconds": total("seconds") if self.attempts else None,
            "prompt_tokens": total("prompt_tokens"),
            "completion_tokens": total("completion_tokens"),
            "cost_usd": total("cost_usd"),
            "retries": retries,
        }

    def with_selection(self) -> "StepRecord":
        """This record with ``target`` / ``related`` taken from its target-selection answer and the labels
        drawn (itself for any other answer)."""
        if not isinstance(self.answer, TargetSelection):
            return self
        return dataclasses.replace(
            self,
            target=self.labels[self.answer.target_label],
            related=[self.labels[n] for n in self.answer.related_labels],
        )

    def with_override(self, answer: AnyAnswer, by: str) -> "StepRecord":
        """A copy of this record whose answer is ``answer`` (kept with what it replaced), before it takes
        effect; this record is left as it was (a reader may hold it)."""
        return dataclasses.replace(
            self,
            override=Override(by=by, answer=answer, replaced=self.answer),
            answer=answer,
            related=list(self.related),
        ).with_selection()


@dataclass(frozen=True)
class Override:
    """An answer given instead of the model's (or of the proposer's action, on an apply step).

    by : who gave it (``person`` in the viewer).  answer : the typed answer that took effect.
    replaced : the answer it replaced (None when nobody had answered yet, e.g. a person's turn).
    """

    by: str
    answer: AnyAnswer
    replaced: AnyAnswer | None = None

    def to_json(self) -> dict[str, Any]:
        return {"by": self.by, "answer": to_wire(self.answer), "replaced": to_wire(self.replaced)}

    @classmethod
    def from_json(cls, step_kind: str, data: Mapping[str, Any]) -> "Override":
        replaced = data.get("replaced")
        return cls(
            by=str(data.get("by") or "person"),
            answer=recorded_answer(step_kind, data["answer"]),
            replaced=None if replaced is None else recorded_answer(step_kind, replaced),
        )


def recorded_answer(step_kind: str, wire: Any) -> AnyAnswer:
    """The typed answer of a step of kind ``step_kind`` from its recorded wire dict."""
    return from_wire(recorded_kind(step_kind, wire), wire)


@dataclass(frozen=True)
class LoopResult:
    """How a run ended; ``to_json()`` is result.json (docs/contracts.md)."""

    status: Status
    error: str | None
    instruction: str
    model: str
    target: str | None
    related: list[str]
    iterations: int
    initial_pose: np.ndarray | None
    final_pose: np.ndarray | None
    axis_length: float | None
    calls: list[dict[str, Any]]
    models: dict[str, list[str]] = field(default_factory=dict)
    truth: SceneTruth | None = None
    failure: Failure | None = None

    @property
    def delta(self) -> np.ndarray | None:
        """(4, 4) world-frame delta: final_world_points = delta @ initial_world_points."""
        if self.initial_pose is None or self.final_pose is None:
            return None
        return self.final_pose @ np.linalg.inv(self.initial_pose)

    def to_json(self) -> dict[str, Any]:
        def mat(m: np.ndarray | None) -> list[list[float]] | None:
            return None if m is None else np.asarray(m, dtype=float).tolist()

        return {
            "status": self.status,
            "error": self.error,
            "instruction": self.instruction,
            "model": self.model,
            "target": self.target,
            "related": list(self.related),
            "iterations": int(self.iterations),
            "initial_pose": mat(self.initial_pose),
            "final_pose": mat(self.final_pose),
            "delta": mat(self.delta),
            "axis_length": self.axis_length,
            "models": {r: list(m) for r, m in self.models.items()},
            "calls": list(self.calls),
            "truth": None
            if self.truth is None
            else {
                "faithful": self.truth.faithful,
                "reason": self.truth.reason,
                "distance": self.truth.distance,
                "constraints": [c.model_dump() for c in self.truth.constraints],
            },
            "failure": self.failure,
        }
