"""The viewer's per-iteration plots (app/plots.py), on a real heuristic run of kitchen.glb.

The series are checked against values worked out by hand from the run's own records (the
heuristic's actions, the recorded poses and attempt timings); the charts are checked through a
real viser server and the websocket client: one tab's panel reaches only that tab, shows those
numbers, and an update with nothing new sends nothing.
"""

from __future__ import annotations

import dataclasses
import socket
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from viser_client import ViserTestClient  # noqa: E402

INSTRUCTION = "Place the mug to the right of the plate, handle facing left"


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    """The chain of a finished heuristic run (two actions, each -90 degrees about world y)."""
    from vlmpose_core.engine.engine import Engine
    from vlmpose_core.engine.records import LoopConfig
    from vlmpose_core.scene.io import load_scene, sample_scene_path

    engine = Engine.create(load_scene(sample_scene_path("kitchen")), INSTRUCTION, model="heuristic",
                           config=LoopConfig(views=2, size=64, max_iterations=5),
                           session_dir=tmp_path_factory.mktemp("plots") / "s")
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
    from vlmpose_viewer.plots import model_latency_by_role

    steps, series = model_latency_by_role(chain)
    calls = [r for r in chain if r.attempts]  # apply steps call no model
    assert steps.tolist() == [r.index for r in calls] and set(series) == set(ROLES)
    for n, rec in enumerate(calls):
        seconds = sum(a["seconds"] for a in rec.attempts)
        assert series[rec.role][n] == pytest.approx(seconds)
        assert all(np.isnan(series[role][n]) for role in ROLES if role != rec.role)
        assert seconds < rec.seconds  # model time only: the step's own time also covers rendering


def test_cumulative_cost_per_iteration(chain):
    from vlmpose_viewer.plots import cumulative_cost_by_iteration

    x, cost, reported = cumulative_cost_by_iteration(chain)
    assert not reported and np.all(cost == 0)  # the heuristic reports no cost
    # the same run as if a paid model had answered: step #i's call cost (i + 1) cents
    priced = [dataclasses.replace(r, attempts=[{**a, "cost_usd": 0.01 * (r.index + 1)} for a in r.attempts])
              for r in chain]
    x, cost, reported = cumulative_cost_by_iteration(priced)
    last = max(r.iteration for r in chain)
    assert reported and x.tolist() == list(range(last + 1))
    by_hand = [sum(0.01 * (r.index + 1) for r in chain if r.attempts and r.iteration <= i) for i in range(last + 1)]
    np.testing.assert_allclose(cost, by_hand)


def test_plots_panel_draws_the_series_on_one_tab_and_resends_only_changes(chain):
    import viser

    from vlmpose_viewer.plots import PlotsPanel, plot_series

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
    a = b = None
    try:
        a, b = ViserTestClient(port), ViserTestClient(port)
        deadline = time.monotonic() + 10
        while len(server_clients := server.get_clients()) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        first = min(server_clients)  # a connected first
        panel = PlotsPanel(server_clients[first].gui)
        panel.update(chain[:5])
        panel.update(chain)

        def charts(c):
            return {e["props"].get("title"): e for e in c.gui.values() if e["type"] == "GuiUplotMessage"}

        expected = plot_series(chain)
        title = "Target: distance from its final pose"
        a.wait_for(lambda c: title in charts(c) and
                   len(np.frombuffer(charts(c)[title]["props"]["data"][0], np.float64)) == len(expected.displacement[0]),
                   what="the displacement chart with the whole chain")
        shown = {t: [np.frombuffer(buf, np.float64) for buf in e["props"]["data"]] for t, e in charts(a).items()}
        for got, want in zip(shown[title], expected.displacement):
            np.testing.assert_allclose(got, want)
        for got, want in zip(shown["Model time per call (s), by role"], expected.latency):
            np.testing.assert_allclose(got, want)
        assert "no model reported a cost" in " ".join(shown)
        assert not charts(b), "another tab's plots appeared in this tab"

        updates = []
        apply = a._apply
        a._apply = lambda m: (m.get("type") == "GuiUpdateMessage" and updates.append(m), apply(m))
        panel.update(list(chain))  # the same chain again: nothing to send
        panel.update(chain[:5])  # then a shorter one: the three charts change
        a.wait_for(lambda c: len(np.frombuffer(charts(c)[title]["props"]["data"][0], np.float64))
                   == len(plot_series(chain[:5]).displacement[0]), what="the shorter chain")
        assert len(updates) == 3, [list(u["updates"]) for u in updates]
    finally:
        for c in (a, b):
            if c is not None:
                c.close()
        server.stop()
