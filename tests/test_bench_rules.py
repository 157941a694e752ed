"""`vlmpose bench --rules reference|corrected` on real Open6DOR V2 task folders, and the PNG figures
that `vlmpose bench` and `vlmpose bench compare` write beside their tables."""

from __future__ import annotations

import json
import math
import re

import pytest
from PIL import Image

from test_bench_run import SMALL, bench, rows_of
from vlmpose_core.bench import plots
from vlmpose_core.bench.report import PLOT_FILES, success_vs_iterations
from vlmpose_core.cli.main import main as cli_main

BETWEEN = "task_refine_pos__between__mug_between"
FULL_N = "task_refine_rot__n__mug_upright"


@pytest.fixture(scope="module")
def suite(tmp_path_factory):
    """Two tasks the heuristic solves by our rules and fails by the reference's.

    between: the references differ in y only, so the reference's x-against-the-y-range typo
    fails a target placed between them; axis n: the mug starts at its goal orientation (yawed
    60 degrees) and the reference compares the goal with the delta rotation (the identity).
    """
    from open6dor_fixture import make_task_folder
    from vlmpose_core.scene.assets import Placement, tabletop_scene

    root = tmp_path_factory.mktemp("o6") / "o6"
    scene = tabletop_scene([Placement("mug", 0.0, 0.15), Placement("box", -0.15, 0.0), Placement("bowl", 0.15, 0.0)])
    make_task_folder(
        root / "task_refine_pos" / "between" / "mug_between",
        scene,
        target="mug",
        references=["box", "bowl"],
        position_tag="between",
        size=(240, 160),
    )
    scene = tabletop_scene([Placement("mug", 0.15, 0.0, yaw_deg=60), Placement("box", -0.15, 0.05)])
    make_task_folder(
        root / "task_refine_rot" / "n" / "mug_upright",
        scene,
        target="mug",
        position_tag=None,
        rotation_instruction="the mug stands upright.",
        axis="n",
        size=(240, 160),
    )
    return root


@pytest.fixture(scope="module")
def runs(suite, tmp_path_factory):
    outs = {}
    for rules in ("reference", "corrected"):
        out = tmp_path_factory.mktemp("bench") / rules
        proc = bench("--suite", str(suite), "--model", "heuristic", *SMALL, "--rules", rules, "--out", str(out))
        assert proc.returncode == 0, proc.stderr
        outs[rules] = out
    return outs


def test_each_run_scores_with_its_rules_records_them_and_lists_the_verdicts_that_differ(runs):
    expected = {"reference": {BETWEEN: False, FULL_N: False}, "corrected": {BETWEEN: True, FULL_N: True}}
    for rules, out in runs.items():
        rows = {r["task_id"]: r for r in rows_of(out)}
        assert {r["rules"] for r in rows.values()} == {rules}
        assert {k: r["success"] for k, r in rows.items()} == expected[rules]
        assert all(r["success_at"][str(len(r["success_at"]))] is r["success"] for r in rows.values())
        assert {
            k: (r["by_rules"]["corrected"]["success"], r["by_rules"]["reference"]["success"]) for k, r in rows.items()
        } == {BETWEEN: (True, False), FULL_N: (True, False)}
        assert json.loads((out / "bench.json").read_text())["rules"] == rules
        summary = json.loads((out / "summary.json").read_text())
        assert summary["rules"] == rules
        assert summary["overall"]["success_rate"] == (1.0 if rules == "corrected" else 0.0)
        both = summary["by_rules"]
        assert both["corrected"]["overall"]["success_rate"] == 1.0 and both["reference"]["overall"]["success_rate"] == 0
        why = {d["task_id"]: d["why"] for d in both["differ"]}
        assert why[BETWEEN].startswith("1:") and why[FULL_N].startswith("3:") and len(why) == 2
        report = (out / "report.md").read_text()
        assert f"Open6DOR scoring rules: `{rules}`" in report
        assert "| corrected | 100.0 | 100.0 | – | 100.0 |" in report and "| reference | 0.0 | 0.0 | – | 0.0 |" in report
        assert f"`{BETWEEN}` (position level 1): corrected success, reference failure — 1: 'between'" in report
        assert f"`{FULL_N}` (rotation level 0): corrected success, reference failure — 3: axis 'n'" in report
    # the reference's own counting only under its rules (sum / (len + 1e-5))
    ref_rates = json.loads((runs["reference"] / "summary.json").read_text())["by_rules"]["reference_rates"]
    assert ref_rates == {"position": {"all": 0.0, "level2": 0.0}, "rotation": {"all": 0.0, "level1": 0.0}}
    assert "reference_rates" not in json.loads((runs["corrected"] / "summary.json").read_text())["by_rules"]


def test_a_resume_with_other_rules_is_refused_in_one_line(runs, suite):
    before = (runs["reference"] / "results.jsonl").read_text()
    proc = bench(
        "--suite", str(suite), "--model", "heuristic", *SMALL, "--rules", "corrected", "--out", str(runs["reference"])
    )
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    assert "scored with the reference rules, not corrected; resume with --rules reference" in proc.stderr
    assert (runs["reference"] / "results.jsonl").read_text() == before


def _png_size(path) -> tuple[int, int]:
    with Image.open(path) as im:
        im.verify()
    with Image.open(path) as im:
        assert im.format == "PNG"
        return im.size


def test_bench_report_shows_its_figures_and_their_data_is_the_summary(runs):
    out = runs["corrected"]
    report = (out / "report.md").read_text()
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report)
    assert sorted(links) == sorted(PLOT_FILES.values())
    for name in links:
        assert _png_size(out / name) == plots.SIZE_PX
    summary = json.loads((out / "summary.json").read_text())
    bars = plots.track_level_data(summary)["configs"]["full"]
    assert bars[plots.TRACK_LEVEL_COLUMNS.index(("position", "level1", "Pos. L1"))] == 100.0
    assert bars[plots.TRACK_LEVEL_COLUMNS.index(("rotation", "level0", "Rot. L0"))] == 100.0
    assert math.isnan(bars[plots.TRACK_LEVEL_COLUMNS.index(("6dof", "overall", "6-DoF"))])  # no 6-DoF task
    calls = plots.calls_seconds_data(summary)
    assert calls["evaluator"] == [summary["calls"]["evaluator"]["per_task"]]
    assert calls["seconds"] == [summary["seconds_per_task"]["mean"]]
    rows = rows_of(out)
    lines = plots.iterations_data(success_vs_iterations(summary, rows))
    ms, rates = lines["all"]
    assert ms == list(range(1, len(rows[0]["success_at"]) + 1))
    assert rates == [100.0 * summary["success_vs_max_iterations"][str(m)]["success_rate"] for m in ms]


def test_bench_compare_refuses_runs_of_different_rules_in_one_line(runs, tmp_path, capsys):
    a, b = str(runs["reference"]), str(runs["corrected"])
    assert cli_main(["bench", "compare", a, b, "--out", str(tmp_path / "refused")]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert "with the reference rules" in err and "with the corrected rules" in err and "--rules corrected" in err
    assert not (tmp_path / "refused").exists()
    # read under one rules, the same trajectories give the same verdicts: nothing changed
    for rules, rate in (("corrected", 1.0), ("reference", 0.0)):
        assert cli_main(["bench", "compare", a, b, "--rules", rules, "--out", str(tmp_path / rules)]) == 0
        out = capsys.readouterr().out
        result = json.loads((tmp_path / rules / "compare.json").read_text())
        total = next(g for g in result["groups"] if g["track"] == "all")
        assert (result["rules"], total["n"], total["a"], total["b"], result["changed"]) == (rules, 2, rate, rate, [])
        assert f"Open6DOR verdicts under the `{rules}` rules" in out and "No task changed." in out


def test_bench_compare_draws_both_runs_with_the_paired_intervals(runs, tmp_path, capsys):
    assert (
        cli_main(
            [
                "bench",
                "compare",
                str(runs["reference"]),
                str(runs["corrected"]),
                "--rules",
                "corrected",
                "--out",
                str(tmp_path),
            ]
        )
        == 0
    )
    result = json.loads((tmp_path / "compare.json").read_text())
    assert "](compare_success.png)" in (tmp_path / "compare.md").read_text()
    assert _png_size(tmp_path / "compare_success.png") == plots.SIZE_PX
    data = plots.compare_data(result["groups"])
    total = data["labels"].index("full all")
    # no pair changed: Agresti-Min with gained 0, lost 0, n 2: centre 0, var (0 + 1 - 0) / 16 = 0.0625,
    # half 1.96 * 0.25 = 0.48999 -> [-0.49, 0.49]
    assert (data["a"][total], data["b"][total], data["difference"][total]) == (100.0, 100.0, 0.0)
    assert data["low"][total] == pytest.approx(-100 * 1.959964 * 0.25, abs=1e-3)
    assert data["high"][total] == pytest.approx(100 * 1.959964 * 0.25, abs=1e-3)
    assert math.isnan(data["low"][data["labels"].index("full position L1")])  # one task: no interval


@pytest.fixture(scope="module")
def broken_suite(tmp_path_factory):
    """A real 'behind' task whose depth file is broken, so its run ends in an error before any step:
    the reference scores the missing output/result.json as the target at [0, 0, 0], which is behind
    the box (x 0.445), so under its rules the task succeeds; and one good task beside it."""
    from open6dor_fixture import make_task_folder
    from vlmpose_core.scene.assets import Placement, tabletop_scene

    root = tmp_path_factory.mktemp("o6err") / "o6"
    scene = tabletop_scene([Placement("mug", 0.15, 0.1), Placement("box", 0.0, -0.1)])
    broken = make_task_folder(
        root / "task_refine_pos" / "behind" / "mug_behind",
        scene,
        target="mug",
        references=["box"],
        position_tag="behind",
        size=(240, 160),
    )
    for depth in broken.glob("isaac_render-depth-*.npy"):
        depth.write_bytes(b"not a numpy file")
    scene = tabletop_scene([Placement("mug", 0.0, 0.15), Placement("box", -0.15, 0.0), Placement("bowl", 0.15, 0.0)])
    make_task_folder(
        root / "task_refine_pos" / "between" / "mug_between",
        scene,
        target="mug",
        references=["box", "bowl"],
        position_tag="between",
        size=(240, 160),
    )
    return root


def test_an_error_fails_under_corrected_and_takes_the_reference_fallback_under_reference(
    broken_suite, tmp_path, capsys
):
    broken, between = "task_refine_pos__behind__mug_behind", "task_refine_pos__between__mug_between"
    outs = {}
    for rules in ("corrected", "reference"):
        outs[rules] = out = tmp_path / rules
        proc = bench("--suite", str(broken_suite), "--model", "heuristic", *SMALL, "--rules", rules, "--out", str(out))
        assert proc.returncode == 0, proc.stderr
        rows = {r["task_id"]: r for r in rows_of(out)}
        row = rows[broken]
        assert row["status"] == "error" and "depth" in row["error"]
        assert (row["by_rules"]["corrected"]["success"], row["by_rules"]["reference"]["success"]) == (False, True)
        assert row["by_rules"]["why"].startswith("5: no prediction")
        assert (row["success"], row["position_success"]) == ((True, True) if rules == "reference" else (False, False))
        summary = json.loads((out / "summary.json").read_text())
        assert summary["errors"] == 1
        both = summary["by_rules"]  # the error is in the rules table: corrected 0/1 + the between task's 1/1
        assert both["corrected"]["position"] == {"n": 2, "success_rate": 0.5}
        assert both["reference"]["position"] == {"n": 2, "success_rate": 0.5}  # fallback success, typo failure
        assert {d["task_id"] for d in both["differ"]} == {broken, between}
        report = (out / "report.md").read_text()
        assert f"`{broken}` (position level 0): corrected failure, reference success — 5: no prediction" in report
    # the reference's own rates count the fallback: level1 (side tags) 1/1, level2 (between) 0/1
    rates = json.loads((outs["reference"] / "summary.json").read_text())["by_rules"]["reference_rates"]
    assert rates["position"] == pytest.approx({"all": 1 / (2 + 1e-5), "level1": 1 / (1 + 1e-5), "level2": 0.0})
    # the two runs read under one rules pair up exactly
    assert cli_main(["bench", "compare", str(outs["corrected"]), str(outs["reference"]), "--rules", "reference"]) == 0
    assert "No task changed." in capsys.readouterr().out


def test_help_does_not_import_matplotlib():
    import subprocess
    import sys

    code = (
        "import sys\nfrom vlmpose_core.cli.main import main\nfor argv in (['--help'], ['bench', '--help']):\n"
        "    try:\n        main(argv)\n    except SystemExit:\n        pass\n"
        "assert 'matplotlib' not in sys.modules, 'help imported matplotlib'\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "--rules {corrected,reference}" in proc.stdout  # bench --help shows the option
