"""The view state a redraw reads while a step runs: it never waits on the engine's lock for how the run ended."""

from __future__ import annotations

import json
import sys
import threading
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from scripted_agent import ROLES, YES  # noqa: E402  (and registers the "scripted" model)
from test_viewer import KITCHEN, start_app, wait_ready  # noqa: E402
from viser_client import ViserTestClient  # noqa: E402
from waiting import wait_until  # noqa: E402

pytestmark = pytest.mark.skipif(not KITCHEN.exists(), reason="needs sample_scenes/kitchen.glb")


def test_a_redraw_while_a_step_runs_does_not_wait_on_the_engine_lock(tmp_path):
    marker = tmp_path / "call started"
    spec = tmp_path / "answers.json"  # each call sleeps 30 s: a step in flight (closing the app abandons it)
    spec.write_text(json.dumps({"answers": {role: [YES] for role in ROLES}, "delay": 30.0, "marker": str(marker)}))
    app = start_app(tmp_path / "session", model=f"scripted:{spec}", size=64, views=2)
    c = ViserTestClient(app.url)
    held, release = threading.Event(), threading.Event()

    def hold_engine_lock() -> None:  # another reader or the step's own bookkeeping, for as long as the test says
        with app.engine._lock:
            held.set()
            release.wait(60)

    holder = threading.Thread(target=hold_engine_lock, daemon=True)
    try:
        wait_ready(c)
        c.click("Step")
        wait_until(lambda: marker.exists() and app.worker.activity is not None, 30, what="the model call to start")
        holder.start()
        assert held.wait(10)
        views: list = []
        reader = threading.Thread(target=lambda: views.append(app.view_state()), daemon=True)
        reader.start()
        reader.join(10)
        assert views, "the redraw's view state waited on the engine's lock while a step runs"
        assert views[0].busy is not None and views[0].done is None
        assert "Running" in views[0].status_text()
    finally:
        release.set()
        if holder.is_alive():
            holder.join(10)
        c.close()
        app.close()
