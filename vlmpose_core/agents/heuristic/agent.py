"""The ``heuristic`` built-in agent: a transparent rule-based player of every loop role.

It reads the instruction with :func:`vlmpose_core.agents.heuristic.instructions.parse_instruction` and the
scene geometry from the request's :class:`WorldState` (world AABBs, semantic axes carried
by the current poses, the cameras of the images) -- never the pixels. It answers in the
same wire format as a VLM, with a rationale that says it is a rule-based heuristic.

Geometry works in the frame's own words: every box is expressed in (right, front, up)
coordinates from :class:`WorldFrame`, so +y-up and +z-up scenes behave the same.

Evaluator: every parsed relation (with a small margin), every orientation constraint within
``angle_tolerance_deg`` (20 degrees, stricter than the benchmark's 45), no AABB
interpenetration beyond a few millimetres, the AABB bottom resting on its support (not
floating, not sunk) and not hanging over the table edge.

Proposer actions are bounded: the horizontal move is capped (``max_step_units`` axis
units, at least ``min_step_m`` metres; a move up to 1.5x the cap is made in one go) and one
world-axis rotation of at most ``max_angle_deg`` per action, chosen as the one that brings
the pose closest (geodesic angle) to the nearest orientation meeting every constraint, so
each action strictly improves and the loop never oscillates. The goal spot is the nearest
point of a grid around the relation's ideal spot that stays on the table, keeps clear of
the other objects and meets every relation; the up component always lands the target's
AABB bottom on its support (the table, the reference's top, a container's floor).
An instruction it cannot parse raises ``StepError("heuristic agent cannot interpret the
instruction: ...")`` from :meth:`HeuristicAgent.answer`, which the loop records as the stop reason.
The pose update the loop applies is DESIGN.md Eq. 5 (rotation about the centre of the
target's current world AABB, then translation L * t-hat in world axes), which this agent
simulates with :func:`vlmpose_core.geometry.pose.action_delta` before answering.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass

import numpy as np

from vlmpose_core.engine.answers import EulerProposal, Evaluation, Proposal, TargetSelection, ViewChoice
from vlmpose_core.errors import StepError
from vlmpose_core.agents.heuristic.instructions import Goal, InstructionError, Orientation, Relation, parse_instruction
from vlmpose_core.geometry.pose import action_delta, axis_length, rotation_about_axis
from vlmpose_core.engine.agent import AgentReply, AgentRequest, Attempt, register_agent
from vlmpose_core.agents.heuristic.views import best_view

TAG = "Rule-based heuristic agent (not a VLM)"
_SIDES = {"left": (0, -1), "right": (0, 1), "front": (1, 1), "back": (1, -1)}
"""Side relation -> (index of the (right, front) coordinate, sign)."""
AXES = ("x", "y", "z")


@register_agent("heuristic")
def make_heuristic(name: str = "heuristic", arg: str | None = None, **options) -> "HeuristicAgent":
    """Factory for ``--model heuristic``; loop options meant for VLMs (api_base, ...) are ignored."""
    keep = {k: options[k] for k in ("max_step_units", "min_step_m", "max_angle_deg", "angle_tolerance_deg")
            if k in options}
    return HeuristicAgent(name=name, **keep)


class HeuristicAgent:
    """Rule-based agent; see the module docstring. ``name`` is recorded as the model name."""

    def __init__(self, name: str = "heuristic", *, max_step_units: float = 8.0, min_step_m: float = 0.2,
                 max_angle_deg: float = 90.0, angle_tolerance_deg: float = 20.0) -> None:
        self.name = name
        self.max_step_units = float(max_step_units)
        self.min_step_m = float(min_step_m)
        self.max_angle_deg = float(max_angle_deg)
        self.angle_tolerance_deg = float(angle_tolerance_deg)

    def answer(self, request: AgentRequest) -> AgentReply:
        start = time.perf_counter()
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
        return AgentReply(answer=answer, raw=raw, model=self.name,
                          attempts=[Attempt(raw=raw, seconds=time.perf_counter() - start)])

    # ---- roles -------------------------------------------------------------------------

    def _goal(self, request: AgentRequest) -> Goal:
        st = request.state
        scene = st.scene
        parts = {o.name: list(o.semantic_axes) for o in scene.objects}
        return parse_instruction(st.instruction, scene.movable_names, scenery=[o.name for o in scene.objects if o.scenery],
                                 parts=parts, target=st.target)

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
            raise StepError(f"heuristic agent: the instruction moves '{goal.target}' but it has no label on the "
                            f"selection image (labelled: {', '.join(by_name) or 'nothing'})")
        related = [r for r in goal.related if r in by_name and r != goal.target]
        missing = [r for r in goal.related if r not in by_name]
        why = (f"{TAG}: the instruction moves the {goal.target} (label {by_name[goal.target]})"
               + (f" relative to {', '.join(f'the {r} (label {by_name[r]})' for r in related)}" if related else "")
               + f"; goal read as: {goal.describe()}."
               + (f" Not labelled on the image: {', '.join(missing)}." if missing else ""))
        return TargetSelection(target_label=by_name[goal.target], target_object=goal.target,
                               related_labels=[by_name[r] for r in related], related_objects=related, reasoning=why)

    def _evaluate(self, request: AgentRequest) -> Evaluation:
        geo = _Geometry(request, self._goal(request), self)
        checks = geo.checks()
        failing = [c for c in checks if not c.ok]
        number, _ = best_view(request, [geo.target, *geo.goal.related], geo.goal.relations)
        detail = "; ".join(c.text for c in checks)
        verdict = "all checks pass, so the instruction is satisfied." if not failing else \
            f"not satisfied yet: {failing[0].text}."
        why = f"{TAG}, geometric check of '{geo.goal.describe()}': {detail}. Verdict: {verdict}"
        return Evaluation(faithfulness="No" if failing else "Yes", image_number=number, reasoning=why)

    def _propose(self, request: AgentRequest) -> Proposal | EulerProposal:
        geo = _Geometry(request, self._goal(request), self)
        axis, angle, rot_note = geo.choose_rotation()
        t_units, move_note = geo.choose_translation(axis, angle)
        why = f"{TAG}: goal '{geo.goal.describe()}'. {move_note} {rot_note}".strip()
        t = tuple(float(round(v, 4)) for v in t_units)
        if request.kind == "proposer_euler":
            rot = [0.0, 0.0, 0.0]
            rot[AXES.index(axis)] = float(round(angle, 3))
            return EulerProposal(target_object=geo.target, reasoning=why, translation=t, rotation=tuple(rot))
        return Proposal(target_object=geo.target, reasoning=why, translation=t,
                        dominant_rotation_axis=axis, angle=float(round(angle, 3)))


# ---- geometry ---------------------------------------------------------------------------

@dataclass
class _Check:
    ok: bool
    text: str


@dataclass
class _Constraint:
    """A semantic axis ``local`` (object frame) that must align with ``world`` ("align") or be
    horizontal ("perp")."""

    label: str
    local: np.ndarray
    world: np.ndarray
    mode: str


class _Geometry:
    """Boxes in (right, front, up) coordinates and the checks/plans of one request."""

    def __init__(self, request: AgentRequest, goal: Goal, agent: HeuristicAgent) -> None:
        st = request.state
        self.agent, self.goal, self.scene, self.frame = agent, goal, st.scene, st.frame
        self.target = goal.target
        self.poses = {n: self.scene.pose_of(n, st.poses) for n in self.scene.names}
        self.A = np.stack([self.frame.right_vec, self.frame.front_vec, self.frame.up_vec])  # world -> (r, f, u)
        self.obj = self.scene[self.target]
        self.L = float(st.axis_length) if st.axis_length else axis_length(np.ptp(self.obj.world_aabb(), axis=0))
        self.tol_rest = max(0.004, 0.15 * self.L)
        self.tol_pen = max(0.003, 0.1 * self.L)
        self.gap = max(0.01, 0.5 * self.L)
        self.clear = max(0.004, 0.1 * self.L)
        self.others = [o.name for o in self.scene.objects if not o.scenery and o.name != self.target]
        self.boxes = {n: self.box(n) for n in self.scene.names}
        self.support = self._support()
        self.allowed = {r: "skip" for rel in goal.relations if rel.kind in ("inside", "pour") for r in rel.refs}
        self.allowed.update({r: "touch" for rel in goal.relations if rel.kind == "on" for r in rel.refs})
        if any(rel.kind == "pour" for rel in goal.relations) and "spout" not in self.obj.semantic_axes:
            raise InstructionError(f"cannot interpret the instruction: it asks to pour with the {self.target}, "
                                   f"which has no 'spout' axis in the scene metadata")

    # boxes: (3, 2) [[r_lo, r_hi], [f_lo, f_hi], [u_lo, u_hi]]
    def to_rfu(self, aabb: np.ndarray) -> np.ndarray:
        a, b = self.A @ aabb[0], self.A @ aabb[1]
        return np.stack([np.minimum(a, b), np.maximum(a, b)], axis=1)

    def box(self, name: str, pose: np.ndarray | None = None) -> np.ndarray:
        return self.to_rfu(self.scene[name].world_aabb(self.poses[name] if pose is None else pose))

    def _support(self) -> str | None:
        """The scenery object under the target now (highest top below its centre), if any."""
        t = self.boxes[self.target]
        c = t.mean(axis=1)
        best, top = None, -np.inf
        for o in self.scene.objects:
            if not o.scenery:
                continue
            b = self.boxes[o.name]
            if b[0, 0] <= c[0] <= b[0, 1] and b[1, 0] <= c[1] <= b[1, 1] and b[2, 1] <= t[2, 0] + 5 * self.tol_rest \
                    and b[2, 1] > top:
                best, top = o.name, b[2, 1]
        if best is None:  # off or below every support: the widest one (the table) brings it back
            area = {o.name: float(np.prod(np.ptp(self.boxes[o.name][:2], axis=1))) for o in self.scene.objects if o.scenery}
            best = max(area, key=area.get) if area else None
        return best

    def floor(self) -> float:
        if self.support is not None:
            return float(self.boxes[self.support][2, 1])
        return float(min(self.to_rfu(o.world_aabb())[2, 0] for o in self.scene.objects))

    def surface_under(self, ref: str, box: np.ndarray) -> float | None:
        """Highest surface height of ``ref`` under the footprint of ``box`` (vertical rays)."""
        o = self.scene[ref]
        pts = [(box[0].mean() + dr * (box[0, 1] - box[0, 0]) * 0.4, box[1].mean() + df * (box[1, 1] - box[1, 0]) * 0.4)
               for dr in (-1, 0, 1) for df in (-1, 0, 1)]
        q = np.asarray(pts)
        v = o.world_vertices(self.poses[ref]) @ self.A.T
        if o.kind != "mesh":
            inside = (v[:, 0] >= box[0, 0]) & (v[:, 0] <= box[0, 1]) & (v[:, 1] >= box[1, 0]) & (v[:, 1] <= box[1, 1])
            return float(v[inside, 2].max()) if inside.any() else None
        tri = v[np.asarray(o.mesh.faces)]  # (T, 3, 3) in r, f, u
        a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
        v0, v1 = (b - a)[:, :2], (c - a)[:, :2]
        den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
        good = np.abs(den) > 1e-12
        a, v0, v1, den, tri = a[good], v0[good], v1[good], den[good], tri[good]
        heights = []
        for p in q:
            w = p - a[:, :2]
            s = (w[:, 0] * v1[:, 1] - v1[:, 0] * w[:, 1]) / den
            t = (v0[:, 0] * w[:, 1] - w[:, 0] * v0[:, 1]) / den
            hit = (s >= -1e-9) & (t >= -1e-9) & (s + t <= 1 + 1e-9)
            if hit.any():
                h = tri[hit, 0, 2] + s[hit] * (tri[hit, 1, 2] - tri[hit, 0, 2]) + t[hit] * (tri[hit, 2, 2] - tri[hit, 0, 2])
                heights.append(float(h.max()))
        return max(heights) if heights else None

    # ---- orientation ------------------------------------------------------------------

    def up_local(self) -> np.ndarray:
        axes = self.obj.semantic_axes
        return np.asarray(axes["up"] if "up" in axes else self.frame.up_vec, dtype=float)

    def constraints(self) -> list[_Constraint]:
        up_w, out = self.frame.up_vec, []
        up_l = self.up_local()
        orientations = list(self.goal.orientations)
        for rel in self.goal.relations:
            if rel.kind == "pour" and not any(o.kind == "facing" and o.part == "spout" for o in orientations):
                orientations.append(Orientation("facing", part="spout", toward=rel.refs[0]))
        for rel in self.goal.relations:
            if rel.kind == "inside" and not orientations:
                long_axis = self._stand_for(rel.refs[0])
                if long_axis is not None:
                    out.append(_Constraint(f"long side up to fit the {rel.refs[0]}", long_axis, up_w, "align"))
        for o in orientations:
            if o.kind == "upright":
                out.append(_Constraint("upright", up_l, up_w, "align"))
            elif o.kind == "upside_down":
                out.append(_Constraint("upside down", up_l, -up_w, "align"))
            elif o.kind == "lying":
                out.append(_Constraint("lying flat", up_l, up_w, "perp"))
            else:
                part_l = np.asarray(self.obj.semantic_axes[o.part], dtype=float)
                part_l = part_l / np.linalg.norm(part_l)
                if o.toward is not None:
                    d = self._toward(o.toward)
                    label = f"{o.part} toward the {o.toward}"
                else:
                    d, label = self.frame.direction(o.direction), f"{o.part} facing {o.direction}"
                horizontal = abs(float(d @ up_w)) < 1e-6
                if horizontal and abs(float(part_l @ up_l)) < 0.95 and o.part != "up":
                    # the part's heading in the object's own horizontal plane, kept upright
                    flat = part_l - (part_l @ up_l) / (up_l @ up_l) * up_l
                    out.append(_Constraint(label, flat / np.linalg.norm(flat), d, "align"))
                    out.append(_Constraint("kept upright", up_l, up_w, "align"))
                else:
                    out.append(_Constraint(label, part_l, d, "align"))
        return out

    def _stand_for(self, ref: str) -> np.ndarray | None:
        """Object-frame longest axis (signed to point up now) when the target is too wide to fit
        into ``ref`` lying as it is; None when it fits."""
        T, R = self.boxes[self.target], self.boxes[ref]
        if np.max(T[:2, 1] - T[:2, 0]) <= 0.9 * np.min(R[:2, 1] - R[:2, 0]):
            return None
        ext = np.ptp(self.obj.local_vertices(), axis=0)
        e = np.eye(3)[int(np.argmax(ext))]
        Rp = self.poses[self.target][:3, :3]
        return e if (Rp @ e) @ self.frame.up_vec >= 0 else -e

    def _toward(self, ref: str) -> np.ndarray:
        d = (self.boxes[ref].mean(axis=1) - self.boxes[self.target].mean(axis=1))
        d[2] = 0.0
        if np.linalg.norm(d) < 1e-9:
            d = np.array([1.0, 0.0, 0.0])
        return self.A.T @ (d / np.linalg.norm(d))

    def _errors(self, cons: list[_Constraint], R_world: np.ndarray) -> np.ndarray:
        """(K, C) angle errors in degrees for K candidate world rotations (K, 3, 3) applied to the current pose."""
        Rp = self.poses[self.target][:3, :3]
        up = self.frame.up_vec
        out = np.zeros((R_world.shape[0], len(cons)))
        for j, c in enumerate(cons):
            v = R_world @ (Rp @ c.local)  # (K, 3)
            v = v / np.linalg.norm(v, axis=1, keepdims=True)
            if c.mode == "align":
                out[:, j] = np.degrees(np.arccos(np.clip(v @ c.world, -1, 1)))
            else:  # perp: horizontal
                out[:, j] = np.abs(np.degrees(np.arcsin(np.clip(v @ up, -1, 1))))
        return out

    def goal_rotation(self, cons: list[_Constraint]) -> np.ndarray:
        """(3, 3) world rotation from the current pose to the nearest orientation meeting ``cons``."""
        Rp = self.poses[self.target][:3, :3]
        up = self.frame.up_vec
        src, dst, w = [], [], []
        for c in cons:
            a = Rp @ c.local
            a = a / np.linalg.norm(a)
            if c.mode == "perp":
                h = a - (a @ up) * up
                # lie along the projection of the current up; from standing, lie across a front/back relation
                across = any(r.kind in ("front", "back") for r in self.goal.relations)
                fallback = self.frame.right_vec if across else self.frame.front_vec
                b = h / np.linalg.norm(h) if np.linalg.norm(h) > 0.2 else fallback
            else:
                b = c.world
            src.append(a), dst.append(b), w.append(0.5 if c.label == "kept upright" else 1.0)
        src, dst = np.asarray(src), np.asarray(dst)
        if len(cons) > 1 and np.linalg.matrix_rank(src, tol=1e-3) > 1:
            H = (src * np.asarray(w)[:, None]).T @ dst
            U, _, Vt = np.linalg.svd(H)
            D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
            return Vt.T @ D @ U.T
        first = next((i for i, c in enumerate(cons) if c.mode == "align"), 0)  # an exact direction beats 'horizontal'
        return _minimal_rotation(src[first], dst[first], up)

    def choose_rotation(self) -> tuple[str, float, str]:
        """Single world-axis rotation (capped) that brings the pose closest to the goal orientation
        -> (axis, degrees, rationale sentence). Always strictly closer, so the loop never oscillates."""
        cons = self.constraints()
        up_name = AXES[self.frame.up_axis_index]
        if not cons:
            return up_name, 0.0, "No rotation is asked for."
        now = self._errors(cons, np.eye(3)[None])[0]
        if now.max() < 1.0:
            return up_name, 0.0, "Orientation already matches (" + _fmt_errors(cons, now) + "); no rotation."
        goal = self.goal_rotation(cons)
        cap = self.agent.max_angle_deg
        best = (_angle_between(goal, np.eye(3)), up_name, 0.0)
        for axis in AXES:
            angles = np.arange(-cap, cap + 1e-9, 1.0)
            for _ in range(2):
                Rs = np.stack([rotation_about_axis(axis, a) for a in angles])
                cost = np.array([_angle_between(goal, R) for R in Rs]) + np.abs(angles) * 1e-4
                k = int(np.argmin(cost))
                if cost[k] < best[0] - 0.25:
                    best = (float(cost[k]), axis, float(angles[k]))
                angles = np.linspace(max(-cap, angles[k] - 1.0), min(cap, angles[k] + 1.0), 41)
        _, axis, angle = best
        if angle == 0.0:
            return up_name, 0.0, "No single-axis rotation improves the orientation (" + _fmt_errors(cons, now) + ")."
        after = self._errors(cons, rotation_about_axis(axis, angle)[None])[0]
        return axis, angle, (f"Rotating {angle:+.0f} degrees about world {axis} (right-hand rule): "
                             f"{_fmt_errors(cons, now)} -> {_fmt_errors(cons, after)}.")

    # ---- relations --------------------------------------------------------------------

    def relation_check(self, rel: Relation, T: np.ndarray, pose: np.ndarray, k: float = 0.0) -> _Check:
        """Is ``rel`` satisfied by target box ``T`` (at ``pose``)?

        ``k`` in [0, 1] tightens the thresholds from the evaluator's (0) to the full margin the
        placement aims for (1), so a placed target passes the evaluator with room to spare.
        The horizontal tests are :meth:`_relation_mask`'s; this adds heights and the words."""
        c = T.mean(axis=1)
        half = (T[:, 1] - T[:, 0]) / 2
        ok = bool(self._relation_mask(rel, c[None, :2], half, k)[0])
        R = self.boxes[rel.refs[0]] if rel.refs else None
        if rel.kind in ("left", "right", "front", "back"):
            i, sign = _SIDES[rel.kind]
            sep = T[i, 0] - R[i, 1] if sign > 0 else R[i, 0] - T[i, 1]
            lateral = abs(c[1 - i] - R[1 - i].mean())
            word = {"left": "left of", "right": "right of", "front": "in front of", "back": "behind"}[rel.kind]
            return _Check(ok, f"{word} the {rel.refs[0]}: {'yes' if ok else 'no'} (clearance {sep * 100:.1f} cm, "
                              f"sideways offset {lateral * 100:.1f} cm)")
        if rel.kind in ("on", "inside"):
            off = np.abs(c[:2] - R[:2].mean(axis=1)) / np.maximum((R[:2, 1] - R[:2, 0]) / 2, 1e-9)
            if rel.kind == "on":
                ok = ok and abs(T[2, 0] - R[2, 1]) <= self.tol_rest
                return _Check(ok, f"on top of the {rel.refs[0]}: {'yes' if ok else 'no'} (bottom "
                                  f"{(T[2, 0] - R[2, 1]) * 100:+.1f} cm from its top, centre offset {off.max():.0%} of its half-size)")
            ok = ok and R[2, 0] - self.tol_pen <= T[2, 0] <= R[2, 1] - 0.1 * (R[2, 1] - R[2, 0])
            return _Check(ok, f"inside the {rel.refs[0]}: {'yes' if ok else 'no'} (bottom "
                              f"{(T[2, 0] - R[2, 0]) * 100:.1f} cm above its base, centre offset {off.max():.0%} of its half-size)")
        if rel.kind == "between":
            a, b = (self.boxes[r].mean(axis=1)[:2] for r in rel.refs)
            d = b - a
            s = float((c[:2] - a) @ d) / max(float(d @ d), 1e-12)
            lateral = float(np.linalg.norm(c[:2] - a - s * d))
            return _Check(ok, f"between the {rel.refs[0]} and the {rel.refs[1]}: {'yes' if ok else 'no'} "
                              f"({s:.0%} of the way, {lateral * 100:.1f} cm off the line)")
        if rel.kind == "center":
            centre, tol, what = self.center_goal(rel)
            dist = float(np.linalg.norm(c[:2] - centre))
            return _Check(ok, f"in the center of {what}: {'yes' if ok else 'no'} ({dist * 100:.1f} cm from it, "
                              f"allowed {tol * 100:.1f} cm)")
        # pour: the spout tip is over the cup and not below its rim
        tip = self.tip(pose)
        off = np.abs(tip[:2] - R[:2].mean(axis=1)) / np.maximum((R[:2, 1] - R[:2, 0]) / 2, 1e-9)
        ok = bool(off.max() <= 1.0 - 0.3 * k and tip[2] >= R[2, 1] - self.tol_rest)
        return _Check(ok, f"spout over the {rel.refs[0]}: {'yes' if ok else 'no'} (tip {off.max():.0%} of its "
                          f"half-size from its centre, {(tip[2] - R[2, 1]) * 100:+.1f} cm above its rim)")

    def tip(self, pose: np.ndarray) -> np.ndarray:
        """(3,) r, f, u of the target vertex farthest along its spout axis at ``pose``."""
        v = self.obj.world_vertices(pose) @ self.A.T
        s = self.A @ self.obj.world_axis("spout", pose)
        return v[int(np.argmax(v @ s))]

    def center_goal(self, rel: Relation) -> tuple[np.ndarray, float, str]:
        """(r, f) centre the target should reach, the allowed distance (m), and words for it."""
        refs = list(rel.refs) or [n for n in self.others if n != self.target]
        if not refs:
            raise InstructionError("cannot interpret the instruction: 'center' needs other objects to be in the middle of")
        scenery = [r for r in refs if self.scene[r].scenery]
        if scenery:
            b = self.boxes[scenery[0]]
            return b[:2].mean(axis=1), max(1.5 * self.L, 0.1 * float(np.min(b[:2, 1] - b[:2, 0]))), f"the {scenery[0]}"
        pts = np.stack([self.boxes[r].mean(axis=1)[:2] for r in refs])
        centre = pts.mean(axis=0)
        spread = float(np.linalg.norm(pts - centre, axis=1).max())
        what = f"the {', '.join(rel.refs)}" if rel.refs else "the other objects"
        return centre, max(1.5 * self.L, 0.25 * spread), what

    def collisions(self, T: np.ndarray, strict: bool) -> list[str]:
        """Names whose AABB the target box ``T`` interpenetrates (beyond tolerance; ``strict`` keeps clearance)."""
        hits = []
        for n in self.others:
            mode = self.allowed.get(n)
            if mode == "skip":
                continue
            O = self.boxes[n]
            overlap = np.minimum(T[:, 1], O[:, 1]) - np.maximum(T[:, 0], O[:, 0])
            if strict and mode != "touch":
                if overlap.min() > -self.clear:
                    hits.append(n)
            elif overlap.min() > self.tol_pen:
                hits.append(n)
        return hits

    def rest_height(self, T: np.ndarray, pose: np.ndarray) -> tuple[float, str]:
        """Height the target's AABB bottom should rest at for box ``T`` and what it rests on."""
        for rel in self.goal.relations:
            R = self.boxes[rel.refs[0]] if rel.refs else None
            c = T.mean(axis=1)
            over = R is not None and R[0, 0] <= c[0] <= R[0, 1] and R[1, 0] <= c[1] <= R[1, 1]
            if rel.kind in ("on", "inside") and not over:
                continue
            if rel.kind == "on":
                return float(self.boxes[rel.refs[0]][2, 1]), f"the top of the {rel.refs[0]}"
            if rel.kind == "inside":
                h = self.surface_under(rel.refs[0], T)
                R = self.boxes[rel.refs[0]]
                base = R[2, 0] + 0.1 * (R[2, 1] - R[2, 0])
                h = base if h is None else min(max(h, R[2, 0]), R[2, 1] - 0.15 * (R[2, 1] - R[2, 0]))
                return float(h), f"the inside of the {rel.refs[0]}"
            if rel.kind == "pour":
                floor = self.floor()
                tip_u = self.tip(pose)[2] - T[2, 0] + floor
                need = self.boxes[rel.refs[0]][2, 1] + self.tol_rest
                lift = max(0.0, need - tip_u)
                return floor + lift, ("the table" if lift == 0 else "held above the table so the spout clears the rim")
        return self.floor(), f"the {self.support}" if self.support else "the floor"

    def checks(self) -> list[_Check]:
        pose = self.poses[self.target]
        T = self.boxes[self.target]
        out = [self.relation_check(rel, T, pose) for rel in self.goal.relations]
        cons = self.constraints()
        if cons:
            err = self._errors(cons, np.eye(3)[None])[0]
            tol = self.agent.angle_tolerance_deg
            for c, e in zip(cons, err):
                out.append(_Check(bool(e <= tol), f"{c.label}: {'yes' if e <= tol else 'no'} ({e:.0f} degrees off, "
                                                  f"allowed {tol:.0f})"))
        hits = self.collisions(T, strict=False)
        out.append(_Check(not hits, "no interpenetration" if not hits else
                          f"it interpenetrates the {', '.join(hits)}"))
        h, what = self.rest_height(T, pose)
        d = T[2, 0] - h
        ok = abs(d) <= self.tol_rest
        state = "resting" if ok else ("floating" if d > 0 else "sunk")
        out.append(_Check(ok, f"{state} on {what} ({d * 100:+.1f} cm)"))
        if self.support is not None and not any(r.kind in ("on", "inside") and not self.scene[r.refs[0]].scenery
                                                    for r in self.goal.relations):
            S = self.boxes[self.support]
            over = float(max(np.max(S[:2, 0] - T[:2, 0]), np.max(T[:2, 1] - S[:2, 1]), 0.0))
            if over > self.tol_pen:
                out.append(_Check(False, f"hangs {over * 100:.1f} cm over the edge of the {self.support}"))
        return out

    # ---- translation ------------------------------------------------------------------

    def ideal_center(self, T: np.ndarray) -> np.ndarray:
        """(2,) r, f the first relation asks for, given the (rotated) target box ``T``."""
        c = T.mean(axis=1)[:2]
        half = (T[:, 1] - T[:, 0]) / 2
        if not self.goal.relations:
            return c
        rel = self.goal.relations[0]
        if rel.kind in ("left", "right", "front", "back"):
            R = self.boxes[rel.refs[0]]
            i, sign = _SIDES[rel.kind]
            out = R[:2].mean(axis=1).copy()
            out[i] = (R[i, 1] + self.gap + half[i]) if sign > 0 else (R[i, 0] - self.gap - half[i])
            return out
        if rel.kind in ("on", "inside"):
            return self.boxes[rel.refs[0]][:2].mean(axis=1)
        if rel.kind == "between":
            return np.mean([self.boxes[r].mean(axis=1)[:2] for r in rel.refs], axis=0)
        if rel.kind == "center":
            return self.center_goal(rel)[0]
        return c  # pour: handled by pour_center

    def pour_center(self, T: np.ndarray, pose: np.ndarray, ref: str) -> np.ndarray:
        """(2,) r, f that puts the spout tip halfway between the cup's centre and its near rim."""
        R = self.boxes[ref]
        cup = R[:2].mean(axis=1)
        side = self.boxes[self.target].mean(axis=1)[:2] - cup
        side = side / np.linalg.norm(side) if np.linalg.norm(side) > 1e-9 else np.array([1.0, 0.0])
        reach = float(np.abs(side) @ ((R[:2, 1] - R[:2, 0]) / 2))
        tip_off = self.tip(pose)[:2] - T.mean(axis=1)[:2]
        return cup + side * 0.5 * reach - tip_off

    def placement(self, T: np.ndarray, pose: np.ndarray) -> tuple[np.ndarray, bool]:
        """(3,) r, f, u box centre to move to, and whether it meets every check.

        Candidates: the current spot, then a grid around the ideal spot of the first relation,
        nearest first. A candidate must stay on the support, keep clear of every other object
        and satisfy every relation -- first with the full margin, then with a small one."""
        half = (T[:, 1] - T[:, 0]) / 2
        pour = [r for r in self.goal.relations if r.kind == "pour"]
        ideal = self.pour_center(T, pose, pour[0].refs[0]) if pour else self.ideal_center(T)
        step = max(0.1 * self.L, 0.005)
        rings = int(np.ceil(0.45 / step))
        g = np.arange(-rings, rings + 1)
        offs = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2) * step
        offs = offs[np.argsort(np.linalg.norm(offs, axis=1), kind="stable")]
        here = T.mean(axis=1)[:2]
        cands = np.vstack([here[None], ideal + offs])  # (N, 2) r, f centres
        lo, hi = cands - half[:2], cands + half[:2]
        h0, _ = self.rest_height(self._moved(T, ideal), self._shifted(pose, np.r_[ideal - here, 0.0]))
        ok = np.ones(len(cands), dtype=bool)
        S = self.boxes[self.support] if self.support is not None else None
        if S is not None:
            ok &= (lo[:, 0] >= S[0, 0]) & (hi[:, 0] <= S[0, 1]) & (lo[:, 1] >= S[1, 0]) & (hi[:, 1] <= S[1, 1])
        inside = any(r.kind == "inside" for r in self.goal.relations)
        for n in self.others:
            mode = self.allowed.get(n)
            if mode == "skip":
                continue
            O = self.boxes[n]
            over_rf = np.minimum(hi, O[:2, 1]) - np.maximum(lo, O[:2, 0])  # (N, 2)
            over_u = min(h0 + 2 * half[2], O[2, 1]) - max(h0, O[2, 0])
            depth = np.minimum(over_rf.min(axis=1), over_u)
            ok &= depth <= (self.tol_pen if mode == "touch" else -self.clear) if not inside else True
        for k in (1.0, 0.25):
            likely = ok.copy()
            for rel in self.goal.relations:
                likely &= self._relation_mask(rel, cands, half, k)
            for i in np.flatnonzero(likely)[:1500]:  # nearest first; bounds the time per answer
                c = cands[i]
                cand = self._moved(T, c)
                cand_pose = self._shifted(pose, np.r_[c - here, 0.0])
                h = self.rest_height(cand, cand_pose)[0] if inside else h0
                cand[2] = [h, h + 2 * half[2]]
                cand_pose = self._shifted(pose, np.r_[c - here, h - T[2, 0]])
                if inside and self.collisions(cand, strict=True):
                    continue
                if all(self.relation_check(r, cand, cand_pose, k).ok for r in self.goal.relations):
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

    def _relation_mask(self, rel: Relation, cands: np.ndarray, half: np.ndarray, k: float) -> np.ndarray:
        """(N,) bool: candidate centres (N, 2) that pass the horizontal part of :meth:`relation_check`
        at margin ``k`` (a vectorised prefilter; the full check still runs on the chosen spot)."""
        def lim(loose: float, tight: float) -> float:
            return loose + k * (tight - loose)

        if rel.kind in ("left", "right", "front", "back"):
            R = self.boxes[rel.refs[0]]
            i, sign = _SIDES[rel.kind]
            j = 1 - i
            sep = (cands[:, i] - half[i] - R[i, 1]) if sign > 0 else (R[i, 0] - cands[:, i] - half[i])
            lat_max = ((R[j, 1] - R[j, 0]) / 2 + half[j]) * lim(1.0, 0.5)
            return (sep >= lim(-self.tol_pen, 0.5 * self.gap)) & (np.abs(cands[:, j] - R[j].mean()) <= lat_max)
        if rel.kind in ("on", "inside"):
            R = self.boxes[rel.refs[0]]
            if rel.kind == "inside":
                shrink = lim(0.75, 0.4)
            else:  # anywhere on the table will do
                shrink = 0.9 if self.scene[rel.refs[0]].scenery else lim(0.9, 0.5)
            off = np.abs(cands - R[:2].mean(axis=1)) / np.maximum((R[:2, 1] - R[:2, 0]) / 2, 1e-9)
            return off.max(axis=1) <= shrink
        if rel.kind == "between":
            a, b = (self.boxes[r].mean(axis=1)[:2] for r in rel.refs)
            d = b - a
            dd = max(float(d @ d), 1e-12)
            t = (cands - a) @ d / dd
            lateral = np.linalg.norm(cands - a - t[:, None] * d, axis=1)
            return (t >= lim(0.25, 0.4)) & (t <= lim(0.75, 0.6)) & (lateral <= lim(0.25, 0.1) * np.sqrt(dd))
        if rel.kind == "center":
            centre, tol, _ = self.center_goal(rel)
            return np.linalg.norm(cands - centre, axis=1) <= lim(1.0, 0.5) * tol
        return np.ones(len(cands), dtype=bool)

    @staticmethod
    def _moved(T: np.ndarray, centre_rf: np.ndarray) -> np.ndarray:
        """Box ``T`` moved horizontally so its centre is at ``centre_rf`` (2,)."""
        out = T.copy()
        out[:2] += (np.asarray(centre_rf) - T[:2].mean(axis=1))[:, None]
        return out

    def _shifted(self, pose: np.ndarray, shift_rfu: np.ndarray) -> np.ndarray:
        out = np.array(pose, dtype=float)
        out[:3, 3] += self.A.T @ shift_rfu
        return out

    def choose_translation(self, axis: str, angle: float) -> tuple[np.ndarray, str]:
        """t-hat (world axis units) after the chosen rotation, capped, landing on the support."""
        pose = self.poses[self.target]
        b = self.scene[self.target].world_aabb(pose).mean(axis=0)
        rotated = action_delta(np.zeros(3), self.L, b, axis=axis, angle_deg=angle) @ pose
        T = self.box(self.target, rotated)
        rest = abs(T[2, 0] - self.rest_height(T, rotated)[0]) <= self.tol_rest
        if not self.goal.relations and rest and not self.collisions(T, strict=False):
            return np.zeros(3), "It stays where it is."
        goal, found = self.placement(T, rotated)
        move = goal - T.mean(axis=1)
        horiz = float(np.linalg.norm(move[:2]))
        cap = max(self.agent.max_step_units * self.L, self.agent.min_step_m)
        note = "" if found else " (no spot satisfies every check with a margin; moving to the closest try)"
        if horiz > 1.5 * cap:
            move[:2] *= cap / horiz
            h = self.floor()
            move[2] = h - T[2, 0]
            text = (f"Moving {cap / self.L:.1f} units ({cap * 100:.0f} cm) of the {horiz * 100:.0f} cm toward a free "
                    f"spot that meets the instruction{note}; the move is capped per action.")
        else:
            _, what = self.rest_height(T + move[:, None], rotated)
            text = (f"Moving {horiz / self.L:.1f} units ({horiz * 100:.0f} cm) to a free spot that meets the "
                    f"instruction{note}, resting on {what}." if horiz > 1e-6 or abs(move[2]) > 1e-6 else "")
        t_world = self.A.T @ move / self.L
        return np.clip(t_world, -45.0, 45.0), text


def _fmt_errors(cons: list[_Constraint], err: np.ndarray) -> str:
    return ", ".join(f"{c.label} {e:.0f} deg off" for c, e in zip(cons, err))


def _angle_between(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Geodesic angle in degrees between two (3, 3) rotations."""
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def _minimal_rotation(a: np.ndarray, b: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(3, 3) smallest rotation taking unit vector ``a`` to ``b``; a half turn about a horizontal axis when opposite."""
    axis = np.cross(a, b)
    s, c = float(np.linalg.norm(axis)), float(a @ b)
    if s < 1e-9:
        if c > 0:
            return np.eye(3)
        helper = np.eye(3)[int(np.argmin(np.abs(a) + 2 * np.abs(up)))]
        axis = np.cross(a, helper)
        axis, angle = axis / np.linalg.norm(axis), np.pi
    else:
        axis, angle = axis / s, np.arctan2(s, c)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K
