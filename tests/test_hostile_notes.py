"""Hostile ``note`` events: a session whose steps.jsonl holds a note a person could not have written (on a step
that is not there, a comment beyond the bound, a score out of range or of the wrong type) is refused in one
line naming steps.jsonl and the line, by the viewer's export (which reopens the session), with no traceback
and nothing written."""

from __future__ import annotations

import json

import pytest

from fault_table import hostile_case
from vlmpose_core.agents.registry import Engine
from vlmpose_core.engine.records import LoopConfig
from vlmpose_core.scene.io import load_scene, sample_scene_path

NOTES = {
    "on a step that is not there": ({"step": 5, "text": "on no step"}, "step 5"),
    "a comment over 4000 characters": ({"step": 0, "text": "x" * 5000}, "text"),
    "a score of 99": ({"step": 0, "score": 99}, "score"),
    "a score that is text": ({"step": 0, "score": "five"}, "score"),
}


@pytest.mark.parametrize("case", list(NOTES))
def test_a_hostile_note_is_one_line_naming_the_line(tmp_path, capsys, record_property, case):
    from vlmpose_viewer.main import main

    hostile_case(
        record_property,
        "bounded input",
        f"a note event {case}: the reopen is refused in one line naming steps.jsonl and its line, nothing written",
    )
    kitchen = sample_scene_path("kitchen")
    engine = Engine.create(
        load_scene(kitchen),
        "put the mug to the left of the plate",
        session_dir=tmp_path / "s",
        config=LoopConfig(views=2, size=64),
        scene_args={"scene": kitchen},
    )
    engine.step()
    engine.close()
    events = tmp_path / "s" / "steps.jsonl"
    with events.open("a") as fh:
        fh.write(json.dumps({"event": "note", "v": 1, **NOTES[case][0]}) + "\n")
    line = len(events.read_text().splitlines())
    before = events.read_bytes()
    assert main(["--session", str(tmp_path / "s"), "--export-recording", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err
    lines = [x for x in err.splitlines() if x.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert "steps.jsonl" in lines[0] and f"line {line}" in lines[0] and NOTES[case][1] in lines[0], lines[0]
    assert events.read_bytes() == before and not (tmp_path / "out").exists()
