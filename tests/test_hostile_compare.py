"""Hostile input to `vlmpose compare`: a folder that is not a session, a bench output, a damaged session: one line each."""

from __future__ import annotations

import json

import pytest

from fault_table import hostile_case
from vlmpose_core.cli.main import main
from command_lines import one_heuristic_iteration


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    return one_heuristic_iteration(tmp_path_factory.mktemp("compare") / "s")


@pytest.mark.parametrize("kind", ["not a session", "bench output", "damaged steps"])
def test_compare_refuses_what_is_not_a_session_in_one_line(kind, session, tmp_path, capsys, record_property):
    hostile_case(record_property, "command-line values", f"vlmpose compare with {kind}: one line, nothing written")
    other = tmp_path / "other"
    if kind == "not a session":
        other.mkdir()
    elif kind == "bench output":
        (other / "sessions" / "full" / "t0").mkdir(parents=True)
        (other / "bench.json").write_text("{}")
        (other / "sessions" / "full" / "t0" / "session.json").write_text("{}")
    else:
        import shutil

        shutil.copytree(session, other)
        with (other / "steps.jsonl").open("a") as fh:
            fh.write(json.dumps({"event": "step", "v": 3, "index": 99, "kind": "evaluate", "branch": 0}) + "\n")
            fh.write("{}\n")
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    capsys.readouterr()
    assert main(["compare", str(session), str(other)]) == 1
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("vlmpose compare: error: ") and "Traceback" not in err
    assert captured.out == ""
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before
