"""A person's notes on steps (the ``note`` session event): written, reopened, refused when bad, absent in old
sessions."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from vlmpose_core.agents.registry import Engine
from vlmpose_core.engine.records import LoopConfig
from vlmpose_core.errors import VlmposeError
from vlmpose_core.scene.io import load_scene, sample_scene_path

FIXTURE = Path(__file__).parent / "fixtures" / "session_v1"


def test_notes_are_kept_in_the_session_and_reopen_as_written(tmp_path):
    engine = Engine.create(
        load_scene(sample_scene_path("kitchen")),
        "put the mug to the left of the plate",
        config=LoopConfig(views=2, size=64, max_iterations=1),
        session_dir=tmp_path / "s",
    )
    for _ in range(3):
        engine.step()
    engine.add_note(2, "  the verdict ignores the handle  ", 2)
    engine.add_note(0, score=5)
    chain, status = [r.to_json() for r in engine.chain()], engine.status
    live = [n.to_json() for n in engine.notes]
    engine.close()
    lines = [json.loads(x) for x in (tmp_path / "s" / "steps.jsonl").read_text().splitlines()]
    assert [x["text"] for x in lines if x["event"] == "note"] == ["the verdict ignores the handle", ""]
    again = Engine.open(tmp_path / "s", scene=load_scene(sample_scene_path("kitchen")))
    try:
        assert [n.to_json() for n in again.notes] == live
        assert [(n.step, n.score) for n in again.notes] == [(2, 2), (0, 5)]
        assert [r.to_json() for r in again.chain()] == chain and again.status == status  # notes change no run
    finally:
        again.close()


@pytest.mark.parametrize(
    "args, words",
    [
        ((9, "x"), "there is no step 9"),
        ((0, "  "), "needs a comment or a score"),
        ((0, "", 6), "from 1 to 5"),
        ((0, "x" * 4001), "at most 4000 characters"),
    ],
)
def test_a_bad_note_is_one_line_and_not_written(tmp_path, args, words):
    engine = Engine.create(
        load_scene(sample_scene_path("kitchen")),
        "put the mug to the left of the plate",
        config=LoopConfig(views=2, size=64),
        session_dir=tmp_path / "s",
    )
    engine.step()
    before = (tmp_path / "s" / "steps.jsonl").read_bytes()
    with pytest.raises(VlmposeError) as err:
        engine.add_note(*args)
    assert words in str(err.value) and "\n" not in str(err.value)
    assert (tmp_path / "s" / "steps.jsonl").read_bytes() == before and engine.notes == []
    engine.close()


def test_a_session_written_before_notes_opens_with_none(tmp_path):
    copy = tmp_path / "session"
    shutil.copytree(FIXTURE, copy)
    engine = Engine.open(copy, scene=load_scene(sample_scene_path("tabletop_position")))
    try:
        assert engine.notes == [] and len(engine.chain()) == 6
    finally:
        engine.close()
