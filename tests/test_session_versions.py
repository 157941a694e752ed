"""Session format 3 records the loop settings and the scene by their schemas' field names; folders of
formats 1 and 2 (the scene under the command line's option names) still open and resume.

The old folders are written here by hand, header and all, as a vlmpose of that version wrote them (no
steps yet, or the committed version-1 fixture's steps), and resumed with the same command line.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from vlmpose_core.cli.main import main
from vlmpose_core.engine.config import LoopConfig
from vlmpose_core.scene.spec import SceneSpec
from command_lines import run_argv

INSTRUCTION = "Put the teacup behind the bowl"
SMALL = ["--views", "2", "--size", "64", "--max-iterations", "1"]
ROLES = ("view_choice", "target_selection", "evaluator", "proposer")


def _old_header(version: int, scene: Path, **scene_args) -> dict:
    """A session.json of format ``version`` (1 or 2): the scene under ``args``, as argparse named its options."""
    args = {
        "scene": str(scene),
        "rgbd": None,
        "up": None,
        "front": None,
        "split": False,
        "depth_scale": None,
        "rgbd_option": [],
        **scene_args,
    }
    config = {
        "views": 2,
        "size": 64,
        "elevation_deg": 20.0,
        "max_iterations": 1,
        "multiview": True,
        "axes": True,
        "euler": False,
        "memory": True,
        "evaluator_axes": False,
        "final_check": False,
    }
    if version == 2:
        config |= {"preset": "default", "top_view": False}
    return {
        "version": version,
        "created": 1797065534.7,
        "instruction": INSTRUCTION,
        "frame": {"up": "+y", "front": "+z"},
        "scene_path": str(scene),
        "scene": {"source": str(scene), "args": args, "objects": None},
        "config": config,
        "target": None,
        "related": [],
        "prompt_dir": None,
        "models": {role: {"model": "heuristic", "options": {}} for role in ROLES},
    }


def _old_session(root: Path, version: int, scene: Path, **scene_args) -> Path:
    root.mkdir(parents=True)
    (root / "session.json").write_text(json.dumps(_old_header(version, scene, **scene_args), indent=1))
    (root / "steps.jsonl").write_text("")
    (root / "images").mkdir()
    return root


@pytest.mark.parametrize("version", [1, 2])
def test_a_hand_made_version_1_or_2_session_resumes_with_the_same_command(version, kitchen_path, tmp_path, capsys):
    out = _old_session(tmp_path / f"v{version}", version, kitchen_path)
    run = ["run", "--scene", str(kitchen_path), "--instruction", INSTRUCTION, *SMALL]
    if version == 1:  # recorded before presets: the paper's
        run += ["--preset", "paper"]
    assert main([*run, "--split", "--out", str(out)]) == 1  # the recorded scene options still count, by their flag
    refused = capsys.readouterr().err.strip().splitlines()
    assert len(refused) == 1 and "--split not given (now given)" in refused[0] and "Traceback" not in refused[0]
    assert (out / "steps.jsonl").read_text() == ""

    assert main([*run, "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert f"resuming the session in {out}" in err
    result = json.loads((out / "result.json").read_text())
    assert result["status"] in ("faithful", "max_iterations") and result["target"] == "teacup"
    from vlmpose_core.agents.registry import Engine

    engine = Engine.open(out)  # its scene loaded again from the recorded arguments, read as a spec
    try:
        assert engine.target == "teacup" and len(engine.steps) >= 3
        assert engine.config == LoopConfig(
            views=2, size=64, max_iterations=1, preset="paper" if version == 1 else "default"
        )
    finally:
        engine.close()


def test_an_old_sessions_rgbd_option_list_is_read_as_the_specs_options(kitchen_path, tmp_path):
    from vlmpose_core.engine.session import Session

    out = _old_session(tmp_path / "v2", 2, kitchen_path, rgbd_option=["dbscan_eps=0.02", "outlier=none"])
    session = Session.open(out)
    assert "args" not in session.header["scene"]
    assert session.header["scene"]["spec"]["rgbd_options"] == {"dbscan_eps": 0.02, "outlier": None}


def test_a_new_session_records_the_loop_settings_and_the_scene_by_their_fields(kitchen_path, tmp_path):
    out = tmp_path / "s"
    assert main(run_argv(kitchen_path, INSTRUCTION, out, *SMALL, "--no-axes", "--elevation", "30", "--up", "+y")) == 0
    header = json.loads((out / "session.json").read_text())
    assert header["version"] == 3
    assert header["config"] == dataclasses.asdict(
        LoopConfig(views=2, size=64, max_iterations=1, axes=False, elevation_deg=30.0)
    )
    assert "args" not in header["scene"]
    assert header["scene"]["spec"] == dataclasses.asdict(SceneSpec(scene=str(kitchen_path.resolve()), up="+y"))


def test_the_python_api_records_a_scene_spec_given_as_one(kitchen_path, tmp_path):
    from vlmpose_core.agents.registry import Engine
    from vlmpose_core.scene.io import load_scene_from_spec

    spec = SceneSpec(scene=str(kitchen_path), split=False, up="+y")
    engine = Engine.create(
        load_scene_from_spec(spec),
        INSTRUCTION,
        config=LoopConfig(views=2, size=64),
        session_dir=tmp_path / "s",
        scene_args=spec,
    )
    engine.close()
    header = json.loads((tmp_path / "s" / "session.json").read_text())
    assert SceneSpec.from_json(header["scene"]["spec"]) == spec
    assert header["scene"]["ref"]["arg"] == "scene" and header["scene"]["ref"]["path"] == str(kitchen_path.resolve())
    reopened = Engine.open(tmp_path / "s")  # the scene loaded from the recorded spec
    try:
        assert reopened.scene.names == engine.scene.names
    finally:
        reopened.close()
