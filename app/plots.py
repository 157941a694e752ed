"""Per-iteration plots of a chain of steps: how far the target still is from where it ended, how far
the scene is from meeting the instruction (the recorded truth's distance), how long each model call
took (by role), and what the run has cost so far.

The series are pure functions of a chain (``Engine.chain()``: :class:`StepRecord` s, oldest
first) returning numpy arrays; :class:`PlotsPanel` draws them with viser's uPlot charts on any
viser GUI API (``server.gui`` for every tab, or one tab's ``client.gui``) and resends a chart
only when its numbers changed, so calling :meth:`PlotsPanel.update` after every event is cheap.

Missing values (a role that made no call at a step) are NaN: uPlot draws no point there, but it
cannot auto-range a scale holding NaN, so the latency chart's y range is set from the data
(:func:`latency_range`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from vlmpose_core.engine.vocab import ROLES

ROLE_COLORS = {"view_choice": "#8e44ad", "target_selection": "#16a085", "evaluator": "#2b7bd6", "proposer": "#e67e22"}
"""Line colour of each role (``vocab.ROLES``) in the latency chart."""
PADDING = (14, 12, 0, 0)
"""Chart padding (top, right, bottom, left) in pixels: room for the top tick labels under the title."""


# ---- the series (no viser) -------------------------------------------------------------------


def target_pose_by_iteration(chain: Sequence[Any]) -> tuple[np.ndarray, np.ndarray]:
    """The target's pose after each applied action.

    Returns ``(iterations (N,) int, poses (N, 4, 4) object->world in metres)``: iteration 0 is
    the pose before the first action (what the first evaluation saw), iteration k the pose after
    the k-th apply step. Empty arrays before the target has a pose.
    """
    by_iteration: dict[int, np.ndarray] = {}
    for rec in chain:
        if rec.kind == "apply" and rec.pose_after is not None:
            by_iteration[int(rec.iteration)] = np.asarray(rec.pose_after, dtype=float)
        elif rec.kind in ("evaluate", "propose") and rec.pose_before is not None:
            by_iteration.setdefault(int(rec.iteration) - 1, np.asarray(rec.pose_before, dtype=float))
    keys = sorted(by_iteration)
    poses = np.stack([by_iteration[k] for k in keys]) if keys else np.zeros((0, 4, 4))
    return np.asarray(keys, dtype=int), poses


def displacement_from_final(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """How far each pose is from the last one: ``(translation (N,) in cm, rotation (N,) in degrees)``.

    poses : (N, 4, 4) object->world. Translation is the distance between the origins; rotation
    is the angle of ``R_i^T R_final`` (0 to 180 degrees).
    """
    poses = np.asarray(poses, dtype=float).reshape(-1, 4, 4)
    if len(poses) == 0:
        return np.zeros(0), np.zeros(0)
    final = poses[-1]
    translation_cm = 100.0 * np.linalg.norm(poses[:, :3, 3] - final[:3, 3], axis=1)
    relative = np.einsum("nji,jk->nik", poses[:, :3, :3], final[:3, :3])  # R_i^T R_final, (N, 3, 3)
    cos = (np.trace(relative, axis1=1, axis2=2) - 1.0) / 2.0
    rotation_deg = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return translation_cm, rotation_deg


def model_latency_by_role(chain: Sequence[Any]) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Model time of each step that called a model, one series per role.

    Returns ``(step ids (M,), {role: seconds (M,)})`` for every role in ``vocab.ROLES``; a role's
    series is NaN at the steps another role answered. Seconds are model time only (all
    attempts of the step, re-asks included; ``StepRecord.usage``), not rendering.
    """
    calls = [(rec.index, rec.role, rec.usage()["seconds"]) for rec in chain]
    calls = [(i, role, s) for i, role, s in calls if s is not None]
    steps = np.asarray([i for i, _, _ in calls], dtype=float)
    series: dict[str, np.ndarray] = {role: np.full(len(calls), np.nan) for role in ROLES}
    for n, (_, role, seconds) in enumerate(calls):
        if role in series:
            series[role][n] = float(seconds)
    return steps, series


def cumulative_cost_by_iteration(chain: Sequence[Any]) -> tuple[np.ndarray, np.ndarray, bool]:
    """What the run had cost by the end of each iteration.

    Returns ``(iterations (N,) int, cost (N,) in USD, reported)``: iteration 0 covers the
    selection steps; a step without a reported cost counts 0, and ``reported`` is False when no
    step reported one (local models, the heuristic).
    """
    if not chain:
        return np.zeros(0, dtype=int), np.zeros(0), False
    last = max(int(rec.iteration) for rec in chain)
    per_iteration = np.zeros(last + 1)
    reported = False
    for rec in chain:
        cost = rec.usage()["cost_usd"]
        if cost is not None:
            per_iteration[int(rec.iteration)] += float(cost)
            reported = True
    return np.arange(last + 1), np.cumsum(per_iteration), reported


def truth_distance_by_iteration(chain: Sequence[Any]) -> tuple[np.ndarray, np.ndarray]:
    """The recorded truth's distance to the goal (axis units; 0: every constraint holds) per iteration.

    Returns ``(iterations (N,) 1-based as the timeline counts them, distance (N,))``: iteration k is the
    state iteration k's evaluation judged (before action k), and after the last action the state it left
    (iteration k + 1). Steps recorded without truth, or whose truth is unknown, give no point.
    """
    by_iteration: dict[int, float] = {}
    for rec in chain:
        truth = getattr(rec, "truth", None)
        if rec.kind in ("evaluate", "propose") and truth is not None and truth.distance is not None:
            by_iteration.setdefault(int(rec.iteration), float(truth.distance))
        elif rec.kind == "apply" and getattr(rec, "distance_after", None) is not None:
            by_iteration.setdefault(int(rec.iteration) + 1, float(rec.distance_after))
    keys = sorted(by_iteration)
    return np.asarray(keys, dtype=np.float64), np.asarray([by_iteration[k] for k in keys], dtype=np.float64)


def distance_range(series: Sequence[np.ndarray]) -> tuple[float, float]:
    """(0, top) for a distance chart (uPlot cannot auto-range NaN): the largest distance, 10 % above it."""
    finite = [v[np.isfinite(v)] for v in series]
    top = max((float(v.max()) for v in finite if len(v)), default=0.0)
    return 0.0, float(top * 1.1) if top > 0 else 1.0


def add_distance_chart(gui: Any, labels: Sequence[tuple[str, str]], *, title: str, height: int = 170) -> Any:
    """A uPlot chart of the truth distance per iteration, one line per ``(label, colour)``."""
    from viser import uplot

    return gui.add_uplot(
        (np.zeros(0),) * (1 + len(labels)),
        (
            uplot.Series(label="iteration"),
            *(
                uplot.Series(label=label, stroke=colour, width=2, points=uplot.Series_Points(show=True))
                for label, colour in labels
            ),
        ),
        title=title,
        scales={"x": uplot.Scale(time=False), "y": uplot.Scale(range=(0.0, 1.0))},
        axes=(uplot.Axis(label="iteration"), uplot.Axis(label="axis units")),
        height=height,
        padding=PADDING,
    )


def distance_scales(y_range: tuple[float, float]) -> dict[str, Any]:
    from viser import uplot

    return {"x": uplot.Scale(time=False), "y": uplot.Scale(range=y_range)}


def latency_range(series: dict[str, np.ndarray]) -> tuple[float, float]:
    """(0, top) seconds for the latency chart: the slowest call rounded up to 1, 2 or 5 x 10^k."""
    values = [v[np.isfinite(v)] for v in series.values()]
    slowest = max((float(v.max()) for v in values if len(v)), default=0.0)
    if slowest <= 0.0:
        return 0.0, 1.0
    scale = 10.0 ** np.floor(np.log10(slowest))
    top = next(m * scale for m in (1.0, 2.0, 5.0, 10.0) if m * scale >= slowest)
    return 0.0, float(top)


@dataclass
class PlotSeries:
    """Everything the three charts show, as uPlot data tuples (x first, then one array per series)."""

    displacement: tuple[np.ndarray, ...]
    latency: tuple[np.ndarray, ...]
    latency_range: tuple[float, float]
    cost: tuple[np.ndarray, ...]
    cost_reported: bool
    distance: tuple[np.ndarray, ...] = ()


def plot_series(chain: Sequence[Any]) -> PlotSeries:
    """The three charts' data for ``chain`` (float64 arrays, equal length per chart; iterations 1-based, as the
    timeline numbers them)."""
    iterations, poses = target_pose_by_iteration(chain)
    translation_cm, rotation_deg = displacement_from_final(poses)
    steps, latency = model_latency_by_role(chain)
    cost_x, cost, reported = cumulative_cost_by_iteration(chain)
    as_f = lambda a: np.asarray(a, dtype=np.float64)  # noqa: E731
    # the x axes count iterations as the timeline does (1 = the first): the pose before action k is the one
    # iteration k's evaluation saw, and the selection steps' cost is counted in iteration 1
    if len(cost_x):
        cost_x, cost = cost_x[1:] if len(cost_x) > 1 else np.ones(1, dtype=int), cost[1:] if len(cost) > 1 else cost
    return PlotSeries(
        displacement=(as_f(iterations + 1), translation_cm, rotation_deg),
        latency=(as_f(steps), *(latency[r] for r in ROLES)),
        latency_range=latency_range(latency),
        cost=(as_f(cost_x), cost),
        cost_reported=reported,
        distance=truth_distance_by_iteration(chain),
    )


# ---- the panel (viser) -----------------------------------------------------------------------


def _same(a: tuple[np.ndarray, ...] | None, b: tuple[np.ndarray, ...]) -> bool:
    return (
        a is not None
        and len(a) == len(b)
        and all(x.shape == y.shape and np.array_equal(x, y, equal_nan=True) for x, y in zip(a, b))
    )


class PlotsPanel:
    """Four uPlot charts added to ``gui`` (``server.gui`` or ``client.gui``), in its current container.

    ``update(chain)`` recomputes the series (about a millisecond for 300 steps) and sends only
    the charts whose numbers changed.
    """

    def __init__(self, gui: Any, *, height: int = 170) -> None:
        from viser import uplot

        x_axis = uplot.Axis(label="iteration")
        self.displacement = gui.add_uplot(
            (np.zeros(0),) * 3,
            (
                uplot.Series(label="iteration"),
                uplot.Series(
                    label="translation (cm)",
                    stroke="#2b7bd6",
                    width=2,
                    scale="cm",
                    points=uplot.Series_Points(show=True),
                ),
                uplot.Series(
                    label="rotation (°)", stroke="#e74c3c", width=2, scale="deg", points=uplot.Series_Points(show=True)
                ),
            ),
            title="Target: distance from its final pose",
            scales={"x": uplot.Scale(time=False), "cm": uplot.Scale(auto=True), "deg": uplot.Scale(auto=True)},
            axes=(x_axis, uplot.Axis(scale="cm", label="cm", side=3), uplot.Axis(scale="deg", label="°", side=1)),
            height=height,
            padding=PADDING,
        )
        self.latency = gui.add_uplot(
            (np.zeros(0),) * (1 + len(ROLES)),
            (
                uplot.Series(label="step #"),
                *(
                    uplot.Series(
                        label=role,
                        stroke=ROLE_COLORS[role],
                        width=0,
                        points=uplot.Series_Points(show=True, size=8, fill=ROLE_COLORS[role]),
                    )
                    for role in ROLES
                ),
            ),
            title="Model time per call (s), by role",
            scales=self._latency_scales((0.0, 1.0)),
            axes=(uplot.Axis(label="step #"), uplot.Axis(label="s")),
            height=height,
            padding=PADDING,
        )
        self.cost = gui.add_uplot(
            (np.zeros(0),) * 2,
            (
                uplot.Series(label="iteration"),
                uplot.Series(label="cost (USD)", stroke="#27ae60", width=2, points=uplot.Series_Points(show=True)),
            ),
            title="Cumulative cost (USD)",
            scales={"x": uplot.Scale(time=False)},
            axes=(x_axis, uplot.Axis(label="USD")),
            height=height,
            padding=PADDING,
        )
        self.distance = add_distance_chart(
            gui,
            (("distance to the goal", "#8e44ad"),),
            height=height,
            title="Truth: distance to the goal (0: the instruction holds)",
        )
        self._distance_range = (0.0, 1.0)
        self._sent: dict[str, tuple[np.ndarray, ...]] = {}
        self._latency_range = (0.0, 1.0)
        self._cost_reported: bool | None = None

    @staticmethod
    def _latency_scales(y_range: tuple[float, float]) -> dict[str, Any]:
        from viser import uplot

        return {"x": uplot.Scale(time=False), "y": uplot.Scale(range=y_range)}

    def update(self, chain: Sequence[Any]) -> None:
        """Show ``chain`` (the branch the tab shows); charts whose data did not change are not resent."""
        series = plot_series(chain)
        for name in ("displacement", "latency", "cost", "distance"):
            data = getattr(series, name)
            if not _same(self._sent.get(name), data):
                getattr(self, name).data = data
                self._sent[name] = data
        if series.latency_range != self._latency_range:
            self._latency_range = series.latency_range
            self.latency.scales = self._latency_scales(series.latency_range)
        y_range = distance_range(series.distance[1:])
        if y_range != self._distance_range:
            self._distance_range = y_range
            self.distance.scales = distance_scales(y_range)
        if series.cost_reported != self._cost_reported:
            self._cost_reported = series.cost_reported
            self.cost.title = (
                "Cumulative cost (USD)" if series.cost_reported else "Cumulative cost (USD): no model reported a cost"
            )

    def remove(self) -> None:
        for handle in (self.displacement, self.latency, self.cost, self.distance):
            handle.remove()
