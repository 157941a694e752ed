"""Hostile values for what the model is shown: an unknown preset, --top-view with the paper preset, and
a session header naming a preset that does not exist are each one line; nothing is written."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from fault_table import hostile_case
from vlmpose_core.cli.main import main as cli_main
from vlmpose_core.agents.registry import Engine
from vlmpose_core.engine.records import LoopConfig
from vlmpose_core.errors import VlmposeError
from command_lines import run_argv

FIXTURE = Path(__file__).parent / "fixtures" / "session_v1"


def test_an_unknown_preset_is_one_line(record_property, capsys, sample_scene_paths, tmp_path):
    hostile_case(
        record_property,
        "command-line values",
        "vlmpose run --preset fancy: argparse names the choices; nothing written",
    )
    with pytest.raises(VlmposeError, match="`preset` must be one of default, paper"):
        LoopConfig(preset="fancy")
    with pytest.raises(SystemExit):
        cli_main(run_argv(sample_scene_paths["kitchen"], "x", tmp_path / "o", "--preset", "fancy"))
    err = capsys.readouterr().err
    assert "invalid choice: 'fancy'" in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()


def test_top_view_with_the_paper_preset_is_refused_in_one_line(record_property, capsys, sample_scene_paths, tmp_path):
    hostile_case(
        record_property,
        "command-line values",
        "vlmpose run --preset paper --top-view: one line saying "
        "the top view belongs to the default preset; nothing written",
    )
    code = cli_main(run_argv(sample_scene_paths["kitchen"], "x", tmp_path / "o", "--preset", "paper", "--top-view"))
    err = capsys.readouterr().err.strip()
    assert code != 0 and len(err.splitlines()) == 1 and "--top-view" in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()


def test_a_session_naming_an_unknown_preset_is_one_line(record_property, tmp_path):
    hostile_case(
        record_property,
        "bounded input",
        "session.json whose config names preset 'fancy': reopening is one line naming the file and the setting",
    )
    shutil.copytree(FIXTURE, tmp_path / "s")
    header = json.loads((tmp_path / "s" / "session.json").read_text())
    header["config"]["preset"] = "fancy"
    (tmp_path / "s" / "session.json").write_text(json.dumps(header))
    with pytest.raises(VlmposeError) as info:
        Engine.open(tmp_path / "s")
    message = str(info.value)
    assert "session.json" in message and "preset" in message and "\n" not in message
