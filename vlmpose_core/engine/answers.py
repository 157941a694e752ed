"""Wire format of the model's answers (docs/contracts.md) as pydantic models, and a lenient parser.

Each role answers one JSON object. The parser accepts code fences, text around the
object, and case/space/underscore/hyphen variants of keys; unknown keys are ignored.
Range checks that depend on the request (how many images were shown, how many labels
were drawn) take a :class:`AnswerLimits`. Image numbers and labels are 1-based.

A failed parse raises :class:`~vlmpose_core.errors.AnswerError` whose message is meant to
be shown back to the model when it is re-asked.

Model text enters through :func:`answer_text` (valid Unicode, at most
:data:`MAX_ANSWER_CHARS` characters with the cut noted); every string in a parsed answer
is valid Unicode too (a JSON escape such as ``"\\ud83d"`` is half an emoji, replaced by
U+FFFD), so what is stored or sent again always encodes as UTF-8.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from typing import Any, Literal, Union, cast

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from vlmpose_core.errors import AnswerError

MAX_TRANSLATION_UNITS = 50.0
"""|t-hat| components above this (axis units) are treated as absurd and re-asked."""
MAX_ANGLE_DEG = 360.0
MAX_ANSWER_CHARS = 65_536
"""Longer answers are cut to this many characters before they are parsed, stored or quoted back."""
MAX_PROBLEM_CHARS = 300
"""A validation message quoting the model's value is cut to this length (it goes back to the model)."""
_SURROGATE = re.compile("[\ud800-\udfff]")


def valid_unicode(text: str) -> str:
    """``text`` with each lone UTF-16 surrogate (half of an emoji) replaced by U+FFFD; pairs are joined."""
    if not _SURROGATE.search(text):
        return text
    return text.encode("utf-16-le", "surrogatepass").decode("utf-16-le", "replace")


def answer_text(raw: Any) -> str:
    """A raw model answer as it is parsed, stored and quoted back: valid Unicode, cut to MAX_ANSWER_CHARS."""
    text = valid_unicode(raw if isinstance(raw, str) else str(raw or ""))
    if len(text) <= MAX_ANSWER_CHARS:
        return text
    return text[:MAX_ANSWER_CHARS] + f"… [cut: {len(text):,} characters, kept the first {MAX_ANSWER_CHARS:,}]"


def _valid_strings(value: Any) -> Any:
    """``value`` (decoded JSON) with every string, key or value, made valid Unicode."""
    if isinstance(value, str):
        return valid_unicode(value)
    if isinstance(value, list):
        return [_valid_strings(v) for v in value]
    if isinstance(value, dict):
        return {_valid_strings(k): _valid_strings(v) for k, v in value.items()}
    return value


def _no_boolean(value: Any, what: str) -> None:
    """JSON true/false is not a number here (pydantic and float() would read true as 1)."""
    if isinstance(value, bool):
        raise ValueError(f"{what}, not {str(value).lower()}")


class _Answer(BaseModel):
    model_config = ConfigDict(populate_by_name=True, extra="ignore", frozen=True)

    @field_validator("image_number", "target_label", "related_labels", mode="before", check_fields=False)
    @classmethod
    def _whole_numbers(cls, v: Any) -> Any:
        for item in v if isinstance(v, list) else [v]:
            _no_boolean(item, "must be a whole number")
        return v

    def to_wire(self) -> dict[str, Any]:
        """The answer as the model would write it (the wire keys)."""
        return self.model_dump(by_alias=True, mode="json")


class ViewChoice(_Answer):
    image_number: int = Field(alias="Image number", description="1-based number of the clearest view")
    reasoning: str = Field(alias="Reasoning", default="")


class TargetSelection(_Answer):
    target_label: int = Field(alias="Target label", description="1-based label drawn on the image")
    target_object: str = Field(alias="Target object", default="")
    related_labels: list[int] = Field(alias="Related labels", default_factory=list)
    related_objects: list[str] = Field(alias="Related objects", default_factory=list)
    reasoning: str = Field(alias="Reasoning", default="")


class Evaluation(_Answer):
    faithfulness: Literal["Yes", "No"] = Field(alias="Faithfulness")
    image_number: int = Field(alias="Image number", description="1-based number of the supporting view")
    reasoning: str = Field(alias="Reasoning", default="")

    @field_validator("faithfulness", mode="before")
    @classmethod
    def _yes_no(cls, v: Any) -> str:
        if isinstance(v, bool):
            return "Yes" if v else "No"
        text = str(v).strip().strip(".").lower()
        if text in ("yes", "y", "true", "faithful"):
            return "Yes"
        if text in ("no", "n", "false", "not faithful", "unfaithful"):
            return "No"
        raise ValueError(f'must be "Yes" or "No", got {v!r}')

    @property
    def faithful(self) -> bool:
        return self.faithfulness == "Yes"


def _finite_vector(v: Any, name: str) -> list[float]:
    if isinstance(v, str):
        v = [float(x) for x in re.findall(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?|nan|inf", v, re.I)]
    if not isinstance(v, (list, tuple)) or len(v) != 3:
        raise ValueError(f"{name} must be a list of three numbers [x, y, z]")
    for x in v:
        _no_boolean(x, f"each {name} component must be a number")
    out = [float(x) for x in v]
    if not all(math.isfinite(x) for x in out):
        raise ValueError(f"{name} must be finite numbers, got {out}")
    return out


def _checked_translation(v: Any) -> list[float]:
    """A proposal's translation: three finite numbers, none implausibly large."""
    out = _finite_vector(v, "Translation")
    if max(abs(x) for x in out) > MAX_TRANSLATION_UNITS:
        raise ValueError(
            f"Translation {out} is implausibly large (each component must be within "
            f"±{MAX_TRANSLATION_UNITS:g} axis units)"
        )
    return out


class Proposal(_Answer):
    target_object: str = Field(alias="Target object", default="")
    reasoning: str = Field(alias="Reasoning", default="")
    translation: tuple[float, float, float] = Field(alias="Translation", description="t-hat in axis units")
    dominant_rotation_axis: Literal["x", "y", "z"] = Field(alias="Dominant rotation axis")
    angle: float = Field(alias="Angle", description="degrees, right-hand rule about the axis")

    @field_validator("translation", mode="before")
    @classmethod
    def _translation(cls, v: Any) -> list[float]:
        return _checked_translation(v)

    @field_validator("dominant_rotation_axis", mode="before")
    @classmethod
    def _axis(cls, v: Any) -> str:
        text = str(v).strip().lower().lstrip("+").removesuffix("-axis").removesuffix(" axis").strip()
        if text not in ("x", "y", "z"):
            raise ValueError(f'must be "x", "y" or "z", got {v!r}')
        return text

    @field_validator("angle", mode="before")
    @classmethod
    def _angle(cls, v: Any) -> float:
        _no_boolean(v, "Angle must be a number of degrees")
        a = float(v)
        if not math.isfinite(a) or abs(a) > MAX_ANGLE_DEG:
            raise ValueError(f"Angle must be a finite number of degrees within ±{MAX_ANGLE_DEG:g}, got {v!r}")
        return a


class EulerProposal(_Answer):
    target_object: str = Field(alias="Target object", default="")
    reasoning: str = Field(alias="Reasoning", default="")
    translation: tuple[float, float, float] = Field(alias="Translation")
    rotation: tuple[float, float, float] = Field(
        alias="Rotation", description="[rx, ry, rz] degrees, applied x then y then z"
    )

    @field_validator("translation", mode="before")
    @classmethod
    def _translation(cls, v: Any) -> list[float]:
        return _checked_translation(v)

    @field_validator("rotation", mode="before")
    @classmethod
    def _rotation(cls, v: Any) -> list[float]:
        out = _finite_vector(v, "Rotation")
        if max(abs(x) for x in out) > MAX_ANGLE_DEG:
            raise ValueError(f"Rotation {out} must have each angle within ±{MAX_ANGLE_DEG:g} degrees")
        return out


AnyAnswer = Union[ViewChoice, TargetSelection, Evaluation, Proposal, EulerProposal]
ANSWER_TYPES: dict[str, type[_Answer]] = {
    "view_choice": ViewChoice,
    "target_selection": TargetSelection,
    "evaluator": Evaluation,
    "proposer": Proposal,
    "proposer_euler": EulerProposal,
}


@dataclass(frozen=True)
class AnswerLimits:
    """Request-dependent bounds: how many images the model saw, how many labels were drawn."""

    n_images: int | None = None
    n_labels: int | None = None


def _norm_key(key: str) -> str:
    return re.sub(r"[\s_\-]+", "_", str(key).strip().lower())


def extract_json_object(text: str) -> dict[str, Any]:
    """The one JSON object in ``text`` (code fences and surrounding prose allowed).

    An object inside a code fence wins over ones in the prose around it. Two different
    objects (in the fences, or in the text when no fence holds one) are ambiguous: AnswerError.
    """
    if not isinstance(text, str) or not text.strip():
        raise AnswerError("the answer was empty; reply with one JSON object")
    fenced = re.findall(r"```(?:json|JSON)?\s*(.*?)```", text, re.S)
    last_error = "no JSON object found"
    for candidates in (fenced, [text]):
        found: list[dict[str, Any]] = []
        for cand in candidates:
            objects, error = _json_objects(cand)
            for obj in objects:
                if obj not in found:  # the same object written twice is not ambiguous
                    found.append(obj)
            last_error = error or last_error
        if len(found) > 1:
            raise AnswerError(
                f"the answer holds {len(found)} different JSON objects, so it is ambiguous; "
                "reply with exactly one JSON object"
            )
        if found:
            return found[0]
    raise AnswerError(f"the answer is not a JSON object: {last_error}; reply with exactly one JSON object")


def _json_objects(text: str) -> tuple[list[dict[str, Any]], str | None]:
    """Top-level JSON objects in ``text``, left to right (scanning resumes after each), and the last decode error."""
    objects: list[dict[str, Any]] = []
    error = None
    decoder = json.JSONDecoder()
    start = text.find("{")
    while start != -1:
        try:
            obj, end = decoder.raw_decode(text, start)
        except json.JSONDecodeError as exc:
            error = f"invalid JSON ({exc.msg} at character {exc.pos - start})"
            start = text.find("{", start + 1)
            continue
        except RecursionError:
            error = "the JSON is nested too deeply"
            start = text.find("{", start + 1)
            continue
        if isinstance(obj, dict):
            objects.append(obj)
            start = text.find("{", end)
        else:
            start = text.find("{", start + 1)
    return objects, error


def parse_answer(kind: str, text: str | dict, limits: AnswerLimits | None = None) -> AnyAnswer:
    """Parse a raw model answer for ``kind`` (a key of :data:`ANSWER_TYPES`).

    Raises AnswerError naming every problem, in words the model can act on.
    """
    model = ANSWER_TYPES[kind]
    data = _valid_strings(text if isinstance(text, dict) else extract_json_object(text))
    by_norm = {}
    for name, field in model.model_fields.items():
        by_norm[_norm_key(field.alias or name)] = field.alias or name
        by_norm[_norm_key(name)] = field.alias or name
    mapped: dict[str, Any] = {}
    for key, value in data.items():
        alias = by_norm.get(_norm_key(key))
        if alias is not None and alias not in mapped:
            mapped[alias] = value
    try:
        answer = model.model_validate(mapped)
    except ValidationError as exc:
        problems = []
        for err in exc.errors():
            where = ".".join(str(p) for p in err["loc"]) or "answer"
            msg = err["msg"].removeprefix("Value error, ")
            msg = msg if len(msg) <= MAX_PROBLEM_CHARS else msg[:MAX_PROBLEM_CHARS] + "…"  # may quote a huge value
            problems.append(f'"{where}": {msg}')
        expected = ", ".join(f'"{f.alias}"' for f in model.model_fields.values())
        raise AnswerError(
            "the answer did not match the required format: "
            + "; ".join(problems)
            + f". Reply with one JSON object with the keys {expected}."
        ) from None
    _check_limits(answer, limits or AnswerLimits())
    return cast(AnyAnswer, answer)  # validated by ANSWER_TYPES[kind], one of AnyAnswer's models


def _check_limits(answer: _Answer, limits: AnswerLimits) -> None:
    n = limits.n_images
    number = getattr(answer, "image_number", None)
    if n is not None and number is not None and not 1 <= number <= n:
        raise AnswerError(f'"Image number" {number} is out of range: the images are numbered 1 to {n}')
    if isinstance(answer, TargetSelection) and limits.n_labels is not None:
        bad = [lab for lab in [answer.target_label, *answer.related_labels] if not 1 <= lab <= limits.n_labels]
        if bad:
            raise AnswerError(f"labels {bad} are out of range: the objects are labelled 1 to {limits.n_labels}")
        if answer.target_label in answer.related_labels:
            raise AnswerError("the target label must not also be listed among the related labels")


def response_schema(kind: str) -> dict[str, Any]:
    """JSON schema (with the wire keys) for structured-output requests."""
    return ANSWER_TYPES[kind].model_json_schema(by_alias=True)


# ---- answers as the engine records them ------------------------------------------------------


def kind_of(answer: AnyAnswer) -> str:
    """The ``ANSWER_TYPES`` key of a parsed answer (``proposer_euler`` for an EulerProposal)."""
    for kind, model in ANSWER_TYPES.items():
        if type(answer) is model:
            return kind
    raise TypeError(f"{type(answer).__name__} is not an answer type")


def recorded_kind(step_kind: str, wire: Any) -> str:
    """The answer schema of a recorded step's wire answer (apply steps hold the proposer's action)."""
    from vlmpose_core.engine.vocab import STEP_KINDS, STEP_ROLE, answer_kind

    role = (STEP_ROLE[step_kind] if step_kind in STEP_KINDS else None) or "proposer"
    return answer_kind(role, euler=isinstance(wire, dict) and "Rotation" in wire)


def from_wire(kind: str, wire: Any, limits: AnswerLimits | None = None) -> AnyAnswer:
    """A typed answer from a wire dict, raw JSON text, or an answer model (checked against ``kind``)."""
    if isinstance(wire, _Answer):
        wire = wire.to_wire()
    return parse_answer(kind, wire, limits)


def to_wire(answer: AnyAnswer | None) -> dict[str, Any] | None:
    """The wire dict (the wire keys) of a typed answer; None stays None."""
    return None if answer is None else answer.to_wire()


def is_action(answer: Any) -> bool:
    """True for a proposer's action (single-axis or Euler)."""
    return isinstance(answer, (Proposal, EulerProposal))


def skeleton(kind: str) -> dict[str, Any]:
    """An answer with every key and neutral values, for a person to fill in (wire form)."""
    values: dict[str, dict[str, Any]] = {
        "view_choice": {"image_number": 1},
        "target_selection": {"target_label": 1},
        "evaluator": {"faithfulness": "No", "image_number": 1},
        "proposer": {"translation": (0.0, 0.0, 0.0), "dominant_rotation_axis": "y", "angle": 0.0},
        "proposer_euler": {"translation": (0.0, 0.0, 0.0), "rotation": (0.0, 0.0, 0.0)},
    }
    return ANSWER_TYPES[kind](**values[kind]).to_wire()


def summary(answer: AnyAnswer | None) -> str:
    """The answer's keys and values without its reasoning, on one line (for tables and logs)."""
    if answer is None:
        return "—"
    return "; ".join(f"{k}: {v}" for k, v in answer.to_wire().items() if k != "Reasoning")


def build(kind: str, **fields: Any) -> AnyAnswer:
    """An answer from field names (``translation=``, ``angle=`` ...), checked like a model's answer.

    Raises AnswerError (one line a person can act on) for a bad value, e.g. an angle of 5000.
    """
    model = ANSWER_TYPES[kind]
    wire = {(model.model_fields[name].alias or name): value for name, value in fields.items()}
    return parse_answer(kind, wire)
