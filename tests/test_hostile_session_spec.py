"""Hostile session headers: a scene spec (``session.json``'s ``scene.spec``) of the wrong types.

Each case is a real session (a quick heuristic ``vlmpose run`` on the kitchen scene) whose header is
edited by hand, then resumed with the same command line: exit 1, one line naming the file and the
field, no traceback, and the session's steps left as they were.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from fault_table import hostile_case
from vlmpose_core.cli.main import main
from command_lines import run_argv

BOUNDED = "bounded input"
INSTRUCTION = "Put the teacup behind the bowl"
SMALL = ["--views", "2", "--size", "64", "--max-iterations", "1"]


@pytest.fixture(scope="module")
def base(kitchen_path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("spec") / "base"
    assert main(run_argv(kitchen_path, INSTRUCTION, out, *SMALL)) == 0
    return out


@pytest.mark.parametrize(
    "field, value, said",
    [
        ("split", "maybe", "split"),
        ("scene", {"nested": "object"}, "scene"),
        ("rgbd_options", "dbscan_eps=0.02", "rgbd_options"),
        ("depth_scale", -3, "--depth-scale must be a positive number"),  # the bound the command line has
    ],
)
def test_a_scene_spec_of_the_wrong_type_is_one_line_naming_the_field(
    field, value, said, base, kitchen_path, tmp_path, capsys, record_property
):
    hostile_case(
        record_property,
        BOUNDED,
        f"session.json whose scene.spec.{field} is {json.dumps(value)}, resumed: "
        "one line naming the file and the field, the steps kept",
    )
    copy = tmp_path / "session"
    shutil.copytree(base, copy, ignore=shutil.ignore_patterns(".lock"))
    header = json.loads((copy / "session.json").read_text())
    header["scene"]["spec"][field] = value
    (copy / "session.json").write_text(json.dumps(header))
    steps = (copy / "steps.jsonl").read_bytes()
    capsys.readouterr()
    assert main(run_argv(kitchen_path, INSTRUCTION, copy, *SMALL)) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0], err
    assert "session.json is damaged (scene.spec:" in err[0] and said in err[0] and "restore" in err[0], err[0]
    assert (copy / "steps.jsonl").read_bytes() == steps
