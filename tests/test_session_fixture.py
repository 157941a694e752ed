"""A committed version-1 session still opens, shows the same timeline and replays to the same pose.

The fixture (`tests/fixtures/session_v1`) was written by
`vlmpose run --scene sample_scenes/tabletop_position.glb --instruction "Put the can to the left of
the box" --size 96 --views 3 --out tests/fixtures/session_v1`. If the session format changes,
keep reading version 1 (or bump the version and write a migration), do not regenerate this.
"""

import json
import shutil
from pathlib import Path

import numpy as np

from vlmpose_core.scene.io import load_scene, sample_scene_path
from vlmpose_core.agents.registry import Engine
from command_lines import run_argv

FIXTURE = Path(__file__).parent / "fixtures" / "session_v1"


def test_version_1_session_reopens_with_the_same_timeline(tmp_path):
    copy = tmp_path / "session"
    shutil.copytree(FIXTURE, copy)
    header = json.loads((copy / "session.json").read_text())
    assert header["version"] == 1
    recorded = json.loads((copy / "result.json").read_text())
    engine = Engine.open(copy, scene=load_scene(sample_scene_path("tabletop_position")))
    try:
        kinds = [rec.kind for rec in engine.chain()]
        assert kinds == ["select_view", "select_target", "evaluate", "propose", "apply", "evaluate"]
        assert engine.target == "can" and list(engine.related) == ["box"]
        assert engine.status == "faithful"
        np.testing.assert_allclose(engine.pose, recorded["final_pose"], atol=1e-9)
        for rec in engine.chain():
            for name in rec.image_files:
                assert (copy / "images" / name).is_file()
    finally:
        engine.close()


def test_replaying_the_fixture_reproduces_its_final_pose(tmp_path):
    from vlmpose_core.cli.main import main

    recorded = json.loads((FIXTURE / "result.json").read_text())
    out = tmp_path / "again"
    assert (
        main(
            run_argv(
                sample_scene_path("tabletop_position"),
                recorded["instruction"],
                out,
                "--model",
                f"replay:{FIXTURE}",
                "--size",
                "96",
                "--views",
                "3",
            )
        )
        == 0
    )
    again = json.loads((out / "result.json").read_text())
    assert again["status"] == "faithful" and again["iterations"] == recorded["iterations"]
    np.testing.assert_allclose(again["final_pose"], recorded["final_pose"], atol=1e-9)
