"""The heuristic evaluator's geometric checks, each with the words that explain it.

Every parsed relation (with a small margin), every orientation constraint within
``angle_tolerance_deg`` (20 degrees, stricter than the benchmark's 45), no AABB
interpenetration beyond a few millimetres, the AABB bottom resting on its support (not
floating, not sunk) and not hanging over the table edge.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vlmpose_core.agents.heuristic.geometry import SceneGeometry
from vlmpose_core.agents.heuristic.instructions import InstructionError, Relation
from vlmpose_core.agents.heuristic.orientation import constraints, orientation_errors

SIDES = {"left": (0, -1), "right": (0, 1), "front": (1, 1), "back": (1, -1)}
"""Side relation -> (index of the (right, front) coordinate, sign)."""


@dataclass
class Check:
    ok: bool
    text: str


def evaluator_checks(geo: SceneGeometry) -> list[Check]:
    """Every check the evaluator reports, in order: relations, orientation, contacts, support edge."""
    pose = geo.poses[geo.target]
    T = geo.boxes[geo.target]
    out = [relation_check(geo, rel, T, pose) for rel in geo.goal.relations]
    cons = constraints(geo)
    if cons:
        err = orientation_errors(geo, cons, np.eye(3)[None])[0]
        tol = geo.agent.angle_tolerance_deg
        for c, e in zip(cons, err):
            out.append(Check(bool(e <= tol), f"{c.label}: {'yes' if e <= tol else 'no'} ({e:.0f} degrees off, "
                                             f"allowed {tol:.0f})"))
    hits = geo.collisions(T, strict=False)
    out.append(Check(not hits, "no interpenetration" if not hits else
                     f"it interpenetrates the {', '.join(hits)}"))
    h, what = geo.rest_height(T, pose)
    d = T[2, 0] - h
    ok = abs(d) <= geo.tol_rest
    state = "resting" if ok else ("floating" if d > 0 else "sunk")
    out.append(Check(ok, f"{state} on {what} ({d * 100:+.1f} cm)"))
    if geo.support is not None and not any(r.kind in ("on", "inside") and not geo.scene[r.refs[0]].scenery
                                           for r in geo.goal.relations):
        S = geo.boxes[geo.support]
        over = float(max(np.max(S[:2, 0] - T[:2, 0]), np.max(T[:2, 1] - S[:2, 1]), 0.0))
        if over > geo.tol_pen:
            out.append(Check(False, f"hangs {over * 100:.1f} cm over the edge of the {geo.support}"))
    return out


def relation_check(geo: SceneGeometry, rel: Relation, T: np.ndarray, pose: np.ndarray, k: float = 0.0) -> Check:
    """Is ``rel`` satisfied by target box ``T`` (at ``pose``)?

    ``k`` in [0, 1] tightens the thresholds from the evaluator's (0) to the full margin the
    placement aims for (1), so a placed target passes the evaluator with room to spare.
    The horizontal tests are :func:`relation_mask`'s; this adds heights and the words."""
    c = T.mean(axis=1)
    half = (T[:, 1] - T[:, 0]) / 2
    ok = bool(relation_mask(geo, rel, c[None, :2], half, k)[0])
    R = geo.boxes[rel.refs[0]] if rel.refs else None
    if rel.kind in ("left", "right", "front", "back"):
        i, sign = SIDES[rel.kind]
        sep = T[i, 0] - R[i, 1] if sign > 0 else R[i, 0] - T[i, 1]
        lateral = abs(c[1 - i] - R[1 - i].mean())
        word = {"left": "left of", "right": "right of", "front": "in front of", "back": "behind"}[rel.kind]
        return Check(ok, f"{word} the {rel.refs[0]}: {'yes' if ok else 'no'} (clearance {sep * 100:.1f} cm, "
                         f"sideways offset {lateral * 100:.1f} cm)")
    if rel.kind in ("on", "inside"):
        off = np.abs(c[:2] - R[:2].mean(axis=1)) / np.maximum((R[:2, 1] - R[:2, 0]) / 2, 1e-9)
        if rel.kind == "on":
            ok = ok and abs(T[2, 0] - R[2, 1]) <= geo.tol_rest
            return Check(ok, f"on top of the {rel.refs[0]}: {'yes' if ok else 'no'} (bottom "
                             f"{(T[2, 0] - R[2, 1]) * 100:+.1f} cm from its top, centre offset {off.max():.0%} of its half-size)")
        ok = ok and R[2, 0] - geo.tol_pen <= T[2, 0] <= R[2, 1] - 0.1 * (R[2, 1] - R[2, 0])
        return Check(ok, f"inside the {rel.refs[0]}: {'yes' if ok else 'no'} (bottom "
                         f"{(T[2, 0] - R[2, 0]) * 100:.1f} cm above its base, centre offset {off.max():.0%} of its half-size)")
    if rel.kind == "between":
        a, b = (geo.boxes[r].mean(axis=1)[:2] for r in rel.refs)
        d = b - a
        s = float((c[:2] - a) @ d) / max(float(d @ d), 1e-12)
        lateral = float(np.linalg.norm(c[:2] - a - s * d))
        return Check(ok, f"between the {rel.refs[0]} and the {rel.refs[1]}: {'yes' if ok else 'no'} "
                         f"({s:.0%} of the way, {lateral * 100:.1f} cm off the line)")
    if rel.kind == "center":
        centre, tol, what = center_goal(geo, rel)
        dist = float(np.linalg.norm(c[:2] - centre))
        return Check(ok, f"in the center of {what}: {'yes' if ok else 'no'} ({dist * 100:.1f} cm from it, "
                         f"allowed {tol * 100:.1f} cm)")
    # pour: the spout tip is over the cup and not below its rim
    tip = geo.tip(pose)
    off = np.abs(tip[:2] - R[:2].mean(axis=1)) / np.maximum((R[:2, 1] - R[:2, 0]) / 2, 1e-9)
    ok = bool(off.max() <= 1.0 - 0.3 * k and tip[2] >= R[2, 1] - geo.tol_rest)
    return Check(ok, f"spout over the {rel.refs[0]}: {'yes' if ok else 'no'} (tip {off.max():.0%} of its "
                     f"half-size from its centre, {(tip[2] - R[2, 1]) * 100:+.1f} cm above its rim)")


def relation_mask(geo: SceneGeometry, rel: Relation, cands: np.ndarray, half: np.ndarray, k: float) -> np.ndarray:
    """(N,) bool: candidate centres (N, 2) that pass the horizontal part of :func:`relation_check`
    at margin ``k`` (a vectorised prefilter; the full check still runs on the chosen spot)."""
    def lim(loose: float, tight: float) -> float:
        return loose + k * (tight - loose)

    if rel.kind in ("left", "right", "front", "back"):
        R = geo.boxes[rel.refs[0]]
        i, sign = SIDES[rel.kind]
        j = 1 - i
        sep = (cands[:, i] - half[i] - R[i, 1]) if sign > 0 else (R[i, 0] - cands[:, i] - half[i])
        lat_max = ((R[j, 1] - R[j, 0]) / 2 + half[j]) * lim(1.0, 0.5)
        return (sep >= lim(-geo.tol_pen, 0.5 * geo.gap)) & (np.abs(cands[:, j] - R[j].mean()) <= lat_max)
    if rel.kind in ("on", "inside"):
        R = geo.boxes[rel.refs[0]]
        if rel.kind == "inside":
            shrink = lim(0.75, 0.4)
        else:  # anywhere on the table will do
            shrink = 0.9 if geo.scene[rel.refs[0]].scenery else lim(0.9, 0.5)
        off = np.abs(cands - R[:2].mean(axis=1)) / np.maximum((R[:2, 1] - R[:2, 0]) / 2, 1e-9)
        return off.max(axis=1) <= shrink
    if rel.kind == "between":
        a, b = (geo.boxes[r].mean(axis=1)[:2] for r in rel.refs)
        d = b - a
        dd = max(float(d @ d), 1e-12)
        t = (cands - a) @ d / dd
        lateral = np.linalg.norm(cands - a - t[:, None] * d, axis=1)
        return (t >= lim(0.25, 0.4)) & (t <= lim(0.75, 0.6)) & (lateral <= lim(0.25, 0.1) * np.sqrt(dd))
    if rel.kind == "center":
        centre, tol, _ = center_goal(geo, rel)
        return np.linalg.norm(cands - centre, axis=1) <= lim(1.0, 0.5) * tol
    return np.ones(len(cands), dtype=bool)


def center_goal(geo: SceneGeometry, rel: Relation) -> tuple[np.ndarray, float, str]:
    """(r, f) centre the target should reach, the allowed distance (m), and words for it."""
    refs = list(rel.refs) or [n for n in geo.others if n != geo.target]
    if not refs:
        raise InstructionError("cannot interpret the instruction: 'center' needs other objects to be in the middle of")
    scenery = [r for r in refs if geo.scene[r].scenery]
    if scenery:
        b = geo.boxes[scenery[0]]
        return b[:2].mean(axis=1), max(1.5 * geo.L, 0.1 * float(np.min(b[:2, 1] - b[:2, 0]))), f"the {scenery[0]}"
    pts = np.stack([geo.boxes[r].mean(axis=1)[:2] for r in refs])
    centre = pts.mean(axis=0)
    spread = float(np.linalg.norm(pts - centre, axis=1).max())
    what = f"the {', '.join(rel.refs)}" if rel.refs else "the other objects"
    return centre, max(1.5 * geo.L, 0.25 * spread), what
