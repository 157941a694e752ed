"""Hostile `--out` of `vlmpose prompts compare`: a lab.json that holds no comparison's settings is one line, kept."""

from __future__ import annotations

import pytest

from fault_table import hostile_case
from vlmpose_core.cli.main import main
from command_lines import one_heuristic_iteration


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    return one_heuristic_iteration(tmp_path_factory.mktemp("lab_settings") / "s")


CASES = {
    "whose agent options are not an object": (
        '{"version": 1, "role": "evaluator", "model": "heuristic", "agent": 5}',
        "agent options: 5 there",
    ),
    "that is a list": ("[1, 2]", "holds no comparison's settings"),
    "that is a string": ('"settings"', "holds no comparison's settings"),
    "that is torn mid-write": ('{"version": 1, "role": "evaluator", "agent": {', "holds no comparison's settings"),
}


@pytest.mark.parametrize("kind", CASES)
def test_a_lab_json_without_settings_is_refused_in_one_line(kind, session, tmp_path, capsys, record_property):
    hostile_case(
        record_property,
        "bounded input",
        f"prompts compare --out holding a lab.json {kind}: one line, the file kept, nothing compared",
    )
    text, words = CASES[kind]
    out = tmp_path / "out"
    out.mkdir()
    (out / "lab.json").write_text(text)
    prompts = tmp_path / "prompts"
    prompts.mkdir()
    capsys.readouterr()
    rc = main(
        [
            "prompts",
            "compare",
            str(session),
            "--role",
            "evaluator",
            "--prompts",
            str(prompts),
            "--model",
            "heuristic",
            "--out",
            str(out),
        ]
    )
    err = capsys.readouterr().err.strip()
    assert rc == 1 and len(err.splitlines()) == 1 and "Traceback" not in err and words in err, err
    assert (out / "lab.json").read_text() == text
    assert sorted(p.name for p in out.iterdir()) == ["lab.json"]
