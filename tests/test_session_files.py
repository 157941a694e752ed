"""The session folder on disk under damage: append-only steps, a torn tail, damaged files, a lost
header, and portable sessions (scene by content hash, relative path, embedded copy)."""

from __future__ import annotations

import json
import random
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from vlmpose_core.cli.main import main as cli_main
from vlmpose_core.errors import VlmposeError
from vlmpose_core.agents.registry import Engine
from vlmpose_core.engine.records import LoopConfig
from vlmpose_core.engine.session import Session
from vlmpose_core.engine.session_scene import scene_hash
from ports import free_port
from waiting import wait_until
from command_lines import run_argv

INSTRUCTION = "Place the mug to the right of the plate, handle facing left"
SMALL = ("--model", "heuristic", "--views", "2", "--size", "64", "--max-iterations", "2")


def _run(scene: Path, out: Path, *extra: str) -> int:
    return cli_main(run_argv(scene, INSTRUCTION, out, *SMALL, *extra))


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _jsonl_objects(path: Path) -> list[dict]:
    data = path.read_bytes()
    assert data.endswith(b"\n")
    lines = [json.loads(line) for line in data.splitlines()]
    assert all(isinstance(x, dict) for x in lines)
    return lines


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    """A finished heuristic session on kitchen.glb (8 steps, status max_iterations), to copy."""
    out = tmp_path_factory.mktemp("recorded") / "s"
    kitchen = Path(__file__).resolve().parents[1] / "sample_scenes" / "kitchen.glb"
    assert _run(kitchen, out) == 0
    return out


@pytest.fixture
def session_copy(recorded, tmp_path) -> Path:
    copy = tmp_path / "s"
    shutil.copytree(recorded, copy)
    return copy


# ---------------------------------------------------------------------------------------- append only


def test_steps_are_appended_to_the_same_file_never_rewritten(kitchen_scene, tmp_path):
    engine = Engine.create(
        kitchen_scene,
        INSTRUCTION,
        model="heuristic",
        session_dir=tmp_path / "s",
        config=LoopConfig(views=2, size=64, max_iterations=2),
    )
    try:
        engine.step()
        engine.step()
        path = tmp_path / "s" / "steps.jsonl"
        inode, first = path.stat().st_ino, path.read_bytes()
        with path.open("rb") as follower:  # like `tail -f`: a reader opened early sees every new line
            assert follower.read() == first
            engine.step()
            engine.step()
            grown = follower.read()
        assert path.stat().st_ino == inode
        assert path.read_bytes() == first + grown
        assert [json.loads(x)["event"] for x in grown.splitlines()].count("step") == 2
        assert [e["index"] for e in _jsonl_objects(path) if e["event"] == "step"] == [0, 1, 2, 3]
        numbered = list(Session.open(tmp_path / "s").numbered_events())
        assert [n for n, _ in numbered] == list(range(1, len(_jsonl_objects(path)) + 1))
        assert [e["kind"] for _, e in numbered if e["event"] == "step"][3] == "propose"
    finally:
        engine.close()


# ---------------------------------------------------------------------------------------- torn tail


def test_a_torn_last_line_is_cut_and_the_run_resumes_and_finishes(session_copy, kitchen_path, capsys):
    steps = session_copy / "steps.jsonl"
    whole = steps.read_bytes()
    torn = whole[:-60]  # the last record cut short, as a crash or a full disk leaves it
    steps.write_bytes(torn)
    cut = torn[torn.rfind(b"\n") + 1 :]
    assert _run(kitchen_path, session_copy) == 0
    err = capsys.readouterr().err
    notes = [line for line in err.splitlines() if "cut a torn last line" in line]
    assert err.splitlines()[0] == notes[0]  # said at once, before the first step
    assert len(notes) == 1 and f"({len(cut)} bytes" in notes[0] and str(steps) in notes[0], err
    assert "resuming the session" in err
    events = [e for e in _jsonl_objects(steps) if e["event"] == "step"]
    assert [e["index"] for e in events] == list(range(8)) and events[-1]["kind"] == "apply"
    assert steps.read_bytes().startswith(torn[: len(torn) - len(cut)])  # nothing before the tear was redone
    backups = list(session_copy.glob("steps.jsonl.torn-*"))
    assert len(backups) == 1 and backups[0].read_bytes() == cut
    assert json.loads((session_copy / "result.json").read_text())["status"] == "max_iterations"


def test_a_reader_skips_a_torn_tail_without_cutting_it(session_copy):
    steps = session_copy / "steps.jsonl"
    steps.write_bytes(steps.read_bytes()[:-25])
    before = steps.read_bytes()
    session = Session.open(session_copy)
    assert [e["event"] for e in session.events()].count("step") == 7 and session.repaired is None
    assert steps.read_bytes() == before  # only a writer (holding the lock) cuts


# ---------------------------------------------------------------------------------------- damaged files


def _header_edit(change):
    def damage(root: Path) -> None:
        path = root / "session.json"
        path.write_text(json.dumps(change(json.loads(path.read_text()))))

    return damage


def _random_header(root: Path) -> None:
    (root / "session.json").write_bytes(random.Random(1).randbytes(300))


def _steps_line(line: bytes):
    def damage(root: Path) -> None:
        path = root / "steps.jsonl"
        lines = path.read_bytes().splitlines(keepends=True)
        lines.insert(2, line + b"\n")
        path.write_bytes(b"".join(lines))

    return damage


DAMAGE = {
    "header random bytes": (_random_header, "session.json", "is not JSON"),
    "header version only": (_header_edit(lambda h: {"version": 1}), "session.json", "instruction: Field required"),
    "header models a string": (_header_edit(lambda h: {**h, "models": "heuristic"}), "session.json", "models:"),
    "header views four": (_header_edit(lambda h: {**h, "config": {"views": "four"}}), "session.json", "config.views:"),
    "steps random bytes": (
        _steps_line(random.Random(2).randbytes(80).replace(b"\n", b"")),
        "steps.jsonl",
        "line 3 is not a JSON object",
    ),
    "steps array line": (_steps_line(b"[1,2,3]"), "steps.jsonl", "line 3 is not a JSON object"),
}


@pytest.mark.parametrize("case", list(DAMAGE))
def test_a_damaged_file_is_one_line_naming_it_and_nothing_is_overwritten(case, session_copy, kitchen_path, capsys):
    damage, name, words = DAMAGE[case]
    damage(session_copy)
    before = _files(session_copy)
    assert _run(kitchen_path, session_copy) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("vlmpose run: error: ") and str(session_copy / name) in err[0], err
    assert words in err[0] and ("restore" in err[0] or "another folder" in err[0]), err
    viewer = subprocess.run(
        [sys.executable, "-m", "vlmpose_viewer.main", "--session", str(session_copy), "--port", str(free_port())],
        capture_output=True,
        text=True,
        timeout=60,
    )
    lines = viewer.stderr.strip().splitlines()
    assert viewer.returncode == 1 and len(lines) == 1, viewer.stderr
    assert lines[0].startswith("vlmpose-viewer: error: ") and str(session_copy / name) in lines[0] and words in lines[0]
    assert _files(session_copy) == before


def test_steps_without_a_header_are_refused_and_kept(session_copy, kitchen_path, capsys):
    (session_copy / "session.json").unlink()
    before = _files(session_copy)
    assert _run(kitchen_path, session_copy) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds steps.jsonl but no session.json" in err[0] and "another folder" in err[0], err
    assert _files(session_copy) == before
    viewer = subprocess.run(
        [
            sys.executable,
            "-m",
            "vlmpose_viewer.main",
            "--session",
            str(session_copy),
            "--scene",
            str(kitchen_path),
            "--port",
            str(free_port()),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    lines = viewer.stderr.strip().splitlines()
    assert viewer.returncode == 1 and len(lines) == 1 and "no session.json" in lines[0], viewer.stderr
    assert _files(session_copy) == before
    with pytest.raises(VlmposeError, match="no session.json"):
        Session.create(session_copy, {"instruction": INSTRUCTION})
    assert _files(session_copy) == before


# ---------------------------------------------------------------------------------------- portable sessions


def test_an_embedded_scene_reopens_after_folder_and_scene_moved(kitchen_path, tmp_path):
    scene = tmp_path / "mine" / "kitchen.glb"
    scene.parent.mkdir()
    shutil.copy(kitchen_path, scene)
    assert _run(scene, tmp_path / "here" / "s", "--embed-scene") == 0
    header = json.loads((tmp_path / "here" / "s" / "session.json").read_text())
    assert header["scene"]["ref"]["sha256"] == scene_hash(scene) and header["scene"]["ref"]["embedded"]
    moved = tmp_path / "colleague" / "s"
    moved.parent.mkdir()
    shutil.move(tmp_path / "here" / "s", moved)
    scene.rename(scene.with_name("gone.glb"))
    engine = Engine.open(moved)
    try:
        assert engine.status == "max_iterations" and len(engine.steps) == 8
        assert Path(engine.scene.source).resolve() == (moved / "scene" / "kitchen.glb").resolve()
    finally:
        engine.close()
    from vlmpose_viewer.main import _build_app, build_parser  # the viewer reopens it too (no --scene)

    app = _build_app(build_parser().parse_args(["--session", str(moved), "--port", str(free_port())])).start()
    try:
        wait_until(lambda: app.engine is not None, 30, what="the viewer opening the session")
        assert app.engine.status == "max_iterations" and len(app.engine.steps) == 8
    finally:
        app.close()


def test_a_session_moved_with_its_scene_finds_it_by_relative_path(kitchen_path, tmp_path):
    project = tmp_path / "project"
    (project / "scenes").mkdir(parents=True)
    shutil.copy(kitchen_path, project / "scenes" / "kitchen.glb")
    assert _run(project / "scenes" / "kitchen.glb", project / "runs" / "s") == 0
    assert (
        json.loads((project / "runs" / "s" / "session.json").read_text())["scene"]["ref"]["relative"]
        == "../../scenes/kitchen.glb"
    )
    shutil.move(project, tmp_path / "zipped_and_unzipped")
    engine = Engine.open(tmp_path / "zipped_and_unzipped" / "runs" / "s")
    try:
        assert engine.status == "max_iterations" and engine.target == "mug"
    finally:
        engine.close()
    # resuming with the scene at its new path is the same run (same content hash), not "other settings"
    moved = tmp_path / "zipped_and_unzipped"
    assert _run(moved / "scenes" / "kitchen.glb", moved / "runs" / "s") == 0


def test_a_changed_scene_is_refused_with_both_hashes(kitchen_path, sample_scene_paths, tmp_path, capsys):
    scene = tmp_path / "kitchen.glb"
    shutil.copy(kitchen_path, scene)
    out = tmp_path / "s"
    assert _run(scene, out) == 0
    capsys.readouterr()
    old = scene_hash(scene)
    shutil.copy(sample_scene_paths["tabletop_position"], scene)  # someone edited the scene since
    new = scene_hash(scene)
    before = _files(out)
    with pytest.raises(VlmposeError) as info:
        Engine.open(out)
    assert old[:12] in str(info.value) and new[:12] in str(info.value)
    assert _run(scene, out) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and old[:12] in err[0] and new[:12] in err[0] and str(scene) in err[0], err
    assert _files(out) == before


def test_an_open6dor_task_resumes_and_embeds_although_its_prediction_was_written(sample_scene_paths, tmp_path):
    from vlmpose_core.scene.io import load_scene
    from open6dor_fixture import make_task_folder

    task = make_task_folder(
        tmp_path / "task",
        load_scene(sample_scene_paths["tabletop_position"]),
        target="box",
        references=["bowl"],
        position_tag="left",
        size=(360, 240),
    )
    argv = run_argv(task, "put the box to the left of the bowl", tmp_path / "o", *SMALL)
    assert cli_main(argv) == 0 and (task / "output" / "result.json").is_file()
    assert cli_main([*argv, "--embed-scene"]) == 0  # the folder's hash leaves out output/, where the prediction goes
    assert (tmp_path / "o" / "scene" / "task" / "task_config_new5.json").is_file()
    assert not (tmp_path / "o" / "scene" / "task" / "output").exists()
    task.rename(tmp_path / "elsewhere")
    engine = Engine.open(tmp_path / "o")  # a folder scene, from the embedded copy
    try:
        assert engine.status == "faithful" and engine.target == "box"
    finally:
        engine.close()


FULL_DISK = """
import resource, signal, sys
from vlmpose_core.errors import VlmposeError
from vlmpose_core.engine.session import Session
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # past the limit, write() fails with EFBIG as on a full disk
session = Session.open(sys.argv[1])
session.repair()
resource.setrlimit(resource.RLIMIT_FSIZE, (int(sys.argv[2]), resource.RLIM_INFINITY))
try:
    session.append({"event": "stop", "branch": 0, "head": 7, "reason": "x" * 20000})
except VlmposeError as exc:
    print(exc)
"""


def test_a_write_that_fails_part_way_leaves_steps_whole(session_copy):
    steps = session_copy / "steps.jsonl"
    before = steps.read_bytes()
    proc = subprocess.run(
        [sys.executable, "-c", FULL_DISK, str(session_copy), str(len(before) + 5000)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0 and proc.stdout.startswith(f"cannot write {steps}"), proc.stdout + proc.stderr
    assert steps.read_bytes() == before  # the 5000 bytes that did get written were cut back off
    session = Session.open(session_copy)
    session.append({"event": "stop", "branch": 0, "head": 7})
    assert _jsonl_objects(steps)[-1]["event"] == "stop" and session.repaired is None
    session.close()


def test_a_session_kept_inside_its_scene_folder_resumes(sample_scene_paths, tmp_path):
    from vlmpose_core.scene.io import load_scene
    from open6dor_fixture import make_task_folder

    task = make_task_folder(
        tmp_path / "task",
        load_scene(sample_scene_paths["tabletop_position"]),
        target="box",
        references=["bowl"],
        position_tag="left",
        size=(360, 240),
    )
    argv = run_argv(task, "put the box to the left of the bowl", task / "runs" / "first", *SMALL)
    assert cli_main(argv) == 0
    assert cli_main(argv) == 0  # the folder's hash leaves out the session growing inside it


FULL_DISK_IMAGE = """
import resource, signal, sys
import numpy as np
from vlmpose_core.errors import VlmposeError
from vlmpose_core.engine.session import Session
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
session = Session.open(sys.argv[1])
session.repair()
resource.setrlimit(resource.RLIMIT_FSIZE, (int(sys.argv[2]), resource.RLIM_INFINITY))
noise = np.random.default_rng(0).integers(0, 256, (256, 256, 3), dtype=np.uint8)  # ~200 kB as PNG
try:
    session.write_image("big.png", noise)
    session.append({"event": "stop", "branch": 0, "head": 7})
except VlmposeError as exc:
    print(exc)
session.write_image("small.png", np.zeros((8, 8, 3), np.uint8))  # synced in the background ...
session.append({"event": "stop", "branch": 0, "head": 7})  # ... and in place before the event naming it
print(session.read_image("small.png").shape)
"""


def test_an_image_that_cannot_be_written_is_one_line_and_leaves_no_file(session_copy):
    images = session_copy / "images"
    before = sorted(p.name for p in images.iterdir())
    limit = (session_copy / "steps.jsonl").stat().st_size + 5000  # room for the events, not for the image
    assert limit < 150_000
    proc = subprocess.run(
        [sys.executable, "-c", FULL_DISK_IMAGE, str(session_copy), str(limit)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    lines = proc.stdout.splitlines()
    assert proc.returncode == 0 and lines[0].startswith(f"cannot write {images / 'big.png'}"), proc.stdout + proc.stderr
    assert lines[1] == "(8, 8, 3)"
    assert sorted(p.name for p in images.iterdir()) == sorted(before + ["small.png"])  # no half image, no temporary
