"""What the exported recording (``vlmpose-viewer --session DIR --export-recording OUT``) holds of a session:
the people's notes in the step labels, and every branch."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_viewer import KITCHEN  # noqa: E402
from test_viewer_qa import filter_session, person_session  # noqa: E402
from test_viewer_recording import decode_viser, scene_at  # noqa: E402

pytestmark = pytest.mark.skipif(not KITCHEN.exists(), reason="needs sample_scenes/kitchen.glb")


def export(session: Path, out: Path, capsys) -> tuple[list, str]:
    """The recording's labels, one per second of player time (one per step), and what the command printed."""
    from vlmpose_viewer.main import main

    assert main(["--session", str(session), "--export-recording", str(out)]) == 0
    printed = capsys.readouterr().out
    recording = decode_viser((out / "recording.viser").read_bytes())
    seconds = int(round(recording["durationSeconds"]))
    labels = [scene_at(recording["messages"], float(k))["/vlmpose_step"]["text"] for k in range(seconds)]
    return labels, printed


def test_the_recording_shows_the_notes_on_each_step(tmp_path, capsys):
    engine = person_session(tmp_path / "s")
    engine.add_note(2, "the verdict ignores the handle", 2)
    engine.close()
    labels, _ = export(tmp_path / "s", tmp_path / "out", capsys)
    assert len(labels) == 5
    assert labels[2].startswith("#2 ") and labels[2].endswith("— note: score 2/5 · the verdict ignores the handle")
    assert all("note:" not in label for k, label in enumerate(labels) if k != 2)


def test_the_recording_holds_every_branch_and_says_so(tmp_path, capsys):
    """A session of two branches (a failed evaluation, run again on branch 1): all 7 steps are in the recording,
    each once, each label naming its branch; the command and README.txt say it holds every branch."""
    filter_session(tmp_path / "s").close()
    labels, printed = export(tmp_path / "s", tmp_path / "out", capsys)
    assert [label.split(" · ", 1)[1].split(" ", 1)[0] for label in labels] == [f"#{i}" for i in range(7)], labels
    assert [label.split(" · ", 1)[0] for label in labels] == ["branch 0"] * 3 + ["branch 1"] * 4
    assert "error: the evaluator said nothing useful" in labels[2]
    assert "every branch: 7 steps on 2 branches" in printed
    assert "every branch (2), 7 steps in all" in (tmp_path / "out" / "README.txt").read_text()
