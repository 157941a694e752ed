"""Prompt templates (``static_prompts/*.txt``, package ``vlmpose_prompts``) and how they are filled.

A template is plain text a person edits. ``{name}`` (a bare identifier in braces) is a
placeholder; every other brace is literal, so JSON examples need no escaping. A line that
is exactly ``=== USER ===`` splits a role template into the system prompt (above) and the
user message (below); without it the whole text is the user message.

Filling a template with a field it does not know raises
:class:`~vlmpose_core.errors.TemplateError` naming the template and the field. Direction
words come from the scene's :class:`~vlmpose_core.geometry.frame.WorldFrame`, never from code.

Templates (``TEMPLATE_NAMES``): one per request kind (``view_choice``,
``target_selection``, ``evaluator``, ``proposer``, ``proposer_euler``), the axis
paragraphs (``axes_overlay`` when arrows are drawn, ``axes_text`` for ``--no-axes`` or
images without arrows) and the context-memory turns (``memory_evaluation``,
``memory_action``) and the unit (``unit``, the ``default`` preset's one definition of a distance
unit, included in both axis paragraphs).

Presets (``LoopConfig.preset``): ``static_prompts/<name>.txt`` is the ``paper`` preset's text;
``static_prompts/<preset>/<name>.txt``, where there is one, replaces it in another preset.
"""

from __future__ import annotations

import copy as _copy
import hashlib
import re
from importlib import resources
from pathlib import Path
from typing import Any, Mapping, Sequence, get_args

import numpy as np

from vlmpose_core.engine.agent import AgentRequest, ImageInput, MemoryTurn, WorldState
from vlmpose_core.engine.answers import AnswerLimits, EulerProposal, valid_unicode
from vlmpose_core.errors import TemplateError, VlmposeError
from vlmpose_core.geometry.frame import AXIS_COLOR_NAMES, WorldFrame, signed_axis_name
from vlmpose_core.engine.vocab import PROMPT_TEMPLATES, AnswerKind, step_answer_kind
from vlmpose_core.truth.instructions import RELATION_PHRASES, InstructionError
from vlmpose_core.truth.state import goal_of
from vlmpose_core.truth.strictness import RULE_FIELDS, rule_fields

PROMPT_PACKAGE = "vlmpose_prompts"
USER_SPLIT = "=== USER ==="
REQUEST_KINDS: tuple[str, ...] = get_args(AnswerKind)
TEMPLATE_NAMES = PROMPT_TEMPLATES
_PLACEHOLDER = re.compile(r"\{([A-Za-z_][A-Za-z0-9_]*)\}")

FRAME_FIELDS = (
    "x_plus",
    "x_minus",
    "y_plus",
    "y_minus",
    "z_plus",
    "z_minus",
    "x_color",
    "y_color",
    "z_color",
    "up_axis",
    "down_axis",
    "left_axis",
    "right_axis",
    "front_axis",
    "back_axis",
    "axis_words",
)
COMMON_FIELDS = ("instruction", "n_images", "image_range", "iteration", "max_iterations") + FRAME_FIELDS
PROPOSER_FIELDS = COMMON_FIELDS + (
    "target",
    "related",
    "axes_section",
    "supporting_image",
    "evaluation_reasoning",
    "supporting_view",
    "top_view_section",
    "relation_rules_section",
)
"""Fields of both proposer templates (one axis and angle, or Euler angles)."""
TEMPLATE_FIELDS: dict[str, tuple[str, ...]] = {
    "view_choice": COMMON_FIELDS,
    "target_selection": COMMON_FIELDS + ("n_labels",),
    "evaluator": COMMON_FIELDS
    + ("target", "related", "axes_section", "view_list", "top_view_section", "relation_rules_section"),
    "proposer": PROPOSER_FIELDS,
    "proposer_euler": PROPOSER_FIELDS,
    "top_view": COMMON_FIELDS + ("target", "top_view", "top_image"),
    "axes_overlay": COMMON_FIELDS + ("target", "unit_section"),
    "axes_text": COMMON_FIELDS + ("target", "unit_section"),
    "unit": COMMON_FIELDS + ("target", "unit_size"),
    "relation_rules": RULE_FIELDS,
    "memory_evaluation": ("iteration", "verdict", "image", "reasoning", "overridden"),
    "memory_action": ("iteration", "translation", "rotation", "reasoning", "overridden"),
}
"""Fields each template may use (what the engine provides for it)."""


def fill_template(name: str, text: str, context: Mapping[str, Any]) -> str:
    """Replace every ``{field}`` in ``text``; an unknown field raises TemplateError naming both."""

    def sub(match: re.Match) -> str:
        key = match.group(1)
        if key not in context:
            known = ", ".join(sorted(context)) or "none"
            raise TemplateError(
                f"prompt template '{name}' uses {{{key}}}, which is not a field of this template; "
                f"its fields are: {known}"
            )
        return str(context[key])

    return _PLACEHOLDER.sub(sub, text)


def split_system_user(text: str) -> tuple[str, str]:
    """(system, user) from a filled role template (split on the ``=== USER ===`` line)."""
    lines = text.splitlines()
    for i, line in enumerate(lines):
        if line.strip() == USER_SPLIT:
            return "\n".join(lines[:i]).strip(), "\n".join(lines[i + 1 :]).strip()
    return "", text.strip()


def default_template(name: str, preset: str = "paper") -> str:
    """The shipped text of template ``name`` in ``preset`` (from the ``vlmpose_prompts`` package data)."""
    if name not in TEMPLATE_NAMES:
        raise TemplateError(f"there is no prompt template '{name}'; templates are: {', '.join(TEMPLATE_NAMES)}")
    try:
        own = resources.files(PROMPT_PACKAGE) / preset / f"{name}.txt"
        if preset != "paper" and own.is_file():
            return own.read_text(encoding="utf-8")
        return (resources.files(PROMPT_PACKAGE) / f"{name}.txt").read_text(encoding="utf-8")
    except (FileNotFoundError, ModuleNotFoundError) as exc:
        raise TemplateError(
            f"prompt template '{name}' is missing from the installation ({exc}); reinstall vlmpose"
        ) from None


class PromptSet:
    """The templates in use: per-name overrides (the viewer's edits), then ``directory``, then the shipped ones.

    directory : optional folder of ``<name>.txt`` files that replace shipped templates.
    """

    def __init__(self, directory: str | Path | None = None, overrides: Mapping[str, str] | None = None) -> None:
        self.directory = None if directory is None else Path(directory)
        if self.directory is not None and not self.directory.is_dir():
            raise VlmposeError(f"prompt folder {self.directory} does not exist; pass a folder of <role>.txt files")
        if self.directory is not None:
            self._check_directory()
        self.overrides: dict[str, str] = {}
        for name, text in (overrides or {}).items():
            self.set_override(name, text)

    def _check_directory(self) -> None:
        """Every ``.txt`` in the folder must be a known template that fills (checked before any model call)."""
        shipped = {p.name for p in resources.files(PROMPT_PACKAGE).iterdir() if p.name.endswith(".txt")}
        assert self.directory is not None, "called only when a folder is given"
        for path in sorted(self.directory.glob("*.txt")):
            if path.stem not in TEMPLATE_NAMES and path.name in shipped:
                continue  # a copy of the shipped folder: the VLM agent's own texts (vlm_*.txt) are not overridden here
            if path.stem not in TEMPLATE_NAMES:
                raise TemplateError(
                    f"prompt folder {self.directory} has '{path.name}', which is not a template "
                    f"name; templates are: {', '.join(TEMPLATE_NAMES)}"
                )
            check_template(path.stem, path.read_text(encoding="utf-8"))

    def text(self, name: str, preset: str = "paper") -> str:
        """The template text in use for ``name`` (``preset``: which shipped text when nothing replaces it)."""
        if name in self.overrides:
            return self.overrides[name]
        if self.directory is not None and (self.directory / f"{name}.txt").is_file():
            return (self.directory / f"{name}.txt").read_text(encoding="utf-8")
        return default_template(name, preset)

    @staticmethod
    def check_override(name: str, text: str | None) -> None:
        """Raise TemplateError unless ``text`` (None: the file again) can replace template ``name``."""
        if name not in TEMPLATE_NAMES:
            raise TemplateError(f"there is no prompt template '{name}'; templates are: {', '.join(TEMPLATE_NAMES)}")
        if text is not None:
            check_template(name, text)

    def set_override(self, name: str, text: str | None) -> None:
        """Use ``text`` for template ``name`` (None: drop the override); checked for unknown fields now."""
        self.check_override(name, text)
        if text is None:
            self.overrides.pop(name, None)
        else:
            self.overrides[name] = str(text)

    def with_override(self, name: str, text: str | None) -> "PromptSet":
        """A copy of this set using ``text`` for template ``name`` (None: without its override); this set
        is left as it was (checked for unknown fields now; the folder is not read again)."""
        self.check_override(name, text)
        copy = _copy.copy(self)
        copy.overrides = {k: v for k, v in self.overrides.items() if k != name}
        if text is not None:
            copy.overrides[name] = str(text)
        return copy

    def fill(self, name: str, context: Mapping[str, Any], preset: str = "paper") -> str:
        return fill_template(name, self.text(name, preset), context)


def template_version(text: str) -> str:
    """The version of a template text: the first 12 hex digits of the SHA-256 of its UTF-8 bytes.

    Equal texts have equal versions wherever they come from (a shipped file, a prompt folder, a
    viewer edit), so a version names a prompt across sessions.
    """
    return hashlib.sha256(str(text).encode("utf-8")).hexdigest()[:12]


def axes_template(kind: str, config) -> str:
    """The axis paragraph an ``evaluate`` or ``propose`` step's prompt includes (arrows drawn or not)."""
    with_arrows = config.axes and (kind == "propose" or config.evaluator_axes)
    return "axes_overlay" if with_arrows else "axes_text"


def templates_used(kind: str, config, memory: Sequence[MemoryTurn] = ()) -> tuple[str, ...]:
    """Names of the templates a step of ``kind`` is filled from (``apply``: none).

    memory : the step's context turns; a memory template counts only when a turn of its kind is there.
    """
    request_kind = step_answer_kind(kind, euler=config.euler)
    if request_kind is None:
        return ()
    names: list[str] = [request_kind]
    if kind in ("evaluate", "propose"):
        names.append(axes_template(kind, config))
        if config.preset != "paper":
            names += ["unit", "relation_rules"]
        if config.top_view:
            names.append("top_view")
    roles = {turn.role for turn in memory}
    names += [
        name for name, role in (("memory_evaluation", "evaluator"), ("memory_action", "proposer")) if role in roles
    ]
    return tuple(names)


def prompt_texts(prompts: "PromptSet", kind: str, config, memory: Sequence[MemoryTurn] = ()) -> dict[str, str]:
    """Template name -> the text ``prompts`` holds, for each template a step of ``kind`` uses."""
    return {name: prompts.text(name, config.preset) for name in templates_used(kind, config, memory)}


def prompt_versions(prompts: "PromptSet", kind: str, config, memory: Sequence[MemoryTurn] = ()) -> dict[str, str]:
    """Template name -> :func:`template_version` of the text ``prompts`` holds, for each template the step uses."""
    return {name: template_version(text) for name, text in prompt_texts(prompts, kind, config, memory).items()}


def check_template(name: str, text: str) -> None:
    """Raise TemplateError if ``text`` uses a field template ``name`` never gets."""
    fill_template(name, text, {field: "" for field in TEMPLATE_FIELDS[name]})


def frame_context(frame: WorldFrame) -> dict[str, str]:
    """Direction words of the scene's frame for templates (``x_plus`` = word for +x, ``front_axis`` = "+z" ...)."""
    ctx: dict[str, str] = {}
    for axis in ("x", "y", "z"):
        plus, minus = frame.axis_words(axis)
        ctx[f"{axis}_plus"], ctx[f"{axis}_minus"] = plus, minus
        ctx[f"{axis}_color"] = AXIS_COLOR_NAMES[axis]
    for word in ("up", "down", "left", "right", "front", "back"):
        ctx[f"{word}_axis"] = signed_axis_name(frame.direction(word))
    ctx["axis_words"] = frame.describe_axes()
    return ctx


_RULE_LINE = re.compile(r"^\s*([a-z_]+)\s*:\s*(.*)$")


def relation_rules(text: str, state: WorldState) -> str:
    """The ``relation_rules`` template filled for the relations the instruction asks of the target: its
    heading (the lines not starting with a relation kind and a colon), then one filled line per relation,
    with the limits the geometric truth checks (:mod:`vlmpose_core.truth.strictness`). "" when the
    instruction has no relation the truth can parse."""
    try:
        goal = goal_of(state.scene, state.instruction, state.target)
    except InstructionError:
        return ""
    heading, rules = [], {}
    for line in text.splitlines():
        match = _RULE_LINE.match(line)
        if match and match.group(1) in RELATION_PHRASES:
            rules[match.group(1)] = match.group(2)
        elif line.strip():
            heading.append(line.strip())
    lines = [
        fill_template("relation_rules", rules[rel.kind], rule_fields(rel.refs, goal.target, state.axis_length))
        for rel in goal.relations
        if rel.kind in rules
    ]
    return "\n".join([*heading, *(f"- {line}" for line in lines)]) if lines else ""


def _image_range(n: int) -> str:
    return "1" if n == 1 else f"1 to {n}"


def unit_size(state: WorldState) -> str:
    """What one unit (L, Eq. 4) is for the target, in words: "the mug's height", "half the teacup's width"."""
    from vlmpose_core.geometry.pose import axis_length_edge

    box = state.scene[state.target].world_aabb()
    edge, half = axis_length_edge(box[1] - box[0])
    words = f"the {state.target}'s {state.frame.extent_word(edge)}"
    return f"half {words}" if half else words


def image_captions(kind: str, cameras: Sequence, frame: WorldFrame, chain: Sequence = ()) -> list[str]:
    """The caption each image of an ``evaluate`` or ``propose`` step carries in the default preset, as drawn
    and as the prompt lists it: the evaluator's views "1 · front" ...; the proposer's its supporting view
    under the evaluator's number, the close-up ("2 · right · close-up"), then the evaluator's top-down view."""
    from vlmpose_core.render.overlay import CLOSE_UP, camera_side, view_caption

    if kind != "propose":
        return [view_caption(k + 1, camera_side(cam, frame)) for k, cam in enumerate(cameras)]
    ev = chain[-1]
    number, side = ev.answer.image_number, camera_side(cameras[0], frame)
    return [
        view_caption(number, side),
        view_caption(number, side, CLOSE_UP),
        *[view_caption(len(ev.cameras), camera_side(cam, frame)) for cam in cameras[2:]],
    ]


def build_request(
    kind: str,
    prompts: PromptSet,
    config,
    state: WorldState,
    images: Sequence[np.ndarray],
    memory: Sequence[MemoryTurn],
    chain: Sequence,
) -> AgentRequest:
    """The :class:`AgentRequest` of one step.

    kind : a step kind (``select_view``, ``select_target``, ``evaluate``, ``propose``).
    images : (H, W, 3) uint8, numbered 1.. in order. chain : the step records so far (oldest first).
    """
    request_kind = step_answer_kind(kind, euler=config.euler)
    if request_kind is None:
        raise ValueError(f"a {kind} step asks no agent: it has no request")
    preset = config.preset
    n = len(images)
    ctx: dict[str, Any] = {
        "instruction": state.instruction,
        "n_images": n,
        "image_range": _image_range(n),
        "iteration": state.iteration,
        "max_iterations": config.max_iterations,
        **frame_context(state.frame),
    }
    limits = AnswerLimits(n_images=n)
    if kind == "select_target":
        ctx["n_labels"] = len(state.labels)
        limits = AnswerLimits(n_images=n, n_labels=len(state.labels))
    if kind in ("evaluate", "propose"):
        ctx["target"] = state.target
        ctx["related"] = ", ".join(state.related) if state.related else "none"
        axes = axes_template(kind, config)
        ctx["axis_words"] = state.frame.describe_axes(colors=axes == "axes_overlay")  # no colours for unseen arrows
        if preset != "paper":
            ctx["unit_size"] = unit_size(state)
            ctx["unit_section"] = prompts.fill("unit", ctx, preset).strip()
        ctx["axes_section"] = prompts.fill(axes, ctx, preset).strip()
        rules = relation_rules(prompts.text("relation_rules", preset), state) if preset != "paper" else ""
        ctx["relation_rules_section"] = f"\n\n{rules}" if rules else ""
    if kind in ("evaluate", "propose") and preset != "paper":
        from vlmpose_core.render.overlay import camera_side

        captions = image_captions(kind, state.cameras, state.frame, chain)
        ctx["view_list"] = ", ".join(f'"{caption}"' for caption in captions)
        ctx["top_view_section"] = ""
        tops = [i for i, cam in enumerate(state.cameras) if camera_side(cam, state.frame) == "top"]
        if tops and config.top_view:
            ctx.update(top_image=tops[0] + 1, top_view=captions[tops[0]])
            ctx["top_view_section"] = "\n" + prompts.fill("top_view", ctx, preset).strip()
    if kind == "propose":
        ev = chain[-1]
        ctx["supporting_image"] = ev.answer.image_number
        ctx["evaluation_reasoning"] = valid_unicode(ev.answer.reasoning or "(no reasoning given)")
        if preset != "paper":
            ctx["supporting_view"] = captions[0]
    system, user = split_system_user(prompts.fill(request_kind, ctx, preset))
    return AgentRequest(
        kind=request_kind,
        system=system,
        user=user,
        images=tuple(ImageInput(pixels=np.asarray(im), number=i + 1) for i, im in enumerate(images)),
        memory=tuple(memory),
        limits=limits,
        state=state,
    )


def _num(x: float) -> str:
    return f"{float(x):g}"


def memory_turns(chain: Sequence, prompts: PromptSet, frame: WorldFrame) -> tuple[MemoryTurn, ...]:
    """Context memory from step records (oldest first): one turn per evaluation and per applied action.

    Record texts are made valid Unicode: a session written before answers were sanitised may hold half an emoji.
    """
    turns: list[MemoryTurn] = []
    by_index = {rec.index: rec for rec in chain}
    for rec in chain:
        if rec.error is not None or rec.answer is None:
            continue
        if rec.kind == "evaluate":
            a = rec.answer
            turns.append(
                MemoryTurn(
                    "evaluator",
                    valid_unicode(
                        prompts.fill(
                            "memory_evaluation",
                            {
                                "iteration": rec.iteration,
                                "verdict": a.faithfulness,
                                "image": a.image_number,
                                "reasoning": a.reasoning,
                                "overridden": "yes" if rec.overridden else "no",
                            },
                        ).strip()
                    ),
                )
            )
        elif rec.kind == "apply":
            a = rec.answer
            proposal = by_index.get(rec.parent)
            if isinstance(a, EulerProposal):
                rotation = "[" + ", ".join(_num(v) for v in a.rotation) + "] degrees (x, y, z)"
            else:
                rotation = f"{_num(a.angle)} degrees about {a.dominant_rotation_axis}"
            overridden = rec.overridden or (proposal is not None and proposal.overridden)
            turns.append(
                MemoryTurn(
                    "proposer",
                    valid_unicode(
                        prompts.fill(
                            "memory_action",
                            {
                                "iteration": rec.iteration,
                                "translation": "[" + ", ".join(_num(v) for v in a.translation) + "]",
                                "rotation": rotation,
                                "reasoning": a.reasoning,
                                "overridden": "yes" if overridden else "no",
                            },
                        ).strip()
                    ),
                )
            )
    return tuple(turns)
