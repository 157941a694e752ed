"""The geometric checks of a scene state against a parsed goal, each with its measurements and words.

Every parsed relation (with a small margin), every orientation constraint within the geometry's
``angle_tolerance_deg`` (20 degrees, stricter than the benchmark's 45), no AABB interpenetration
beyond a few millimetres, the AABB bottom resting on its support (not floating, not sunk) and not
hanging over the table edge. Each :class:`Check` also says how far the state is from passing
(``shortfall``: metres, degrees for an orientation), which :mod:`.state` sums into a distance.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from vlmpose_core.truth.geometry import SceneGeometry
from vlmpose_core.truth.instructions import InstructionError, Relation
from vlmpose_core.truth.strictness import (
    BETWEEN_FROM,
    BETWEEN_OFF_LINE,
    BETWEEN_TO,
    CENTER_L,
    INSIDE_BELOW_TOP,
    INSIDE_FOOTPRINT,
    ON_FOOTPRINT,
)
from vlmpose_core.truth.orientation import constraints, orientation_errors

SIDES = {"left": (0, -1), "right": (0, 1), "front": (1, 1), "back": (1, -1)}
"""Side relation -> (index of the (right, front) coordinate, sign)."""

CheckKind = Literal["relation", "orientation", "contact", "support", "edge"]


@dataclass
class Check:
    """One check: passed?, the words that explain it, and what was measured.

    kind : what is checked; name : the constraint in a few words (``left of the plate``).
    shortfall : how far from passing (metres; degrees for an orientation; 0 when it passes).
    values : the measurements by name, metres (``*_m``) or degrees (``*_deg``).
    objects : the other objects it concerns (for a contact: the ones interpenetrated).
    """

    ok: bool
    text: str
    kind: CheckKind = "relation"
    name: str = ""
    shortfall: float = 0.0
    values: dict[str, float] = field(default_factory=dict)
    objects: tuple[str, ...] = ()


def _short(ok: bool, *gaps: float) -> float:
    """The shortfall of a check from its gaps (each > 0 where a limit is missed); never 0 when it fails."""
    return 0.0 if ok else max(float(sum(max(g, 0.0) for g in gaps)), 1e-6)


def evaluator_checks(geo: SceneGeometry) -> list[Check]:
    """Every check the evaluator reports, in order: relations, orientation, contacts, support edge."""
    pose = geo.poses[geo.target]
    T = geo.boxes[geo.target]
    out = [relation_check(geo, rel, T, pose) for rel in geo.goal.relations]
    cons = constraints(geo)
    if cons:
        err = orientation_errors(geo, cons, np.eye(3)[None])[0]
        tol = geo.angle_tolerance_deg
        for c, e in zip(cons, err):
            ok = bool(e <= tol)
            out.append(
                Check(
                    ok,
                    f"{c.label}: {'yes' if ok else 'no'} ({e:.0f} degrees off, allowed {tol:.0f})",
                    "orientation",
                    c.label,
                    _short(ok, float(e) - tol),
                    {"error_deg": float(e)},
                )
            )
    depths = geo.penetrations(T)
    hits = geo.collisions(T, strict=False)
    deepest = max((depths[n] for n in hits), default=max(depths.values(), default=0.0))
    out.append(
        Check(
            not hits,
            "no interpenetration" if not hits else f"it interpenetrates the {', '.join(hits)}",
            "contact",
            "no interpenetration",
            _short(not hits, deepest - geo.tol_pen),
            {"depth_m": max(deepest, 0.0)},
            tuple(hits),
        )
    )
    h, what = geo.rest_height(T, pose)
    d = T[2, 0] - h
    ok = bool(abs(d) <= geo.tol_rest)
    state = "resting" if ok else ("floating" if d > 0 else "sunk")
    out.append(
        Check(
            ok,
            f"{state} on {what} ({d * 100:+.1f} cm)",
            "support",
            state,
            _short(ok, abs(d) - geo.tol_rest),
            {"height_m": float(d)},
            (what,),
        )
    )
    if geo.support is not None and not any(
        r.kind in ("on", "inside") and not geo.scene[r.refs[0]].scenery for r in geo.goal.relations
    ):
        S = geo.boxes[geo.support]
        over = float(max(np.max(S[:2, 0] - T[:2, 0]), np.max(T[:2, 1] - S[:2, 1]), 0.0))
        if over > geo.tol_pen:
            out.append(
                Check(
                    False,
                    f"hangs {over * 100:.1f} cm over the edge of the {geo.support}",
                    "edge",
                    f"over the edge of the {geo.support}",
                    _short(False, over - geo.tol_pen),
                    {"overhang_m": over},
                    (geo.support,),
                )
            )
    return out


_ONE_REF = "every relation but center and between names its one reference (the parser always gives it)"


def relation_check(geo: SceneGeometry, rel: Relation, T: np.ndarray, pose: np.ndarray, k: float = 0.0) -> Check:
    """Is ``rel`` satisfied by target box ``T`` (at ``pose``)?

    ``k`` in [0, 1] tightens the thresholds from the evaluator's (0) to the full margin the
    placement aims for (1), so a placed target passes the evaluator with room to spare.
    The horizontal tests are :func:`relation_mask`'s; this adds heights, the shortfall and the words."""

    def lim(loose: float, tight: float) -> float:
        return loose + k * (tight - loose)

    c = T.mean(axis=1)
    half = (T[:, 1] - T[:, 0]) / 2
    ok = bool(relation_mask(geo, rel, c[None, :2], half, k)[0])
    R = geo.boxes[rel.refs[0]] if rel.refs else None
    name = rel.describe()
    if rel.kind in ("left", "right", "front", "back"):
        i, sign = SIDES[rel.kind]
        j = 1 - i
        assert R is not None, _ONE_REF
        sep = T[i, 0] - R[i, 1] if sign > 0 else R[i, 0] - T[i, 1]
        lateral = abs(c[j] - R[j].mean())
        lat_max = ((R[j, 1] - R[j, 0]) / 2 + half[j]) * lim(1.0, 0.5)
        word = {"left": "left of", "right": "right of", "front": "in front of", "back": "behind"}[rel.kind]
        return Check(
            ok,
            f"{word} the {rel.refs[0]}: {'yes' if ok else 'no'} (clearance {sep * 100:.1f} cm, "
            f"sideways offset {lateral * 100:.1f} cm)",
            "relation",
            name,
            _short(ok, lim(-geo.tol_pen, 0.5 * geo.gap) - sep, lateral - lat_max),
            {"clearance_m": float(sep), "offset_m": float(lateral)},
            rel.refs,
        )
    if rel.kind in ("on", "inside"):
        assert R is not None, _ONE_REF
        size = np.maximum((R[:2, 1] - R[:2, 0]) / 2, 1e-9)
        off = np.abs(c[:2] - R[:2].mean(axis=1)) / size
        if rel.kind == "inside":
            shrink = lim(INSIDE_FOOTPRINT, 0.4)
        else:
            shrink = ON_FOOTPRINT if geo.scene[rel.refs[0]].scenery else lim(ON_FOOTPRINT, 0.5)
        beyond = float(np.max((off - shrink) * size))  # metres outside the allowed footprint
        if rel.kind == "on":
            height = float(T[2, 0] - R[2, 1])
            ok = ok and abs(height) <= geo.tol_rest
            return Check(
                ok,
                f"on top of the {rel.refs[0]}: {'yes' if ok else 'no'} (bottom "
                f"{height * 100:+.1f} cm from its top, centre offset {off.max():.0%} of its half-size)",
                "relation",
                name,
                _short(ok, beyond, abs(height) - geo.tol_rest),
                {"height_m": height, "offset_ratio": float(off.max())},
                rel.refs,
            )
        low, high = R[2, 0] - geo.tol_pen, R[2, 1] - INSIDE_BELOW_TOP * (R[2, 1] - R[2, 0])
        ok = ok and low <= T[2, 0] <= high
        return Check(
            ok,
            f"inside the {rel.refs[0]}: {'yes' if ok else 'no'} (bottom "
            f"{(T[2, 0] - R[2, 0]) * 100:.1f} cm above its base, centre offset {off.max():.0%} of its half-size)",
            "relation",
            name,
            _short(ok, beyond, low - T[2, 0], T[2, 0] - high),
            {"height_m": float(T[2, 0] - R[2, 0]), "offset_ratio": float(off.max())},
            rel.refs,
        )
    if rel.kind == "between":
        a, b = (geo.boxes[r].mean(axis=1)[:2] for r in rel.refs)
        d = b - a
        s = float((c[:2] - a) @ d) / max(float(d @ d), 1e-12)
        lateral = float(np.linalg.norm(c[:2] - a - s * d))
        n = float(np.sqrt(d @ d))
        return Check(
            ok,
            f"between the {rel.refs[0]} and the {rel.refs[1]}: {'yes' if ok else 'no'} "
            f"({s:.0%} of the way, {lateral * 100:.1f} cm off the line)",
            "relation",
            name,
            _short(
                ok,
                (lim(BETWEEN_FROM, 0.4) - s) * n,
                (s - lim(BETWEEN_TO, 0.6)) * n,
                lateral - lim(BETWEEN_OFF_LINE, 0.1) * n,
            ),
            {"fraction": s, "offset_m": lateral},
            rel.refs,
        )
    if rel.kind == "center":
        centre, tol, what = center_goal(geo, rel)
        dist = float(np.linalg.norm(c[:2] - centre))
        return Check(
            ok,
            f"in the center of {what}: {'yes' if ok else 'no'} ({dist * 100:.1f} cm from it, "
            f"allowed {tol * 100:.1f} cm)",
            "relation",
            name,
            _short(ok, dist - lim(1.0, 0.5) * tol),
            {"distance_m": dist, "allowed_m": float(tol)},
            rel.refs,
        )
    # pour: the spout tip is over the cup and not below its rim
    tip = geo.tip(pose)
    assert R is not None, _ONE_REF
    size = np.maximum((R[:2, 1] - R[:2, 0]) / 2, 1e-9)
    off = np.abs(tip[:2] - R[:2].mean(axis=1)) / size
    above = float(tip[2] - R[2, 1])
    ok = bool(off.max() <= 1.0 - 0.3 * k and above >= -geo.tol_rest)
    return Check(
        ok,
        f"spout over the {rel.refs[0]}: {'yes' if ok else 'no'} (tip {off.max():.0%} of its "
        f"half-size from its centre, {above * 100:+.1f} cm above its rim)",
        "relation",
        name,
        _short(ok, float(np.max((off - (1.0 - 0.3 * k)) * size)), -geo.tol_rest - above),
        {"height_m": above, "offset_ratio": float(off.max())},
        rel.refs,
    )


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
            shrink = lim(INSIDE_FOOTPRINT, 0.4)
        else:  # anywhere on the table will do
            shrink = ON_FOOTPRINT if geo.scene[rel.refs[0]].scenery else lim(ON_FOOTPRINT, 0.5)
        off = np.abs(cands - R[:2].mean(axis=1)) / np.maximum((R[:2, 1] - R[:2, 0]) / 2, 1e-9)
        return off.max(axis=1) <= shrink
    if rel.kind == "between":
        a, b = (geo.boxes[r].mean(axis=1)[:2] for r in rel.refs)
        d = b - a
        dd = max(float(d @ d), 1e-12)
        t = (cands - a) @ d / dd
        lateral = np.linalg.norm(cands - a - t[:, None] * d, axis=1)
        return (
            (t >= lim(BETWEEN_FROM, 0.4))
            & (t <= lim(BETWEEN_TO, 0.6))
            & (lateral <= lim(BETWEEN_OFF_LINE, 0.1) * np.sqrt(dd))
        )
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
        return b[:2].mean(axis=1), max(CENTER_L * geo.L, 0.1 * float(np.min(b[:2, 1] - b[:2, 0]))), f"the {scenery[0]}"
    pts = np.stack([geo.boxes[r].mean(axis=1)[:2] for r in refs])
    centre = pts.mean(axis=0)
    spread = float(np.linalg.norm(pts - centre, axis=1).max())
    what = f"the {', '.join(rel.refs)}" if rel.refs else "the other objects"
    return centre, max(CENTER_L * geo.L, 0.25 * spread), what
