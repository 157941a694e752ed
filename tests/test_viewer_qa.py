"""What a person debugging a run reads in the viewer, through the real viser server and its websocket protocol.

Sessions come from real runs (``vlmpose run`` in process, the loopback OpenAI server through litellm, or the
offline heuristic); the viewer opens them as ``vlmpose-viewer --session`` does, and
:class:`viser_client.ViserTestClient` reads what the page shows.
"""

from __future__ import annotations

import json
import socket
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from openai_server import Reply  # noqa: E402
from provider_servers import OpenAIChatServer  # noqa: E402
from test_viewer import KITCHEN, INSTRUCTION, start_app, status_line, wait_ready  # noqa: E402
from viser_client import ViserTestClient  # noqa: E402

from vlmpose_core.cli.main import main as cli_main  # noqa: E402
from command_lines import MUG_BY_PLATE, run_argv  # noqa: E402

pytestmark = pytest.mark.skipif(not KITCHEN.exists(), reason="needs sample_scenes/kitchen.glb")

QUICK = ("--views", "2", "--size", "64")


def model_run(out: Path, api_base: str, monkeypatch, *extra: str) -> int:
    """``vlmpose run`` with an OpenAI-compatible model at ``api_base`` (target chosen: the first step evaluates)."""
    monkeypatch.setenv("FAKE_OPENAI_KEY", "test-key-for-the-viewer")
    return cli_main(
        run_argv(
            KITCHEN,
            INSTRUCTION,
            out,
            "--model",
            "openai/gpt-4o",
            "--api-base",
            api_base,
            "--api-key-env",
            "FAKE_OPENAI_KEY",
            *MUG_BY_PLATE,
            *QUICK,
            "--max-iterations",
            "1",
            "--retries",
            "0",
            *extra,
        )
    )


def raw_window(c: ViserTestClient) -> str:
    """The Raw answer window's content (the details panel's first HTML element that is not the step list)."""
    texts = [h for h in c.html_texts() if h and "<table" not in h and "<svg" not in h]
    return "\n".join(texts)


def closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_raw_answer_window_shows_every_call_of_a_failed_step(tmp_path, monkeypatch):
    """A model that answers prose three times: the window shows the three replies, each call's problem and
    timing and that the step failed; a connection failure says so, never "answered by a person"."""
    prose = ["The mug sits left of the plate, I think.", "Honestly it looks fine to me.", "Yes. View one."]
    with OpenAIChatServer(*(Reply(t, usage=(100 + i, 7)) for i, t in enumerate(prose))) as server:
        model_run(tmp_path / "prose", server.url, monkeypatch)
    model_run(tmp_path / "down", f"http://127.0.0.1:{closed_port()}/v1", monkeypatch)
    for folder in ("prose", "down"):
        app = start_app(tmp_path / folder, reopen=True)
        c = ViserTestClient(app.url)
        try:
            wait_ready(c)
            c.wait_for(lambda cl: "Call 1 of" in raw_window(cl), 20, "the calls of the failed step")
            window = raw_window(c)
            assert "answered by a person" not in window and "no raw answer" not in window
            assert "The step failed:" in window
            if folder == "prose":
                for i, text in enumerate(prose, 1):
                    assert f"Call {i} of 3" in window and text in window, window
                assert "tokens 101 in / 7 out" in window and window.count("Problem") == 3, window
                assert "re-asked" in window
            else:
                assert "Call 1 of 1" in window and "cannot connect" in window and "(no text came back)" in window
        finally:
            c.close()
            app.close()


def person_session(folder: Path, max_iterations: int = 2):
    """A heuristic run of four steps, a person's view choice first and a person's action applied at step #4."""
    from vlmpose_core import Engine
    from vlmpose_core.engine.records import LoopConfig
    from vlmpose_core.scene.io import load_scene

    engine = Engine.create(
        load_scene(KITCHEN),
        INSTRUCTION,
        session_dir=folder,
        scene_args={"scene": KITCHEN},
        config=LoopConfig(views=2, size=64, max_iterations=max_iterations),
    )
    engine.step(answer={"Image number": 2, "Reasoning": "view 2 shows the mug"})
    for _ in range(3):  # target selection, evaluation, proposal by the heuristic
        engine.step()
    engine.step(
        answer={
            "Target object": "mug",
            "Translation": [0.125, 0.0, -0.05],
            "Dominant rotation axis": "z",
            "Angle": 30,
            "Reasoning": "a person's move",
        }
    )
    return engine


def step_list(c: ViserTestClient) -> str:
    """The step list's HTML: its table, or the line saying no step matches the filter."""
    return next((h for h in c.html_texts() if "verdict / action" in h or "No step of the" in h), "")


def row(table: str, index: int) -> str:
    import html
    import re

    found = re.search(rf"<tr[^>]*><td[^>]*>#{index}</td>(.*?)</tr>", table)
    return html.unescape(re.sub(r"<[^>]+>", " | ", found.group(1))) if found else ""


def test_step_list_shows_each_answer_in_full_and_who_gave_it(tmp_path):
    """The action column holds t̂, axis and angle in full; a person's turn reads "answered by person", a
    person's action over the proposer's "overridden by person"; the model's own answers carry neither."""
    engine = person_session(tmp_path / "s")
    proposal = engine.steps[3].answer
    engine.session.close()
    app = start_app(tmp_path / "s", reopen=True)
    c = ViserTestClient(app.url)
    try:
        wait_ready(c)
        c.wait_for(lambda cl: row(step_list(cl), 4), 20, "the step list")
        table = step_list(c)
        assert "…" not in table
        assert "view 2 (answered by person)" in row(table, 0), row(table, 0)
        assert "mug: t̂ [+0.12, +0.00, -0.05], +30.0° about z (overridden by person)" in row(table, 4), row(table, 4)
        t_hat = ", ".join(f"{x:+.2f}" for x in proposal.translation)
        assert f"t̂ [{t_hat}], {proposal.angle:+.1f}° about {proposal.dominant_rotation_axis}" in row(table, 3)
        assert "(overridden" not in row(table, 3) and "(answered" not in row(table, 1)
        assert "(view " in row(table, 2) and "faithful" in row(table, 2)
    finally:
        c.close()
        app.close()


HOLD_SESSION = """
import sys, time
from vlmpose_core.engine.session import Session
Session.open(sys.argv[1]).repair()  # takes the write lock, as a viewer or vlmpose run writing it does
print("writing", flush=True)
time.sleep(120)
"""


def test_a_session_another_process_writes_opens_read_only(tmp_path):
    """A second viewer shows the session's steps; Step (button off, hotkey refused) changes nothing and
    says so in one line naming --session, not a flag of vlmpose run."""
    import subprocess

    folder = tmp_path / "s"
    person_session(folder).session.close()
    before = (folder / "steps.jsonl").read_bytes()
    writer = subprocess.Popen([sys.executable, "-c", HOLD_SESSION, str(folder)], stdout=subprocess.PIPE, text=True)
    try:
        assert writer.stdout.readline().strip() == "writing"
        app = start_app(folder, reopen=True)
        c = ViserTestClient(app.url)
        try:
            c.wait_for(
                lambda cl: "Read-only" in status_line(cl) and len(re_ids(step_list(cl))) == 5,
                30,
                "the steps, read-only",
            )
            assert "5 step(s)" in status_line(c) and "No steps yet" not in "".join(c.markdown_texts())
            assert not c.enabled("Step") and not c.enabled("Run") and not c.enabled("Override action")
            c.press_hotkey("N")
            c.wait_for(
                lambda cl: any(n.get("title") == "Read-only session" for n in cl.notifications.values()),
                10,
                "the refusal",
            )
            body = next(n["body"] for n in c.notifications.values() if n.get("title") == "Read-only session")
            assert "\n" not in body and f"--session {folder}" in body and "--out" not in body, body
            assert app.worker.wait_idle(10) and (folder / "steps.jsonl").read_bytes() == before
        finally:
            c.close()
            app.close()
    finally:
        writer.kill()
        writer.wait(10)


def re_ids(table: str) -> list[int]:
    import re

    return [int(m) for m in re.findall(r"<tr[^>]*><td[^>]*>#(\d+)</td>", table)]


YES = {"Faithfulness": "Yes", "Image number": 1, "Reasoning": "a person says it is done"}


def uplot_x(c: ViserTestClient, title_start: str) -> list[float]:
    import numpy as np

    with c._lock:
        entry = next(
            (
                e
                for e in c.gui.values()
                if e["type"] == "GuiUplotMessage" and str(e["props"].get("title", "")).startswith(title_start)
            ),
            None,
        )
        return [] if entry is None else np.frombuffer(entry["props"]["data"][0], np.float64).tolist()


def test_small_things_a_new_user_noticed(tmp_path):
    """Ready: Stop is off; one wording for tokens not reported (entry, step list, totals); the command palette
    names each key once. Finished faithful: no Override verdict under "Step does nothing now"; the Plots
    count iterations 1, 2 as the timeline does."""
    person_session(tmp_path / "ready").session.close()
    app = start_app(tmp_path / "ready", reopen=True)
    c = ViserTestClient(app.url)
    try:
        c.wait_for(lambda cl: "Ready" in status_line(cl) and row(step_list(cl), 4), 30, "ready")
        assert not c.enabled("Stop") and c.enabled("Step")
        shown = "\n".join(c.markdown_texts()) + step_list(c)
        assert shown.count("tokens not reported") >= 3 and "n/a" not in shown and "0/0" not in shown, shown
        from vlmpose_viewer.tab import HOTKEYS

        commands = c.wait_for(lambda cl: len(cl.commands) == len(HOTKEYS) and cl.commands, 10, "the palette")
        assert len({command["hotkey"] for command in commands.values()}) == len(HOTKEYS)
        for command in commands.values():
            assert f"({command['hotkey']})" not in command.get("description", ""), command
    finally:
        c.close()
        app.close()
    engine = person_session(tmp_path / "done")
    engine.step(answer=YES)  # iteration 2's evaluation: faithful, the run has ended
    engine.session.close()
    app = start_app(tmp_path / "done", reopen=True)
    c = ViserTestClient(app.url)
    try:
        c.wait_for(lambda cl: "Finished: faithful" in status_line(cl) and row(step_list(cl), 5), 30, "finished")
        assert not c.enabled("Override verdict") and not c.enabled("Stop")
        iterations = sorted({r.iteration for r in engine.steps if r.iteration})
        assert iterations == [1, 2]
        c.wait_for(lambda cl: uplot_x(cl, "Target: distance") == [1.0, 2.0], 10, "the pose plot over iterations 1-2")
        c.wait_for(lambda cl: uplot_x(cl, "Cumulative cost") == [1.0, 2.0], 10, "the cost plot over iterations 1-2")
    finally:
        c.close()
        app.close()


def filter_session(folder: Path):
    """Steps: #0 #1 selection (heuristic), #2 an evaluation that fails, #3 its re-run on branch 1 ("No"),
    #4 a proposal, #5 a person's action over it, #6 a person's "Yes" (a verdict flip)."""
    from vlmpose_core import Agent, Engine
    from vlmpose_core.engine.records import LoopConfig
    from vlmpose_core.errors import VlmposeError
    from vlmpose_core.scene.io import load_scene

    class FlakyEvaluator(Agent):
        name = "flaky-evaluator"
        calls = 0

        def respond(self, request):
            FlakyEvaluator.calls += 1
            if FlakyEvaluator.calls == 1:
                raise VlmposeError("the evaluator said nothing useful")
            return {"Faithfulness": "No", "Image number": 2, "Reasoning": "the handle still points right"}

    engine = Engine.create(
        load_scene(KITCHEN),
        INSTRUCTION,
        session_dir=folder,
        scene_args={"scene": KITCHEN},
        agents={"evaluator": FlakyEvaluator()},
        config=LoopConfig(views=2, size=64, max_iterations=3),
    )
    engine.step()
    engine.step()
    engine.step()  # fails
    engine.continue_run()
    engine.step()  # the evaluation again, on branch 1
    engine.step()  # proposal
    engine.step(answer={"Translation": [0.1, 0.0, 0.0], "Dominant rotation axis": "z", "Angle": 15, "Reasoning": ""})
    engine.step(answer=YES)
    return engine


def test_step_filter_and_search_find_steps_of_every_branch(tmp_path):
    engine = filter_session(tmp_path / "s")
    records = engine.records()
    assert [r.branch for r in records] == [0, 0, 0, 1, 1, 1, 1] and records[2].error
    evaluator_version = records[3].prompt_versions["evaluator"]
    engine.session.close()
    app = start_app(tmp_path / "s", reopen=True)
    c = ViserTestClient(app.url)
    try:
        c.wait_for(lambda cl: re_ids(step_list(cl)) == [0, 1, 3, 4, 5, 6], 30, "branch 1's steps")
        for show, search, ids in (
            ("errors", "", [2]),
            ("a person's answers", "", [5, 6]),
            ("verdict flips", "", [6]),
            ("all steps", "role:evaluator", [2, 3, 6]),
            ("all steps", "model:flaky", [2, 3]),
            ("all steps", "said nothing", [2]),
            ("all steps", '"handle still points"', [3]),
            ("all steps", f"prompt:{evaluator_version[:8]}", [2, 3, 6]),
            ("a person's answers", "kind:evaluate", [6]),
            ("errors", "branch:1", []),
        ):
            c.set_value("Show steps", show)
            c.set_value("Search steps", search)
            c.wait_for(
                lambda cl: re_ids(step_list(cl)) == ids and (ids or "No step of the 7" in step_list(cl)),
                10,
                f"{show} / {search!r}: {ids} (shows {step_list(c)[-300:]})",
            )
        c.set_value("Search steps", "")
        c.set_value("Show steps", "errors")
        c.wait_for(lambda cl: "1 of the 7 steps of this session" in step_list(cl), 10, "how many match")
        c.set_value("Show steps", "all steps")
        c.wait_for(lambda cl: re_ids(step_list(cl)) == [0, 1, 3, 4, 5, 6], 10, "the branch again")
    finally:
        c.close()
        app.close()


def test_a_note_on_a_step_is_shown_kept_and_found(tmp_path):
    """A note typed in the page is in the step's row and its details, is kept in steps.jsonl, shows again in
    a reopened viewer, and Show steps "with a note" and Search steps find it."""
    person_session(tmp_path / "s").session.close()
    app = start_app(tmp_path / "s", reopen=True)
    c = ViserTestClient(app.url)
    try:
        c.wait_for(lambda cl: row(step_list(cl), 4), 30, "the step list")
        c.set_value("Go to step #", 2)
        c.wait_for(lambda cl: any(md.startswith("### #2 Evaluation") for md in cl.markdown_texts()), 10, "#2")
        c.set_value("Note", "the verdict ignores the handle")
        c.set_value("Score", "2")
        c.click("Add note")
        c.wait_for(
            lambda cl: "note: score 2/5 · the verdict ignores the handle" in row(step_list(cl), 2),
            10,
            "the note in the row",
        )
        assert any("**Note** by person: score 2/5 · the verdict ignores the handle" in md for md in c.markdown_texts())
        c.wait_for(lambda cl: cl.value("Note") == "", 10, "the note box emptied")
    finally:
        c.close()
        app.close()
    notes = [
        json.loads(x)
        for x in (tmp_path / "s" / "steps.jsonl").read_text().splitlines()
        if json.loads(x)["event"] == "note"
    ]
    assert [(n["step"], n["score"], n["text"]) for n in notes] == [(2, 2, "the verdict ignores the handle")]
    app = start_app(tmp_path / "s", reopen=True)
    c = ViserTestClient(app.url)
    try:
        c.wait_for(lambda cl: "the verdict ignores the handle" in row(step_list(cl), 2), 30, "the note after a reopen")
        c.set_value("Show steps", "with a note")
        c.wait_for(lambda cl: re_ids(step_list(cl)) == [2], 10, "the steps with a note")
        c.set_value("Show steps", "all steps")
        c.set_value("Search steps", "ignores the handle")
        c.wait_for(lambda cl: re_ids(step_list(cl)) == [2], 10, "the note found by its words")
    finally:
        c.close()
        app.close()


def test_the_drag_gizmo_keeps_a_size_one_can_grab(tmp_path):
    """The gizmo is drawn at a fixed size on screen (pixels), not sized by the target (about 25 px)."""
    from vlmpose_viewer.scene_view import GIZMO_PIXELS

    person_session(tmp_path / "s").session.close()
    app = start_app(tmp_path / "s", reopen=True)
    c = ViserTestClient(app.url)
    try:
        c.wait_for(lambda cl: "/override_gizmo" in cl.scene, 30, "the gizmo")
        c.set_value("Drag the target", True)
        c.wait_for(lambda cl: cl.scene["/override_gizmo"].get("visible", True), 10, "the gizmo shown")
        props = c.scene["/override_gizmo"]["props"]
        assert props["fixed"] is True and props["scale"] == GIZMO_PIXELS >= 100, props
    finally:
        c.close()
        app.close()


def test_the_preset_shows_the_model_in_use_after_a_swap(tmp_path):
    """After Use this model the Preset names the model now in use (the Model name draft is left as typed);
    choosing another Role shows that role's model."""
    app = start_app(tmp_path / "s", size=64, views=2)
    c = ViserTestClient(app.url)
    try:
        wait_ready(c)
        assert c.value("Preset") == "heuristic"
        c.set_value("Role", "evaluator")
        c.set_value("Model name", "human")
        c.click("Use this model")
        c.wait_for(lambda cl: any("| evaluator | `human`" in md for md in cl.markdown_texts()), 20, "the table")
        c.wait_for(lambda cl: cl.value("Preset") == "human", 10, "the Preset follows the swap")
        assert c.value("Model name") == "human"
        c.set_value("Role", "proposer")
        c.wait_for(lambda cl: cl.value("Preset") == "heuristic", 10, "the proposer's model")
        c.set_value("Role", "all roles")
        c.wait_for(lambda cl: cl.value("Preset") == "human", 10, "all roles: the evaluator's model")
    finally:
        c.close()
        app.close()
