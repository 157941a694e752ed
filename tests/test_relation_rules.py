"""The default preset tells both roles how strictly each relation of the instruction is judged, in the
numbers the geometric truth checks with: a target placed just inside the stated limit passes the truth,
just outside it fails. The paper preset's prompts stay the paper's."""

from __future__ import annotations

import re

import numpy as np
import pytest

from vlmpose_core.agents.registry import Engine
from vlmpose_core.engine.records import LoopConfig
from vlmpose_core.geometry.pose import axis_length
from vlmpose_core.truth.state import TruthJudge

INSTRUCTION = "Put the teacup behind the bowl"
BEHIND = "behind the bowl: "


def first_requests(scene, preset: str, instruction: str = INSTRUCTION):
    """The evaluator's and the proposer's first filled prompts (system texts) of a heuristic run."""
    engine = Engine.create(
        scene, instruction, model="heuristic", config=LoopConfig(views=2, size=64, preset=preset, max_iterations=1)
    )
    texts = {}
    for record in engine.stream():
        if record.kind in ("evaluate", "propose"):
            texts.setdefault(record.kind, record)
    return engine, texts


def stated_overlap(text: str) -> float:
    """The overlap (axis units) the 'behind the bowl' rule line allows."""
    line = next(x for x in text.splitlines() if x.startswith("- " + BEHIND))
    return float(re.search(r"by at most ([0-9.]+) unit", line).group(1))


def teacup_behind_bowl_overlapping(scene, overlap_m: float) -> np.ndarray:
    """The teacup's pose with its footprint behind the bowl's, overlapping it front to back by ``overlap_m``,
    centred on the bowl left to right."""
    frame = scene.frame
    cup, bowl = scene["teacup"], scene["bowl"]
    front, right = frame.front_vec, frame.right_vec
    cb, bb = cup.world_aabb(), bowl.world_aabb()
    cup_front = float(max(cb[0] @ front, cb[1] @ front))
    bowl_back = float(min(bb[0] @ front, bb[1] @ front))
    shift = (bowl_back + overlap_m - cup_front) * front
    shift += (float(bb.mean(axis=0) @ right) - float(cb.mean(axis=0) @ right)) * right
    pose = cup.pose.copy()
    pose[:3, 3] += shift
    return pose


def test_both_roles_are_told_the_limit_the_truth_checks(kitchen_scene):
    _, steps = first_requests(kitchen_scene, "default")
    evaluate, propose = steps["evaluate"], steps["propose"]
    assert BEHIND in evaluate.system and BEHIND in propose.system
    assert stated_overlap(evaluate.system) == stated_overlap(propose.system)
    assert evaluate.prompt_versions.get("relation_rules") and propose.prompt_versions.get("relation_rules")
    units = stated_overlap(evaluate.system)
    judge = TruthJudge(kitchen_scene, INSTRUCTION)
    length = teacup_axis_length(kitchen_scene)  # the unit, as the truth takes it without a recorded one
    behind = {}
    for factor in (0.8, 1.2):
        pose = teacup_behind_bowl_overlapping(kitchen_scene, factor * units * length)
        truth = judge.truth("teacup", pose)
        behind[factor] = next(c.ok for c in truth.constraints if c.kind == "relation")
    assert behind == {0.8: True, 1.2: False}, (units, length)


def teacup_axis_length(scene) -> float:
    return float(axis_length(np.ptp(scene["teacup"].world_aabb(), axis=0)))


def test_an_instruction_without_a_relation_states_no_rule_and_the_paper_preset_none(kitchen_scene):
    from vlmpose_core.engine.prompts import default_template

    heading = default_template("relation_rules").splitlines()[0].strip()  # what a stated rule section starts with
    _, steps = first_requests(kitchen_scene, "default")
    assert heading in steps["evaluate"].system  # so its absence below means something
    _, steps = first_requests(kitchen_scene, "default", "Turn the teacup upside down")
    assert heading not in steps["evaluate"].system
    _, steps = first_requests(kitchen_scene, "paper")
    assert heading not in steps["evaluate"].system
    assert "relation_rules" not in steps["evaluate"].prompt_versions


def test_an_edited_rules_template_with_an_unknown_field_is_refused_naming_it():
    from vlmpose_core.engine.prompts import PromptSet
    from vlmpose_core.errors import TemplateError

    with pytest.raises(TemplateError, match="relation_rules.*nope"):
        PromptSet(overrides={"relation_rules": "left: left of the {nope}"})
