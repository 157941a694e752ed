"""`vlmpose bench` end to end with the offline heuristic agent: outputs, resume, recount, bad tasks."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROW_FIELDS = {
    "task_id",
    "track",
    "level",
    "status",
    "error",
    "success",
    "position_success",
    "rotation_success",
    "rotation_deviation_deg",
    "strict_success",
    "iterations",
    "calls",
    "seconds",
}
SMALL = ["--size", "128", "--views", "4"]


def bench(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "vlmpose_core.cli.main", "bench", *args], capture_output=True, text=True, timeout=timeout
    )


def rows_of(out: Path) -> list[dict]:
    return [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines() if x.strip()]


def _rate(values):
    vals = [bool(v) for v in values if v is not None]
    return None if not vals else sum(vals) / len(vals)


FIRST_RUN = (
    *("--suite", "synthetic", "--tasks", "6", "--seed", "1", "--tracks", "position,rotation,6dof"),
    *("--model", "heuristic", "--concurrency", "3", *SMALL),
)
"""The bench of :func:`first_run` (``--out`` aside): six synthetic tasks, three tracks, three at once."""


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "run"
    proc = bench(*FIRST_RUN, "--out", str(out))
    return out, proc


def test_bench_writes_every_output(first_run):
    out, proc = first_run
    assert proc.returncode == 0, proc.stderr
    for name in ("results.jsonl", "summary.json", "report.md", "bench.json", "suite/suite.json"):
        assert (out / name).is_file(), name
    rows = rows_of(out)
    assert len(rows) == 6 and len({r["task_id"] for r in rows}) == 6
    for r in rows:
        assert ROW_FIELDS <= set(r), set(ROW_FIELDS) - set(r)
        assert set(r["calls"]) == {"evaluator", "proposer"}
        assert r["rules"] == "corrected" and r["by_rules"] is None  # synthetic criteria have no reference variant
        assert r["status"] in ("faithful", "max_iterations", "error")
        if r["status"] == "error":
            assert r["error"] and r["success"] is False
        else:
            session = out / "sessions" / r["config"] / r["task_id"]
            assert (session / "session.json").is_file() and (session / "result.json").is_file()
            assert r["calls"]["evaluator"] >= 1 and r["iterations"] == r["calls"]["proposer"]
    assert {r["track"] for r in rows} == {"position", "rotation", "6dof"}
    assert any(r["success"] for r in rows), "the heuristic agent solved none of the tasks"
    report = (out / "report.md").read_text()
    for heading in ("Success rate", "Calls and time per call", "Tokens and cost", "Success vs. max iterations"):
        assert heading in report
    assert "success" in proc.stderr and "ETA" in proc.stderr  # the progress line


def test_summary_equals_a_recount_of_results_jsonl(first_run):
    out, _ = first_run
    rows = rows_of(out)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["errors"] == sum(r["status"] == "error" for r in rows)
    for track, levels in (("position", (0, 1)), ("rotation", (0, 1, 2))):
        mine = [r for r in rows if r["track"] == track]
        for lvl in levels:
            sel = [r["success"] for r in mine if r["level"] == lvl]
            assert summary["tracks"][track][f"level{lvl}"]["n"] == len(sel)
            assert summary["tracks"][track][f"level{lvl}"]["success_rate"] == _rate(sel)
        assert summary["tracks"][track]["overall"]["success_rate"] == _rate(r["success"] for r in mine)
    six = [r for r in rows if r["track"] == "6dof"]
    for key, field in (("position", "position_success"), ("rotation", "rotation_success"), ("overall", "success")):
        assert summary["tracks"]["6dof"][key]["success_rate"] == _rate(r[field] for r in six)
    for role in ("evaluator", "proposer"):
        per_task = sum(r["calls"][role] for r in rows) / len(rows)
        assert summary["calls"][role]["per_task"] == pytest.approx(per_task, abs=1e-4)
        secs = [s for r in rows for s in r["call_seconds"][role]]
        if secs:
            assert summary["calls"][role]["seconds"]["mean"] == pytest.approx(np.mean(secs), abs=1e-4)
            assert summary["calls"][role]["seconds"]["p90"] == pytest.approx(np.percentile(secs, 90), abs=1e-4)
    for rate in [v["success_rate"] for t in summary["tracks"].values() for v in t.values()]:
        assert rate is None or 0.0 <= rate <= 1.0


def test_each_episode_has_its_failure_class_and_the_report_counts_them(first_run):
    out, _ = first_run
    rows = rows_of(out)
    classes = {None, "false_yes", "false_no", "regress", "oscillation", "iteration_limit", "error"}
    for r in rows:
        assert r["failure"] in classes
        if r["status"] != "error":  # the row's class is its episode's result.json's
            result = json.loads((out / "sessions" / r["config"] / r["task_id"] / "result.json").read_text())
            assert r["failure"] == result["failure"] and result["truth"]["constraints"]
    summary = json.loads((out / "summary.json").read_text())
    report = (out / "report.md").read_text()
    assert "## Why episodes failed" in report
    for track, levels in summary["failures"].items():
        for level, cell in levels.items():
            mine = [r for r in rows if r["track"] == track and f"level{r['level']}" == level]
            assert cell["n"] == len(mine) and cell["none"] == sum(r["failure"] is None for r in mine)
            assert cell["false_yes"] == sum(r["failure"] == "false_yes" for r in mine)
            assert f"| full | {track} | {level.removeprefix('level')} | {cell['n']} | {cell['none']} |" in report
    assert sum(c["n"] for levels in summary["failures"].values() for c in levels.values()) == len(rows)


def test_second_run_skips_finished_tasks(first_run):
    out, _ = first_run
    before = (out / "results.jsonl").read_text()
    proc = bench(*FIRST_RUN, "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "resuming: 6 of 6 tasks already finished" in proc.stderr
    assert (out / "results.jsonl").read_text() == before
    proc = bench(
        "--suite", "synthetic", "--tasks", "6", "--seed", "2", "--model", "heuristic", *SMALL, "--out", str(out)
    )
    assert proc.returncode == 1 and "other settings (seed" in proc.stderr and "Traceback" not in proc.stderr


def test_a_bad_task_is_an_error_row_and_the_run_goes_on(first_run, tmp_path):
    out, _ = first_run
    suite = tmp_path / "suite"
    tasks = sorted((out / "suite" / "tasks").iterdir())[:2]
    for t in tasks:
        shutil.copytree(t, suite / t.name)
    (suite / tasks[0].name / "scene.glb").write_bytes(b"this is not a glb file")
    run2 = tmp_path / "run2"
    proc = bench("--suite", str(suite), "--model", "heuristic", "--oracle-target", *SMALL, "--out", str(run2))
    assert proc.returncode == 0, proc.stderr
    rows = {r["task_id"]: r for r in rows_of(run2)}
    assert set(rows) == {tasks[0].name, tasks[1].name}
    bad, good = rows[tasks[0].name], rows[tasks[1].name]
    assert bad["status"] == "error" and "scene.glb" in bad["error"] and bad["success"] is False
    assert good["status"] != "error"
    assert json.loads((run2 / "summary.json").read_text())["errors"] == 1
    assert "Errors (1)" in (run2 / "report.md").read_text()


def test_ctrl_c_keeps_finished_rows_and_the_next_run_resumes(first_run, tmp_path):
    """Real HTTP on loopback: a slow OpenAI-compatible server; SIGINT mid-run; resume."""
    import signal
    import threading

    from openai_server import SCRIPTED_ANSWER, OpenAIServer, Reply
    from proc_tree import STACKS_ENV, communicate_or_stacks, sigint_as_in_a_terminal
    from waiting import wait_until

    out, _ = first_run
    suite = tmp_path / "suite"
    for t in sorted((out / "suite" / "tasks").iterdir())[:6]:
        shutil.copytree(t, suite / t.name)
    run3 = tmp_path / "run3"
    args = [
        sys.executable,
        "-m",
        "vlmpose_core.cli.main",
        "bench",
        "--suite",
        str(suite),
        "--model",
        "openai/scripted",
        "--oracle-target",
        "--max-iterations",
        "1",
        "--concurrency",
        "2",
        *SMALL,
        "--out",
        str(run3),
    ]
    interrupted = threading.Event()  # the calls of the tasks after the first two wait until the command has ended
    first_two = [Reply(SCRIPTED_ANSWER, delay=0.2) for _ in range(4)]  # two tasks of two calls each, side by side
    with OpenAIServer(*first_two, default=Reply(SCRIPTED_ANSWER, hold=interrupted)) as server:
        proc = subprocess.Popen(
            [*args, "--api-base", server.url],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, **STACKS_ENV},
            preexec_fn=sigint_as_in_a_terminal,
        )
        results = run3 / "results.jsonl"
        wait_until(
            lambda: (results.exists() and results.read_text().count("\n") >= 1) or proc.poll() is not None,
            120,
            interval=0.1,
            what="a first finished task",
        )
        proc.send_signal(signal.SIGINT)
        try:
            _, stderr = communicate_or_stacks(proc, 60, "vlmpose bench after its SIGINT")
        finally:
            interrupted.set()  # the held calls answer now, to a command that has ended
        assert proc.returncode == 130, (proc.returncode, stderr[-3000:])
        assert "stopped by the user" in stderr and "Traceback" not in stderr
        rows = rows_of(run3)
        assert 1 <= len(rows) < 6
        assert (run3 / "summary.json").is_file()
        proc = subprocess.run([*args, "--api-base", server.url], capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr
    assert f"resuming: {len(rows)} of 6 tasks already finished" in proc.stderr
    final = rows_of(run3)
    assert len(final) == 6 and len({r["task_id"] for r in final}) == 6
    assert final[: len(rows)] == rows
    assert all(r["calls"]["evaluator"] == 1 and r["calls"]["proposer"] == 1 for r in final if r["status"] != "error")
    assert json.loads((run3 / "summary.json").read_text())["n_tasks"] == 6


def test_open6dor_task_folders_run_and_are_scored(tmp_path):
    """An Open6DOR V2 folder rendered by our renderer (RGB-D), run by the heuristic, scored by the evaluator."""
    from vlmpose_core.scene.assets import Placement, tabletop_scene
    from open6dor_fixture import make_task_folder

    scene = tabletop_scene([Placement("mug", 0.15, 0.0), Placement("box", -0.15, 0.05)])
    task = make_task_folder(
        tmp_path / "o6" / "task_refine_pos" / "left" / "Place_the_mug_left",
        scene,
        target="mug",
        references=["box"],
        position_tag="left",
    )
    out = tmp_path / "out"
    proc = bench("--suite", str(tmp_path / "o6"), "--model", "heuristic", *SMALL, "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    (row,) = rows_of(out)
    assert row["task_id"] == "task_refine_pos__left__Place_the_mug_left"
    assert (row["track"], row["level"], row["status"]) == ("position", 0, "faithful")
    assert row["success"] is True and row["position_success"] is True and row["rotation_success"] is None
    assert row["success_at"]["5"] is True  # replayed from the session, scored as an Open6DOR prediction
    prediction = json.loads((out / "sessions" / "full" / row["task_id"] / "output" / "result.json").read_text())
    assert {"target_position", "transform_matrix"} <= set(prediction)
    assert not (task / "output").exists()  # the dataset folder is left untouched


def test_open6dor_folders_are_read_as_they_run_and_a_resume_reads_no_finished_one(tmp_path):
    """Folders are read lazily: a broken config met mid-run is that task's error row, the others run;
    a resume picks folders by path alone, so a finished folder's files are not even opened again."""
    import shutil

    from vlmpose_core.scene.assets import Placement, tabletop_scene
    from open6dor_fixture import make_task_folder

    scene = tabletop_scene([Placement("mug", 0.15, 0.0), Placement("box", -0.15, 0.05)])
    tag = tmp_path / "o6" / "task_refine_pos" / "left"
    first = make_task_folder(tag / "a", scene, target="mug", references=["box"], position_tag="left", size=(180, 120))
    for name in ("b", "c"):
        shutil.copytree(first, tag / name)
    config = (first / "task_config_new5.json").read_text()
    (tag / "b" / "task_config_new5.json").write_text("{broken")
    out = tmp_path / "out"
    proc = bench("--suite", str(tmp_path / "o6"), "--model", "heuristic", *SMALL, "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    rows = {r["task_id"].rsplit("__", 1)[1]: r for r in rows_of(out)}
    assert sorted(rows) == ["a", "b", "c"]
    assert rows["b"]["status"] == "error" and "task_config_new5.json is not valid JSON" in rows["b"]["error"]
    assert rows["a"]["success"] is True and rows["c"]["success"] is True

    kept = [line for line in (out / "results.jsonl").read_text().splitlines() if json.loads(line)["status"] != "error"]
    (out / "results.jsonl").write_text("\n".join(kept) + "\n")
    (tag / "b" / "task_config_new5.json").write_text(config)  # b fixed
    (tag / "a" / "task_config_new5.json").write_text("{broken")  # a finished: never read again
    proc = bench("--suite", str(tmp_path / "o6"), "--model", "heuristic", *SMALL, "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "resuming: 2 of 3 tasks already finished" in proc.stderr
    assert (out / "results.jsonl").read_text().splitlines()[:2] == kept
    assert [r["success"] for r in rows_of(out)] == [True, True, True]


def test_report_has_an_ablation_table_for_several_configurations():
    from vlmpose_core.bench.report import render_report, summarize_run

    def row(config, task, track, level, success, calls=(2, 1)):
        return {
            "task_id": task,
            "track": track,
            "level": level,
            "status": "faithful",
            "error": None,
            "success": success,
            "position_success": success if track != "rotation" else None,
            "rotation_success": success if track != "position" else None,
            "rotation_deviation_deg": None,
            "strict_success": success,
            "iterations": calls[1],
            "calls": {"evaluator": calls[0], "proposer": calls[1]},
            "seconds": 1.0,
            "config": config,
            "call_seconds": {"evaluator": [3.0] * calls[0], "proposer": [9.0] * calls[1]},
            "tokens": {"prompt": 100, "completion": 10},
            "cost_usd": 0.01,
            "success_at": {"1": False, "2": success},
        }

    rows = [
        row("full", "a", "position", 0, True),
        row("full", "b", "rotation", 2, False),
        row("no-axes", "a", "position", 0, False),
        row("no-axes", "b", "rotation", 2, False),
    ]
    settings = {
        "model": "m",
        "suite": "synthetic",
        "tracks": ["position", "rotation"],
        "configs": [{"name": "full", "loop": {"axes": True}}, {"name": "no-axes", "loop": {"axes": False}}],
    }
    summary = summarize_run(rows, ["full", "no-axes"])
    assert summary["tracks"]["position"]["overall"]["success_rate"] == 1.0
    assert summary["configs"]["no-axes"]["tracks"]["position"]["overall"]["success_rate"] == 0.0
    assert summary["calls"]["proposer"]["seconds"]["mean"] == 9.0
    assert summary["success_vs_max_iterations"]["2"]["success_rate"] == 0.5
    report = render_report(summary, rows, settings)
    assert "| full | ✓ | ✓ | ✓ | ✓ | 100.0 | 0.0 | – |" in report
    assert "| no-axes | ✓ |  | ✓ | ✓ | 0.0 | 0.0 | – |" in report
    assert "| full | 2.000 | 1.000 | 3.00 \\| 3.00 \\| 3.00 | 9.00 \\| 9.00 \\| 9.00 |" in report
    assert "| full | 200 | 20 | 110 | 0.0200 | 0.01000 |" in report
    assert "- what the model is shown: preset `paper`" in report  # settings recorded before presets
    settings["configs"][1]["loop"] = {"axes": False, "preset": "default", "top_view": True}
    assert "`full`: preset `paper`; `no-axes`: preset `default + top view`" in render_report(summary, rows, settings)


def _open6dor_tag(root: Path, names) -> Path:
    """Open6DOR V2 folders ``names`` under ``root`` (copies of one rendered task), their tag folder."""
    from vlmpose_core.scene.assets import Placement, tabletop_scene
    from open6dor_fixture import make_task_folder

    scene = tabletop_scene([Placement("mug", 0.15, 0.0), Placement("box", -0.15, 0.05)])
    tag = root / "mytag" / "left"
    first = make_task_folder(
        tag / names[0], scene, target="mug", references=["box"], position_tag="left", size=(180, 120)
    )
    for name in names[1:]:
        shutil.copytree(first, tag / name)
    return tag


def test_a_config_the_evaluator_chokes_on_is_that_tasks_error_row_and_the_rest_run(tmp_path):
    """Valid JSON whose annotation is no object makes reading the task raise (AttributeError inside the
    evaluator's track detection): that task is one error row, the folders after it still run."""
    tag = _open6dor_tag(tmp_path / "o6", ["a", "b", "c", "d"])
    config = tag / "b" / "task_config_new5.json"
    config.write_text(
        json.dumps({**json.loads(config.read_text()), "anno_target": "oops", "rotation_instruction": "x"})
    )
    out = tmp_path / "out"
    proc = bench("--suite", str(tmp_path / "o6"), "--model", "heuristic", *SMALL, "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr and "4/4 tasks finished" in proc.stdout, proc.stdout + proc.stderr
    rows = {r["task_id"].rsplit("__", 1)[1]: r for r in rows_of(out)}
    assert sorted(rows) == ["a", "b", "c", "d"]
    assert rows["b"]["status"] == "error" and rows["b"]["error"].startswith("AttributeError: "), rows["b"]
    assert [rows[k]["success"] for k in "acd"] == [True, True, True]


def _one_job_then_failure(tmp_path: Path):
    """(jobs: one real synthetic task then a listing that raises OSError, the task's id)."""
    from vlmpose_core.bench.runner import BenchConfig, stream_jobs
    from vlmpose_core.bench.suite import generate_suite, write_suite
    from vlmpose_core.engine.records import LoopConfig

    tasks = generate_suite(1, seed=2, tracks=["position"])
    dirs = write_suite(tasks, tmp_path / "suite", seed=2, tracks=["position"], up="+z")
    cfg = BenchConfig(name="full", loop=LoopConfig(views=4, size=96), model="heuristic")

    def jobs():
        yield from stream_jobs(lambda: iter(dirs), [cfg], set())
        raise OSError("the suite's disk went away")

    return jobs(), tasks[0].task_id


def test_a_failing_task_listing_stops_the_run_with_one_line_and_keeps_finished_rows(tmp_path):
    """A generator of jobs that raises is finished: before, every worker then read "no more jobs"
    and the run ended quietly with exit 0. Now the run takes no new task and says why (JobsFailed)."""
    from vlmpose_core.bench.runner import JobsFailed, read_results, run_pool

    jobs, task_id = _one_job_then_failure(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(JobsFailed, match="listing the next task failed .OSError: the suite's disk went away"):
        run_pool(jobs, out, concurrency=2, done_keys=set())
    (row,) = read_results(out / "results.jsonl")  # the task taken before the failure finished and is kept
    assert row["task_id"] == task_id and row["status"] != "error"
