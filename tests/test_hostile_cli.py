"""Hostile command lines: every bad value is one line naming its option, a key given inside a URL
reaches no file and no terminal, and a full disk names the file it could not write.

Each case goes through the real command line: ``vlmpose`` in this process
(``vlmpose_core.cli.main.main``), ``vlmpose-viewer`` as a subprocess; models behind the loopback
OpenAI-compatible server (real HTTP through litellm); the full disk is a real, small tmpfs
(mounting needs root, as CI has; the case is skipped elsewhere).
"""

from __future__ import annotations

import errno
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from ports import free_port
from fault_table import hostile_case
from openai_server import OpenAIServer
from vlmpose_core.cli.main import main
from command_lines import SMALL_VIEWS, TEACUP_BY_BOWL, run_argv

KITCHEN = Path(__file__).resolve().parents[1] / "sample_scenes" / "kitchen.glb"
INSTRUCTION = "Put the teacup behind the bowl"
SMALL = ["--views", "2", "--size", "64", "--max-iterations", "1"]
MOVE = json.dumps(
    {
        "Faithfulness": "No",
        "Image number": 1,
        "Reasoning": "the teacup must go back",
        "Translation": [0.0, 0.0, -1.0],
        "Dominant rotation axis": "y",
        "Angle": 10,
    }
)
YES = json.dumps({"Faithfulness": "Yes", "Image number": 1, "Reasoning": "the teacup is behind the bowl"})
PASSWORD = "hunter2-pass-0001"  # not key-shaped: only its place in the URL says it is a secret
QUERY_KEY = "plain-lab-key-77"


def run_args(out, *extra: str) -> list[str]:
    return run_argv(KITCHEN, INSTRUCTION, out, *SMALL, *extra)


def refused(capsys, argv: list[str]) -> str:
    """`vlmpose <argv>` must stop in argparse (exit code 2) with one error line and no traceback; that line."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as stop:
        main(argv)
    err = capsys.readouterr().err
    assert stop.value.code == 2, err
    assert "Traceback" not in err
    errors = [line for line in err.splitlines() if "error:" in line]
    assert len(errors) == 1, err
    return errors[0]


def files_holding(root: Path, secret: str) -> list[Path]:
    return [p for p in root.rglob("*") if p.is_file() and secret.encode() in p.read_bytes()]


# ----------------------------------------------------------------------------- command-line values

RUN_CASES = [  # (flag, value): accepted without a word, or a traceback, before
    ("--image-format", "gif"),
    ("--image-policy", "foo"),
    ("--structured-output", "maybe"),
    ("--jpeg-quality", "1000"),
    ("--timeout", "-1"),
    ("--retry-backoff", "-1"),
    ("--retries", "-2"),
    ("--max-images", "0"),
    ("--evaluator-model", ""),
    ("--proposer-model", " "),
    ("--model", ""),
    ("--elevation", "nan"),
    ("--views", "0"),
    ("--api-base", "garbage url"),
]


@pytest.mark.parametrize("flag,value", RUN_CASES, ids=[f"{f}={v!r}" for f, v in RUN_CASES])
def test_a_bad_run_value_is_one_line_naming_its_option(flag, value, tmp_path, capsys, record_property):
    hostile_case(
        record_property, "command-line values", f"vlmpose run {flag} {value!r}: one line naming {flag}, nothing written"
    )
    out = tmp_path / "out"
    line = refused(capsys, run_args(out, flag, value))
    assert line.startswith(f"vlmpose run: error: argument {flag}"), line
    assert not out.exists()


@pytest.mark.parametrize("flag,value", [("--views", "0"), ("--size", "99999")])
def test_a_bad_render_size_is_refused_as_the_run_refuses_it(flag, value, tmp_path, capsys, record_property):
    """Before, `vlmpose render` checked views and size after parsing (exit 1, unlike run's exit 2)."""
    hostile_case(
        record_property,
        "command-line values",
        f"vlmpose render {flag} {value}: argparse's one line naming it, exit 2, nothing rendered",
    )
    out = tmp_path / "renders"
    line = refused(capsys, ["render", "--scene", str(KITCHEN), flag, value, "--out", str(out)])
    assert line.startswith(f"vlmpose render: error: argument {flag}: {flag} must be between"), line
    assert not out.exists()


def test_an_empty_out_is_refused_not_the_current_folder(tmp_path, capsys, monkeypatch, record_property):
    hostile_case(
        record_property,
        "command-line values",
        "vlmpose run --out '': refused in one line; the current folder is left alone",
    )
    monkeypatch.chdir(tmp_path)
    line = refused(capsys, run_args(""))
    assert line.startswith("vlmpose run: error: argument --out") and "empty" in line, line
    assert list(tmp_path.iterdir()) == []


BENCH_CASES = [
    ("--tracks", ""),
    ("--tracks", "position,,sideways"),
    ("--seed", "-1"),
    ("--tasks", "0"),
    ("--concurrency", "0"),
    ("--rpm", "-5"),
    ("--out", ""),
]


@pytest.mark.parametrize("flag,value", BENCH_CASES, ids=[f"{f}={v!r}" for f, v in BENCH_CASES])
def test_a_bad_bench_value_is_one_line_naming_its_option(flag, value, tmp_path, capsys, record_property):
    hostile_case(record_property, "command-line values", f"vlmpose bench {flag} {value!r}: one line naming {flag}")
    argv = ["bench", "--tasks", "1", *SMALL, "--out", str(tmp_path / "b"), flag, value]
    line = refused(capsys, argv)
    assert line.startswith(f"vlmpose bench: error: argument {flag}"), line
    assert not (tmp_path / "b").exists()


@pytest.mark.parametrize(
    "extra",
    [["--api-base", "garbage url", "--ping"], ["--timeout", "-1"], ["--model", ""]],
    ids=["garbage-url-ping", "timeout", "empty-model"],
)
def test_a_bad_doctor_value_is_one_line(extra, capsys, record_property):
    hostile_case(record_property, "command-line values", f"vlmpose doctor {' '.join(extra)}: one line, no traceback")
    line = refused(capsys, ["doctor", "--model", "openai/x", *extra])
    assert line.startswith(f"vlmpose doctor: error: argument {extra[0]}"), line


@pytest.fixture(scope="module")
def a_session(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("viewer") / "session"
    assert main(run_args(out)) == 0
    return out


@pytest.mark.parametrize("flag,value", [("--step", "-1"), ("--views", "0"), ("--port", "70000")])
def test_a_bad_viewer_value_is_one_line(flag, value, a_session, tmp_path, record_property):
    hostile_case(record_property, "command-line values", f"vlmpose-viewer {flag} {value}: one line, no server started")
    viewer = Path(sys.executable).with_name("vlmpose-viewer")
    try:
        port = [] if flag == "--port" else ["--port", str(free_port())]
        proc = subprocess.run(
            [str(viewer), "--session", str(a_session), *port, flag, value],
            capture_output=True,
            text=True,
            timeout=60,
            cwd=tmp_path,
        )
    except subprocess.TimeoutExpired:
        pytest.fail(f"vlmpose-viewer {flag} {value} started serving")
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    errors = [line for line in proc.stderr.splitlines() if "error:" in line]
    assert len(errors) == 1 and errors[0].startswith(f"vlmpose-viewer: error: argument {flag}"), proc.stderr


# ----------------------------------------------------------------------------- routing and keys


def with_userinfo(url: str) -> str:
    scheme, rest = url.split("://", 1)
    return f"{scheme}://vlmuser:{PASSWORD}@{rest}"


def test_a_key_in_the_api_base_userinfo_is_in_no_bench_file_or_line(tmp_path, capfd, record_property):
    hostile_case(
        record_property,
        "routing and keys",
        "bench --api-base http://user:KEY@host/v1: the run reaches "
        "the server; bench.json, summary, report, rows and sessions "
        "hold the URL with its key redacted; no printed line has it",
    )
    out = tmp_path / "bench"
    with OpenAIServer() as server:
        server.responder = lambda req: YES
        rc = main(
            [
                "bench",
                "--suite",
                "synthetic",
                "--tasks",
                "1",
                *SMALL,
                "--oracle-target",
                "--model",
                "openai/bench-key",
                "--api-base",
                with_userinfo(server.url),
                "--retries",
                "0",
                "--out",
                str(out),
            ]
        )
        assert server.chat_requests, "the URL with userinfo did not reach the server"
    stdout, stderr = capfd.readouterr()
    assert rc == 0, stderr[-2000:]
    assert PASSWORD not in stdout + stderr
    assert files_holding(out, PASSWORD) == []
    api_base = json.loads((out / "bench.json").read_text())["api_base"]
    assert api_base.startswith("http://vlmuser:[redacted key]@127.0.0.1:"), api_base
    sessions = list((out / "sessions").rglob("session.json"))
    assert sessions and all("[redacted key]" in p.read_text() for p in sessions)


def test_a_key_in_the_api_base_query_is_in_no_lab_file_or_line(tmp_path, capfd, record_property):
    hostile_case(
        record_property,
        "routing and keys",
        "prompts compare --api-base ...?key=KEY: lab.json and every "
        "output hold the URL with its key redacted; no printed line has it",
    )
    source = tmp_path / "session"
    assert main(run_args(source)) == 0  # a recorded session of the heuristic agent
    prompts = tmp_path / "variant"
    prompts.mkdir()
    out = tmp_path / "lab"
    with OpenAIServer() as server:
        server.responder = lambda req: YES
        rc = main(
            [
                "prompts",
                "compare",
                str(source),
                "--role",
                "evaluator",
                "--prompts",
                str(prompts),
                "--model",
                "openai/lab-key",
                "--api-base",
                f"{server.url}?key={QUERY_KEY}&api_key={QUERY_KEY}x",
                "--retries",
                "0",
                "--out",
                str(out),
            ]
        )
        assert server.requests  # the URL with its key was sent to for real (litellm puts its path after the query)
    stdout, stderr = capfd.readouterr()
    assert rc in (0, 1) and "Traceback" not in stderr, stderr[-2000:]
    assert QUERY_KEY not in stdout + stderr
    assert files_holding(out, QUERY_KEY) == []
    api_base = json.loads((out / "lab.json").read_text())["agent"]["api_base"]
    assert api_base.endswith("?key=[redacted key]&api_key=[redacted key]"), api_base


def test_doctor_prints_no_key_given_in_the_api_base(capsys, record_property):
    hostile_case(
        record_property,
        "routing and keys",
        "doctor --api-base http://user:KEY@host/v1?token=KEY: the "
        "endpoint row names the server with both keys redacted",
    )
    base = f"http://vlmuser:{PASSWORD}@127.0.0.1:{free_port()}/v1?token={QUERY_KEY}&sig={QUERY_KEY}2"
    assert main(["doctor", "--model", "openai/doctor-key", "--api-base", base, "--timeout", "2"]) == 1
    out, err = capsys.readouterr()
    assert PASSWORD not in out + err and QUERY_KEY not in out + err
    endpoint = next(line for line in out.splitlines() if line.strip().startswith("endpoint"))
    assert "vlmuser:[redacted key]@127.0.0.1" in endpoint and "token=[redacted key]&sig=[redacted key]" in endpoint


# ----------------------------------------------------------------------------- a full disk


@pytest.fixture
def small_disk(tmp_path):
    """A real 1 MB filesystem (tmpfs) at ``tmp_path / "disk"``; skipped where mounting is not allowed."""
    disk = tmp_path / "disk"
    disk.mkdir()
    if (
        shutil.which("mount") is None
        or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(disk)], capture_output=True).returncode
        != 0
    ):
        pytest.skip("mounting a small tmpfs needs root")
    try:
        yield disk
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)


def fill(disk: Path) -> Path:
    """Write a file until the filesystem is full (ENOSPC); the file."""
    filler = disk / "filler"
    with filler.open("wb", buffering=0) as fh:
        try:
            while True:
                fh.write(b"\0" * 4096)
        except OSError as exc:
            assert exc.errno == errno.ENOSPC
    return filler


def test_a_full_disk_names_the_file_and_keeps_the_steps(small_disk, capfd, record_property):
    hostile_case(
        record_property,
        "command-line values",
        "vlmpose run whose --out fills up mid-run: one line naming "
        "the file and saying the disk is full; the finished steps "
        "are kept and the same command resumes once there is room",
    )
    out = small_disk / "session"
    filled = []

    def answer(req):  # the third call finds the disk full: its step cannot be written
        if len(filled) == 0 and len(server.chat_requests) == 3:
            filled.append(fill(small_disk))
        return MOVE

    argv = run_argv(KITCHEN, INSTRUCTION, out, *SMALL_VIEWS, "--max-iterations", "2", *TEACUP_BY_BOWL)
    with OpenAIServer() as server:
        server.responder = answer
        model = ["--model", "openai/full-disk", "--api-base", server.url, "--retries", "0"]
        capfd.readouterr()
        rc = main(argv + model)
        stderr = capfd.readouterr().err
        assert filled, "the run did not reach its third call"
        assert rc == 1 and "Traceback" not in stderr, stderr[-2000:]
        last = stderr.strip().splitlines()[-1]
        assert last.startswith(f"vlmpose run: error: cannot write {out}") and "the disk is full" in last, last
        assert "Errno" not in stderr
        kept = [json.loads(x) for x in (out / "steps.jsonl").read_text().splitlines() if x.strip()]
        assert [e["kind"] for e in kept if e.get("event") == "step"] == ["evaluate", "propose", "apply"]

        filled[0].unlink()  # room again: the same command goes on from the kept steps
        assert main(argv + model) == 0, capfd.readouterr().err[-2000:]
    result = json.loads((out / "result.json").read_text())
    assert result["status"] == "max_iterations" and result["iterations"] == 2


def test_a_full_disk_under_bench_names_the_file(small_disk, capfd, record_property):
    hostile_case(
        record_property,
        "command-line values",
        "vlmpose bench whose --out fills up mid-run: one line naming the file and saying the disk is full",
    )
    out = small_disk / "bench"
    filled = []

    def answer(req):
        if not filled:
            filled.append(fill(small_disk))
        return YES

    with OpenAIServer() as server:
        server.responder = answer
        capfd.readouterr()
        rc = main(
            [
                "bench",
                "--suite",
                "synthetic",
                "--tasks",
                "1",
                *SMALL,
                "--oracle-target",
                "--concurrency",
                "1",
                "--model",
                "openai/full-disk",
                "--api-base",
                server.url,
                "--retries",
                "0",
                "--out",
                str(out),
            ]
        )
    stderr = capfd.readouterr().err
    assert filled and rc == 1 and "Traceback" not in stderr, stderr[-2000:]
    last = stderr.strip().splitlines()[-1]
    assert last.startswith(f"vlmpose bench: error: cannot write {out}") and "the disk is full" in last, last
    assert "Errno" not in stderr
