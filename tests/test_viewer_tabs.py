"""Per-tab viewer behaviour through the real server and viser's websocket protocol.

Two clients are two browser tabs: each has its own selection, viewed branch and form drafts;
a command carries the values of the tab that sent it. A gizmo drag fills that tab's form and
applies nothing. The step list, the slider marks and "Go to step #" name the engine's step
ids; hotkeys arrive as command-palette triggers, as the browser sends them.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_viewer import KITCHEN, heading, node_pose, press_step, settled, start_app, status_line, wait_ready  # noqa: E402
from viser_client import ViserTestClient  # noqa: E402
from waiting import wait_until  # noqa: E402

pytestmark = pytest.mark.skipif(not KITCHEN.exists(), reason="needs sample_scenes/kitchen.glb")

FIRST_FOUR = ("### #0 View choice", "### #1 Target selection", "### #2 Evaluation", "### #3 Proposal")


def shows(c: ViserTestClient, title: str) -> bool:
    return any(md.startswith(title) for md in c.markdown_texts())


def step_list_ids(c: ViserTestClient) -> list[int]:
    """Step ids in the rows of the step list table, top to bottom."""
    table = next((h for h in c.html_texts() if "<table" in h and "verdict / action" in h), "")
    return [int(m) for m in re.findall(r"<tr[^>]*><td[^>]*>#(\d+)</td>", table)]


def highlighted_id(c: ViserTestClient) -> int | None:
    table = next((h for h in c.html_texts() if "<table" in h and "verdict / action" in h), "")
    m = re.search(r"<tr style='background[^']*'><td[^>]*>#(\d+)</td>", table)
    return int(m.group(1)) if m else None


def slider_mark(c: ViserTestClient) -> str | None:
    """The mark label under the slider's current position (e.g. "#17")."""
    with c._lock:
        _, entry = c.find("Timeline step")
        marks = entry["props"].get("_marks") or ()
        value = entry["value"]
    return next((m["label"] for m in marks if float(m["value"]) == float(value)), None)


@pytest.fixture()
def two_tabs(tmp_path):
    app = start_app(tmp_path / "session")
    a, b = ViserTestClient(app.url), ViserTestClient(app.url)
    try:
        wait_ready(a)
        wait_ready(b)
        for title in FIRST_FOUR:
            press_step(a, title)
        b.wait_for(lambda cl: shows(cl, "### #3 Proposal"), 10, "tab B at the proposal")
        yield app, a, b
    finally:
        a.close()
        b.close()
        app.close()


def test_two_tabs_have_their_own_selection_and_drafts(two_tabs):
    from vlmpose_core.engine.prompts import default_template

    app, a, b = two_tabs
    # selection: A goes to step #1, B stays at the end
    a.set_value("Timeline step", 1)
    a.wait_for(lambda cl: shows(cl, "### #1 Target selection"), 10, "A shows #1")
    settled(app, a, b)
    assert shows(b, "### #3 Proposal") and not shows(b, "### #1 Target selection")
    assert (a.value("Go to step #"), b.value("Go to step #")) == (1, 3)
    # template drafts: each tab types its own; B's button applies B's text, A keeps its draft
    for c, mark in ((a, "RULE FROM TAB A"), (b, "RULE FROM TAB B")):
        c.set_value("Template", "evaluator")
        c.wait_for(lambda cl: len(str(cl.value("Template text"))) > 50, 10, "template text")
        c.set_value("Template text", default_template("evaluator") + f"\n{mark}\n")
    b.click("Use edited template")
    b.wait_for(
        lambda cl: any(n.get("title") == "Template in use" for n in cl.notifications.values()), 20, "template in use"
    )
    in_use = app.engine.prompts.text("evaluator")
    assert "RULE FROM TAB B" in in_use and "RULE FROM TAB A" not in in_use
    assert "RULE FROM TAB A" in str(a.value("Template text"))
    # model drafts: A types a model but does not press; B's press uses B's field
    a.set_value("Model name", "human")
    b.click("Use this model")
    b.wait_for(lambda cl: any(n.get("title") == "Model changed" for n in cl.notifications.values()), 20, "changed")
    assert all(spec["model"] == "heuristic" for spec in app.engine.models.values())
    assert a.value("Model name") == "human"
    # jump by step id: "Go to step #" in B; A's selection stays
    b.set_value("Go to step #", 2)
    b.wait_for(lambda cl: shows(cl, "### #2 Evaluation"), 10, "B jumped to #2")
    assert a.value("Go to step #") == 1


def test_typed_override_is_applied_exactly_and_a_drag_applies_nothing(two_tabs):
    from vlmpose_core.engine.answers import build
    from vlmpose_core.geometry.pose import rotation_about_axis
    from vlmpose_viewer.scene_view import pose_to_viser

    app, a, b = two_tabs
    engine = app.engine
    proposed = tuple(engine.steps[3].answer.translation)
    # B drags the target: B's form holds the drag, a white preview shows it, nothing is applied
    pose = node_pose(b, "/scene/mug")
    dragged = pose.copy()
    dragged[:3, :3] = rotation_about_axis("y", 90.0) @ pose[:3, :3]
    dragged[:3, 3] += [0.1, 0.0, 0.0]
    b.set_value("Drag the target", True)
    b.wait_for(lambda cl: cl.scene.get("/override_gizmo", {}).get("visible") is True, 10, "gizmo shown")
    wxyz, pos = pose_to_viser(dragged)
    b.drag_gizmo("/override_gizmo", tuple(wxyz), tuple(pos))
    b.wait_for(lambda cl: abs(float(cl.value("Angle (deg)")) - 90.0) < 1e-3, 10, "the drag in B's form")
    b.wait_for(
        lambda cl: (
            cl.scene.get("/override_preview", {}).get("visible", True) is not False and "/override_preview" in cl.scene
        ),
        10,
        "the preview of the dragged pose",
    )
    b.wait_for(lambda cl: any(md.startswith("**Dragged:**") for md in cl.markdown_texts()), 10, "the drag's end")
    settled(app, a, b)
    assert len(engine.steps) == 4 and engine.steps[3].override is None  # the drag applied nothing
    assert np.allclose(node_pose(b, "/scene/mug"), pose, atol=1e-6)  # the mug itself did not move
    assert "/override_preview" not in a.scene  # A's 3D view has no trace of B's drag
    assert tuple(a.value("Translation t̂ (axis units)")) == pytest.approx(proposed, abs=1e-3)
    # A types -3 and 45 degrees; commands and refreshes from B in between do not touch A's fields
    a.set_value("Translation t̂ (axis units)", (0.0, 0.0, -3.0))
    a.set_value("Rotation axis", "y")
    a.set_value("Angle (deg)", 45.0)
    for _ in range(2):
        before = titles(b).count("Model changed")
        b.click("Use this model")
        b.wait_for(lambda cl: titles(cl).count("Model changed") > before, 10, "model set")
    settled(app, a, b)
    assert tuple(a.value("Translation t̂ (axis units)")) == (0.0, 0.0, -3.0) and a.value("Angle (deg)") == 45.0
    a.click("Override action")
    a.wait_for(heading(a, "### #4 Apply action"), 30, "the typed override applied")
    answer = engine.steps[3].override.answer
    assert tuple(answer.translation) == (0.0, 0.0, -3.0)
    assert (answer.dominant_rotation_axis, answer.angle) == ("y", 45.0)
    applied = engine.steps[4]
    typed = build("proposer", translation=(0.0, 0.0, -3.0), dominant_rotation_axis="y", angle=45.0, reasoning="")
    assert np.allclose(applied.pose_after, engine.pose_after("mug", np.asarray(applied.pose_before), typed))


def timeline_sliders(c: ViserTestClient) -> list[dict]:
    """Every timeline slider on the page (``uuid`` added): there is one."""
    with c._lock:
        return [{**e, "uuid": u} for u, e in c.gui.items() if e["props"].get("label") == "Timeline step"]


def test_step_list_slider_and_branches_name_the_same_ids(two_tabs):
    app, a, b = two_tabs
    press_step(a, "### #4 Apply action")
    a.wait_for(lambda cl: slider_mark(cl) == "#4", 10, "#4 marked at the end of the slider")
    (before,) = timeline_sliders(a)
    a.set_value("Timeline step", 2)
    a.wait_for(lambda cl: shows(cl, "### #2 Evaluation"), 10, "#2 selected")
    a.click("Redo from this step")
    a.wait_for(lambda cl: len(cl.find("Branch")[1]["props"].get("options", ())) == 2, 20, "two branches")
    press_step(a, "### #5 Evaluation")
    engine = app.engine
    for c in (a, b):
        chain = [r.index for r in engine.chain()]
        c.wait_for(lambda cl: step_list_ids(cl) == chain, 10, "the step list of the run's branch")
        assert chain == [0, 1, 5]
        assert highlighted_id(c) == 5 and slider_mark(c) == "#5" and c.value("Go to step #") == 5
        assert c.value("Timeline step") == 5  # the slider's own number is the step id, not the position (2)
    # the fork's marks came with a new slider: one, where the old one was (same tab, same place in it)
    (after,) = timeline_sliders(a)
    assert [m["label"] for m in after["props"]["_marks"]] == ["#0", "#1", "#5"]
    assert (after["container"], after["props"]["order"]) == (before["container"], before["props"]["order"])
    # the slider skips the ids of the other branch: 4 (a step of branch 0) snaps to #5, 2 to #1
    b.set_value("Timeline step", 4)
    b.wait_for(lambda cl: shows(cl, "### #5 Evaluation") and cl.value("Timeline step") == 5, 10, "4 snaps to #5")
    b.set_value("Timeline step", 2)
    b.wait_for(lambda cl: shows(cl, "### #1 Target selection") and cl.value("Timeline step") == 1, 10, "2 -> #1")
    # A views branch 0: its list is branch 0's records; B still shows branch 1; the run stays on branch 1
    a.set_value("Branch", "0")
    branch0 = [r.index for r in engine.chain(head=engine.branch_heads()[0])]
    a.wait_for(lambda cl: step_list_ids(cl) == branch0, 10, "branch 0's steps in A")
    assert branch0 == [0, 1, 2, 3, 4] and slider_mark(a) == "#4" and highlighted_id(a) == 4
    assert step_list_ids(b) == [0, 1, 5] and engine.branch == 1
    a.wait_for(lambda cl: "This tab shows branch **0**" in status_line(cl), 10, "A says which branch runs")
    assert "continues branch **1**" in status_line(a) and "This tab shows branch" not in status_line(b)
    # the branch tree names the fork; the panel offers the command line for the selected step
    assert any("branch 1 after #1" in h for h in a.html_texts())
    (held,) = timeline_sliders(a)
    a.set_value("Timeline step", 3)
    a.wait_for(lambda cl: cl.value("Timeline step") == 3 and highlighted_id(cl) == 3, 10, "#3 in slider and list")
    assert [s["uuid"] for s in timeline_sliders(a)] == [held["uuid"]]  # a move keeps the slider a person holds
    assert any(f"vlmpose-viewer --session {engine.session_dir} --step 3" in md for md in a.markdown_texts())
    # a step id of another branch shows that branch
    b.set_value("Go to step #", 4)
    b.wait_for(lambda cl: shows(cl, "### #4 Apply action") and cl.value("Branch") == "0", 10, "B on branch 0")
    # Continue this branch: the run goes on from the branch this tab shows
    a.click("Continue this branch")
    a.wait_for(lambda cl: engine.branch == 0 and "continues branch **0**" in status_line(cl), 20, "branch 0 runs")


def test_hotkeys_are_command_palette_triggers(tmp_path):
    app = start_app(tmp_path / "session")
    c = ViserTestClient(app.url)
    try:
        wait_ready(c)
        assert {
            v["hotkey"]
            for v in c.wait_for(lambda cl: len(cl.commands) == 6 and cl.commands, 10, "six commands").values()
        } == {"N", "R", "J", "K", "B", "X"}
        c.press_hotkey("N")
        c.wait_for(heading(c, "### #0 View choice"), 30, "S ran a step")
        c.press_hotkey("N")
        c.wait_for(heading(c, "### #1 Target selection"), 30, "S ran another")
        c.press_hotkey("K")
        c.wait_for(lambda cl: shows(cl, "### #0 View choice") and cl.value("Go to step #") == 0, 10, "K: previous")
        c.press_hotkey("J")
        c.wait_for(lambda cl: shows(cl, "### #1 Target selection"), 10, "J: next")
        c.wait_for(lambda cl: "/frusta/view_1" in cl.scene, 10, "frusta")
        c.click_node("/frusta/view_1")
        c.wait_for(lambda cl: cl.visible("Back to overview"), 10, "looking through view 1")
        n_cam = len(c.camera_messages)
        c.press_hotkey("B")
        c.wait_for(
            lambda cl: len(cl.camera_messages) > n_cam and not cl.visible("Back to overview"),
            10,
            "B: the overview camera",
        )
        c.press_hotkey("R")  # Run to the end (the heuristic is quick)
        c.wait_for(lambda cl: "Finished:" in status_line(cl), 60, "R ran the loop")
        assert app.engine.done
    finally:
        c.close()
        app.close()


def test_status_clears_a_stale_error_after_a_model_change_and_reset_answers_at_once(tmp_path):
    app = start_app(tmp_path / "session")
    c = ViserTestClient(app.url)
    try:
        wait_ready(c)
        # a model this tab cannot use: a notification on this tab names openai/<served-name>; the run has no error
        c.set_value("Model name", "openai/local-model")
        c.click("Use this model")
        c.wait_for(
            lambda cl: any("openai/<served-name>" in str(n.get("body")) for n in list(cl.notifications.values())),
            20,
            "the placeholder in the notice",
        )
        assert "Error" not in status_line(c)
        app.engine.set_agent("view_choice", "totally-bogus-model-xyz")
        c.click("Step")
        c.wait_for(lambda cl: "✖ **Error**" in status_line(cl) and "Error:" in status_line(cl), 30, "error status")
        c.set_value("Model name", "heuristic")
        c.click("Use this model")
        c.wait_for(
            lambda cl: "**Error:" not in status_line(cl) and "press Step to run it again" in status_line(cl),
            20,
            "the model change clears the error message; the status says the run is at a failed step",
        )
        press_step(c, "### #1 View choice")
        c.wait_for(lambda cl: "Ready" in status_line(cl) and "Error" not in status_line(cl), 10, "ready again")
        c.click("Reset")
        c.wait_for(lambda cl: "0 step(s)" in status_line(cl), 30, "the new run")
        c.wait_for(lambda cl: "New session folder" in titles(cl), 10, "the new folder named")
        assert titles(c).index("Reset") < titles(c).index("New session folder")  # feedback before the new run
    finally:
        c.close()
        app.close()


def test_step_list_is_a_window_around_the_selection(tmp_path):
    """With many steps the list shows a few rows around the selected step, named by the records' ids."""
    from vlmpose_core.agents.registry import Engine
    from vlmpose_core.engine.records import LoopConfig
    from vlmpose_core.scene.io import load_scene
    from vlmpose_viewer.state import branch_tree_html, step_list_html

    engine = Engine.create(
        load_scene(KITCHEN),
        "Place the mug to the right of the plate, handle facing left",
        model="heuristic",
        session_dir=tmp_path / "s",
        config=LoopConfig(views=1, size=64, max_iterations=1),
    )
    while engine.next_step() is not None:
        engine.step()
    chain = engine.chain()
    ids = [r.index for r in chain]
    assert len(ids) >= 5

    class Page:  # what step_list_ids reads: the HTML elements of a page
        def __init__(self, html):
            self._html = html

        def html_texts(self):
            return [self._html]

    middle = ids[len(ids) // 2]
    window = step_list_ids(Page(step_list_html(chain, middle, rows=3)))
    assert window == ids[ids.index(middle) - 1 : ids.index(middle) + 2]
    assert step_list_ids(Page(step_list_html(chain, ids[-1], rows=3))) == ids[-3:]
    assert step_list_ids(Page(step_list_html(chain, ids[0], rows=3))) == ids[:3]
    assert f"of {len(ids)} on" in step_list_html(chain, middle, rows=3)
    engine.rewind(ids[2])
    tree = branch_tree_html(engine.records(), engine.branches, shown=0, current=1)
    assert f"branch 1 after #{ids[1]}" in tree and "br 1 run" in tree


def titles(c: ViserTestClient) -> list[str]:
    return [n.get("title") for n in list(c.notifications.values())]


def test_a_bug_in_one_tabs_redraw_stops_neither_the_worker_nor_the_other_tab(tmp_path, capfd):
    app = start_app(tmp_path / "session")
    a = ViserTestClient(app.url)
    b = None
    try:
        wait_ready(a)
        (tab_a,) = app.tabs.values()  # the only tab yet: A's
        b = ViserTestClient(app.url)
        wait_ready(b)

        def broken(*_args):
            raise RuntimeError("a bug in this tab's redraw")

        tab_a._refresh_tree = broken  # a defect in A's drawing code (fault injected into one tab only)
        press_step(b, "### #0 View choice")
        a.wait_for(lambda cl: "This tab could not redraw" in titles(cl), 10, "A is told its redraw failed")
        assert "This tab could not redraw" not in titles(b)
        assert "a bug in this tab's redraw" in capfd.readouterr().err  # the traceback goes to stderr
        press_step(b, "### #1 Target selection")  # the engine thread still serves every tab
        assert app.worker._thread.is_alive() and "Error" not in status_line(b)
        del tab_a._refresh_tree  # A's code fixed: A draws again on the next event
        press_step(a, "### #2 Evaluation")
    finally:
        a.close()
        if b is not None:
            b.close()
        app.close()


def test_a_failed_command_is_told_to_its_tab_only_and_keeps_its_selection(two_tabs):
    app, a, b = two_tabs
    # A's model name is left empty: A is told; neither status shows an error
    a.set_value("Model name", "")
    a.click("Use this model")
    a.wait_for(lambda cl: "Set model failed" in titles(cl), 10, "A told its form is incomplete")
    settled(app, a, b)
    assert "Error" not in status_line(a) and "Error" not in status_line(b)
    assert "Set model failed" not in titles(b)
    # A re-runs an apply step (it has no prompt): the command fails and A's selection stays at #4
    for title in ("### #4 Apply", "### #5 Evaluation"):
        press_step(a, title)
    a.set_value("Go to step #", 4)
    # wait until the server shows #4 (the field alone holds 4 at once; a click racing it would re-run #5)
    a.wait_for(lambda cl: shows(cl, "### #4 Apply action"), 10, "A at #4")
    a.click("Re-run selected step")
    a.wait_for(lambda cl: "Rerun failed" in titles(cl), 10, "A told the re-run failed")
    settled(app, a)
    assert a.value("Go to step #") == 4 and highlighted_id(a) == 4
    assert len(app.engine.branches) == 1  # no branch was opened
    # a command that goes through does follow the run: Redo from #4 shows the new branch's end
    a.click("Redo from this step")
    a.wait_for(lambda cl: cl.value("Go to step #") == 3, 10, "A follows the new branch")


def test_a_page_closed_while_it_opens_leaves_no_tab_behind(tmp_path):
    app = start_app(tmp_path / "session")
    c = ViserTestClient(app.url)
    try:
        wait_ready(c)
        for _ in range(8):  # a fast reload: the page goes before its tab is built
            ViserTestClient(app.url).close()
        c.wait_for(lambda _cl: len(app.server.get_clients()) == 1, 10, "the closed pages are gone")
        c.wait_for(lambda _cl: len(app.tabs) == 1, 10, "one tab for the one page left")
        press_step(c, "### #0 View choice")
        assert len(app.tabs) == 1
    finally:
        c.close()
        app.close()


def test_each_event_of_a_step_redraws_each_tab_at_most_once(two_tabs, monkeypatch):
    from vlmpose_viewer.events import Changed
    from vlmpose_viewer.tab import Tab

    app, a, b = two_tabs
    counts = {"refresh": 0, "depth": 0, "deepest": 0, "events": 0}
    refresh, apply_event = Tab.refresh, app._apply_event

    def counted_refresh(self, view=None):
        counts["refresh"] += 1
        counts["depth"] += 1
        counts["deepest"] = max(counts["deepest"], counts["depth"])
        try:
            return refresh(self, view)
        finally:
            counts["depth"] -= 1

    def counted_event(event):  # once per change the worker reports
        counts["events"] += isinstance(event, Changed)
        return apply_event(event)

    with app.lock:  # an event is applied and its redraws made under the lock: each is counted whole or not at all
        monkeypatch.setattr(Tab, "refresh", counted_refresh)
        monkeypatch.setattr(app, "_apply_event", counted_event)
    a.click("Step")
    a.wait_for(lambda cl: shows(cl, "### #4 Apply"), 30, "the step shown")
    settled(app, a, b)  # every event of the step applied and drawn
    assert len(app.engine.steps) == 5
    assert counts["deepest"] == 1  # no redraw inside a redraw (the slider reporting the value it was given)
    assert 2 <= counts["refresh"] <= 2 * counts["events"]  # two tabs, at most one redraw each per change


def test_a_burst_of_changes_while_drawing_is_one_redraw_of_the_latest(two_tabs):
    """Five changes while the tabs cannot draw (a redraw holds the app's lock): each tab then redraws once,
    from the latest version, not once per change."""
    from vlmpose_viewer.events import Changed

    app, a, b = two_tabs
    settled(app, a, b)
    tabs = app.live_tabs()
    before = {id(t): t.redraws for t in tabs}
    latest = app.worker.version + 5
    with app.lock:  # what a tab's redraw holds: the burst comes while it draws
        for version in range(app.worker.version + 1, latest + 1):
            app.on_event(Changed(version))

    def all_drawn() -> bool:
        with app.lock:
            return all(t.drawn_version == latest for t in tabs)

    wait_until(all_drawn, 20, interval=0.02, what="each tab drawing the latest version")
    assert {id(t): t.redraws - before[id(t)] for t in tabs} == {id(t): 1 for t in tabs}


def test_drag_preview_and_gizmo_follow_a_new_target_after_reset(tmp_path):
    app = start_app(tmp_path / "session")
    c = ViserTestClient(app.url)
    try:
        wait_ready(c)

        def preview_vertices(cl):
            props = cl.scene.get("/override_preview", {}).get("props", {})
            v = props.get("vertices")
            return (
                None
                if v is None
                else (len(v) // 12 if isinstance(v, (bytes, bytearray)) else np.asarray(v).reshape(-1, 3).shape[0])
            )

        for title in FIRST_FOUR:
            press_step(c, title)
        c.set_value("Drag the target", True)
        c.wait_for(lambda cl: preview_vertices(cl) is not None, 10, "the mug's preview")
        mug, bowl = (len(app.scene[name].mesh.vertices) for name in ("mug", "bowl"))
        assert mug != bowl and preview_vertices(c) == mug
        c.set_value("Drag the target", False)
        c.set_value("Instruction", "Place the bowl to the left of the plate")
        c.click("Reset")
        c.wait_for(lambda cl: "0 step(s)" in status_line(cl), 30, "the new run")
        for title in FIRST_FOUR:
            press_step(c, title)
        assert app.engine.target == "bowl"
        c.set_value("Drag the target", True)
        c.wait_for(lambda cl: preview_vertices(cl) == bowl, 10, "the bowl's preview")
        bowl_at = np.asarray(app.engine.pose)[:3, 3]  # the gizmo has a fixed size on screen: it moved to the bowl
        c.wait_for(
            lambda cl: np.allclose(node_pose(cl, "/override_gizmo")[:3, 3], bowl_at, atol=1e-4),
            10,
            "the gizmo on the bowl",
        )
    finally:
        c.close()
        app.close()


def test_a_quick_run_of_slider_moves_ends_on_the_last_one(two_tabs):
    """viser runs each move's callback on a thread pool, so they can run out of order; the tab still
    shows the step the slider was last moved to, as a person dragging the slider expects."""
    app, a, _ = two_tabs

    def moves_acted_on(app) -> bool:  # each tab acts on its queue of moves under the app lock
        with app.lock:
            return all(not tab.panels.moves_waiting for tab in app.live_tabs())

    for _ in range(3):
        for value in (3, 0, 2, 3, 2, 0, 3, 2) * 4:  # #1 only last: showing it means the last move was acted on
            a.set_value("Timeline step", value)
        a.set_value("Go to step #", 3)
        for value in (0, 2, 3, 0, 2):
            a.set_value("Timeline step", value)
        a.set_value("Timeline step", 1)
        a.wait_for(lambda cl: shows(cl, "### #1 Target selection") and highlighted_id(cl) == 1, 10, "#1 shown")
        wait_until(lambda: moves_acted_on(app), 10, what="every move acted on")  # none still queued takes it elsewhere
        settled(app, a)
        assert shows(a, "### #1 Target selection") and highlighted_id(a) == 1 and a.value("Timeline step") == 1
        a.set_value("Timeline step", 3)
        a.wait_for(lambda cl: shows(cl, "### #3 Proposal"), 10, "#3 shown")


def test_a_tab_drawn_while_the_engine_renames_an_object_keys_each_node_by_its_object(tmp_path):
    """A tab's 3D view is built outside the app lock (sending meshes takes a while), so opening a session
    can rename an object in the middle of it (a reopened RGB-D session names object_1 "mug" again). Each
    node stays its own object's, under the object's new name, once the tab catches up."""
    import viser

    from ports import free_port
    from vlmpose_core.scene.io import load_scene
    from vlmpose_viewer.scene_view import SceneView

    scene = load_scene(KITCHEN)
    first, second = scene.objects[0].name, scene.objects[1].name
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        api = server.scene
        add_mesh = api.add_mesh_trimesh

        def add_then_rename(name, *args, **kwargs):  # the first object is renamed while the second is sent
            if name == f"/scene/{second}":
                scene.objects[0].name = "renamed_first"
            return add_mesh(name, *args, **kwargs)

        api.add_mesh_trimesh = add_then_rename
        view = SceneView(api, scene)
        view.sync_names()  # what the tab does when it takes the engine (Tab._new_engine)
        assert set(view.nodes) == set(scene.names)
        assert view.nodes["renamed_first"].name == f"/scene/{first}"  # the node made for it, kept
        assert view.nodes[second].name == f"/scene/{second}"
    finally:
        server.stop()
