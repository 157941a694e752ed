"""The `vlmpose` command line: every mistake a user makes is one line on stderr and exit 1."""

import pytest

from vlmpose_core.cli import main


@pytest.mark.parametrize("argv, needle", [
    (["run", "--scene", "{kitchen}", "--out", "{tmp}/a"], "--instruction TEXT is required"),
    (["run", "--scene", "{kitchen}", "--instruction", "put the mug left of the plate", "--target", "cup",
      "--out", "{tmp}/b"], "no object named 'cup'"),
    (["run", "--instruction", "x", "--out", "{tmp}/c"], "no scene given"),
    (["render", "--scene", "{tmp}/missing.glb", "--out", "{tmp}/d"], "missing.glb"),
    (["render", "--scene", "{kitchen}", "--up", "+w", "--out", "{tmp}/e"], "+w"),
    (["render", "--scene", "{kitchen}", "--focus", "spaceship", "--out", "{tmp}/f"], "spaceship"),
])
def test_user_mistakes_are_one_clear_line(argv, needle, kitchen_path, tmp_path, capsys):
    argv = [a.format(kitchen=kitchen_path, tmp=tmp_path) for a in argv]
    assert main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert needle in err[0] and "Traceback" not in err[0]
