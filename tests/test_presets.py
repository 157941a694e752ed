"""Presets: ``--preset paper`` shows the model exactly what it was shown before presets existed (images
pixel for pixel, prompts character for character, pinned in tests/fixtures/paper_preset/); the default
preset's views name their side; sessions recorded without a preset open as ``paper``."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

import scripted_agent  # noqa: F401  (registers the "scripted" agent the command line runs)
from preset_inputs import ANSWERS, CONFIG, SCENES, capture, read_fixture
from vlmpose_core.cli.main import main as cli_main
from vlmpose_core.agents.registry import Engine
from vlmpose_core.engine.records import LoopConfig
from command_lines import run_argv


def _assert_same(got: dict, want: dict) -> None:
    assert set(got) == set(want)
    for role in want:
        assert got[role]["system"] == want[role]["system"], role
        assert got[role]["user"] == want[role]["user"], role
        assert len(got[role]["images"]) == len(want[role]["images"]), role
        for a, b in zip(got[role]["images"], want[role]["images"]):
            assert np.array_equal(a, b), role


@pytest.mark.parametrize("scene", SCENES)
def test_the_paper_preset_shows_every_role_what_it_was_shown_before_presets(sample_scene_paths, scene):
    got = capture(sample_scene_paths[scene.removesuffix(".glb")], preset="paper")
    _assert_same(got, read_fixture(scene))


def test_run_with_preset_paper_records_the_paper_images_and_prompts(sample_scene_paths, tmp_path):
    answers = tmp_path / "answers.json"
    answers.write_text(json.dumps({"answers": ANSWERS}))
    out = tmp_path / "run"
    code = cli_main(
        run_argv(
            sample_scene_paths["kitchen"],
            "put the first object to the left of the second",
            out,
            "--model",
            f"scripted:{answers}",
            "--views",
            str(CONFIG["views"]),
            "--size",
            str(CONFIG["size"]),
            "--max-iterations",
            "1",
            "--preset",
            "paper",
        )
    )
    assert code == 0
    assert json.loads((out / "session.json").read_text())["config"]["preset"] == "paper"
    engine = Engine.open(out)
    try:
        got = {
            rec.role: {"system": rec.system, "user": rec.user, "images": engine.step_images(rec)}
            for rec in engine.steps
            if rec.role is not None
        }
    finally:
        engine.close()
    _assert_same(got, read_fixture("kitchen.glb"))


def test_the_default_preset_differs_from_paper_and_is_the_default(sample_scene_paths):
    assert LoopConfig().preset == "default"
    got = capture(sample_scene_paths["kitchen"])
    paper = read_fixture("kitchen.glb")
    assert got["view_choice"]["system"] == paper["view_choice"]["system"]  # the view choice is the same
    assert all(np.array_equal(a, b) for a, b in zip(got["view_choice"]["images"], paper["view_choice"]["images"]))
    for role in ("target_selection", "evaluator", "proposer"):
        assert got[role]["system"] != paper[role]["system"]
    # labels beside small objects
    assert not np.array_equal(got["target_selection"]["images"][0], paper["target_selection"]["images"][0])
    assert '"1 · front", "2 · back-right", "3 · back-left"' in got["evaluator"]["system"]
    assert not np.array_equal(got["evaluator"]["images"][0], paper["evaluator"]["images"][0])


def test_a_session_recorded_without_a_preset_opens_as_paper(tmp_path):
    from pathlib import Path

    fixture = Path(__file__).parent / "fixtures" / "session_v1"
    assert "preset" not in json.loads((fixture / "session.json").read_text())["config"]
    shutil.copytree(fixture, tmp_path / "s")
    engine = Engine.open(tmp_path / "s")
    try:
        assert engine.config.preset == "paper"
    finally:
        engine.close()
    assert LoopConfig.from_json({"views": 2}).preset == "paper"
