"""Hostile session folders: names leading out of the session, files that are not files, input without bounds.

A session folder may come from anyone, so each case here is a real session (a quick heuristic
``vlmpose run`` on the kitchen scene, its scene embedded), copied and edited by hand the way an
attacker would, then given to ``vlmpose run`` (resume), ``vlmpose prompts list``, ``vlmpose
prompts compare`` (against the loopback model server) and the viewer's ``--export-recording``.
Each asserts what the person sees: exit 1 with one line naming the offending file (and line),
no traceback, and nothing outside the session read: a planted outside PNG never reaches a
request, an outside file's hash is never printed, a FIFO never blocks, a sparse file is never
read whole and its torn-tail copy never written.
"""

from __future__ import annotations

import base64
import hashlib
import io
import json
import os
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from fault_table import hostile_case
from openai_server import openai_server  # noqa: F401 - fixture
from ports import free_port
from vlmpose_core.cli.main import main as cli_main
from command_lines import run_argv

OUTSIDE = "reads and writes outside the session"
BOUNDED = "bounded input"
INSTRUCTION = "Place the mug to the right of the plate, handle facing left"
SMALL = ["--model", "heuristic", "--views", "2", "--size", "64", "--max-iterations", "2"]
MAGENTA = (255, 0, 255)
MAX_LINE_BYTES = 16 << 20  # the longest event line (vlmpose_core.engine.session_files), at most kept of a torn tail
VIEWS = (1, 360)  # LOOP_BOUNDS["views"] (vlmpose_core.engine.records)
NO = '{"Faithfulness": "No", "Image number": 1, "Reasoning": "not yet"}'


@pytest.fixture(scope="module")
def base(kitchen_path, tmp_path_factory) -> Path:
    """A finished heuristic session with its scene embedded (so it is whole by itself)."""
    out = tmp_path_factory.mktemp("hostile") / "base"
    assert cli_main(run_argv(kitchen_path, INSTRUCTION, out, *SMALL, "--embed-scene")) == 0
    return out


@pytest.fixture
def hostile(base, tmp_path) -> Path:
    """A copy of the base session, in ``tmp_path/box/session`` (``tmp_path/box`` holds what is "outside")."""
    copy = tmp_path / "box" / "session"
    shutil.copytree(base, copy, ignore=shutil.ignore_patterns(".lock"))
    return copy


def lines(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


def write_lines(path: Path, events: list[dict]) -> None:
    path.write_text("".join(json.dumps(e) + "\n" for e in events))


def edit_first_step(session: Path, change) -> int:
    """Apply ``change`` to the first step event with images; its 1-based line number in steps.jsonl."""
    events = lines(session / "steps.jsonl")
    number = next(i for i, e in enumerate(events) if e.get("event") == "step" and e.get("image_files"))
    change(events[number])
    write_lines(session / "steps.jsonl", events)
    return number + 1


def edit_header(session: Path, change) -> None:
    header = json.loads((session / "session.json").read_text())
    change(header)
    (session / "session.json").write_text(json.dumps(header))


def outside_png(path: Path) -> Path:
    Image.fromarray(np.full((64, 64, 3), MAGENTA, dtype=np.uint8)).save(path)
    return path


def one_line(capsys, rc: int, *words: str) -> str:
    """The run ended with exit 1 and one line on stderr holding ``words``, no traceback; that line."""
    err = capsys.readouterr().err
    assert rc == 1, err
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert len(last) < 600 and all(w in last for w in words), err
    return last


def prompts_list(session: Path) -> int:
    return cli_main(["prompts", "list", str(session)])


def resume(session: Path, kitchen_path: Path) -> int:
    return cli_main(run_argv(kitchen_path, INSTRUCTION, session, *SMALL))


def compare(session: Path, server, out: Path) -> int:
    prompts = out.parent / "variant"
    prompts.mkdir(exist_ok=True)
    return cli_main(
        [
            "prompts",
            "compare",
            str(session),
            "--role",
            "evaluator",
            "--prompts",
            str(prompts),
            "--model",
            "openai/hostile",
            "--api-base",
            server.url,
            "--retries",
            "0",
            "--retry-backoff",
            "0.01",
            "--out",
            str(out),
        ]
    )


def export(session: Path, out: Path) -> int:
    from vlmpose_viewer.main import main as viewer_main

    return viewer_main(["--session", str(session), "--export-recording", str(out)])


def viewer(session: Path) -> int:
    """``vlmpose-viewer --session DIR`` (a refused session ends before anything is served)."""
    from vlmpose_viewer.main import main as viewer_main

    return viewer_main(["--session", str(session), "--port", str(free_port())])


def magenta_sent(server) -> bool:
    """Did any request carry the planted outside image (decoded: a solid magenta picture)?"""
    for request in server.chat_requests:
        for url in request.images():
            pixels = np.asarray(Image.open(io.BytesIO(base64.b64decode(url.split(",", 1)[1]))).convert("RGB"))
            if np.abs(pixels.reshape(-1, 3).mean(axis=0) - MAGENTA).max() < 20:
                return True
    return False


# ---- reads and writes outside the session ------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["absolute", "dotdot", "etc_passwd"])
def test_an_image_name_leading_out_of_images_is_refused_with_its_line(
    kind, hostile, openai_server, capsys, record_property
):
    hostile_case(
        record_property,
        OUTSIDE,
        f"a step's image name leading out of images/ ({kind}): prompts list and "
        "compare refuse it naming steps.jsonl and the line; no request carries it",
    )
    planted = outside_png(hostile.parent / "x.png")
    name = {"absolute": str(planted), "dotdot": "../../x.png", "etc_passwd": "/etc/passwd"}[kind]
    line = edit_first_step(hostile, lambda e: e["image_files"].__setitem__(0, name))
    one_line(capsys, prompts_list(hostile), "steps.jsonl", f"line {line}", "images/")
    openai_server.responder = lambda req: NO
    one_line(capsys, compare(hostile, openai_server, hostile.parent / "cmp"), "steps.jsonl", f"line {line}")
    assert openai_server.chat_requests == [] and not magenta_sent(openai_server)


def test_a_symlink_in_images_pointing_out_is_never_read(hostile, openai_server, capsys, record_property):
    hostile_case(
        record_property,
        OUTSIDE,
        "a symlink in images/ to a PNG outside: compare never sends it, the "
        "viewer's step images leave it out, the error names the link",
    )
    planted = outside_png(hostile.parent / "x.png")
    name = next(e for e in lines(hostile / "steps.jsonl") if e.get("kind") == "evaluate")["image_files"][0]
    (hostile / "images" / name).unlink()
    (hostile / "images" / name).symlink_to(planted)
    openai_server.responder = lambda req: NO
    rc = compare(hostile, openai_server, hostile.parent / "cmp")
    err = capsys.readouterr().err
    assert "Traceback" not in err and not magenta_sent(openai_server)
    assert rc == 1 and name in err and "outside" in err, err

    from vlmpose_core.agents.registry import Engine
    from vlmpose_viewer.state import step_images

    engine = Engine.open(hostile)
    try:
        rec = next(r for r in engine.steps if name in r.image_files)
        assert step_images(engine, rec) == []  # the viewer's thumbnails: nothing from outside
    finally:
        engine.close()


def test_a_scene_entry_leading_out_is_refused_without_reading_it(
    hostile, tmp_path, openai_server, capsys, record_property
):
    hostile_case(
        record_property,
        OUTSIDE,
        "the header's scene entries point at ../../outside (a secret file): "
        "prompts list, compare, the viewer and its export refuse it, its hash "
        "never printed, no call made",
    )
    secret = hostile.parent.parent / "outside"
    secret.write_bytes(b"root:secret-hash:19000:0:99999:7:::\n")
    digest = hashlib.sha256(secret.read_bytes()).hexdigest()

    def point_out(header):
        ref = header["scene"]["ref"]
        ref.update(embedded=None, relative="../../outside", path=str(secret))
        header["scene"]["spec"]["scene"] = header["scene"]["source"] = str(secret)

    edit_header(hostile, point_out)
    shutil.rmtree(hostile / "scene")
    last = one_line(capsys, prompts_list(hostile), "outside", "not a scene file")
    assert digest[:12] not in last
    last = one_line(capsys, export(hostile, tmp_path / "rec"), "outside", "not a scene file")
    assert digest[:12] not in last and not (tmp_path / "rec").exists()
    last = one_line(capsys, compare(hostile, openai_server, tmp_path / "cmp"), "outside", "not a scene file")
    assert digest[:12] not in last and openai_server.chat_requests == []
    last = one_line(capsys, viewer(hostile), "outside", "not a scene file")  # reopening it in the viewer
    assert digest[:12] not in last


def test_an_embedded_entry_leading_out_is_refused(hostile, capsys, record_property):
    hostile_case(
        record_property,
        OUTSIDE,
        "the embedded scene entry is scene/../../outside.glb: prompts list refuses it in one line",
    )
    shutil.copy(next((hostile / "scene").iterdir()), hostile.parent / "outside.glb")
    edit_header(hostile, lambda h: h["scene"]["ref"].update(embedded="scene/../../outside.glb"))
    one_line(capsys, prompts_list(hostile), "outside.glb", "outside")


def test_a_fifo_as_the_sessions_scene_does_not_block(hostile, capsys, record_property):
    hostile_case(
        record_property,
        OUTSIDE,
        "the embedded scene is a FIFO: prompts list ends at once with one line (never waits for a writer)",
    )
    scene = next((hostile / "scene").iterdir())
    scene.unlink()
    os.mkfifo(scene)
    fed: list[Path] = []
    unblock = threading.Timer(FIFO_RESCUE_SECONDS, _feed_fifo, args=(scene, fed))  # a blocked reader is released
    unblock.start()
    try:
        rc = prompts_list(hostile)
    finally:
        unblock.cancel()
    assert not fed, "prompts list waited on the FIFO until the test fed it"
    one_line(capsys, rc, str(scene), "not a regular file")


@pytest.mark.parametrize("which", ["steps.jsonl", "image"])
def test_a_fifo_in_place_of_a_session_file_does_not_block(
    which, hostile, kitchen_path, openai_server, capsys, record_property
):
    hostile_case(
        record_property,
        OUTSIDE,
        f"the session's {which} is a FIFO: resume and compare end at once with one "
        "line naming it (never wait for a writer)",
    )
    if which == "image":
        name = next(e for e in lines(hostile / "steps.jsonl") if e.get("kind") == "evaluate")["image_files"][0]
        fifo = hostile / "images" / name
    else:
        fifo = hostile / "steps.jsonl"
    fifo.unlink()
    os.mkfifo(fifo)
    openai_server.responder = lambda req: NO
    fed: list[Path] = []
    unblock = threading.Timer(FIFO_RESCUE_SECONDS, _feed_fifo, args=(fifo, fed))
    unblock.start()
    try:
        rc = (
            compare(hostile, openai_server, hostile.parent / "cmp")
            if which == "image"
            else resume(hostile, kitchen_path)
        )
    finally:
        unblock.cancel()
    assert not fed, f"{'compare' if which == 'image' else 'resume'} waited on the FIFO until the test fed it"
    one_line(capsys, rc, str(fifo), "not a regular file")


FIFO_RESCUE_SECONDS = 60
"""After this the test opens both ends of the FIFO, so a command blocked on it ends (and the test fails on
``fed``) instead of hanging; it only bounds the failing case, so it can be generous."""


def _feed_fifo(path: Path, fed: list[Path]) -> None:
    """Release whoever waits on the FIFO (a reader waiting for a writer, or a writer for a reader)."""
    fed.append(path)
    fds = []
    try:
        fds.append(os.open(path, os.O_RDONLY | os.O_NONBLOCK))
        fds.append(os.open(path, os.O_WRONLY | os.O_NONBLOCK))
        time.sleep(0.5)  # the blocked side gets through its open before the ends close
    except OSError:
        pass
    finally:
        for fd in fds:
            os.close(fd)


def test_a_lock_file_linking_out_creates_nothing_outside(hostile, kitchen_path, capsys, record_property):
    hostile_case(
        record_property,
        OUTSIDE,
        "the session ships .lock as a link to a path outside: resume refuses it in one line and creates nothing there",
    )
    target = hostile.parent / "created-by-lock"
    (hostile / ".lock").symlink_to(target)
    one_line(capsys, resume(hostile, kitchen_path), ".lock", "link")
    assert not target.exists()


def test_the_viewers_glb_export_never_writes_through_a_link_the_session_ships(hostile, record_property):
    hostile_case(
        record_property,
        OUTSIDE,
        "the session ships final_scene.glb.tmp as a link to an outside file: the "
        "viewer's Export GLB writes final_scene.glb inside, the outside file intact",
    )
    from vlmpose_core.agents.registry import Engine
    from vlmpose_viewer.commands import ExportGlb

    victim = hostile.parent / "victim.txt"
    victim.write_bytes(b"keep me\n")
    (hostile / "final_scene.glb.tmp").symlink_to(victim)
    engine = Engine.open(hostile)
    try:
        ExportGlb().run(engine)
    finally:
        engine.close()
    assert victim.read_bytes() == b"keep me\n"
    assert (hostile / "final_scene.glb").read_bytes()[:4] == b"glTF"


# ---- bounded input -----------------------------------------------------------------------------------------------


def test_a_sparse_two_gigabyte_events_file_is_refused_before_it_is_read(hostile, kitchen_path, capsys, record_property):
    hostile_case(
        record_property,
        BOUNDED,
        "a sparse 2 GB steps.jsonl (holes): list, resume and the viewer refuse it "
        "at once, no memory taken, no torn-tail copy written",
    )
    events = hostile / "steps.jsonl"
    with events.open("r+b") as fh:
        fh.truncate(2 << 30)
    read_before, peak_before = _bytes_read(), _peak_memory()
    one_line(capsys, prompts_list(hostile), "steps.jsonl", "sparse")
    one_line(capsys, resume(hostile, kitchen_path), "steps.jsonl", "sparse")
    one_line(capsys, viewer(hostile), "steps.jsonl", "sparse")
    assert _bytes_read() - read_before < 256 << 20  # the three together read less than an eighth of the file
    assert _peak_memory() - peak_before < 256 << 20
    assert not list(hostile.glob("steps.jsonl.torn-*"))


def _bytes_read() -> int:
    """Bytes this process has read through read() calls so far (Linux ``/proc/self/io``)."""
    fields = dict(line.split(": ") for line in Path("/proc/self/io").read_text().splitlines())
    return int(fields["rchar"])


def _peak_memory() -> int:
    """This process's peak resident memory in bytes so far."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def test_a_torn_tail_longer_than_a_line_is_kept_only_up_to_a_line(hostile, kitchen_path, capsys, record_property):
    hostile_case(
        record_property,
        BOUNDED,
        "a torn tail longer than an event may be: resume cuts it and keeps at most one line's bytes of it",
    )
    events = hostile / "steps.jsonl"
    whole = events.stat().st_size
    with events.open("ab") as fh:
        fh.write(b"[" * (MAX_LINE_BYTES + (1 << 20)))
    assert resume(hostile, kitchen_path) == 0
    err = capsys.readouterr().err
    assert "torn last line" in err and "Traceback" not in err
    torn = list(hostile.glob("steps.jsonl.torn-*"))
    assert len(torn) == 1 and torn[0].stat().st_size == MAX_LINE_BYTES
    assert events.stat().st_size >= whole
    from vlmpose_core.engine import session_files

    assert session_files.MAX_LINE_BYTES == MAX_LINE_BYTES


@pytest.mark.parametrize("tool", ["list", "resume", "export"])
def test_a_deeply_nested_line_is_one_line_naming_it(tool, hostile, kitchen_path, tmp_path, capsys, record_property):
    hostile_case(
        record_property,
        BOUNDED,
        f"a line of 200,000 nested arrays in steps.jsonl: {tool} says which line, no RecursionError",
    )
    events = lines(hostile / "steps.jsonl")
    text = (
        "".join(json.dumps(e) + "\n" for e in events[:2])
        + "[" * 200_000
        + "]" * 200_000
        + "\n"
        + "".join(json.dumps(e) + "\n" for e in events[2:])
    )
    (hostile / "steps.jsonl").write_text(text)
    rc = {
        "list": lambda: prompts_list(hostile),
        "resume": lambda: resume(hostile, kitchen_path),
        "export": lambda: export(hostile, tmp_path / "rec"),
    }[tool]()
    one_line(capsys, rc, "steps.jsonl", "line 3", "nested deeper")


@pytest.mark.parametrize("value", [1e308, -1e308, float("nan")])
def test_a_pose_beyond_the_scene_is_one_line(value, hostile, tmp_path, capsys, record_property):
    hostile_case(
        record_property,
        BOUNDED,
        f"a recorded pose holding {value}: prompts list and the viewer export refuse it naming the line",
    )
    events = lines(hostile / "steps.jsonl")
    number = next(i for i, e in enumerate(events) if e.get("event") == "step" and e.get("pose_after"))
    events[number]["pose_after"][0][3] = value
    (hostile / "steps.jsonl").write_text("".join(json.dumps(e) + "\n" for e in events))  # NaN as JSON's NaN
    one_line(capsys, prompts_list(hostile), "steps.jsonl", f"line {number + 1}")
    one_line(capsys, export(hostile, tmp_path / "rec"), "steps.jsonl", f"line {number + 1}")


def test_a_header_asking_for_huge_views_and_size_is_refused(hostile, kitchen_path, capsys, record_property):
    hostile_case(
        record_property,
        BOUNDED,
        "a header with views 100000 and size 1000000: list and resume refuse it with the bounds the CLI has",
    )
    edit_header(hostile, lambda h: h["config"].update(views=100000, size=1000000))
    low, high = VIEWS
    one_line(capsys, prompts_list(hostile), "session.json", "--views", f"between {low} and {high}")
    one_line(capsys, resume(hostile, kitchen_path), "session.json", "--views")
    with pytest.raises(SystemExit) as refused:  # the same bound on the command line: argparse's one line, exit 2
        cli_main(
            run_argv(
                kitchen_path,
                INSTRUCTION,
                hostile.parent / "new",
                "--model",
                "heuristic",
                "--views",
                str(high + 1),
            )
        )
    assert refused.value.code == 2
    one_line(capsys, 1, "--views", f"between {low} and {high}")
    from vlmpose_core.engine.records import LOOP_BOUNDS

    assert LOOP_BOUNDS["views"] == VIEWS


@pytest.mark.parametrize("views", [100000, "many"])
def test_a_config_event_out_of_bounds_is_one_line_naming_it(views, hostile, capsys, record_property):
    hostile_case(
        record_property,
        BOUNDED,
        f"a config event in steps.jsonl setting views to {views!r}: prompts list refuses it naming the line",
    )
    events = lines(hostile / "steps.jsonl")
    events.insert(3, {"event": "config", "changes": {"views": views}})
    write_lines(hostile / "steps.jsonl", events)
    one_line(capsys, prompts_list(hostile), "steps.jsonl", "line 4", "views")


@pytest.mark.parametrize("figure", [{"seconds": "x"}, {"prompt_tokens": -1000}, {"cost_usd": 1e308}])
def test_a_recorded_calls_figures_out_of_range_are_one_line(figure, hostile, kitchen_path, capsys, record_property):
    hostile_case(
        record_property,
        BOUNDED,
        f"a step's recorded call holding {figure}: resume and prompts list refuse "
        "it naming the line (nothing summed from it)",
    )
    events = lines(hostile / "steps.jsonl")
    number = next(i for i, e in enumerate(events) if e.get("kind") == "evaluate")
    events[number]["attempts"] = [{**(events[number]["attempts"] or [{"raw": ""}])[0], **figure}]
    write_lines(hostile / "steps.jsonl", events)
    key = next(iter(figure))
    one_line(capsys, resume(hostile, kitchen_path), "steps.jsonl", f"line {number + 1}", key)
    one_line(capsys, prompts_list(hostile), "steps.jsonl", f"line {number + 1}", key)


def test_a_bench_output_with_a_deeply_nested_settings_file_is_one_line(base, tmp_path, capsys, record_property):
    hostile_case(
        record_property,
        BOUNDED,
        "a bench output whose bench.json is 200,000 nested arrays: prompts list names bench.json, no RecursionError",
    )
    bench = tmp_path / "bench"
    shutil.copytree(base, bench / "sessions" / "heuristic" / "task-0", ignore=shutil.ignore_patterns(".lock"))
    (bench / "bench.json").write_text("[" * 200_000 + "]" * 200_000)
    one_line(capsys, prompts_list(bench), "bench.json", "nested deeper")


def _link_out(hostile: Path, folder: str) -> tuple[Path, list[str]]:
    """Move the session's ``folder`` outside it and leave a link in its place; (where it went, its names)."""
    elsewhere = hostile.parent / f"elsewhere_{folder}"
    shutil.move(hostile / folder, elsewhere)
    (hostile / folder).symlink_to(elsewhere)
    return elsewhere, sorted(p.name for p in elsewhere.iterdir())


def test_an_images_folder_that_is_itself_a_link_out_is_neither_read_nor_written(
    hostile, kitchen_path, capsys, record_property
):
    hostile_case(
        record_property,
        OUTSIDE,
        "the session's images/ is a link to a folder outside: a resume (which "
        "renders and writes images) refuses it in one line; nothing written there",
    )
    elsewhere, before = _link_out(hostile, "images")
    events = lines(hostile / "steps.jsonl")  # cut back to the first step: the resume has steps to run
    write_lines(
        hostile / "steps.jsonl", events[: next(i for i, e in enumerate(events) if e.get("event") == "step") + 1]
    )
    one_line(capsys, resume(hostile, kitchen_path), "images", "link")
    assert sorted(p.name for p in elsewhere.iterdir()) == before


def test_a_scene_folder_that_is_itself_a_link_out_is_refused(hostile, capsys, record_property):
    hostile_case(
        record_property,
        OUTSIDE,
        "the session's scene/ is a link to a folder outside: prompts list refuses the embedded scene in one line",
    )
    _link_out(hostile, "scene")
    one_line(capsys, prompts_list(hostile), "scene", "link")


def test_a_sparse_file_in_the_embedded_scene_folder_is_refused_before_it_is_hashed(hostile, capsys, record_property):
    hostile_case(
        record_property,
        BOUNDED,
        "a 200 GB sparse file inside the embedded scene folder: prompts list refuses it at once instead of hashing it",
    )
    scene_file = next((hostile / "scene").iterdir())
    room = hostile / "scene" / "room"
    room.mkdir()
    shutil.move(scene_file, room / scene_file.name)
    with open(room / "zz.bin", "wb") as fh:
        fh.truncate(200 << 30)
    edit_header(hostile, lambda h: h["scene"]["ref"].update(embedded="scene/room"))
    started = time.monotonic()
    rc = prompts_list(hostile)
    assert time.monotonic() - started < 60  # hashing the 200 GB would take minutes
    one_line(capsys, rc, "zz.bin", "sparse")
