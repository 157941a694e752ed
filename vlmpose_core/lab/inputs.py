"""A recorded step's request, filled again from other templates on the same inputs.

The images are the PNGs the step showed the model (read back from the session), the numbers,
cameras and labels are the recorded ones, and the chain before the step is the recorded chain,
so only the template texts differ. The context memory is the recorded turns, unless the
variant brings its own ``memory_evaluation`` / ``memory_action`` template: then the turns are
written again from the same chain with the variant's texts.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from vlmpose_core.engine.agent import AgentRequest, MemoryTurn, WorldState
from vlmpose_core.engine.records import StepRecord

MEMORY_TEMPLATES = ("memory_evaluation", "memory_action")


def target_pose_before(session, rec: StepRecord) -> dict[str, np.ndarray]:
    """Object -> (4, 4) object->world poses when step ``rec`` ran (the target at ``rec.pose_before``)."""
    scene = session.engine.scene
    poses = scene.initial_poses()
    if rec.target is not None and rec.pose_before is not None and rec.kind in ("evaluate", "propose"):
        poses[rec.target] = np.asarray(rec.pose_before, dtype=float)
    return poses


def target_axis_length(scene, target: str | None) -> float | None:
    """L (Eq. 4) of ``target`` from its AABB at its initial pose, as the engine measures it."""
    from vlmpose_core.geometry.pose import axis_length

    if target is None:
        return None
    box = scene[target].world_aabb(scene[target].pose)
    return axis_length(box[1] - box[0])


def recorded_request(
    session, rec: StepRecord, prompts, *, variant_dir_has: frozenset[str] = frozenset()
) -> AgentRequest:
    """The request of recorded step ``rec`` filled from ``prompts`` (a PromptSet).

    variant_dir_has : template names the variant supplies; a memory template among them makes
    the memory turns be written again with the variant's texts.
    """
    from vlmpose_core.engine.prompts import build_request, memory_turns
    from vlmpose_core.geometry.camera import Camera

    engine = session.engine
    config = session.config_at(rec.index)
    chain = engine.chain(rec.parent)
    selecting = rec.kind in ("select_view", "select_target")
    target = None if selecting else rec.target
    state = WorldState(
        scene=engine.scene,
        frame=engine.frame,
        instruction=engine.instruction,
        poses=target_pose_before(session, rec),
        target=target,
        related=() if selecting else tuple(rec.related),
        axis_length=target_axis_length(engine.scene, target),
        cameras=tuple(Camera.from_json(c) for c in rec.cameras),
        labels=dict(rec.labels),
        iteration=rec.iteration,
    )
    images = engine.step_images(rec)
    memory: tuple[MemoryTurn, ...] = tuple(MemoryTurn(m["role"], m["text"]) for m in rec.memory)
    if memory and variant_dir_has & set(MEMORY_TEMPLATES):
        memory = memory_turns(chain[:-1] if rec.kind == "propose" else chain, prompts, engine.frame)
    return build_request(rec.kind, prompts, config, state, images, memory, chain)


def recorded_model_answer(rec: StepRecord) -> Any:
    """What the model answered at ``rec`` (before any person's override); None when it gave no answer."""
    if rec.model_answer is not None:
        return rec.model_answer
    return None if rec.overridden else rec.answer
