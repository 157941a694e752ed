"""The viewer's per-iteration plots (app/plots.py), on a real heuristic run of kitchen.glb.

The series are checked against values worked out by hand from the run's own records (the
heuristic's actions, the recorded poses and attempt timings); the charts are checked through a
real viser server and the websocket client: one tab's panel reaches only that tab, shows those
numbers, and an update with nothing new sends nothing.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from headless_chromium import chromium, has_chromium  # noqa: E402
from ports import free_port  # noqa: E402
from viser_client import ViserTestClient  # noqa: E402
from waiting import wait_until  # noqa: E402

INSTRUCTION = "Place the mug to the right of the plate, handle facing left"
DISPLACEMENT, LATENCY = "Target: distance from its final pose", "Model time per call (s), by role"
COST = "Cumulative cost (USD): no model reported a cost"  # the heuristic's
DISTANCE = "Truth: distance to the goal (0: the instruction holds)"


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    """The chain of a finished heuristic run (two actions, each -90 degrees about world y)."""
    from vlmpose_core.agents.registry import Engine
    from vlmpose_core.engine.records import LoopConfig
    from vlmpose_core.scene.io import load_scene, sample_scene_path

    engine = Engine.create(
        load_scene(sample_scene_path("kitchen")),
        INSTRUCTION,
        model="heuristic",
        config=LoopConfig(views=2, size=64, max_iterations=5),
        session_dir=tmp_path_factory.mktemp("plots") / "s",
    )
    engine.run()
    try:
        return engine.chain()
    finally:
        engine.close()


def test_displacement_from_the_final_pose_per_iteration(chain):
    from vlmpose_viewer.plots import displacement_from_final, target_pose_by_iteration

    applies = [r for r in chain if r.kind == "apply"]
    assert len(applies) >= 2, "the heuristic should need more than one action here"
    iterations, poses = target_pose_by_iteration(chain)
    assert iterations.tolist() == list(range(len(applies) + 1))
    # by hand: iteration 0 is the first evaluation's starting pose, then each apply's result
    first_eval = next(r for r in chain if r.kind == "evaluate")
    origins = [np.asarray(first_eval.pose_before)[:3, 3]] + [np.asarray(r.pose_after)[:3, 3] for r in applies]
    expected_cm = [100 * float(np.sqrt(((o - origins[-1]) ** 2).sum())) for o in origins]
    # each action turns about the same world axis, so what is left to turn is the sum of the later angles
    actions = [r.answer for r in chain if r.kind == "apply"]
    assert len({a.dominant_rotation_axis for a in actions}) == 1
    left = [abs(sum(a.angle for a in actions[i:])) % 360 for i in range(len(actions) + 1)]
    expected_deg = [min(x, 360 - x) for x in left]

    translation_cm, rotation_deg = displacement_from_final(poses)
    np.testing.assert_allclose(translation_cm, expected_cm, atol=1e-6)
    np.testing.assert_allclose(rotation_deg, expected_deg, atol=1e-4)
    assert translation_cm[0] > 10 and translation_cm[-1] == 0 and rotation_deg[0] > 90


def test_model_latency_per_call_by_role(chain):
    from vlmpose_core.engine.vocab import ROLES
    from vlmpose_viewer.plots import latency_range, model_latency_by_role

    steps, series = model_latency_by_role(chain)
    calls = [r for r in chain if r.attempts]  # apply steps call no model
    assert steps.tolist() == [r.index for r in calls] and set(series) == set(ROLES)
    for n, rec in enumerate(calls):
        seconds = sum(a["seconds"] for a in rec.attempts)
        assert series[rec.role][n] == pytest.approx(seconds)
        assert all(np.isnan(series[role][n]) for role in ROLES if role != rec.role)
        assert seconds < rec.seconds  # model time only: the step's own time also covers rendering
    # uPlot cannot auto-range a scale with NaN in it: the y range is set, just above the slowest call
    low, top = latency_range(series)
    slowest = max(sum(a["seconds"] for a in r.attempts) for r in calls)
    assert low == 0 and slowest <= top < 5 * slowest
    assert latency_range({"evaluator": np.array([np.nan, 0.3])}) == (0.0, 0.5)
    assert latency_range({"evaluator": np.array([np.nan])}) == (0.0, 1.0)


def test_cumulative_cost_per_iteration(chain):
    from vlmpose_viewer.plots import cumulative_cost_by_iteration

    x, cost, reported = cumulative_cost_by_iteration(chain)
    assert not reported and np.all(cost == 0)  # the heuristic reports no cost
    # the same run as if a paid model had answered: step #i's call cost (i + 1) cents
    priced = [
        dataclasses.replace(r, attempts=[{**a, "cost_usd": 0.01 * (r.index + 1)} for a in r.attempts]) for r in chain
    ]
    x, cost, reported = cumulative_cost_by_iteration(priced)
    last = max(r.iteration for r in chain)
    assert reported and x.tolist() == list(range(last + 1))
    by_hand = [sum(0.01 * (r.index + 1) for r in chain if r.attempts and r.iteration <= i) for i in range(last + 1)]
    np.testing.assert_allclose(cost, by_hand)


def test_plots_panel_draws_the_series_on_one_tab_and_resends_only_changes(chain):
    import viser

    from vlmpose_viewer.plots import PlotsPanel, distance_range, plot_series

    port = free_port()
    server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
    a = b = None
    try:
        a, b = ViserTestClient(port), ViserTestClient(port)
        server_clients = wait_until(
            lambda: len(clients := server.get_clients()) >= 2 and clients, 10, what="both pages connecting"
        )
        first = min(server_clients)  # a connected first
        panel = PlotsPanel(server_clients[first].gui)
        panel.update(chain[:5])
        panel.update(chain)

        def charts(c):
            return {e["props"].get("title"): e for e in c.gui.values() if e["type"] == "GuiUplotMessage"}

        def data(c, title):
            entry = charts(c).get(title)
            return [] if entry is None else [np.frombuffer(buf, np.float64) for buf in entry["props"]["data"]]

        def shows(c, series):
            """The tab's four charts hold ``series`` (compared as the browser gets them)."""
            if len(charts(c)) != 4:
                return False
            pairs = (
                (LATENCY, series.latency),
                (DISPLACEMENT, series.displacement),
                (COST, series.cost),
                (DISTANCE, series.distance),
            )
            return (
                all(
                    len(got) == len(want)
                    and all(g.shape == w.shape and np.allclose(g, w, equal_nan=True) for g, w in zip(got, want))
                    for got, want in ((data(c, t), s) for t, s in pairs)
                )
                and tuple(charts(c)[LATENCY]["props"]["scales"]["y"]["range"]) == series.latency_range
            )

        expected = plot_series(chain)
        a.wait_for(lambda c: shows(c, expected), what="the charts of the whole chain")
        assert len(data(a, DISPLACEMENT)[0]) == sum(r.kind == "apply" for r in chain) + 1
        assert expected.latency_range[1] < 1.0  # the heuristic answers in milliseconds
        assert not charts(b), "another tab's plots appeared in this tab"

        updates = []
        apply = a._apply
        a._apply = lambda m: (m.get("type") == "GuiUpdateMessage" and updates.append(m), apply(m))
        panel.update(list(chain))  # the same chain again: nothing to send
        shorter = plot_series(chain[:5])
        panel.update(chain[:5])  # then a shorter one: the charts whose numbers changed are sent again
        a.wait_for(lambda c: shows(c, shorter), what="the charts of the shorter chain")
        changed = sum(
            not (len(x) == len(y) and all(np.array_equal(u, v, equal_nan=True) for u, v in zip(x, y)))
            for x, y in (
                (getattr(expected, n), getattr(shorter, n)) for n in ("displacement", "latency", "cost", "distance")
            )
        )
        ranges = (shorter.latency_range != expected.latency_range) + (
            distance_range(shorter.distance[1:]) != distance_range(expected.distance[1:])
        )
        assert changed >= 3 and len(updates) == changed + ranges, [list(u["updates"]) for u in updates]
    finally:
        for c in (a, b):
            if c is not None:
                c.close()
        server.stop()


@pytest.mark.skipif(not has_chromium(), reason="needs /usr/bin/chromium and playwright")
def test_latency_chart_draws_a_point_per_call_in_a_browser(chain):
    """uPlot cannot auto-range NaN gaps: without the set y range the chart shows no point at all."""
    import io

    import viser
    from PIL import Image

    from vlmpose_viewer.plots import ROLE_COLORS, PlotsPanel

    port = free_port()
    server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
    try:
        PlotsPanel(server.gui).update(chain)
        with chromium() as browser:
            page = browser.new_page(viewport={"width": 1200, "height": 900})
            page.goto(f"http://127.0.0.1:{port}/", wait_until="domcontentloaded", timeout=30_000)
            page.get_by_text(LATENCY).first.wait_for(timeout=30_000)
            page.wait_for_timeout(1000)  # the charts draw
            chart = page.locator(".uplot", has_text=LATENCY).first
            shot = np.asarray(Image.open(io.BytesIO(chart.screenshot())).convert("RGB")).astype(int)
    finally:
        server.stop()
    legend_rows = 70  # the legend under the chart shows each colour too: look above it
    plot = shot[:-legend_rows]
    for role in ("evaluator", "proposer"):
        rgb = np.array([int(ROLE_COLORS[role][i : i + 2], 16) for i in (1, 3, 5)])
        near = (np.abs(plot - rgb).sum(axis=2) < 60).sum()
        assert near > 10, f"no {role} point drawn ({near} pixels of its colour)"
