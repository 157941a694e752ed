"""The geometric truth of each step in the viewer, through the real viser server and its websocket protocol.

The session is real: kitchen.glb, a person's verdicts (one right, one wrong against the geometry) around a
heuristic proposal and its apply step; the viewer opens it as ``vlmpose-viewer --session`` does.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_viewer import INSTRUCTION, KITCHEN, start_app, wait_ready  # noqa: E402
from test_viewer_qa import row, step_list  # noqa: E402
from viser_client import ViserTestClient  # noqa: E402

pytestmark = pytest.mark.skipif(not KITCHEN.exists(), reason="needs sample_scenes/kitchen.glb")


def judged_session(folder: Path, final_verdict: str = "Yes"):
    """#0 a person's No (the mug is not right of the plate: right), #1 the heuristic's proposal, #2 its apply,
    #3 a person's ``final_verdict`` (Yes: wrong, the mug is still short of the plate's right side)."""
    from vlmpose_core import Engine
    from vlmpose_core.engine.records import LoopConfig
    from vlmpose_core.scene.io import load_scene

    engine = Engine.create(
        load_scene(KITCHEN),
        INSTRUCTION,
        session_dir=folder,
        scene_args={"scene": KITCHEN},
        config=LoopConfig(views=2, size=64, max_iterations=3),
        target="mug",
        related=["plate"],
    )
    engine.step(answer={"Faithfulness": "No", "Image number": 1, "Reasoning": "the mug is left of the plate"})
    engine.step()
    engine.step()
    engine.step(answer={"Faithfulness": final_verdict, "Image number": 2, "Reasoning": "it looks done"})
    engine.close()
    return folder


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    return judged_session(tmp_path_factory.mktemp("truth") / "s")


@pytest.fixture
def page(session):
    app = start_app(session, reopen=True, views=2, size=64)
    c = ViserTestClient(app.url)
    try:
        wait_ready(c)
        c.wait_for(lambda cl: row(step_list(cl), 3), 20, "the step list")
        yield app, c
    finally:
        c.close()
        app.close()


def selected_heading(c: ViserTestClient) -> str:
    return next((m for m in c.markdown_texts() if m.startswith("### #")), "")


def test_step_list_marks_each_verdict_by_the_geometry_and_w_jumps_to_the_first_wrong_one(page):
    """The list reads "No ✓" for the right verdict and "Yes ✗" for the wrong one; Show steps "wrong verdicts"
    keeps only the wrong one; the palette lists "First wrong step" once, under W, and W selects step #3."""
    _app, c = page
    table = step_list(c)
    assert "No ✓" in row(table, 0) and "Yes ✗" in row(table, 3), (row(table, 0), row(table, 3))
    assert "✓" not in row(table, 1) and "✗" not in row(table, 2)  # a proposal gives no verdict
    c.set_value("Show steps", "wrong verdicts")
    c.wait_for(lambda cl: "1 of the 4 steps" in step_list(cl), 20, "only the wrong verdict listed")
    assert row(step_list(c), 3) and not row(step_list(c), 0)
    c.set_value("Show steps", "all steps")
    c.set_value("Go to step #", 0)
    c.wait_for(lambda cl: selected_heading(cl).startswith("### #0 "), 20, "step #0 selected")
    commands = [v for v in c.commands.values() if v.get("hotkey") == "X"]
    assert len(commands) == 1, commands
    c.press_hotkey("X")
    c.wait_for(lambda cl: selected_heading(cl).startswith("### #3 "), 20, "W selects the wrong verdict #3")


def test_a_verdict_whose_truth_is_unknown_reads_a_question_mark(tmp_path):
    """An instruction the checks cannot read: the verdict is "No ?" in the list and the Truth section says why."""
    from vlmpose_core import Engine
    from vlmpose_core.engine.records import LoopConfig
    from vlmpose_core.scene.io import load_scene

    engine = Engine.create(
        load_scene(KITCHEN),
        "make the table look tidy",
        session_dir=tmp_path / "s",
        scene_args={"scene": KITCHEN},
        config=LoopConfig(views=2, size=64),
        target="mug",
    )
    engine.step(answer={"Faithfulness": "No", "Image number": 1, "Reasoning": "untidy"})
    engine.close()
    app = start_app(tmp_path / "s", reopen=True, views=2, size=64)
    c = ViserTestClient(app.url)
    try:
        wait_ready(c)
        c.wait_for(lambda cl: "No ? ·" in row(step_list(cl), 0), 20, "the unknown verdict")
        c.wait_for(
            lambda cl: "cannot be checked" in truth_section(cl) and "unknown:" in truth_section(cl),
            20,
            "why the truth is unknown",
        )
    finally:
        c.close()
        app.close()


def truth_section(c: ViserTestClient) -> str:
    import html
    import re

    found = next((h for h in c.html_texts() if "<b>Truth</b>" in h), "")
    return html.unescape(re.sub(r"<[^>]+>", " | ", found))


def test_truth_section_shows_the_constraints_beside_the_verdict_and_the_distance_before_and_after(page, session):
    """The selected evaluation shows its verdict against the truth and every constraint with its measurement
    in cm / degrees and its objects; the apply step shows the distance to the goal before and after."""
    from vlmpose_core.agents.registry import Engine

    engine = Engine.open(session)
    truth, apply = engine.step_truth(engine.steps[3]), engine.steps[2]
    engine.close()
    _app, c = page
    c.set_value("Go to step #", 3)
    c.wait_for(lambda cl: "Yes ✗" in truth_section(cl), 20, "the truth of step #3")
    text = truth_section(c)
    assert "contradicts the geometry" in text
    clearance = next(con for con in truth.constraints if "clearance_cm" in con.values)
    assert clearance.name in text and f"clearance {clearance.values['clearance_cm']:g} cm" in text, text
    assert "mug, plate" in text and "error 90°" in text, text
    c.set_value("Go to step #", 2)
    c.wait_for(
        lambda cl: "Distance to the goal" in truth_section(cl) and "Verdict" not in truth_section(cl),
        20,
        "the truth of the apply step #2",
    )
    text = truth_section(c)
    assert f"before {apply.truth.distance:.3f} · after {apply.distance_after:.3f}" in text, text
    assert apply.distance_after < apply.truth.distance


def test_plots_tab_draws_the_truth_distance_per_iteration(page, session):
    """The Plots tab's distance chart: iteration 1 (counted as the timeline does) holds the distance the first
    evaluation judged, iteration 2 the distance after the one action."""
    import numpy as np

    from vlmpose_core.agents.registry import Engine

    engine = Engine.open(session)
    first, apply = engine.steps[0].truth.distance, engine.steps[2].distance_after
    engine.close()
    _app, c = page

    def chart(cl):
        entry = next(
            (
                e
                for e in cl.gui.values()
                if e["type"] == "GuiUplotMessage"
                and str(e["props"].get("title", "")).startswith("Truth: distance to the goal")
            ),
            None,
        )
        return None if entry is None else [np.frombuffer(b, np.float64) for b in entry["props"]["data"]]

    data = c.wait_for(lambda cl: (d := chart(cl)) is not None and len(d[0]) == 2 and d, 20, "the distance chart")
    assert data[0].tolist() == [1.0, 2.0]
    np.testing.assert_allclose(data[1], [first, apply])
    assert first > apply > 0


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    """A: the judged session with a second branch (a No in #3's place, as #4, the branch it continues); B: another
    judged session (its Yes at iteration 2, as A's branch 0). A's current branch and B part at iteration 2's
    verdict."""
    from vlmpose_core.agents.registry import Engine

    root = tmp_path_factory.mktemp("compare")
    a = judged_session(root / "A")
    engine = Engine.open(a)
    engine.rewind(3)
    engine.step(answer={"Faithfulness": "No", "Image number": 2, "Reasoning": "still short of the plate"})
    engine.close()
    return a, judged_session(root / "B", final_verdict="Yes")


def compare_page(a: Path, b: Path | None):
    from vlmpose_core.engine.records import LoopConfig
    from vlmpose_core.scene.io import load_scene
    from vlmpose_viewer.compare import open_compared
    from vlmpose_viewer.server import ViewerApp
    from ports import free_port

    scene = load_scene(KITCHEN)
    app = ViewerApp(
        scene,
        instruction=INSTRUCTION,
        model="heuristic",
        port=free_port(),
        session_dir=a,
        reopen=True,
        config=LoopConfig(views=2, size=64),
        compare=None if b is None else open_compared(b, scene),
        compare_dir=b,
    ).start()
    return app, ViserTestClient(app.url)


def compare_rows(c: ViserTestClient) -> dict[str, str]:
    import html
    import re

    table = next((h for h in c.html_texts() if "A verdict" in h), "")
    out = {}
    for tr in re.findall(r"<tr style='[^']*' data-differs='[^']*'>.*?</tr>", table):
        cells = [html.unescape(x) for x in re.findall(r"<td[^>]*>(.*?)</td>", tr)]
        out[cells[0].split()[0]] = tr
    return out


def test_compare_tab_aligns_two_sessions_with_both_poses_and_distances(two_runs):
    """--compare B: the Compare tab's table aligns A (the branch shown) and B by iteration with the first
    divergence (iteration 2, the verdict) highlighted; both runs' target poses are ghosts in A's and B's
    colours and both distances share one chart; B's folder is left as it was."""
    import numpy as np

    from vlmpose_viewer.compare import COLORS

    a, b = two_runs
    before = {p: p.read_bytes() for p in b.rglob("*") if p.is_file()}
    app, c = compare_page(a, b)
    try:
        wait_ready(c)
        rows = c.wait_for(lambda cl: len(r := compare_rows(cl)) == 3 and r, 20, "the aligned table")
        assert "first divergence" in rows["2"] and "background:#ffd6d6" in rows["2"]
        assert "data-differs='verdict'" in rows["2"] and "No" in rows["2"] and "Yes" in rows["2"]
        assert "data-differs=''" in rows["1"] and "background" not in rows["1"]
        assert "right of plate" in rows["1"]  # the truth column
        assert any("first divergence: iteration 2, verdict" in m for m in c.markdown_texts())
        ghosts = c.wait_for(
            lambda cl: (
                {n: e for n, e in cl.scene.items() if n.startswith("/compare/") and e.get("visible", True)} or None
            ),
            20,
            "the compare ghosts",
        )
        assert {"/compare/A/iter_0", "/compare/A/iter_1", "/compare/B/iter_0", "/compare/B/iter_1"} <= set(ghosts)
        assert tuple(ghosts["/compare/A/iter_1"]["props"]["color"]) == COLORS["A"]
        assert tuple(ghosts["/compare/B/iter_1"]["props"]["color"]) == COLORS["B"]

        def chart(cl):
            entry = next(
                (
                    e
                    for e in cl.gui.values()
                    if e["type"] == "GuiUplotMessage"
                    and e["props"].get("title") == "Truth: distance to the goal, A and B"
                ),
                None,
            )
            return None if entry is None else [np.frombuffer(x, np.float64) for x in entry["props"]["data"]]

        data = c.wait_for(lambda cl: (d := chart(cl)) is not None and len(d[0]) == 2 and d, 20, "both distances")
        assert data[0].tolist() == [1.0, 2.0] and np.allclose(data[1], data[2]) and data[1][0] > data[1][1]
    finally:
        c.close()
        app.close()
    assert {p: p.read_bytes() for p in b.rglob("*") if p.is_file()} == before


def test_compare_with_another_branch_of_the_same_session(two_runs):
    """Without --compare, "Compare with" branch 0 aligns the branch shown (1) with branch 0: they part at
    iteration 2's verdict."""
    a, _b = two_runs
    app, c = compare_page(a, None)
    try:
        wait_ready(c)
        c.wait_for(lambda cl: "branch 0" in cl.component("Compare with")[1]["props"]["options"], 20, "the branches")
        assert not compare_rows(c)
        c.set_value("Compare with", "branch 0")
        rows = c.wait_for(lambda cl: len(r := compare_rows(cl)) == 3 and r, 20, "the aligned table")
        assert "data-differs='verdict'" in rows["2"] and "first divergence" in rows["2"]
        assert any("B** (orange): branch 0 of this session" in m for m in c.markdown_texts())
    finally:
        c.close()
        app.close()
