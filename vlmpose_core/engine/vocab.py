"""The engine's vocabulary, each fact once: roles, step kinds, which role plays which step,
which answer schema (and template) a role uses, and the names of the prompt templates.

Everything else (the engine, the prompts, the agents, the viewer, the CLIs) imports these
names instead of spelling the strings again.
"""

from __future__ import annotations

from typing import Literal

Role = Literal["view_choice", "target_selection", "evaluator", "proposer"]
ROLES: tuple[Role, ...] = ("view_choice", "target_selection", "evaluator", "proposer")
"""The four roles a model (or a person) plays, in the order a run meets them."""

StepKind = Literal["select_view", "select_target", "evaluate", "propose", "apply"]
STEP_KINDS: tuple[StepKind, ...] = ("select_view", "select_target", "evaluate", "propose", "apply")
"""Step kinds: ``select_view -> select_target -> (evaluate -> propose -> apply)*``."""

STEP_ROLE: dict[StepKind, Role | None] = {
    "select_view": "view_choice",
    "select_target": "target_selection",
    "evaluate": "evaluator",
    "propose": "proposer",
    "apply": None,
}
"""The role that answers each step kind (``apply`` is a pose update, no model call)."""

Preset = Literal["default", "paper"]
PRESETS: tuple[Preset, ...] = ("default", "paper")
"""What the model is shown: ``paper`` is the paper's images and wording as first implemented (kept so
its results reproduce; a session recorded before presets existed is ``paper``), ``default`` adds views
that name their side, one unit for both roles, wording that matches the loop and readable arrows."""

AnswerKind = Literal["view_choice", "target_selection", "evaluator", "proposer", "proposer_euler"]
"""Keys of ``answers.ANSWER_TYPES``: the role's schema, with the Euler ablation's proposer apart."""

PROMPT_TEMPLATES: tuple[str, ...] = (
    "evaluator",
    "proposer",
    "proposer_euler",
    "view_choice",
    "target_selection",
    "axes_overlay",
    "axes_text",
    "memory_evaluation",
    "memory_action",
    "unit",
    "top_view",
    "relation_rules",
)
"""Template names (``static_prompts/<name>.txt``) a person may edit."""


def answer_kind(role: Role | str, *, euler: bool) -> AnswerKind:
    """Which answer schema (and prompt template) ``role`` uses; ``euler`` is the ablation switch."""
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r}; roles are: {', '.join(ROLES)}")
    if role == "proposer" and euler:
        return "proposer_euler"
    return role  # narrowed to Role by the membership test above


def step_answer_kind(kind: StepKind | str, *, euler: bool) -> AnswerKind | None:
    """The answer schema of a step kind (None for ``apply``, which applies the proposer's answer)."""
    role = STEP_ROLE[kind]  # type: ignore[index]
    return None if role is None else answer_kind(role, euler=euler)


def role_of_answer_kind(kind: AnswerKind | str) -> Role:
    """The role that answers with schema ``kind`` (``proposer_euler`` -> ``proposer``)."""
    return "proposer" if kind == "proposer_euler" else kind  # type: ignore[return-value]
