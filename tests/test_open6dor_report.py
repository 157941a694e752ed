"""`vlmpose bench --suite DIR` over Open6DOR V2 folders writes the paper's table layout into report.md."""

from __future__ import annotations

import json
import subprocess
import sys


def _rate(rows, **match):
    vals = [r["success"] for r in rows if all(r[k] == v for k, v in match.items()) and r["success"] is not None]
    return None if not vals else 100 * sum(map(bool, vals)) / len(vals)


def _cell(rate):
    return "–" if rate is None else f"{rate:.1f}"


def test_open6dor_report_uses_the_papers_table_layout(tmp_path):
    from open6dor_fixture import make_task_folder
    from vlmpose_core.scene.assets import Placement, tabletop_scene

    root = tmp_path / "open6dor"
    scene = tabletop_scene([Placement("mug", 0.15, 0.0), Placement("box", -0.15, 0.05), Placement("bowl", -0.1, -0.2)])
    size = (180, 120)
    make_task_folder(
        root / "task_refine_pos" / "left" / "Place_the_mug_left",
        scene,
        target="mug",
        references=["box"],
        position_tag="left",
        size=size,
    )
    make_task_folder(
        root / "task_refine_pos" / "between" / "Place_the_mug_between",
        scene,
        target="mug",
        references=["box", "bowl"],
        position_tag="between",
        size=size,
    )
    make_task_folder(
        root / "task_refine_rot" / "upright" / "mug_upright",
        scene,
        target="mug",
        position_tag=None,
        rotation_instruction="the mug stands upright.",
        size=size,
    )
    out = tmp_path / "out"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "vlmpose_core.cli.main",
            "bench",
            "--suite",
            str(root),
            "--model",
            "heuristic",
            "--size",
            "64",
            "--views",
            "2",
            "--max-iterations",
            "1",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert proc.returncode == 0, proc.stderr
    rows = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines() if x.strip()]
    assert sorted((r["track"], r["level"]) for r in rows) == [("position", 0), ("position", 1), ("rotation", 0)]

    report = (out / "report.md").read_text()
    lines = report.splitlines()
    start = lines.index("## Open6DOR V2 — 6-DoF rearrangement, the paper's table layout (success %)")
    groups, _rule, columns, model_row, counts = lines[start + 2 : start + 7]
    assert [c.strip() for c in groups.strip("|").split("|")] == [
        "Method",
        "Position Track",
        "",
        "",
        "Rotation Track",
        "",
        "",
        "",
        "6-DoF Track",
        "",
        "",
    ]
    assert [c.strip() for c in columns.strip("|").split("|")] == [
        "",
        "Level 0",
        "Level 1",
        "Overall",
        "Level 0",
        "Level 1",
        "Level 2",
        "Overall",
        "Position",
        "Rotation",
        "Overall",
    ]
    pos, rot = [r for r in rows if r["track"] == "position"], [r for r in rows if r["track"] == "rotation"]
    expected = [
        _cell(_rate(pos, level=0)),
        _cell(_rate(pos, level=1)),
        _cell(_rate(pos)),
        _cell(_rate(rot, level=0)),
        "–",
        "–",
        _cell(_rate(rot)),
    ] + ["N/A"] * 3  # no 6-DoF task in this run
    assert [c.strip() for c in model_row.strip("|").split("|")] == ["heuristic", *expected]
    assert [c.strip() for c in counts.strip("|").split("|")][1:4] == ["1", "1", "2"]

    latex = report[report.index("```latex") :]
    assert (
        "\\multicolumn{3}{c}{Position Track} & \\multicolumn{4}{c}{Rotation Track} & \\multicolumn{3}{c}{6-DoF Track}"
        in latex
    )
    assert "\\multicolumn{2}{l}{heuristic} & " + " & ".join(expected) + " \\\\" in latex


def test_synthetic_runs_have_no_open6dor_section():
    from vlmpose_core.bench.open6dor_report import open6dor_section

    assert open6dor_section({}, [], {"suite": "synthetic"}) == []
