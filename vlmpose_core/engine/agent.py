"""The contract between the loop and whatever answers its questions.

The loop builds an :class:`AgentRequest` for one role (filled prompt, numbered images,
context memory, and a read-only :class:`WorldState` for built-in agents that reason on
geometry instead of pixels) and gets back an :class:`AgentReply` (the parsed answer, the
raw text, and one :class:`Attempt` per model call, re-asks included).

Model names (docs/contracts.md): litellm names (``gpt-5.2``, ``openai/<name>`` with an api base,
``ollama/<name>`` ...) and the built-ins ``heuristic``, ``human``, ``replay:<session dir>``; the engine
turns a name into an agent through the :class:`AgentFactory` its caller hands it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

from vlmpose_core.engine.answers import AnswerLimits, AnyAnswer
from vlmpose_core.errors import VlmposeError
from vlmpose_core.geometry.frame import WorldFrame
from vlmpose_core.engine.vocab import AnswerKind, role_of_answer_kind

RequestKind = AnswerKind


@dataclass(frozen=True)
class ImageInput:
    """One numbered image shown to the model. ``pixels`` (H, W, 3) uint8 RGB; ``number`` 1-based."""

    pixels: np.ndarray
    number: int
    caption: str = ""


@dataclass(frozen=True)
class MemoryTurn:
    """One earlier turn given back as context: ``role`` of the turn and its text summary."""

    role: str
    text: str


@dataclass(frozen=True)
class WorldState:
    """What the built-in agents may read instead of images (never sent to a VLM).

    scene : vlmpose_core.scene.model.Scene
    poses : name -> (4, 4) current object->world poses (all objects)
    target, related : names (None before target selection)
    axis_length : L in metres (None before target selection)
    cameras : the cameras of the images in the request (1-based image n = cameras[n-1])
    labels : for target selection, 1-based label n -> object name
    """

    scene: Any
    frame: WorldFrame
    instruction: str
    poses: Mapping[str, np.ndarray]
    target: str | None = None
    related: tuple[str, ...] = ()
    axis_length: float | None = None
    cameras: tuple[Any, ...] = ()
    labels: Mapping[int, str] = field(default_factory=dict)
    iteration: int = 0


@dataclass(frozen=True)
class CallProgress:
    """What a model call has sent back so far while its answer streams in (``AgentRequest.on_progress``).

    text : the answer so far. reasoning : the model's thinking text so far (kept apart from the answer).
    ask : 0 for the first ask, then 1, 2 ... for each re-ask. seconds : since this ask was sent.
    """

    text: str
    reasoning: str = ""
    ask: int = 0
    seconds: float = 0.0


class CallCancelled(Exception):
    """Raised by an ``on_progress`` callback to end the call at once (its stream is closed)."""


@dataclass(frozen=True)
class AgentRequest:
    """One question to an agent.

    kind : which answer schema is expected (``vlmpose_core.engine.answers.ANSWER_TYPES`` key).
    system, user : filled prompt texts (the system prompt and the turn's user message).
    images : numbered images, shown after the user text.
    memory : earlier turns (empty when memory is off).
    limits : request-dependent bounds for the parser.
    state : geometry for built-in agents.
    on_progress : called with a :class:`CallProgress` as a streamed answer arrives (agents that stream
        call it; others need not); it may raise :class:`CallCancelled` to end the call.
    on_cancel : an agent that calls a service may hand it a function ending the call in flight at once;
        it is called from another thread when the step is abandoned (the agent then raises
        :class:`CallCancelled`).
    """

    kind: RequestKind
    system: str
    user: str
    images: tuple[ImageInput, ...]
    memory: tuple[MemoryTurn, ...]
    limits: AnswerLimits
    state: WorldState
    on_progress: Callable[[CallProgress], None] | None = field(default=None, compare=False, repr=False)
    on_cancel: Callable[[Callable[[], None]], None] | None = field(default=None, compare=False, repr=False)

    @property
    def role(self) -> str:
        return role_of_answer_kind(self.kind)


@dataclass
class Attempt:
    """One call to the model (or one built-in answer): what came back and what it cost."""

    raw: str
    error: str | None = None
    seconds: float = 0.0
    prompt_tokens: int | None = None
    completion_tokens: int | None = None
    cost_usd: float | None = None
    retries: int = 0
    cached: bool = False
    image_bytes: int | None = None  # base64 bytes of the images sent in this call
    image_tokens: int | None = None  # the provider's published estimate of their input tokens
    endpoint: str | None = None  # the API base that answered (several with --api-base ... --api-base)
    transport: bool = False  # no answer came at all (connection, timeout, 5xx after the retries)
    reasoning: str | None = None  # the model's thinking text, when the provider sent it (never parsed)
    request: dict[str, Any] | None = None  # what was sent: messages (images by reference), parameters; no key
    timing: dict[str, Any] | None = None  # seconds of each phase: encode, each try (queue, headers, tokens), parse


@dataclass
class AgentReply:
    answer: AnyAnswer
    raw: str
    attempts: list[Attempt]
    model: str

    @property
    def seconds(self) -> float:
        return sum(a.seconds for a in self.attempts)


class Agent:
    """Base class of anything that answers the loop's requests.

    A custom agent only implements :meth:`respond`, returning its answer as an ``answers``
    model, a wire dict (the wire keys) or raw JSON text; it is parsed against the request's
    schema and limits. ``name`` (default: the class name) is what records and ``result.json``
    name as the model. Agents that call a service override :meth:`answer` to report their
    own attempts (tokens, cost, retries). Duck-typed objects with ``name`` and ``answer`` work too.

        class AlwaysFaithful(Agent):
            def respond(self, request):
                return {"Faithfulness": "Yes", "Image number": 1, "Reasoning": "looks right"}
    """

    name: str = ""
    waits_for_person: bool = False

    def respond(self, request: AgentRequest) -> Any:
        raise NotImplementedError(f"{type(self).__name__} must implement respond(request) or answer(request)")

    def answer(self, request: AgentRequest) -> AgentReply:
        import json
        import time

        from vlmpose_core.engine.answers import parse_answer

        started = time.perf_counter()
        value = self.respond(request)
        if hasattr(value, "to_wire"):
            value = value.to_wire()
        raw = value if isinstance(value, str) else json.dumps(value)
        answer = parse_answer(request.kind, value, request.limits)
        return AgentReply(
            answer=answer,
            raw=raw,
            model=agent_name(self),
            attempts=[Attempt(raw=raw, seconds=time.perf_counter() - started)],
        )


def agent_name(agent: Any) -> str:
    """The model name an agent object is recorded under (its ``name``, else its class name)."""
    return str(getattr(agent, "name", "") or type(agent).__name__)


def _no_builtins(name: str) -> bool:
    return False


def _no_agent_for(name: str, **options: Any) -> Agent:
    raise VlmposeError(
        f"no agent for the model name '{name}': this engine was given no agent factory; pass "
        "agent_factory=..., use vlmpose_core.Engine (built-in agents and litellm), or give the "
        "role an Agent object"
    )


@dataclass(frozen=True)
class AgentFactory:
    """How an engine turns a model name into an :class:`Agent`; the engine layer knows no agent, so its
    callers hand it one (the built-ins and litellm: ``vlmpose_core.Engine`` has them).

    make : ``make(name, **options) -> Agent``.
    is_builtin : True for names that call no service, whose recorded routing options are not asked for.
    """

    make: Callable[..., Agent]
    is_builtin: Callable[[str], bool] = _no_builtins


NO_AGENT_FACTORY = AgentFactory(make=_no_agent_for)
"""The factory of an engine given none: it makes no agent (every role needs an Agent object)."""
