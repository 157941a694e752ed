"""The ``heuristic`` built-in agent: a transparent rule-based player of every loop role.

It reads the instruction with :func:`vlmpose_core.truth.instructions.parse_instruction` and the
scene geometry from the request's :class:`WorldState` (world AABBs, semantic axes carried
by the current poses, the cameras of the images) -- never the pixels. It answers in the
same wire format as a VLM, with a rationale that says it is a rule-based heuristic.

The pieces: :mod:`vlmpose_core.truth` (the parse, boxes in the frame's (right, front, up) words,
supports, contacts, and the evaluator's geometric checks: the same truth the engine records),
:mod:`.orientation` (the one capped world-axis rotation per action), :mod:`.placement` (the capped
move toward a free spot that meets the instruction), :mod:`.views` (which view shows it best).

An instruction it cannot parse raises ``StepError("heuristic agent cannot interpret the
instruction: ...")`` from :meth:`HeuristicAgent.answer`, which the loop records as the stop reason.
The pose update the loop applies is Eq. 5 (docs/contracts.md) (rotation about the centre of the
target's current world AABB, then translation L * t-hat in world axes), which this agent
simulates with :func:`vlmpose_core.geometry.pose.action_delta` before answering.
"""

from __future__ import annotations

import json
import time

from vlmpose_core.agents.heuristic.orientation import AXES, choose_rotation
from vlmpose_core.agents.heuristic.placement import choose_translation
from vlmpose_core.agents.heuristic.views import best_view
from vlmpose_core.engine.agent import Agent, AgentReply, AgentRequest, Attempt
from vlmpose_core.engine.answers import AnyAnswer, EulerProposal, Evaluation, Proposal, TargetSelection, ViewChoice
from vlmpose_core.errors import StepError
from vlmpose_core.truth.checks import evaluator_checks
from vlmpose_core.truth.geometry import SceneGeometry
from vlmpose_core.truth.instructions import Goal, InstructionError
from vlmpose_core.truth.state import goal_of

TAG = "Rule-based heuristic agent (not a VLM)"


def make_heuristic(name: str = "heuristic", arg: str | None = None, **options) -> "HeuristicAgent":
    """Factory for ``--model heuristic``; loop options meant for VLMs (api_base, ...) are ignored."""
    keep = {
        k: options[k] for k in ("max_step_units", "min_step_m", "max_angle_deg", "angle_tolerance_deg") if k in options
    }
    return HeuristicAgent(name=name, **keep)


class HeuristicAgent(Agent):
    """Rule-based agent; see the module docstring. ``name`` is recorded as the model name."""

    def __init__(
        self,
        name: str = "heuristic",
        *,
        max_step_units: float = 8.0,
        min_step_m: float = 0.2,
        max_angle_deg: float = 90.0,
        angle_tolerance_deg: float = 20.0,
    ) -> None:
        self.name = name
        self.max_step_units = float(max_step_units)
        self.min_step_m = float(min_step_m)
        self.max_angle_deg = float(max_angle_deg)
        self.angle_tolerance_deg = float(angle_tolerance_deg)

    def answer(self, request: AgentRequest) -> AgentReply:
        start = time.perf_counter()
        answer: AnyAnswer
        try:
            if request.kind == "view_choice":
                answer = self._view_choice(request)
            elif request.kind == "target_selection":
                answer = self._target_selection(request)
            elif request.kind == "evaluator":
                answer = self._evaluate(request)
            elif request.kind in ("proposer", "proposer_euler"):
                answer = self._propose(request)
            else:
                raise StepError(f"heuristic agent cannot answer requests of kind '{request.kind}'")
        except InstructionError as exc:
            raise StepError(f"heuristic agent {exc}") from None
        raw = json.dumps(answer.to_wire())
        return AgentReply(
            answer=answer, raw=raw, model=self.name, attempts=[Attempt(raw=raw, seconds=time.perf_counter() - start)]
        )

    # ---- roles -------------------------------------------------------------------------

    def _goal(self, request: AgentRequest) -> Goal:
        return goal_of(request.state.scene, request.state.instruction, request.state.target)

    def _geometry(self, request: AgentRequest) -> SceneGeometry:
        st = request.state
        return SceneGeometry(
            st.scene,
            st.poses,
            self._goal(request),
            axis_length=st.axis_length,
            angle_tolerance_deg=self.angle_tolerance_deg,
        )

    def _view_choice(self, request: AgentRequest) -> ViewChoice:
        st = request.state
        try:
            goal = self._goal(request)
            names = [goal.target, *goal.related]
            relations = goal.relations
        except InstructionError:
            names, relations = list(st.scene.movable_names), ()
        number, why = best_view(request, names, relations, front_weight=0.15)
        return ViewChoice(image_number=number, reasoning=f"{TAG}: {why}")

    def _target_selection(self, request: AgentRequest) -> TargetSelection:
        st = request.state
        goal = self._goal(request)
        by_name = {name: label for label, name in st.labels.items()}
        if goal.target not in by_name:
            raise StepError(
                f"heuristic agent: the instruction moves '{goal.target}' but it has no label on the "
                f"selection image (labelled: {', '.join(by_name) or 'nothing'})"
            )
        related = [r for r in goal.related if r in by_name and r != goal.target]
        missing = [r for r in goal.related if r not in by_name]
        why = (
            f"{TAG}: the instruction moves the {goal.target} (label {by_name[goal.target]})"
            + (f" relative to {', '.join(f'the {r} (label {by_name[r]})' for r in related)}" if related else "")
            + f"; goal read as: {goal.describe()}."
            + (f" Not labelled on the image: {', '.join(missing)}." if missing else "")
        )
        return TargetSelection(
            target_label=by_name[goal.target],
            target_object=goal.target,
            related_labels=[by_name[r] for r in related],
            related_objects=related,
            reasoning=why,
        )

    def _evaluate(self, request: AgentRequest) -> Evaluation:
        geo = self._geometry(request)
        checks = evaluator_checks(geo)
        failing = [c for c in checks if not c.ok]
        number, _ = best_view(request, [geo.target, *geo.goal.related], geo.goal.relations)
        detail = "; ".join(c.text for c in checks)
        verdict = (
            "all checks pass, so the instruction is satisfied."
            if not failing
            else f"not satisfied yet: {failing[0].text}."
        )
        why = f"{TAG}, geometric check of '{geo.goal.describe()}': {detail}. Verdict: {verdict}"
        return Evaluation(faithfulness="No" if failing else "Yes", image_number=number, reasoning=why)

    def _propose(self, request: AgentRequest) -> Proposal | EulerProposal:
        geo = self._geometry(request)
        axis, angle, rot_note = choose_rotation(geo, self.max_angle_deg)
        t_units, move_note = choose_translation(geo, axis, angle, max(self.max_step_units * geo.L, self.min_step_m))
        why = f"{TAG}: goal '{geo.goal.describe()}'. {move_note} {rot_note}".strip()
        t = tuple(float(round(v, 4)) for v in t_units)
        if request.kind == "proposer_euler":
            rot = [0.0, 0.0, 0.0]
            rot[AXES.index(axis)] = float(round(angle, 3))
            return EulerProposal(target_object=geo.target, reasoning=why, translation=t, rotation=tuple(rot))
        return Proposal(
            target_object=geo.target,
            reasoning=why,
            translation=t,
            dominant_rotation_axis=axis,
            angle=float(round(angle, 3)),
        )
