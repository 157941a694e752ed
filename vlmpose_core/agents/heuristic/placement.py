"""Where the heuristic proposer moves the target: a free spot that meets every relation,
reached by capped moves.

The horizontal move is capped (``max_step_units`` axis units, at least ``min_step_m``
metres; a move up to 1.5x the cap is made in one go). The goal spot is the nearest point of
a grid around the relation's ideal spot that stays on the table, keeps clear of the other
objects and meets every relation; the up component always lands the target's AABB bottom
on its support (the table, the reference's top, a container's floor).
"""

from __future__ import annotations

import numpy as np

from vlmpose_core.geometry.pose import AxisName, action_delta
from vlmpose_core.truth.checks import SIDES, center_goal, relation_check, relation_mask
from vlmpose_core.truth.geometry import SceneGeometry


def choose_translation(geo: SceneGeometry, axis: AxisName, angle: float, cap: float) -> tuple[np.ndarray, str]:
    """t-hat (world axis units) after the chosen rotation, its horizontal move capped at ``cap`` metres,
    landing on the support."""
    pose = geo.poses[geo.target]
    b = geo.scene[geo.target].world_aabb(pose).mean(axis=0)
    rotated = action_delta(np.zeros(3), geo.L, b, axis=axis, angle_deg=angle) @ pose
    T = geo.box(geo.target, rotated)
    rest = abs(T[2, 0] - geo.rest_height(T, rotated)[0]) <= geo.tol_rest
    if not geo.goal.relations and rest and not geo.collisions(T, strict=False):
        return np.zeros(3), "It stays where it is."
    goal, found = placement(geo, T, rotated)
    move = goal - T.mean(axis=1)
    horiz = float(np.linalg.norm(move[:2]))
    note = "" if found else " (no spot satisfies every check with a margin; moving to the closest try)"
    if horiz > 1.5 * cap:
        move[:2] *= cap / horiz
        h = geo.floor()
        move[2] = h - T[2, 0]
        text = (
            f"Moving {cap / geo.L:.1f} units ({cap * 100:.0f} cm) of the {horiz * 100:.0f} cm toward a free "
            f"spot that meets the instruction{note}; the move is capped per action."
        )
    else:
        _, what = geo.rest_height(T + move[:, None], rotated)
        text = (
            f"Moving {horiz / geo.L:.1f} units ({horiz * 100:.0f} cm) to a free spot that meets the "
            f"instruction{note}, resting on {what}."
            if horiz > 1e-6 or abs(move[2]) > 1e-6
            else ""
        )
    t_world = geo.A.T @ move / geo.L
    return np.clip(t_world, -45.0, 45.0), text


def placement(geo: SceneGeometry, T: np.ndarray, pose: np.ndarray) -> tuple[np.ndarray, bool]:
    """(3,) r, f, u box centre to move to, and whether it meets every check.

    Candidates: the current spot, then a grid around the ideal spot of the first relation,
    nearest first. A candidate must stay on the support, keep clear of every other object
    and satisfy every relation -- first with the full margin, then with a small one."""
    half = (T[:, 1] - T[:, 0]) / 2
    pour = [r for r in geo.goal.relations if r.kind == "pour"]
    ideal = pour_center(geo, T, pose, pour[0].refs[0]) if pour else ideal_center(geo, T)
    step = max(0.1 * geo.L, 0.005)
    rings = int(np.ceil(0.45 / step))
    g = np.arange(-rings, rings + 1)
    offs = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2) * step
    offs = offs[np.argsort(np.linalg.norm(offs, axis=1), kind="stable")]
    here = T.mean(axis=1)[:2]
    cands = np.vstack([here[None], ideal + offs])  # (N, 2) r, f centres
    lo, hi = cands - half[:2], cands + half[:2]
    h0, _ = geo.rest_height(geo.moved(T, ideal), geo.shifted(pose, np.r_[ideal - here, 0.0]))
    ok = np.ones(len(cands), dtype=bool)
    S = geo.boxes[geo.support] if geo.support is not None else None
    if S is not None:
        ok &= (lo[:, 0] >= S[0, 0]) & (hi[:, 0] <= S[0, 1]) & (lo[:, 1] >= S[1, 0]) & (hi[:, 1] <= S[1, 1])
    inside = any(r.kind == "inside" for r in geo.goal.relations)
    for n in geo.others:
        mode = geo.allowed.get(n)
        if mode == "skip":
            continue
        O = geo.boxes[n]
        over_rf = np.minimum(hi, O[:2, 1]) - np.maximum(lo, O[:2, 0])  # (N, 2)
        over_u = min(h0 + 2 * half[2], O[2, 1]) - max(h0, O[2, 0])
        depth = np.minimum(over_rf.min(axis=1), over_u)
        ok &= depth <= (geo.tol_pen if mode == "touch" else -geo.clear) if not inside else True
    for k in (1.0, 0.25):
        likely = ok.copy()
        for rel in geo.goal.relations:
            likely &= relation_mask(geo, rel, cands, half, k)
        for i in np.flatnonzero(likely)[:1500]:  # nearest first; bounds the time per answer
            c = cands[i]
            cand = geo.moved(T, c)
            cand_pose = geo.shifted(pose, np.r_[c - here, 0.0])
            h = geo.rest_height(cand, cand_pose)[0] if inside else h0
            cand[2] = [h, h + 2 * half[2]]
            cand_pose = geo.shifted(pose, np.r_[c - here, h - T[2, 0]])
            if inside and geo.collisions(cand, strict=True):
                continue
            if all(relation_check(geo, r, cand, cand_pose, k).ok for r in geo.goal.relations):
                return cand.mean(axis=1), True
    free = np.flatnonzero(ok)
    free = free[free > 0]
    if len(free):  # nothing meets the relation: the free spot nearest the ideal one
        c = cands[free[0]]
    elif S is not None:  # nothing is free: the ideal spot, pulled back onto the support
        c = np.clip(ideal, S[:2, 0] + half[:2], np.maximum(S[:2, 1] - half[:2], S[:2, 0] + half[:2]))
    else:
        c = ideal
    return np.r_[c, h0 + half[2]], False


def ideal_center(geo: SceneGeometry, T: np.ndarray) -> np.ndarray:
    """(2,) r, f the first relation asks for, given the (rotated) target box ``T``."""
    c = T.mean(axis=1)[:2]
    half = (T[:, 1] - T[:, 0]) / 2
    if not geo.goal.relations:
        return c
    rel = geo.goal.relations[0]
    if rel.kind in ("left", "right", "front", "back"):
        R = geo.boxes[rel.refs[0]]
        i, sign = SIDES[rel.kind]
        out = R[:2].mean(axis=1).copy()
        out[i] = (R[i, 1] + geo.gap + half[i]) if sign > 0 else (R[i, 0] - geo.gap - half[i])
        return out
    if rel.kind in ("on", "inside"):
        return geo.boxes[rel.refs[0]][:2].mean(axis=1)
    if rel.kind == "between":
        return np.mean([geo.boxes[r].mean(axis=1)[:2] for r in rel.refs], axis=0)
    if rel.kind == "center":
        return center_goal(geo, rel)[0]
    return c  # pour: handled by pour_center


def pour_center(geo: SceneGeometry, T: np.ndarray, pose: np.ndarray, ref: str) -> np.ndarray:
    """(2,) r, f that puts the spout tip halfway between the cup's centre and its near rim."""
    R = geo.boxes[ref]
    cup = R[:2].mean(axis=1)
    side = geo.boxes[geo.target].mean(axis=1)[:2] - cup
    side = side / np.linalg.norm(side) if np.linalg.norm(side) > 1e-9 else np.array([1.0, 0.0])
    reach = float(np.abs(side) @ ((R[:2, 1] - R[:2, 0]) / 2))
    tip_off = geo.tip(pose)[:2] - T.mean(axis=1)[:2]
    return cup + side * 0.5 * reach - tip_off
