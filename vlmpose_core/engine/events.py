"""Session events and the one reducer that turns them into the engine's state.

Every change of an :class:`~vlmpose_core.engine.engine.Engine` (a finished step, an override, a new
branch, a stop, a model or template change, ...) is one event. The engine validates a
command, builds its event, appends it to ``steps.jsonl`` and then applies it with
:func:`apply_event`; reopening a session applies the same events in the same order with the
same function. So each change is coded once, and the state after a reopen is the state
before it.

Events are pydantic models tagged by ``event`` (a discriminated union, :data:`Event`); each
carries ``v``, the version of its own schema (1 today; 3 for ``step``: 2 added ``prompt_versions``,
whose texts ``template_text`` events keep, once per session, and 3 ``truth`` and ``distance_after``). Readers skip event types they do not know (:func:`parse_event` returns
None), so a newer writer's extra events do not break an older reader. Format version 1 sessions hold the same events, minus ``rename`` (their renames
are in the header; :func:`legacy_rename_events` turns them into events).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Annotated, Any, Callable, Literal, Mapping, Union, get_args

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, model_serializer, model_validator

from vlmpose_core.errors import VlmposeError
from vlmpose_core.engine.vocab import Role


class EventError(VlmposeError):
    """An event that does not fit the state it is applied to (e.g. an override of a missing step)."""


class RecordedEvent(BaseModel):
    """The base of every event the session log records (one JSON line each)."""

    model_config = ConfigDict(extra="ignore", frozen=True)
    v: int = 1

    def to_json(self) -> dict[str, Any]:
        return self.model_dump(mode="json")


class ModelSpec(BaseModel):
    """The model that plays a role and its options (never a key: ``api_key_env`` names a variable)."""

    model_config = ConfigDict(frozen=True)
    model: str
    options: dict[str, Any] = Field(default_factory=dict)


class StepEvent(RecordedEvent):
    """A finished step. On disk the record's fields sit beside ``event`` (flat, as in version 1).

    Schema 2 adds the record's ``prompt_versions``, schema 3 its ``truth`` and ``distance_after``; an
    older step reads with none.
    """

    event: Literal["step"] = "step"
    v: int = 3
    record: Any  # a StepRecord (kept Any so this module does not import the engine's step types)

    @model_validator(mode="before")
    @classmethod
    def _nest(cls, data: Any) -> Any:
        if isinstance(data, Mapping) and "record" not in data:
            from vlmpose_core.engine.records import StepRecord

            return {"event": "step", "v": data.get("v", 1), "record": StepRecord.from_json(data)}
        return data

    @model_serializer(mode="plain")
    def _flat(self) -> dict[str, Any]:
        return {**self.record.to_json(), "event": "step", "v": self.v}


class OverrideEvent(RecordedEvent):
    """A person (or a script) replaced the answer of step ``step`` before it took effect."""

    event: Literal["override"] = "override"
    step: int
    by: str = "person"
    answer: dict[str, Any]


class BranchEvent(RecordedEvent):
    """A rewind: branch ``branch`` continues from step ``base`` (None: from the start), re-running ``from_step``."""

    event: Literal["branch"] = "branch"
    branch: int
    base: int | None = None
    from_step: int | None = None


class _AtPosition(RecordedEvent):
    """An event about one position of the session: branch ``branch`` at step ``head`` (None: before any)."""

    branch: int
    head: int | None = None


class CheckoutEvent(_AtPosition):
    """Branch ``branch`` is current again, at ``head``."""

    event: Literal["checkout"] = "checkout"


class StopEvent(_AtPosition):
    """The branch ends at ``head`` (status "stopped") until a resume."""

    event: Literal["stop"] = "stop"
    reason: str = "stopped"


class ResumeEvent(_AtPosition):
    """A stopped branch goes on from ``head``."""

    event: Literal["resume"] = "resume"


class AbandonedEvent(RecordedEvent):
    """A step whose model call a stop gave up on: kept for the record, part of no chain."""

    event: Literal["abandoned"] = "abandoned"
    step: dict[str, Any]


class SetAgentEvent(RecordedEvent):
    """Role ``role`` is played by ``model`` from the next step on."""

    event: Literal["set_agent"] = "set_agent"
    role: Role
    model: str
    options: dict[str, Any] = Field(default_factory=dict)


class SetTemplateEvent(RecordedEvent):
    """Template ``name`` is ``text`` from the next step on (None: back to the file)."""

    event: Literal["set_template"] = "set_template"
    name: str
    text: str | None = None


class StepTemplatesEvent(_AtPosition):
    """Template texts for the next step only, at (``branch``, ``head``); empty clears them."""

    event: Literal["step_templates"] = "step_templates"
    templates: dict[str, str] = Field(default_factory=dict)


class TemplateTextEvent(RecordedEvent):
    """The text of template version ``version`` (:func:`vlmpose_core.engine.prompts.template_version`),
    written once per session just before the first step that used it; ``name`` is the template it
    was first used as. Steps name versions only (``prompt_versions``); this is where their texts are.
    """

    event: Literal["template_text"] = "template_text"
    version: str
    name: str
    text: str


NOTE_TEXT_CHARS = 4000
"""Longest comment a note may hold (characters)."""
NOTE_SCORES = (1, 5)
"""Lowest and highest score a note may give a step (1: wrong, 5: right)."""


class NoteEvent(RecordedEvent):
    """A person's note on step ``step``: a comment (``text``) and/or a ``score`` (:data:`NOTE_SCORES`), by ``by``
    at ``at`` (seconds since the epoch). A note only annotates: the run's state does not change."""

    event: Literal["note"] = "note"
    step: int
    text: str = Field(default="", max_length=NOTE_TEXT_CHARS)
    score: int | None = Field(default=None, ge=NOTE_SCORES[0], le=NOTE_SCORES[1])
    by: str = Field(default="person", max_length=80)
    at: float = 0.0


class ConfigEvent(RecordedEvent):
    """LoopConfig fields changed between steps."""

    event: Literal["config"] = "config"
    changes: dict[str, Any]


class RenameEvent(RecordedEvent):
    """Object ``old`` is called ``new`` from now on (allowed only before the first step)."""

    event: Literal["rename"] = "rename"
    old: str
    new: str


Event = Annotated[
    Union[
        StepEvent,
        OverrideEvent,
        BranchEvent,
        CheckoutEvent,
        StopEvent,
        ResumeEvent,
        AbandonedEvent,
        SetAgentEvent,
        SetTemplateEvent,
        StepTemplatesEvent,
        ConfigEvent,
        RenameEvent,
        TemplateTextEvent,
        NoteEvent,
    ],
    Field(discriminator="event"),
]
"""Any session event."""
EVENT_TYPES: dict[str, type[RecordedEvent]] = {
    cls.model_fields["event"].default: cls for cls in get_args(get_args(Event)[0])
}
"""Event tag -> its model (the list ARCHITECTURE.md documents; a test keeps them equal)."""
_ADAPTER: TypeAdapter = TypeAdapter(Event)


def parse_event(data: Mapping[str, Any]) -> RecordedEvent | None:
    """The typed event of one ``steps.jsonl`` object; None for an event type this code does not know.

    Raises EventError naming the fields that are wrong.
    """
    if not isinstance(data, Mapping):
        raise EventError(f"an event must be a JSON object, got {type(data).__name__}")
    if data.get("event") not in EVENT_TYPES:
        return None
    try:
        return _ADAPTER.validate_python(dict(data))
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in err['loc'][1:]) or 'event'}: {err['msg'].removeprefix('Value error, ')}"
            for err in exc.errors()[:3]
        )
        raise EventError(f"a '{data.get('event')}' event is malformed ({problems})") from None
    except (TypeError, ValueError) as exc:  # a record field the step type rejects
        raise EventError(f"a '{data.get('event')}' event is malformed ({exc})") from None


# ---- the state and the reducer ---------------------------------------------------------------


@dataclass(frozen=True)
class Branch:
    branch: int
    base: int | None = None
    from_step: int | None = None


@dataclass(frozen=True)
class LogState:
    """Everything the event log implies; the engine derives the rest (pose, status, next step) from it.

    Frozen: :func:`apply_event` makes a new state for each event (the containers of a state are never
    changed after it is made, so a reader holding one sees it whole).

    steps : every recorded step, all branches, by index.  branches : by id.
    branch, head : the current branch and its head step (None: before the first step).
    stops : (branch, head) -> reason, for heads a stop ended.
    step_templates : (branch, head) -> template texts for the next step there only.
    models : role -> ModelSpec in use.  prompts : the PromptSet in use (its overrides are the
    ``set_template`` edits).  config : the LoopConfig in use.
    renames : original object name -> current name.  given_target, given_related : names given
    at the start (current names).  abandoned : records of abandoned steps.
    template_texts : template version -> its text, for the versions steps of this session used
    (sessions written before texts were kept have none).
    notes : the people's notes on steps (:class:`NoteEvent`), oldest first (none in older sessions).
    """

    models: dict[str, ModelSpec]
    prompts: Any
    config: Any
    given_target: str | None = None
    given_related: list[str] = field(default_factory=list)
    steps: list[Any] = field(default_factory=list)
    branches: list[Branch] = field(default_factory=lambda: [Branch(0)])
    branch: int = 0
    head: int | None = None
    stops: dict[tuple[int, int | None], str] = field(default_factory=dict)
    step_templates: dict[tuple[int, int | None], dict[str, str]] = field(default_factory=dict)
    renames: dict[str, str] = field(default_factory=dict)
    abandoned: list[Any] = field(default_factory=list)
    template_texts: dict[str, str] = field(default_factory=dict)
    notes: list[NoteEvent] = field(default_factory=list)

    @property
    def position(self) -> tuple[int, int | None]:
        return self.branch, self.head

    def latest_on(self, branch: int) -> int | None:
        """Index of the latest step of ``branch`` (its base when it has none yet)."""
        mine = [r.index for r in self.steps if r.branch == branch]
        return mine[-1] if mine else self.branches[branch].base


def apply_event(state: LogState, event: RecordedEvent) -> LogState:
    """The state after ``event``: the only code that makes an engine's recorded state. ``state`` is left
    as it was; a recorded step is never changed: an override puts a new record in its place.

    Raises EventError when the event does not fit the state (a damaged or hand-edited log).
    """
    try:
        return _HANDLERS[type(event)](state, event)
    except (KeyError, IndexError, ValueError, TypeError) as exc:  # e.g. an override naming a label never drawn
        name = getattr(event, "event", type(event).__name__)
        raise EventError(f"a '{name}' event does not fit the session ({type(exc).__name__}: {exc})") from None


_replace = dataclasses.replace


def _step(state: LogState, ev: StepEvent) -> LogState:
    rec = ev.record
    if rec.index != len(state.steps):
        raise EventError(f"step {rec.index} is out of order (expected step {len(state.steps)})")
    if rec.parent is not None and not 0 <= rec.parent < rec.index:
        raise EventError(f"step {rec.index} names parent {rec.parent}, which is not an earlier step")
    if not 0 <= rec.branch < len(state.branches):
        raise EventError(f"step {rec.index} is on branch {rec.branch}, which was never opened")
    return _replace(state, steps=[*state.steps, rec], branch=rec.branch, head=rec.index)


def _override(state: LogState, ev: OverrideEvent) -> LogState:
    if not 0 <= ev.step < len(state.steps):
        raise EventError(f"an override names step {ev.step}, which does not exist")
    from vlmpose_core.engine.records import recorded_answer

    rec = state.steps[ev.step]
    steps = list(state.steps)
    steps[ev.step] = rec.with_override(recorded_answer(rec.kind, dict(ev.answer)), ev.by)
    return _replace(state, steps=steps)


def _branch(state: LogState, ev: BranchEvent) -> LogState:
    if ev.branch != len(state.branches):
        raise EventError(f"branch {ev.branch} is out of order (expected branch {len(state.branches)})")
    if ev.base is not None and not 0 <= ev.base < len(state.steps):
        raise EventError(f"branch {ev.branch} starts after step {ev.base}, which does not exist")
    return _replace(
        state, branches=[*state.branches, Branch(ev.branch, ev.base, ev.from_step)], branch=ev.branch, head=ev.base
    )


def _checkout(state: LogState, ev: CheckoutEvent) -> LogState:
    if not 0 <= ev.branch < len(state.branches):
        raise EventError(f"a checkout names branch {ev.branch}, which does not exist")
    return _replace(state, branch=ev.branch, head=ev.head)


def _stop(state: LogState, ev: StopEvent) -> LogState:
    return _replace(state, stops={**state.stops, (ev.branch, ev.head): ev.reason})


def _resume(state: LogState, ev: ResumeEvent) -> LogState:
    return _replace(state, stops={k: v for k, v in state.stops.items() if k != (ev.branch, ev.head)})


def _abandoned(state: LogState, ev: AbandonedEvent) -> LogState:
    from vlmpose_core.engine.records import StepRecord

    return _replace(state, abandoned=[*state.abandoned, StepRecord.from_json(ev.step)])


def _set_agent(state: LogState, ev: SetAgentEvent) -> LogState:
    return _replace(state, models={**state.models, ev.role: ModelSpec(model=ev.model, options=dict(ev.options))})


def _set_template(state: LogState, ev: SetTemplateEvent) -> LogState:
    return _replace(state, prompts=state.prompts.with_override(ev.name, ev.text))


def _step_templates(state: LogState, ev: StepTemplatesEvent) -> LogState:
    key = (ev.branch, ev.head)
    kept = {k: v for k, v in state.step_templates.items() if k != key}
    return _replace(state, step_templates={**kept, key: dict(ev.templates)} if ev.templates else kept)


def _config(state: LogState, ev: ConfigEvent) -> LogState:
    names = {f.name for f in dataclasses.fields(state.config)}
    unknown = sorted(set(ev.changes) - names)
    if unknown:
        raise EventError(f"a config event changes unknown settings: {', '.join(unknown)}")
    from vlmpose_core.engine.records import LoopConfig

    # types and bounds checked
    return _replace(state, config=LoopConfig.from_json({**dataclasses.asdict(state.config), **ev.changes}))


def _rename(state: LogState, ev: RenameEvent) -> LogState:
    if state.steps:
        raise EventError(f"'{ev.old}' is renamed after the first step; renames must come before it")
    original = next((k for k, v in state.renames.items() if v == ev.old), ev.old)
    renames = {k: v for k, v in {**state.renames, original: ev.new}.items() if k != v}
    return _replace(
        state,
        renames=renames,
        given_target=ev.new if state.given_target == ev.old else state.given_target,
        given_related=[ev.new if n == ev.old else n for n in state.given_related],
    )


def _template_text(state: LogState, ev: TemplateTextEvent) -> LogState:
    if ev.version in state.template_texts:  # once per session; a repeat changes nothing
        return state
    return _replace(state, template_texts={**state.template_texts, ev.version: ev.text})


def _note(state: LogState, ev: NoteEvent) -> LogState:
    if not 0 <= ev.step < len(state.steps):
        raise EventError(f"a note names step {ev.step}, which does not exist")
    return _replace(state, notes=[*state.notes, ev])


_HANDLERS: dict[type, Callable[[LogState, Any], LogState]] = {
    StepEvent: _step,
    OverrideEvent: _override,
    BranchEvent: _branch,
    CheckoutEvent: _checkout,
    StopEvent: _stop,
    ResumeEvent: _resume,
    AbandonedEvent: _abandoned,
    SetAgentEvent: _set_agent,
    SetTemplateEvent: _set_template,
    StepTemplatesEvent: _step_templates,
    ConfigEvent: _config,
    RenameEvent: _rename,
    TemplateTextEvent: _template_text,
    NoteEvent: _note,
}


def legacy_rename_events(renames: Mapping[str, str]) -> list[RenameEvent]:
    """Version 1 kept renames (original -> current, applied all at once) in the header: as events.

    Applied one by one, a swap (a -> b, b -> a) would collide; going through temporary names
    keeps it exact.
    """
    pairs = [(old, new) for old, new in renames.items() if old != new]
    temps = [(old, f"\0rename{i}") for i, (old, _) in enumerate(pairs)]
    return [RenameEvent(old=o, new=t) for o, t in temps] + [
        RenameEvent(old=t, new=new) for (_, t), (_, new) in zip(temps, pairs)
    ]
