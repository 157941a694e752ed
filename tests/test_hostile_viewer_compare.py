"""Hostile input to ``vlmpose-viewer --compare B``: a folder that is not a session, a session of another scene,
a damaged session: one line naming --compare, before any server starts, nothing in B written."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fault_table import hostile_case  # noqa: E402
from ports import free_port  # noqa: E402
from test_viewer import KITCHEN  # noqa: E402
from test_viewer_truth import judged_session  # noqa: E402

pytestmark = pytest.mark.skipif(not KITCHEN.exists(), reason="needs sample_scenes/kitchen.glb")


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    return judged_session(tmp_path_factory.mktemp("hostile_compare") / "A")


def other_scene_session(folder: Path) -> None:
    from vlmpose_core import Engine
    from vlmpose_core.scene.io import load_scene, sample_scene_path

    path = sample_scene_path("tabletop_position")
    Engine.create(
        load_scene(path), "put the mug to the left of the plate", session_dir=folder, scene_args={"scene": path}
    ).close()


@pytest.mark.parametrize("kind", ["not a session", "another scene", "damaged steps"])
def test_compare_refuses_what_is_no_session_of_this_scene_in_one_line(kind, session, tmp_path, capsys, record_property):
    hostile_case(
        record_property,
        "command-line values",
        f"vlmpose-viewer --compare with {kind}: one line naming --compare, nothing written, no server",
    )
    from vlmpose_viewer.main import main

    other = tmp_path / "B"
    if kind == "not a session":
        other.mkdir()
        (other / "notes.txt").write_text("just a folder")
    elif kind == "another scene":
        other_scene_session(other)
    else:
        import shutil

        shutil.copytree(session, other)
        with (other / "steps.jsonl").open("a") as fh:
            fh.write(json.dumps({"event": "step", "v": 3, "index": 99, "kind": "evaluate", "branch": 0}) + "\n")
            fh.write("{}\n")
    before = {p: p.read_bytes() for p in sorted(other.rglob("*")) if p.is_file()}
    capsys.readouterr()
    assert main(["--session", str(session), "--compare", str(other), "--port", str(free_port())]) == 1
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith(f"vlmpose-viewer: error: --compare {other}: ") and "Traceback" not in err, err
    assert "serving" not in captured.out
    assert ("a session of another scene" in err) == (kind == "another scene"), err
    assert {p: p.read_bytes() for p in sorted(other.rglob("*")) if p.is_file()} == before
