"""Renaming an object is a name map of the session: the scene given to the engine keeps its names, while
the prompts, the labels, the truth and result.json use the new name, and a reopened session shows it."""

import json

from vlmpose_core.agents.registry import Engine
from vlmpose_core.engine.records import LoopConfig
from vlmpose_core.scene.io import load_scene


def test_a_rename_leaves_the_scene_given_as_it_was_and_the_run_and_its_reopen_use_the_new_name(kitchen_path, tmp_path):
    scene = load_scene(kitchen_path)
    before = list(scene.names)
    engine = Engine.create(
        scene,
        "put the cup to the left of the plate",
        config=LoopConfig(views=2, size=64),
        session_dir=tmp_path / "s",
        scene_args={"scene": str(kitchen_path)},
    )
    engine.rename_object("mug", "cup")

    assert scene.names == before and scene["mug"].loaded_name is None  # the caller's scene: untouched
    assert "cup" in engine.scene.names and "mug" not in engine.scene.names
    assert engine.renamed_objects == {"cup": "mug"}
    result = engine.run()
    assert result.target == "cup" and result.truth.faithful is not None  # the instruction's "cup" is found
    target_step = next(r for r in engine.records() if r.kind == "select_target")
    assert "cup" in target_step.labels.values() and "mug" not in target_step.labels.values()
    evaluate = next(r for r in engine.records() if r.kind == "evaluate")
    assert "cup" in evaluate.user and "mug" not in evaluate.user
    assert json.loads((tmp_path / "s" / "result.json").read_text())["target"] == "cup"
    assert scene.names == before
    engine.close()

    again = Engine.open(tmp_path / "s")  # the scene loaded again from its file, under its own names
    try:
        assert again.target == "cup" and "cup" in again.scene.names and "mug" not in again.scene.names
        assert again.result().to_json() == result.to_json()
    finally:
        again.close()
    shared = Engine.open(tmp_path / "s", scene=scene)  # reopened on the caller's scene: it keeps its names too
    try:
        assert shared.target == "cup" and scene.names == before
    finally:
        shared.close()
