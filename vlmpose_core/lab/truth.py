"""What the right answer of a recorded step was, from the task's goal and the step's poses.

Evaluator steps: is the goal met at the poses the step showed? Proposer steps: does applying
the proposed action (Eq. 5 from the step's pose) bring the target closer to meeting the goal,
i.e. lower :meth:`Judge.distance` (or keep it at 0)? Each judge says where its truth comes from:

- a synthetic bench task: the benchmark's own evaluator (Open6DOR criteria on the task's goal);
  distance = position shortfall / L + rotation deviation beyond 45 degrees / 45;
- an Open6DOR V2 task folder: the Open6DOR evaluator (no distance: proposer truth unknown);
- a free session: the engine's truth (:mod:`vlmpose_core.truth.state`: the instruction's parse and
  geometric checks, the same each step records) judges it, and the physical check
  (:mod:`vlmpose_core.bench.physical`) must pass; distance = the truth's distance + 1 when the
  physical check fails.

Where no truth is known (an instruction that does not parse, no target) the judge is None
and the lab says why instead of scoring.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Mapping

import numpy as np

from vlmpose_core.errors import VlmposeError

CLOSER_EPS = 1e-9


@dataclass
class Judge:
    """satisfied(poses) -> bool, or None where the evaluator skips the task (no verdict: the step
    is unscored); distance(poses) -> float >= 0 (0 when met) or None; explain(poses) -> why, in
    words (what holds and by how much), or None; ``source`` in words."""

    source: str
    satisfied: Callable[[Mapping[str, np.ndarray]], bool | None]
    distance: Callable[[Mapping[str, np.ndarray]], float] | None = None
    explain: Callable[[Mapping[str, np.ndarray]], str] | None = None


def truth_reason(judge: Judge | None, poses: Mapping[str, np.ndarray]) -> str | None:
    """Why the goal is (not) met at ``poses``, in words; None where the judge cannot say."""
    return None if judge is None or judge.explain is None else judge.explain(poses)


def judge_for(session) -> tuple[Judge | None, str]:
    """(the judge of ``session``'s goal or None, the reason in words)."""
    task = session.task
    if task is not None and task.kind == "synthetic":
        return _synthetic_judge(session, task), "the benchmark's evaluator on the synthetic task's goal"
    if task is not None:
        return _open6dor_judge(session, task), "the Open6DOR evaluator on the task's goal"
    try:
        judge = _free_judge(session)
    except VlmposeError as exc:
        return None, f"no truth: {str(exc).splitlines()[0]}"
    if judge is None:
        return None, "no truth: the session has no selected target"
    return (
        judge,
        "the recorded truth of each scene state (the instruction's parse and geometric checks) and the physical check",
    )


def evaluator_truth(judge: Judge | None, poses: Mapping[str, np.ndarray]) -> bool | None:
    """Is the goal met at ``poses``? None without a judge, or where its evaluator gives no verdict."""
    met = None if judge is None else judge.satisfied(poses)
    return None if met is None else bool(met)


def action_closer(
    judge: Judge | None, engine, target: str, poses: Mapping[str, np.ndarray], action: Any
) -> tuple[bool | None, float | None, float | None]:
    """(closer?, distance before, distance after) for ``action`` applied to ``target`` at ``poses``.

    closer : the distance drops, or stays at 0 (the goal stays met); None without a distance.
    """
    if judge is None or judge.distance is None or action is None or target is None:
        return None, None, None
    before = float(judge.distance(poses))
    moved = dict(poses)
    moved[target] = engine.pose_after(target, np.asarray(poses[target], dtype=float), action)
    after = float(judge.distance(moved))
    closer = after < before - CLOSER_EPS or (before <= CLOSER_EPS and after <= CLOSER_EPS)
    return bool(closer), before, after


# ---- synthetic tasks -------------------------------------------------------------------


def position_shortfall(relation: str, target_center: np.ndarray, reference_centers: list, frame) -> float:
    """How far (metres) the target centre is from meeting an Open6DOR position relation (0 when met).

    Side relations: the distance to the reference's side along the relation's axis; ``between``:
    the smaller distance to the references' open range along the right or the front axis;
    ``center``: the distances outside the range along both axes, added.
    """
    from vlmpose_core.open6dor.criteria import SIDE_WORD, position_success

    t = np.asarray(target_center, dtype=float)
    refs = [np.asarray(r, dtype=float) for r in reference_centers]
    if position_success(relation, t, refs, frame):
        return 0.0
    rel = relation.strip().lower()
    if rel in SIDE_WORD:
        return max(float(-(t - refs[0]) @ frame.direction(SIDE_WORD[rel])), CLOSER_EPS * 10)

    def outside(axis: np.ndarray, centres: list) -> float:
        coords = [float(r @ axis) for r in centres]
        x = float(t @ axis)
        if min(coords) < x < max(coords):
            return 0.0
        return max(min(coords) - x, x - max(coords), 0.0) + CLOSER_EPS * 10  # on the edge is not inside

    axes = (frame.right_vec, frame.front_vec)
    if rel == "between":
        return min(outside(a, refs[:2]) for a in axes)
    return sum(outside(a, refs) for a in axes)


def _synthetic_judge(session, ref) -> Judge:
    from vlmpose_core.bench.runner import score_synthetic
    from vlmpose_core.lab.inputs import target_axis_length
    from vlmpose_core.open6dor.criteria import ROTATION_THRESHOLD_DEG

    scene, task = session.engine.scene, ref.task
    length = target_axis_length(scene, task.target)
    assert length is not None, "a benchmark task always names its target"

    def satisfied(poses) -> bool:
        return score_synthetic(ref, scene, dict(poses), physical=False)[0].success

    def distance(poses) -> float:
        score, _ = score_synthetic(ref, scene, dict(poses), physical=False)
        d = 0.0
        if task.position is not None:
            final = scene.pose_of(task.target, poses)
            centre = scene[task.target].world_aabb(final).mean(axis=0)
            refs = [scene[r].world_aabb(scene[r].pose).mean(axis=0) for r in task.position.references]
            d += position_shortfall(task.position.relation, centre, refs, scene.frame) / length
        if score.rotation_deviation_deg is not None:
            d += max(0.0, score.rotation_deviation_deg - ROTATION_THRESHOLD_DEG) / ROTATION_THRESHOLD_DEG
        return d

    def explain(poses) -> str:
        score, _ = score_synthetic(ref, scene, dict(poses), physical=False)
        parts = (
            []
            if score.position_success is None
            else [
                f"{task.position.relation} {', '.join(task.position.references)}: {'yes' if score.position_success else 'no'}"
            ]
        )
        if score.rotation_deviation_deg is not None:
            parts.append(
                f"rotation {score.rotation_deviation_deg:.0f} degrees off (allowed {ROTATION_THRESHOLD_DEG:.0f})"
            )
        return "; ".join(parts)

    return Judge("synthetic task", satisfied, distance, explain)


# ---- Open6DOR task folders -------------------------------------------------------------


def _open6dor_judge(session, ref) -> Judge:
    from vlmpose_core.open6dor.evaluate import score_prediction

    scene = session.engine.scene
    target = scene.metadata.get("open6dor", {}).get("target")

    def satisfied(poses) -> bool | None:
        final = scene.pose_of(target, poses)
        delta = final @ np.linalg.inv(np.asarray(scene[target].pose, dtype=float))
        pred = {"target_position": final[:3, 3].tolist(), "transform_matrix": delta[:3, :3]}
        success = score_prediction(ref.config, pred, track=ref.track, name=ref.task_id)["success"]
        return None if success is None else bool(success)  # None: the evaluator skips this task

    return Judge("Open6DOR task", satisfied, None)


# ---- free sessions ---------------------------------------------------------------------


def _free_judge(session) -> Judge | None:
    """The engine's own truth (:mod:`vlmpose_core.truth.state`, what each step records) and the physical check."""
    from vlmpose_core.bench.physical import physical_check

    engine = session.engine
    scene = engine.scene
    target = next((r.target for r in engine.steps if r.target is not None), engine.given_target)
    if target is None:
        return None
    goal = engine.instruction_goal(target)
    if isinstance(goal, str):
        raise VlmposeError(goal)
    cache: dict[bytes, tuple[Any, bool]] = {}

    def checks(poses) -> tuple[Any, bool]:
        """(the scene's truth, physical check passed)."""
        pose = np.asarray(scene.pose_of(target, poses), dtype=float)
        key = pose.tobytes()
        if key not in cache:
            cache[key] = (engine.truth_at(target, pose), physical_check(scene, target, dict(poses)).ok is not False)
        return cache[key]

    def satisfied(poses) -> bool:
        truth, physical_ok = checks(poses)
        return bool(truth.faithful) and physical_ok

    def distance(poses) -> float:
        truth, physical_ok = checks(poses)
        return float(truth.distance or 0.0) + (0 if physical_ok else 1)

    def explain(poses) -> str:
        truth, physical_ok = checks(poses)
        return truth.summary() + ("" if physical_ok else "; the physical check fails")

    return Judge("free session", satisfied, distance, explain)
