"""End-to-end tests of ``vlmpose-viewer``, driven like a user through viser's websocket protocol.

The real app (real kitchen.glb, real renderer, real engine with the offline ``heuristic``
agent) runs in this process on a free loopback port; :class:`viser_client.ViserTestClient`
speaks viser's wire protocol as the browser does (presses buttons, edits inputs, clicks
frusta) and reads back what the page would show.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ports import free_port  # noqa: E402
from viser_client import ViserTestClient  # noqa: E402
from waiting import wait_until  # noqa: E402
from command_lines import SMALL_VIEWS, run_argv  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
KITCHEN = ROOT / "sample_scenes" / "kitchen.glb"
INSTRUCTION = "Place the mug to the right of the plate, handle facing left"

pytestmark = pytest.mark.skipif(not KITCHEN.exists(), reason="needs sample_scenes/kitchen.glb")


def start_app(session_dir: Path, *, reopen: bool = False, model: str = "heuristic", size: int = 128, views: int = 4):
    from vlmpose_core.scene.io import load_scene
    from vlmpose_core.engine.records import LoopConfig
    from vlmpose_viewer.server import ViewerApp

    app = ViewerApp(
        load_scene(KITCHEN),
        instruction=INSTRUCTION,
        model=model,
        model_note=f"Model: {model}",
        port=free_port(),
        session_dir=session_dir,
        reopen=reopen,
        config=LoopConfig(views=views, size=size, max_iterations=5),
    )
    return app.start()


def run_cli(*args: str, timeout: float = 30.0) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "vlmpose_viewer.main", *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT
    )


# ---- command line ---------------------------------------------------------------------


@pytest.mark.parametrize("make_bad", ["missing", "garbage"])
def test_bad_scene_is_one_line_and_exit_1(tmp_path, make_bad):
    path = tmp_path / "scene.glb"
    if make_bad == "garbage":
        path.write_bytes(b"this is not a glb file")
    port = free_port()
    proc = run_cli("--scene", str(path), "--port", str(port))
    assert proc.returncode == 1
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "scene.glb" in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr and "http://" not in proc.stdout
    with socket.socket() as s:  # no server was started
        assert s.connect_ex(("127.0.0.1", port)) != 0


def test_cli_prints_url_binds_loopback_and_stays_offline(tmp_path):
    """The console script serves on 127.0.0.1, says it uses the heuristic, and never imports litellm."""
    port = free_port()
    code = (  # litellm is looked for once the viewer has started: its URL printed, its engine made and idle
        "import io, os, sys, threading, time\n"
        "from vlmpose_viewer import main as m, server\n"
        "class Seen(io.StringIO):\n"
        "    def write(self, text):\n"
        "        sys.__stdout__.write(text)\n"
        "        sys.__stdout__.flush()\n"
        "        return super().write(text)\n"
        "seen = sys.stdout = Seen()\n"
        "apps, start = [], server.ViewerApp.start\n"
        "server.ViewerApp.start = lambda self: apps.append(self) or start(self)\n"
        f"args = ['--scene', {str(KITCHEN)!r}, '--port', '{port}', '--session', {str(tmp_path / 's')!r}]\n"
        "threading.Thread(target=m.main, args=(args,), daemon=True).start()\n"
        "deadline = time.monotonic() + 50\n"
        "started = lambda: 'serving' in seen.getvalue() and apps[0].engine is not None and apps[0].worker.wait_idle(1)\n"
        "while not started() and time.monotonic() < deadline:\n"
        "    time.sleep(0.05)\n"
        "print('STARTED', started(), flush=True)\n"
        "print('LITELLM', 'litellm' in sys.modules, flush=True)\n"
        "os._exit(0)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert f"http://127.0.0.1:{port}" in proc.stdout and "STARTED True" in proc.stdout, proc.stdout + proc.stderr
    assert "LITELLM False" in proc.stdout, "litellm was imported at startup with the heuristic agent"


def test_choose_model_defaults_to_heuristic_and_says_so(monkeypatch):
    from vlmpose_viewer.main import choose_model

    monkeypatch.delenv("VLMPOSE_MODEL", raising=False)
    name, note = choose_model(None)
    assert name == "heuristic" and "no model was configured" in note
    assert choose_model("gpt-5.2")[0] == "gpt-5.2"


# ---- the page, driven like a user -----------------------------------------------------


def heading(c: ViserTestClient, text: str):
    return lambda cl: any(md.startswith(text) or f"\n{text}" in md for md in cl.markdown_texts()) and cl.enabled("Step")


def press_step(c: ViserTestClient, expect: str, timeout: float = 60.0) -> None:
    c.click("Step", timeout=timeout)
    c.wait_for(heading(c, expect), timeout, f"timeline entry '{expect}'")


def node_pose(c: ViserTestClient, name: str) -> np.ndarray:
    from vlmpose_viewer.scene_view import viser_to_pose

    with c._lock:
        node = c.scene[name]
        return viser_to_pose(node.get("wxyz") or (1.0, 0.0, 0.0, 0.0), node.get("position") or (0.0, 0.0, 0.0))


def wait_ready(c: ViserTestClient) -> None:
    try:
        c.wait_for(
            lambda cl: any(
                w in status_line(cl) for w in ("Ready", "Finished", "Waiting for you", "Error", "Stopped", "Paused")
            ),
            60,
            "engine ready",
        )
    except TimeoutError as exc:
        raise TimeoutError(f"{exc}; the status says: {status_line(c)!r}") from None


def settled(app, *clients: ViserTestClient, timeout: float = 20.0) -> None:
    """Wait until the viewer has done what it was going to do about everything so far and these pages have it.

    The engine worker is idle and has been through its idle pass (where it prepares the next step, and where
    a further step would begin), then ran a command posted after that pass; every tab has drawn the app's
    latest version; and a marker the server sent each page after that has arrived (a page's messages arrive
    in order). Before asserting that something did not happen."""
    from vlmpose_viewer.commands import Pause

    worker = app.worker
    assert worker.wait_idle(timeout), "the engine worker did not go idle"
    assert worker.wait_idle_pass(timeout), "the worker's idle pass did not come"
    worker.post(Pause())  # changes nothing while nothing runs; taken after that pass and any step it began
    assert worker.wait_idle(timeout), "the engine worker did not go idle after its idle pass"

    def drawn() -> bool:
        with app.lock:
            return all(tab.drawn_version == app.version for tab in app.live_tabs())

    wait_until(drawn, timeout, what="every tab drawing the latest version")
    before = [c.marks for c in clients]
    for handle in list(app.server.get_clients().values()):
        handle.gui.set_panel_label(None)  # the page shows no label, as before; it comes after all sent so far
    for c, n in zip(clients, before):
        c.wait_for(lambda cl, n=n: cl.marks > n, timeout, "the marker sent after everything else")


def status_line(c: ViserTestClient) -> str:
    """The status markdown at the top of the panel (the first markdown the page creates)."""
    texts = c.markdown_texts()
    return texts[0] if texts else ""


def screen_fraction(frustum: dict, cam_pos, look_at, up, vfov_deg: float = 50.0, aspect: float = 16 / 9) -> float:
    """Fraction of a (vfov, aspect) view from ``cam_pos`` covered by a frustum's image rectangle."""
    import math

    from vlmpose_viewer.scene_view import viser_to_pose

    props = frustum["props"]
    c2w = viser_to_pose(frustum.get("wxyz") or (1, 0, 0, 0), frustum.get("position") or (0, 0, 0))
    scale = float(props["scale"])
    y = math.tan(float(props["fov"]) / 2) * scale
    x = y * float(props["aspect"])
    fwd = np.asarray(look_at, float) - cam_pos
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    upv = np.cross(right, fwd)
    t = math.tan(math.radians(vfov_deg) / 2)
    pts = []
    for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
        d = c2w[:3, :3] @ np.array([sx * x, sy * y, scale]) + c2w[:3, 3] - cam_pos
        z = d @ fwd
        pts.append((d @ right / (z * t * aspect), d @ upv / (z * t)))
    xs, ys = np.asarray(pts).T
    return 0.5 * abs(np.dot(xs, np.roll(ys, 1)) - np.dot(ys, np.roll(xs, 1))) / 4.0


@pytest.fixture()
def session(tmp_path):
    return tmp_path / "session"


def test_step_override_rewind_model_prompt_and_reopen(session):
    from vlmpose_core.geometry.pose import action_delta

    app = start_app(session)
    c = ViserTestClient(app.url)
    try:
        wait_ready(c)
        assert any("heuristic" in md for md in c.markdown_texts())
        # -- Step until the first action: view choice, target selection, evaluation, proposal
        press_step(c, "### #0 View choice")
        press_step(c, "### #1 Target selection")
        press_step(c, "### #2 Evaluation")
        assert any("not faithful" in md for md in c.markdown_texts())
        press_step(c, "### #3 Proposal")
        entry = next(md for md in c.markdown_texts() if md.startswith("### #3 Proposal"))
        assert "t̂ = [" in entry and "world translation" in entry and "model " in entry and "whole step" in entry
        c.wait_for(
            lambda cl: any(
                md.startswith("**Run totals** (this branch): 4 steps · 4 model calls") for md in cl.markdown_texts()
            ),
            10,
            "run totals for the four steps",
        )
        assert any(md.startswith("**Rationale**") and len(md) > 40 for md in c.markdown_texts())
        with c._lock:
            sup = [
                e
                for e in c.gui.values()
                if e["type"] == "GuiImageMessage" and str(e["props"].get("label", "")).startswith("Supporting view")
            ]
            assert sup and sup[0]["props"]["visible"] and len(sup[0]["props"]["_data"]) > 500
            assert sup[0]["props"]["_data"][:2] == b"\xff\xd8"  # a JPEG
            frusta = [n for n in c.scene if n.startswith("/frusta/view_")]
            assert len(frusta) == 4
            # geometry went out once; poses only moved nodes afterwards
            assert all(count == 1 for name, count in c.created_counts.items() if name.startswith("/scene/"))
        # -- override the action before it is applied: the target moves by exactly that action
        assert c.enabled("Override action")
        before = node_pose(c, "/scene/mug")
        c.set_value("Translation t̂ (axis units)", (0.5, 0.0, 0.25))
        c.set_value("Rotation axis", "y")
        c.set_value("Angle (deg)", 30.0)
        c.click("Override action")
        c.wait_for(heading(c, "### #4 Apply action"), 30, "apply entry")
        engine = app.engine
        box = engine.scene["mug"].world_aabb(before)
        expected = (
            action_delta([0.5, 0.0, 0.25], engine.axis_length, box.mean(axis=0), axis="y", angle_deg=30.0) @ before
        )
        c.wait_for(lambda cl: np.allclose(node_pose(cl, "/scene/mug"), expected, atol=1e-5), 10, "mug at the override")
        assert engine.steps[3].override is not None
        assert any("Overridden" in md for md in c.markdown_texts()) is False  # the apply entry is shown
        c.set_value("Timeline step", 3)
        c.wait_for(
            lambda cl: any(md.startswith("### #3 Proposal") and "Overridden" in md for md in cl.markdown_texts()),
            10,
            "override mark on the proposal",
        )
        # -- a ghost per applied iteration, coloured by iteration
        c.set_value("Timeline step", 4)
        c.wait_for(lambda cl: "/ghosts/iter_0" in cl.scene, 10, "ghost of iteration 1")
        # -- click a frustum to look through it
        n_cam = len(c.camera_messages)
        c.set_value("Timeline step", 2)
        c.wait_for(heading(c, "### #2 Evaluation"), 10, "step 2 selected")
        c.wait_for(lambda cl: "/frusta/view_2" in cl.scene, 10, "frusta of the evaluation")
        # frusta are small from the default camera; the supporting one stands out by colour, not by size
        with c._lock:
            frusta = {n: dict(c.scene[n]) for n in c.scene if n.startswith("/frusta/view_")}
        sizes = {n: f["props"]["scale"] for n, f in frusta.items()}
        colours = {tuple(f["props"]["color"]) for f in frusta.values()}
        assert len(set(sizes.values())) == 1 and len(colours) == 2, (sizes, colours)
        pos, look = app.initial_camera()
        cover = [screen_fraction(f, pos, look, app.scene.frame.up_vec) for f in frusta.values()]
        assert max(cover) < 0.002, f"a frustum covers {max(cover):.2%} of a 16:9, 50° view"
        assert all(len(f["props"].get("_image_data") or b"") > 1000 for f in frusta.values())  # thumbnails sent
        c.click_node("/frusta/view_2")
        c.wait_for(lambda cl: len(cl.camera_messages) > n_cam, 10, "camera moved to the view")

        # -- rewind: redo from the evaluation (step 2) as branch 1
        c.click("Redo from this step")
        c.wait_for(lambda cl: (b := cl.find("Branch")) and len(b[1]["props"].get("options", ())) == 2, 20, "2 branches")
        assert c.value("Branch") == "1"
        press_step(c, "### #5 Evaluation")
        press_step(c, "### #6 Proposal")
        # drag the target with the gizmo: +0.1 m along x and 90 degrees about y
        pose = node_pose(c, "/scene/mug")
        from vlmpose_core.geometry.pose import rotation_about_axis
        from vlmpose_viewer.scene_view import pose_to_viser

        target_pose = pose.copy()
        target_pose[:3, :3] = rotation_about_axis("y", 90.0) @ pose[:3, :3]
        target_pose[:3, 3] += [0.1, 0.0, 0.0]
        wxyz, pos = pose_to_viser(target_pose)
        c.set_value("Drag the target", True)
        c.wait_for(lambda cl: cl.scene.get("/override_gizmo", {}).get("visible") is True, 10, "gizmo shown")
        c.drag_gizmo("/override_gizmo", tuple(wxyz), tuple(pos))
        # the drag fills the form and previews the pose; nothing is applied until Override action
        c.wait_for(lambda cl: abs(float(cl.value("Angle (deg)")) - 90.0) < 1e-3, 10, "the drag in the form")
        assert len(app.engine.steps) == 7 and app.engine.steps[6].override is None
        c.click("Override action")
        c.wait_for(heading(c, "### #7 Apply action"), 30, "apply of the dragged action")
        c.wait_for(lambda cl: np.allclose(node_pose(cl, "/scene/mug"), target_pose, atol=1e-5), 10, "mug at the drag")
        assert app.engine.steps[6].override.answer.dominant_rotation_axis == "y"
        assert abs(app.engine.steps[6].override.answer.angle - 90.0) < 1e-6
        # view branch 0: its timeline returns; Continue this branch makes the run go on from there
        c.set_value("Branch", "0")
        c.wait_for(heading(c, "### #4 Apply action"), 60, "branch 0 head")
        assert app.engine.branch == 1  # viewing is this tab's; the run still continues branch 1
        c.click("Continue this branch")
        c.wait_for(lambda cl: "continues branch **0**" in status_line(cl), 60, "the run continues branch 0")

        # -- switch model: the evaluator becomes the human; the next step waits for a person
        c.set_value("Role", "evaluator")
        c.set_value("Model name", "human")
        c.click("Use this model")
        c.wait_for(lambda cl: any("| evaluator | `human`" in md for md in cl.markdown_texts()), 20, "model table")
        c.click("Step")
        c.wait_for(lambda cl: any("Waiting for you" in md for md in cl.markdown_texts()), 30, "waiting status")
        c.set_value("Verdict", "Yes")
        c.set_value("Supporting view", 2)
        c.click("Override verdict")
        c.wait_for(heading(c, "### #8 Evaluation"), 30, "the person's verdict")
        c.wait_for(lambda cl: any("Finished: faithful" in md for md in cl.markdown_texts()), 20, "finished")
        assert app.engine.steps[8].model == "person"

        # -- edit a prompt and re-run step 2 with the replay agent, as a new branch
        c.set_value("Model name", f"replay:{session}")
        c.click("Use this model")
        c.wait_for(lambda cl: any("`replay:" in md for md in cl.markdown_texts()), 20, "replay model")
        c.set_value("Template", "evaluator")
        c.wait_for(lambda cl: len(str(cl.value("Template text"))) > 50, 10, "template text")
        edited = str(c.value("Template text")) + "\nEXTRA RULE: answer strictly.\n"
        c.set_value("Template text", edited)
        c.set_value("Timeline step", 2)
        c.wait_for(heading(c, "### #2 Evaluation"), 10, "step 2 selected")
        c.click("Re-run selected step")
        c.wait_for(lambda cl: any("Re-run of step #2" in md for md in cl.markdown_texts()), 30, "comparison")
        # the comparison diffs the prompts (the edited template as filled) and the raw answers
        c.wait_for(
            lambda cl: any(
                "+EXTRA RULE: answer strictly." in h and "Raw answer, before → after" in h for h in cl.html_texts()
            ),
            10,
            "the re-run diff",
        )
        new = app.engine.steps[-1]
        assert new.kind == "evaluate" and new.branch == 2 and "EXTRA RULE: answer strictly." in new.system + new.user
        assert new.model.startswith("replay:")
        c.wait_for(lambda cl: any("EXTRA RULE" in h for h in cl.html_texts()), 10, "filled prompt shown")
        # the edit applied to that step only: the record says so, the template in use is still the shipped one
        assert new.templates == {"evaluator": edited}
        assert any("for this step only" in md and "Re-run of step #2" in md for md in c.markdown_texts())
        c.wait_for(
            lambda cl: any(
                md.startswith(f"### #{new.index} Evaluation") and "edited `evaluator` template" in md
                for md in cl.markdown_texts()
            ),
            10,
            "the re-run step, its edit named",
        )
        from vlmpose_core.engine.prompts import default_template

        shipped = default_template("evaluator", app.engine.config.preset)
        assert app.engine.template("evaluator") == shipped
        c.set_value("Template", "proposer")
        c.wait_for(lambda cl: "EXTRA RULE" not in str(cl.value("Template text")), 10, "proposer template")
        c.set_value("Template", "evaluator")
        c.wait_for(
            lambda cl: str(cl.value("Template text")) == shipped, 10, "the evaluator template in use is the shipped one"
        )
        # save the template to a file
        out = session.parent / "evaluator_edited.txt"
        c.set_value("Template text", edited)
        c.set_value("Save to file", str(out))
        c.click("Save template")
        c.wait_for(lambda cl: out.exists(), 10, "saved template")
        assert "EXTRA RULE" in out.read_text()
        # exports
        c.click("Write result.json")
        c.wait_for(lambda cl: (session / "result.json").exists(), 20, "result.json")
        embedded = lambda: json.loads((session / "session.json").read_text())["scene"]["ref"].get("embedded")  # noqa: E731
        c.wait_for(lambda cl: embedded(), 20, "the scene copied into the session")
        assert (session / embedded()).read_bytes() == KITCHEN.read_bytes()  # the export carries its scene
        c.click("Export final scene (.glb)")
        c.wait_for(lambda cl: (session / "final_scene.glb").exists(), 20, "final glb")
        heads_before = [(r.index, r.kind, r.branch) for r in app.engine.chain()]
        n_steps = len(app.engine.steps)
    finally:
        c.close()
        app.close()

    # -- reopen the saved session with --session (no --scene: it comes from the session): same timeline
    from vlmpose_viewer.main import _build_app, build_parser

    app2 = _build_app(build_parser().parse_args(["--session", str(session), "--port", str(free_port())])).start()
    c2 = ViserTestClient(app2.url)
    try:
        wait_ready(c2)
        assert len(app2.engine.steps) == n_steps
        assert [(r.index, r.kind, r.branch) for r in app2.engine.chain()] == heads_before
        last = heads_before[-1]
        c2.wait_for(heading(c2, f"### #{last[0]} Evaluation"), 20, "reopened head entry")
        c2.wait_for(
            lambda cl: (b := cl.find("Branch")) and len(b[1]["props"].get("options", ())) == 3,
            20,
            "3 branches after reopen",
        )
        # the header names the session's models (the person left the evaluator on replay)
        names = sorted({spec["model"] for spec in app2.engine.models.values()})
        assert any(n.startswith("replay:") for n in names)
        header = c2.markdown_texts()[1]
        assert header.startswith("Models: ") and all(f"**{n}**" in header for n in names), header
    finally:
        c2.close()
        app2.close()


class _SlowAgent:
    """The heuristic agent, but each answer takes ``delay`` seconds (a model call in flight)."""

    def __init__(self, delay: float) -> None:
        from vlmpose_core.agents.registry import make_agent

        self.inner, self.delay, self.name = make_agent("heuristic"), delay, "slowtest"

    def answer(self, request):
        time.sleep(self.delay)
        reply = self.inner.answer(request)
        reply.model = self.name
        return reply


def test_run_status_busy_controls_two_tabs_errors_and_reset(session):
    from vlmpose_core.agents.registry import register_agent

    register_agent("slowtest")(lambda name="slowtest", arg=None, **_: _SlowAgent(1.2))
    app = start_app(session)
    c1, c2 = ViserTestClient(app.url), ViserTestClient(app.url)
    try:
        wait_ready(c1)
        # a bad model choice is a notification that says what to do
        c1.set_value("Model name", "openai/local-model")
        c1.set_value("API base", "")
        c1.click("Use this model")
        c1.wait_for(
            lambda cl: any("API base" in n.get("body", "") for n in cl.notifications.values()),
            20,
            "notification about the missing API base",
        )
        # a slow model: the status animates with elapsed seconds; conflicting controls are disabled
        c1.set_value("Model name", "slowtest")
        c1.click("Use this model")
        c1.wait_for(lambda cl: any("`slowtest`" in md for md in cl.markdown_texts()), 20, "slow model in use")
        c1.click("Step")
        status = status_line
        first = c1.wait_for(lambda cl: "Running" in status(cl) and status(cl), 10, "running status")
        assert not c1.enabled("Step") and not c1.enabled("Reset") and not c1.enabled("Redo from this step")
        c1.wait_for(lambda cl: "Running" in status(cl) and status(cl)[0] != first[0], 5, "spinner animation")
        assert "s" in first and "slowtest" in first
        c2.wait_for(lambda cl: "Running" in status_line(cl), 5, "second tab sees the run")
        c1.wait_for(heading(c1, "### #0 View choice"), 30, "slow step done")
        # Run, then Pause while the model call is in flight: the run stops after that step
        c1.click("Run")
        c1.wait_for(lambda cl: "Running" in status(cl) and cl.enabled("Pause"), 10, "auto-run with Pause enabled")
        c1.click("Pause")
        c1.wait_for(lambda cl: "Pausing" in status(cl), 5, "pausing while the step is in flight")
        c1.wait_for(
            lambda cl: "Paused" in status(cl) and "Ready" not in status(cl), 30, "paused after the step in flight"
        )
        settled(app, c1)  # the worker is idle: no further slow step started
        assert [r.kind for r in app.engine.chain()] == ["select_view", "select_target"] and "Paused" in status(c1)
        # Run to the end with the heuristic; both tabs see the same finished timeline
        c1.set_value("Model name", "heuristic")
        c1.click("Use this model")
        c1.wait_for(lambda cl: any("| evaluator | `heuristic`" in md for md in cl.markdown_texts()), 20, "heuristic")
        c1.click("Run")
        c1.wait_for(lambda cl: "Finished: faithful" in status(cl), 60, "run finished")
        saved = json.loads((session / "result.json").read_text())  # kept current as the run ends
        assert saved["status"] == "faithful" and saved["target"] == "mug" and saved["iterations"] >= 1
        c2.wait_for(lambda cl: "Finished: faithful" in status(cl), 10, "second tab finished")
        assert app.engine.iterations >= 1 and app.engine.status == "faithful"
        last = app.engine.chain()[-1].index
        for cl in (c1, c2):
            cl.wait_for(heading(cl, f"### #{last} Evaluation"), 10, "same head in both tabs")
        # Step after the end does nothing to the run and says so
        c1.click("Step")
        c1.wait_for(
            lambda cl: any(n.get("title") == "The run has ended" for n in cl.notifications.values()),
            10,
            "a notice that the run has ended",
        )
        assert len(app.engine.steps) == last + 1 and app.engine.status == "faithful"
        # Reset: a new run (with the instruction from the Run setup tab) in a new session folder
        old_dir, old_steps = app.engine.session_dir, len(app.engine.steps)
        c1.set_value("Instruction", "Put the mug on the plate")
        c1.click("Reset")
        c1.wait_for(lambda cl: "Ready" in status(cl) and "0 step(s)" in status(cl), 30, "reset")
        assert app.engine.session_dir != old_dir and app.engine.instruction == "Put the mug on the plate"
        assert (old_dir / "steps.jsonl").read_text().count('"event": "step"') == old_steps  # old run kept
        # with no step yet, Stop and Redo cannot act and are disabled
        assert not c1.enabled("Stop") and not c1.enabled("Redo from this step")
        # Ready after a step: nothing runs, so Stop has nothing to end and stays off
        press_step(c1, "### #0 View choice")
        c1.wait_for(lambda cl: "Ready" in status(cl) and "1 step(s)" in status(cl), 20, "ready")
        assert not c1.enabled("Stop") and app.engine.status == "running"
    finally:
        c1.close()
        c2.close()
        app.close()


class _FakeOpenAI:
    """A local OpenAI-compatible chat endpoint (the network edge) answering one fixed JSON text."""

    def __init__(self, content: str) -> None:
        import http.server
        import json
        import threading

        self.requests: list[dict] = []
        outer = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_POST(self):  # noqa: N802 - http.server API
                body = self.rfile.read(int(self.headers.get("Content-Length", 0)))
                outer.requests.append(json.loads(body or b"{}"))
                reply = json.dumps(
                    {
                        "id": "chatcmpl-test",
                        "object": "chat.completion",
                        "created": int(time.time()),
                        "model": "fake-vlm",
                        "choices": [
                            {"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": "stop"}
                        ],
                        "usage": {"prompt_tokens": 123, "completion_tokens": 17, "total_tokens": 140},
                    }
                ).encode()
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(reply)))
                self.end_headers()
                self.wfile.write(reply)

            def log_message(self, *args):
                pass

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        threading.Thread(target=self.httpd.serve_forever, daemon=True).start()

    def close(self) -> None:
        self.httpd.shutdown()


def test_vlm_chosen_in_the_page_answers_through_its_api_base(session):
    fake = _FakeOpenAI('{"Image number": 2, "Reasoning": "view 2 shows every object clearly"}')
    app = start_app(session)
    c = ViserTestClient(app.url)
    try:
        wait_ready(c)
        # a model name litellm cannot route is refused when it is set (no network call), in one line
        c.set_value("Model name", "totally-bogus-model-xyz")
        c.click("Use this model")
        c.wait_for(
            lambda cl: any(
                "not a model name litellm can route" in n.get("body", "") for n in cl.notifications.values()
            ),
            30,
            "unknown model refused",
        )
        assert all(spec["model"] == "heuristic" for spec in app.engine.models.values())
        c.set_value("Role", "view_choice")
        c.set_value("Model name", "openai/fake-vlm")
        c.set_value("API base", fake.url)
        c.click("Use this model")
        c.wait_for(
            lambda cl: any("| view_choice | `openai/fake-vlm` @ " in md for md in cl.markdown_texts()),
            20,
            "the VLM in the model table",
        )
        press_step(c, "### #0 View choice", timeout=90)
        entry = next(md for md in c.markdown_texts() if md.startswith("### #0 View choice"))
        assert "openai/fake-vlm" in entry and "**Chosen view:** 2" in entry and "tokens 123 in / 17 out" in entry
        assert fake.requests and fake.requests[0]["model"] == "fake-vlm"
        assert any("view 2 shows every object clearly" in md for md in c.markdown_texts())
        with c._lock:
            chosen = [
                e
                for e in c.gui.values()
                if e["type"] == "GuiImageMessage" and e["props"].get("label") == "Chosen view 2"
            ]
        assert chosen and chosen[0]["props"]["visible"]
        # a session started with a name litellm cannot route (--model): the failed call is one short line, once
        app.engine.set_agent("target_selection", "totally-bogus-model-xyz")
        c.click("Step")
        c.wait_for(
            lambda cl: any("select target step failed" in n.get("title", "") for n in red_toasts(cl)),
            30,
            "the failed call",
        )
        body = next(n["body"] for n in red_toasts(c) if "select target step failed" in n.get("title", ""))
        assert "knows no provider" in body and "Pass in the LLM provider" not in body and "\n" not in body, body
        assert "step failed: " not in body and len(body) < 400, body
        c.wait_for(lambda cl: "Error:" in status_line(cl), 10, "the error in the status line")
        assert status_line(c).count("knows no provider") == 1, status_line(c)
    finally:
        c.close()
        app.close()
        fake.close()


def test_human_agent_answers_through_the_page(session):
    app = start_app(session, model="human")
    c = ViserTestClient(app.url)
    try:
        wait_ready(c)
        c.click("Step")
        c.wait_for(lambda cl: "Waiting for you" in status_line(cl), 30, "waiting for a person")
        c.wait_for(
            lambda cl: "Image number" in str(cl.value("Answer (JSON)")) and cl.enabled("Send answer"),
            10,
            "answer skeleton",
        )
        # before answering, the person sees what the model would see: every view and the filled prompt
        pending = app.engine.pending()

        def shown_images(cl, prefix):
            return [
                e
                for e in cl.gui.values()
                if e["type"] == "GuiImageMessage"
                and str(e["props"].get("label", "")).startswith(prefix)
                and e["props"].get("visible")
                and len(e["props"].get("_data") or b"") > 500
            ]

        c.wait_for(lambda cl: len(shown_images(cl, "Pending view")) == len(pending.images) == 4, 10, "all views")
        c.wait_for(
            lambda cl: (
                any("waits for you: select view" in md for md in cl.markdown_texts())
                and any(INSTRUCTION in h and h.startswith("<pre") for h in cl.html_texts())
            ),
            10,
            "the filled prompt",
        )
        c.set_value("Answer (JSON)", '{"Image number": 3, "Reasoning": "I like view 3"}')
        c.click("Send answer")
        c.wait_for(heading(c, "### #0 View choice"), 30, "the person's view choice")
        entry = next(md for md in c.markdown_texts() if md.startswith("### #0 View choice"))
        assert "`person`" in entry and "**Chosen view:** 3" in entry
        c.wait_for(lambda cl: "Waiting for you" in status_line(cl), 30, "next step waits too")
        # target selection: the labelled image and its label -> name list
        labels = dict(app.engine.pending().labels)
        c.wait_for(
            lambda cl: shown_images(cl, "Labelled image") and not shown_images(cl, "Pending view"),
            10,
            "the labelled image",
        )
        listing = next(md for md in c.markdown_texts() if "waits for you: select target" in md)
        assert labels and all(f"- {n}: {name}" in listing for n, name in labels.items()), listing
        # a malformed answer is a notification, not a crash
        c.set_value("Answer (JSON)", '{"Target label": 99}')
        c.click("Send answer")
        c.wait_for(
            lambda cl: any("Send answer failed" in n.get("title", "") for n in cl.notifications.values()),
            20,
            "notification for a bad answer",
        )
        # a valid target: the evaluation waits with its views; then the proposal shows its supporting view
        c.set_value(
            "Answer (JSON)",
            json.dumps(
                {
                    "Target label": next(n for n, v in labels.items() if v == "mug"),
                    "Related labels": [next(n for n, v in labels.items() if v == "plate")],
                    "Reasoning": "",
                }
            ),
        )
        c.click("Send answer")
        c.wait_for(
            lambda cl: (
                any("waits for you: evaluate" in md for md in cl.markdown_texts())
                and len(shown_images(cl, "Pending view")) == 4
            ),
            30,
            "evaluation views",
        )
        c.set_value("Verdict", "No")
        c.set_value("Supporting view", 2)
        c.click("Override verdict")
        c.wait_for(
            lambda cl: (
                any("waits for you: propose" in md for md in cl.markdown_texts())
                and shown_images(cl, "Supporting view (the proposer's input)")
                and len(shown_images(cl, "Pending view")) == 2
            ),
            30,  # the default preset adds a close-up
            "the proposer's supporting view and its close-up",
        )
    finally:
        c.close()
        app.close()


def test_point_cloud_scene_is_shown_as_points(tmp_path):
    """RGB-D scenes are point clouds: each object goes to the page once as a point cloud."""
    from vlmpose_core.scene.io import load_scene
    from vlmpose_core.scene.model import Scene, SceneObject
    from vlmpose_viewer.server import ViewerApp

    mesh_scene = load_scene(KITCHEN)
    objects = []
    for obj in mesh_scene.objects:
        pts = np.asarray(obj.mesh.sample(800), dtype=np.float32)
        objects.append(
            SceneObject(
                name=obj.name,
                kind="points",
                pose=obj.pose,
                points=pts,
                point_colors=np.full((len(pts), 3), 128, np.uint8),
                scenery=obj.scenery,
                semantic_axes=obj.semantic_axes,
            )
        )
    scene = Scene(objects=objects, frame=mesh_scene.frame, source=None)
    app = ViewerApp(
        scene, instruction=INSTRUCTION, model="heuristic", port=free_port(), session_dir=tmp_path / "s"
    ).start()
    c = ViserTestClient(app.url)
    try:
        c.wait_for(lambda cl: "/scene/mug" in cl.scene and "/scene/table" in cl.scene, 20, "scene nodes")
        with c._lock:
            kinds = {name: node["type"] for name, node in c.scene.items() if name.startswith("/scene/")}
        assert kinds.get("/scene/mug") == "PointCloudMessage" and kinds.get("/scene/table") == "PointCloudMessage"
    finally:
        c.close()
        app.close()


_RELEASE = None  # threading.Event the blocking test agent waits on (a model call in flight)


class _BlockingAgent:
    """The heuristic agent, but each answer waits for ``_RELEASE`` (up to 60 s): a long model call."""

    def __init__(self) -> None:
        from vlmpose_core.agents.registry import make_agent

        self.inner, self.name, self.returned = make_agent("heuristic"), "blocktest", 0

    def answer(self, request):
        _RELEASE.wait(60)
        self.returned += 1
        reply = self.inner.answer(request)
        reply.model = self.name
        return reply


def test_stop_abandons_the_call_in_flight_pause_says_it_waits_and_step_resumes(session):
    import threading

    from vlmpose_core.agents.registry import register_agent

    global _RELEASE
    _RELEASE = threading.Event()
    made: list = []
    register_agent("blocktest")(lambda name="blocktest", arg=None, **_: made.append(_BlockingAgent()) or made[-1])
    # model calls other tests of this process abandoned may still be running out their scripted delays
    earlier_calls = {t for t in threading.enumerate() if t.name == "vlmpose-model-call"}
    app = start_app(session)
    c = ViserTestClient(app.url)
    try:
        wait_ready(c)
        press_step(c, "### #0 View choice")
        press_step(c, "### #1 Target selection")
        c.set_value("Model name", "blocktest")
        c.click("Use this model")
        c.wait_for(lambda cl: any("| evaluator | `blocktest`" in md for md in cl.markdown_texts()), 20, "blocktest")
        c.click("Run")
        c.wait_for(lambda cl: "Running evaluate" in status_line(cl) and cl.enabled("Pause"), 20, "call in flight")
        assert "Stop abandons it" in status_line(c)
        # the page still reads the session while the call is in flight
        c.set_value("Timeline step", 0)
        c.wait_for(
            lambda cl: any(md.startswith("### #0 View choice") for md in cl.markdown_texts()),
            10,
            "earlier entry shown during the call",
        )
        c.click("Pause")
        c.wait_for(lambda cl: "Pausing" in status_line(cl) and "Stop" in status_line(cl), 10, "pause says it waits")
        began = time.monotonic()
        c.click("Stop")
        c.wait_for(lambda cl: "Stopped" in status_line(cl), 10, "stopped at once")
        assert time.monotonic() - began < 3.0
        c.wait_for(
            lambda cl: any(
                n.get("title") == "Stopped" and "abandoned" in n.get("body", "") for n in cl.notifications.values()
            ),
            10,
            "notification",
        )
        assert len(app.engine.records()) == 2 and app.engine.status == "stopped"
        _RELEASE.set()  # the late answer arrives: dropped
        c.wait_for(lambda cl: made and made[0].returned == 1, 10, "late answer returned")
        wait_until(
            lambda: not any(t.name == "vlmpose-model-call" and t not in earlier_calls for t in threading.enumerate()),
            30,
            what="the abandoned call's thread ending with its late answer",
        )
        settled(app, c)
        assert len(app.engine.records()) == 2
        events = (session / "steps.jsonl").read_text()
        assert events.count('"event": "abandoned"') == 1
        # Step resumes the stopped run: the abandoned evaluation runs again
        c.set_value("Model name", "heuristic")
        c.click("Use this model")
        c.wait_for(lambda cl: any("| evaluator | `heuristic`" in md for md in cl.markdown_texts()), 20, "heuristic")
        # the selection stayed on step 0, where the user put it; at the end again, the timeline follows new steps
        assert c.value("Timeline step") == 0
        assert any(md.startswith("### #0 View choice") for md in c.markdown_texts())
        c.set_value("Timeline step", 1)
        press_step(c, "### #2 Evaluation")
        assert [r.kind for r in app.engine.chain()] == ["select_view", "select_target", "evaluate"]
    finally:
        _RELEASE.set()
        c.close()
        app.close()


def test_rgbd_scene_segmentation_toggle_and_rename(tmp_path):
    """``--rgbd DIR``: per-object colours on/off, and object_1 … renamed before the run starts."""
    from vlmpose_core.scene import assets
    from vlmpose_core.engine.records import LoopConfig
    from vlmpose_core.geometry.camera import Camera
    from vlmpose_core.render.renderer import Renderer
    from vlmpose_core.scene.rgbd import load_rgbd, write_frame
    from vlmpose_viewer.server import ViewerApp

    mesh = assets.tabletop_scene([assets.Placement("mug", -0.15, 0.0), assets.Placement("box", 0.12, -0.02)])
    cam = Camera.look_at(
        [0.0, assets.TABLE_TOP + 0.55, 0.7], [0.0, assets.TABLE_TOP, 0.0], width=200, height=150, hfov_deg=60
    )
    with Renderer(mesh) as r:
        view = r.render([cam], number_views=False)[0]
    folder = write_frame(tmp_path / "frame", view.rgb, view.depth, view.camera)
    scene = load_rgbd(folder)
    movable = [o.name for o in scene.objects if not o.scenery]
    assert movable == ["object_1", "object_2"]  # left to right: the mug, then the box
    app = ViewerApp(
        scene,
        instruction="Place the mug to the right of the box",
        model="heuristic",
        port=free_port(),
        session_dir=tmp_path / "s",
        config=LoopConfig(views=2, size=128),
        scene_args={"rgbd": folder},
    ).start()
    c = ViserTestClient(app.url)
    try:
        wait_ready(c)
        node = "/scene/object_1"
        with c._lock:
            own = c.scene[node]["props"]["colors"]
        c.set_value("Segmentation colours", True)
        c.wait_for(lambda cl: cl.scene[node]["props"]["colors"] != own, 10, "segment colours")
        with c._lock:
            seg = {n: bytes(c.scene[f"/scene/{n}"]["props"]["colors"]) for n in movable}
        assert len(set(seg[movable[0]][i : i + 3] for i in range(0, 300, 3))) == 1  # one colour per object
        assert seg[movable[0]][:3] != seg[movable[1]][:3]
        c.set_value("Segmentation colours", False)
        c.wait_for(lambda cl: cl.scene[node]["props"]["colors"] == own, 10, "own colours back")
        # rename both clusters; the selection step then finds the objects the instruction names
        for old, new in (("object_1", "mug"), ("object_2", "box")):
            c.set_value("Object", old)
            c.set_value("New name", new)
            c.click("Rename object")
            c.wait_for(lambda cl: new in cl.find("Object")[1]["props"]["options"], 10, f"{new} listed")
        assert [o.name for o in app.scene.objects if not o.scenery] == ["mug", "box"]
        press_step(c, "### #0 View choice")
        press_step(c, "### #1 Target selection")
        entry = next(md for md in c.markdown_texts() if md.startswith("### #1 Target selection"))
        assert "**Target:** mug" in entry and "**Related:** box" in entry
        # after the run started, Rename cannot act: its button is disabled (its hint says why)
        c.wait_for(lambda cl: not cl.enabled("Rename object"), 10, "rename disabled during a run")
        assert "Before the first step" in c.find("Rename object")[1]["props"].get("hint", "")
    finally:
        c.close()
        app.close()
    # reopened with --session alone: the recorded --rgbd folder is lifted again and the names come back
    from vlmpose_viewer.main import _build_app, build_parser

    app2 = _build_app(build_parser().parse_args(["--session", str(tmp_path / "s"), "--port", str(free_port())]))
    app2.start()
    c2 = ViserTestClient(app2.url)
    try:
        c2.wait_for(
            lambda cl: any(
                md.startswith("### #1 Target selection") and "**Target:** mug" in md for md in cl.markdown_texts()
            ),
            90,
            "reopened timeline with the new names",
        )
        c2.wait_for(
            lambda cl: {"mug", "box"} <= set(cl.find("Object")[1]["props"]["options"]),
            20,
            "the Object choices renamed too",
        )  # sent after the timeline: wait for it as well
    finally:
        c2.close()
        app2.close()


def red_toasts(c: ViserTestClient) -> list[dict]:
    with c._lock:
        return [n for n in c.notifications.values() if n.get("color") == "red"]


def test_selection_errors_model_header_look_through_reset_and_downloads(session):
    """QA findings: the selection stays where the user put it; stale errors go; the Model header follows
    the engine; looking through a frustum hides the frusta; Reset says where the new run is saved;
    exports arrive as downloads; the Angle field shows what is applied."""
    app = start_app(session)
    c = ViserTestClient(app.url)
    c2 = None
    try:
        wait_ready(c)
        for expect in ("### #0 View choice", "### #1 Target selection", "### #2 Evaluation", "### #3 Proposal"):
            press_step(c, expect)
        # -- a numeric override the engine refuses: advice for a person, no model-facing sentence
        c.set_value("Angle (deg)", 5000.0)
        c.click("Override action")
        c.wait_for(
            lambda cl: any("Override action failed" in n.get("title", "") for n in red_toasts(cl)),
            20,
            "override refused",
        )
        body = next(n["body"] for n in red_toasts(c) if "Override action failed" in n.get("title", ""))
        assert "Angle" in body and "Reply with one JSON object" not in body, body
        assert "Error" not in status_line(c)  # this tab's mistake, not an error of the run
        # -- the Angle field: text that is not a number leaves the old value, and the page shows it again
        c.set_value("Angle (deg)", 30.0)
        c.set_local_value("Angle (deg)", None)  # the field shows a blank; the server still holds 30
        c.click("Override action")
        c.wait_for(lambda cl: cl.value("Angle (deg)") == 30.0, 10, "the applied angle shown again")
        c.wait_for(
            lambda cl: any(
                "applying" in n.get("body", "") and "30° about y" in n.get("body", "")
                for n in cl.notifications.values()
            ),
            10,
            "what is applied",
        )
        c.wait_for(heading(c, "### #4 Apply action"), 30, "override applied")
        # a later step succeeded: the old error is gone from the status line and its toast is closed
        c.wait_for(lambda cl: "Error:" not in status_line(cl) and not red_toasts(cl), 10, "stale error cleared")

        # -- the selection stays on step 2 through a model change from another tab; Redo branches from it
        c2 = ViserTestClient(app.url)
        c2.component("Use this model")
        c.set_value("Timeline step", 2)
        c.wait_for(lambda cl: any(md.startswith("### #2 Evaluation") for md in cl.markdown_texts()), 10, "step 2")
        c2.set_value("Model name", "human")
        c2.click("Use this model")
        c.wait_for(lambda cl: any("| evaluator | `human`" in md for md in cl.markdown_texts()), 20, "human in use")
        assert c.value("Timeline step") == 2 and c.value("Go to step #") == 2
        # the header follows the engine's models, also back to the start-up model
        c.wait_for(lambda cl: "Model: **human**" in cl.markdown_texts()[1], 10, "header says human")
        c2.set_value("Model name", "heuristic")
        c2.click("Use this model")
        c.wait_for(
            lambda cl: "heuristic" in cl.markdown_texts()[1] and "human" not in cl.markdown_texts()[1],
            10,
            "header says heuristic again",
        )
        assert c.value("Go to step #") == 2
        c.click("Redo from this step")
        c.wait_for(
            lambda cl: any("just before step #2" in n.get("body", "") for n in cl.notifications.values()),
            20,
            "redo from step 2",
        )
        assert [r.index for r in app.engine.chain()] == [0, 1]
        press_step(c, "### #5 Evaluation")  # at the end: the timeline follows the new step

        # -- look through a frustum: the frusta hide, Back to overview restores view and frusta
        c.wait_for(lambda cl: "/frusta/view_2" in cl.scene, 10, "frusta")
        n_cam = len(c.camera_messages)
        c.click_node("/frusta/view_2")
        c.wait_for(lambda cl: cl.visible("Back to overview") and len(cl.camera_messages) > n_cam, 10, "looking")
        c.wait_for(
            lambda cl: all(cl.scene[n].get("visible") is False for n in cl.scene if n.startswith("/frusta/view_")),
            10,
            "frusta hidden",
        )
        n_cam = len(c.camera_messages)
        c.click("Back to overview")
        c.wait_for(lambda cl: not cl.visible("Back to overview") and len(cl.camera_messages) > n_cam, 10, "overview")
        c.wait_for(
            lambda cl: all(cl.scene[n].get("visible") is not False for n in cl.scene if n.startswith("/frusta/view_")),
            10,
            "frusta back",
        )

        # -- exports are written in the session folder and sent to the browser
        c.click("Write result.json")
        c.wait_for(lambda cl: "result.json" in cl.downloads, 20, "result.json download")
        assert json.loads(c.downloads["result.json"]) == json.loads((session / "result.json").read_text())
        c.click("Export final scene (.glb)")
        c.wait_for(lambda cl: "final_scene.glb" in cl.downloads, 20, "glb download")
        assert c.downloads["final_scene.glb"][:4] == b"glTF" and (session / "final_scene.glb").exists()

        # -- an instruction the heuristic cannot interpret: advice to change it, then Reset
        c.set_value("Instruction", "Do a backflip")
        c.click("Reset")
        c.wait_for(
            lambda cl: any(n.get("title") == "New session folder" for n in cl.notifications.values()),
            30,
            "reset notification",
        )
        new_dir = app.session_dir
        assert new_dir != session and new_dir.name.startswith(session.name + "+")
        assert any(str(new_dir) in n.get("body", "") for n in c.notifications.values())
        c.wait_for(
            lambda cl: (
                str(new_dir) in status_line(cl)
                and any(str(new_dir) in md and "Session folder" in md for md in cl.markdown_texts())
            ),
            10,
            "new folder shown",
        )
        assert not any("written to" in md for md in c.markdown_texts())  # old export text gone
        for n in range(3):  # view choice passes; target selection reads the instruction
            c.click("Step", timeout=30)
            c.wait_for(lambda cl: len(app.engine.records()) > n and cl.enabled("Step"), 30, "a step")
            if app.engine.records()[-1].error:
                break
        c.wait_for(lambda cl: red_toasts(cl), 10, "the heuristic refuses the instruction")
        body = red_toasts(c)[0]["body"]
        assert "change the instruction in Run setup, then press Reset" in body and "Model tab" not in body, body
        c.wait_for(lambda cl: "Error:" in status_line(cl), 5, "error shown")
        # a newly opened tab sees the status, but no old toast
        c3 = ViserTestClient(app.url)
        try:
            c3.wait_for(lambda cl: "Error:" in status_line(cl), 10, "status in the new tab")
            settled(app, c3)  # everything the new tab was sent on connecting has arrived
            assert not c3.notifications
        finally:
            c3.close()
        c.set_value("Instruction", INSTRUCTION)
        c.click("Reset")
        c.wait_for(
            lambda cl: "0 step(s)" in status_line(cl) and "Error:" not in status_line(cl) and not red_toasts(cl),
            30,
            "reset clears the error",
        )
    finally:
        if c2 is not None:
            c2.close()
        c.close()
        app.close()


def test_reopened_session_shows_its_own_settings_and_reset_keeps_them(tmp_path):
    """A session recorded with 4 views at 128 px, 3 iterations, evaluator axes and the paper preset shows
    those, not the defaults."""
    from vlmpose_core.cli.main import main
    from vlmpose_core.scene.io import load_scene
    from vlmpose_core.engine.records import LoopConfig
    from vlmpose_viewer.server import ViewerApp

    recorded = tmp_path / "recorded"
    assert (
        main(
            run_argv(
                KITCHEN,
                INSTRUCTION,
                recorded,
                "--model",
                "heuristic",
                "--views",
                "4",
                "--size",
                "128",
                "--max-iterations",
                "3",
                "--evaluator-axes",
                "--preset",
                "paper",
            )
        )
        == 0
    )
    app = ViewerApp(
        load_scene(KITCHEN),
        instruction=INSTRUCTION,
        model="heuristic",
        port=free_port(),
        session_dir=recorded,
        reopen=True,
        config=LoopConfig(),
    ).start()
    c = ViserTestClient(app.url)
    try:
        wait_ready(c)
        c.wait_for(
            lambda cl: cl.value("Views") == 4 and cl.value("What the model sees") == "paper",
            20,
            "the session's view count and preset",
        )
        assert (c.value("Views"), c.value("Image size"), c.value("Max iterations")) == (4, 128, 3)
        assert c.value("Top-down view") is False
        c.click("Reset")
        c.wait_for(
            lambda cl: (
                app.session_dir != recorded and app.engine is not None and app.engine.session_dir == app.session_dir
            ),
            30,
            "a new run after Reset",
        )
        config = app.engine.config
        assert (config.views, config.size, config.max_iterations, config.evaluator_axes) == (4, 128, 3, True)
        assert config.preset == "paper" and not config.top_view
    finally:
        c.close()
        app.close()


def test_unroutable_model_and_taken_port_are_one_line_before_serving(tmp_path):
    """A model name litellm cannot route and a port something listens on are refused at start-up."""
    proc = run_cli("--scene", str(KITCHEN), "--model", "not-a-model", "--port", str(free_port()), timeout=60)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 1 and len(lines) == 1 and "not-a-model" in lines[0], proc.stderr
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        proc = run_cli("--scene", str(KITCHEN), "--port", str(port))
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 1 and len(lines) == 1 and f"port {port} is taken" in lines[0], proc.stderr
    assert "http://" not in proc.stdout


def test_session_opens_at_the_step_asked_for(tmp_path):
    """`vlmpose-viewer --session DIR --step N` shows step #N, not the last one."""
    from vlmpose_core.cli.main import main
    from vlmpose_core.scene.io import load_scene
    from vlmpose_viewer.server import ViewerApp

    recorded = tmp_path / "recorded"
    assert (
        main(run_argv(KITCHEN, INSTRUCTION, recorded, "--model", "heuristic", *SMALL_VIEWS, "--max-iterations", "2"))
        == 0
    )
    app = ViewerApp(
        load_scene(KITCHEN),
        instruction=INSTRUCTION,
        model="heuristic",
        port=free_port(),
        session_dir=recorded,
        reopen=True,
        open_at_step=2,
    ).start()
    c = ViserTestClient(app.url)
    try:
        wait_ready(c)
        c.wait_for(
            lambda cl: any(md.startswith("### #2 Evaluation") for md in cl.markdown_texts()), 20, "step #2 shown"
        )
        c.wait_for(lambda cl: cl.value("Go to step #") == 2, 20, "Go to step # at 2")  # a later message
        assert len(app.engine.steps) > 3
    finally:
        c.close()
        app.close()
    proc = run_cli("--scene", str(KITCHEN), "--step", "2", "--port", str(free_port()))
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 1 and len(lines) == 1 and "--session" in lines[0], proc.stderr
