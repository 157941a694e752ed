"""`vlmpose bench compare RUN_A RUN_B`: paired success per track and level, and the tasks that changed."""

from __future__ import annotations

import json
import pytest

from vlmpose_core.cli.main import main as cli_main


def write_run(folder, outcomes: dict[str, tuple[str, int, bool | None]], seed: int = 0, suite="synthetic") -> None:
    folder.mkdir()
    (folder / "bench.json").write_text(
        json.dumps(
            {
                "version": 1,
                "suite": suite,
                "seed": seed,
                "up": "+z",
                "tracks": ["position", "rotation"],
                "model": "heuristic",
            }
        )
    )
    rows = [
        {
            "task_id": t,
            "track": track,
            "level": level,
            "status": "error" if ok is False and t.endswith("e") else "max_iterations",
            "success": ok,
            "config": "full",
        }
        for t, (track, level, ok) in outcomes.items()
    ]
    (folder / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_paired_intervals_and_changed_tasks_as_counted_by_hand(tmp_path, capsys):
    pos_a = [True, True, False, False, True, False]
    pos_b = [True, False, True, True, True, False]
    a = {f"p{i}": ("position", 0, ok) for i, ok in enumerate(pos_a)}
    b = {f"p{i}": ("position", 0, ok) for i, ok in enumerate(pos_b)}
    a.update(
        {
            "r0": ("rotation", 1, False),
            "r1e": ("rotation", 1, False),
            "skip": ("rotation", 1, None),
            "only_a": ("rotation", 1, True),
        }
    )
    b.update(
        {
            "r0": ("rotation", 1, True),
            "r1e": ("rotation", 1, True),
            "skip": ("rotation", 1, True),
            "only_b": ("position", 0, True),
        }
    )
    write_run(tmp_path / "A", a)
    write_run(tmp_path / "B", b)
    assert cli_main(["bench", "compare", str(tmp_path / "A"), str(tmp_path / "B"), "--out", str(tmp_path / "cmp")]) == 0
    out = capsys.readouterr().out
    result = json.loads((tmp_path / "cmp" / "compare.json").read_text())
    assert (result["tasks"], result["only_a"], result["only_b"], result["no_verdict"]) == (8, 1, 1, 1)  # "skip"
    groups = {(g["track"], g["level"]): g for g in result["groups"]}
    pos = groups[("position", 0)]
    # Agresti-Min by hand: gained 2 (p2, p3), lost 1 (p1), n 6 -> centre 1 / 8, var (4 - 1 / 8) / 64,
    # half 1.96 * 0.24606 = 0.48227
    assert (pos["n"], pos["a"], pos["b"]) == (6, pytest.approx(3 / 6), pytest.approx(4 / 6))
    assert pos["difference"] == pytest.approx(1 / 6) and pos["ci95"] == pytest.approx([-0.35727, 0.60727], abs=1e-5)
    rot = groups[("rotation", 1)]
    assert (rot["n"], rot["a"], rot["b"], rot["difference"]) == (2, 0.0, 1.0, 1.0)
    # every pair moved from failure to success, yet the interval is no point: gained 2, lost 0, n 2 ->
    # centre 2 / 4 = 0.5, var (3 - 4 / 4) / 16 = 0.125, half 1.96 * 0.35355 = 0.69295, clipped at 1
    assert rot["ci95"] == pytest.approx([-0.19295, 1.0], abs=1e-5)
    total = groups[("all", None)]
    assert (total["n"], total["a"], total["b"]) == (8, pytest.approx(3 / 8), pytest.approx(6 / 8))
    assert sorted(c["task_id"] for c in result["changed"]) == ["p1", "p2", "p3", "r0", "r1e"]
    assert "| full | position | 0 | 6 | 50.0% | 66.7% | +16.7% |" in out
    assert "`p1` (full, position level 0): success -> failure" in out


def test_bench_compare_shows_how_the_failure_classes_moved(tmp_path, capsys):
    outcomes = {f"t{i}": ("position", 0, ok) for i, ok in enumerate([False, False, True, False])}
    write_run(tmp_path / "A", outcomes)
    write_run(tmp_path / "B", outcomes)
    for run, classes in (
        ("A", ["false_yes", "false_yes", None, "regress"]),
        ("B", ["false_no", None, None, "regress"]),
    ):
        path = tmp_path / run / "results.jsonl"
        rows = [json.loads(line) for line in path.read_text().splitlines()]
        path.write_text("".join(json.dumps({**r, "failure": c}) + "\n" for r, c in zip(rows, classes)))
    assert cli_main(["bench", "compare", str(tmp_path / "A"), str(tmp_path / "B"), "--out", str(tmp_path / "cmp")]) == 0
    out = capsys.readouterr().out
    failures = json.loads((tmp_path / "cmp" / "compare.json").read_text())["failures"]
    assert failures["counts"] == {
        "false_no": {"a": 0, "b": 1},
        "false_yes": {"a": 2, "b": 0},
        "none": {"a": 1, "b": 2},
        "regress": {"a": 1, "b": 1},
    }
    assert failures["moves"] == [{"a": "false_yes", "b": "false_no", "n": 1}, {"a": "false_yes", "b": "none", "n": 1}]
    assert "| false_yes | 2 | 0 | -2 |" in out and "Moves: false_yes -> false_no: 1, false_yes -> none: 1." in out


def test_bench_compare_bad_input_is_one_line(tmp_path, capsys):
    (tmp_path / "A").mkdir()
    assert cli_main(["bench", "compare", str(tmp_path / "A"), str(tmp_path)]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not a vlmpose bench output" in err
    assert cli_main(["bench", "--tasks", "1"]) == 1
    assert "--out DIR is required" in capsys.readouterr().err


def test_runs_of_different_suites_are_refused_not_paired(tmp_path, capsys):
    # the same ids, but seed 0 and seed 1 generate different tasks under them; so do two suite folders
    same_ids = {"p0": ("position", 0, True), "p1": ("position", 0, False)}
    write_run(tmp_path / "A", same_ids)
    write_run(tmp_path / "B", same_ids, seed=1)
    write_run(tmp_path / "C", same_ids, seed=None, suite="/data/suite-one")
    write_run(tmp_path / "D", same_ids, seed=None, suite="/data/suite-two")
    for other, word in (("B", "seed: 0 in A, 1 in B"), ("C", "suite: 'synthetic' in A")):
        assert cli_main(["bench", "compare", str(tmp_path / "A"), str(tmp_path / other)]) == 1
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "ran different suites" in err and word in err, err
    assert cli_main(["bench", "compare", str(tmp_path / "C"), str(tmp_path / "D"), "--out", str(tmp_path / "x")]) == 1
    assert "suite-one" in capsys.readouterr().err and not (tmp_path / "x").exists()


def test_rules_refuses_an_open6dor_run_whose_rows_hold_one_verdict_but_not_a_synthetic_one(tmp_path, capsys):
    # A: rows scored both ways; B: the same tasks from an older run, rows without by_rules nor rules
    # (their verdict is the corrected one); so a reference reading of B would be corrected verdicts in disguise
    outcomes = {"p0": ("position", 0, True), "p1": ("position", 0, False)}
    write_run(tmp_path / "A", outcomes, seed=None, suite="/data/open6dor")
    write_run(tmp_path / "B", outcomes, seed=None, suite="/data/open6dor")
    rows = [json.loads(line) for line in (tmp_path / "A" / "results.jsonl").read_text().splitlines()]
    for r in rows:
        verdict = {
            "success": r["success"],
            "position_success": r["success"],
            "rotation_success": None,
            "rotation_deviation_deg": None,
        }
        r.update(
            rules="corrected", by_rules={"corrected": verdict, "reference": {**verdict, "success": True}, "why": None}
        )
    (tmp_path / "A" / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    a, b = str(tmp_path / "A"), str(tmp_path / "B")
    assert cli_main(["bench", "compare", a, b, "--rules", "reference", "--out", str(tmp_path / "ref")]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and b in err and "corrected rules only" in err, err
    assert not (tmp_path / "ref").exists()
    assert cli_main(["bench", "compare", a, b, "--rules", "corrected", "--out", str(tmp_path / "cor")]) == 0
    assert "No task changed." in capsys.readouterr().out
    # a synthetic run's rows never hold by_rules (its criteria have one variant): read as they are
    write_run(tmp_path / "S1", outcomes)
    write_run(tmp_path / "S2", outcomes)
    assert (
        cli_main(
            [
                "bench",
                "compare",
                str(tmp_path / "S1"),
                str(tmp_path / "S2"),
                "--rules",
                "reference",
                "--out",
                str(tmp_path / "syn"),
            ]
        )
        == 0
    )
    assert "under the `reference` rules" in capsys.readouterr().out
