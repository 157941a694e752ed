"""The ``vlmpose`` process ends as soon as its outputs are complete (``vlmpose_core/process.py``).

A real ``vlmpose prompts compare`` (litellm, real HTTP to the loopback server) on the committed
session fixture, run as a user runs it: a new interpreter through the ``vlmpose`` entry point.
The program around it also leaves what someone may rely on at exit: an ``atexit`` hook, a file
written and never closed, a non-daemon thread still working, a job queued on a thread pool. All
of them must be finished, and every output of the command complete, while the interpreter's
teardown (module globals cleared one by one, the final collections that took seconds after
litellm) must not have run: a module global's finalizer would write a mark there. How much time
that saves is measured in ``benchmarks/bench_lab.py``.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from openai_server import Reply, openai_server  # noqa: F401 - fixture

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "session_v1"
YES = '{"Faithfulness": "Yes", "Image number": 1, "Reasoning": "fine"}'

PROGRAM = """
import atexit, sys, threading, time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

marks = Path(sys.argv[1])
atexit.register(lambda: (marks / "atexit.txt").write_text("ran"))
left_open = open(marks / "left-open.txt", "w")
left_open.write("a line\\n" * 1000)  # in the buffer: never flushed, never closed by this program


def late(name):
    time.sleep(0.3)
    (marks / name).write_text("done")


threading.Thread(target=late, args=("thread.txt",)).start()
pool = ThreadPoolExecutor(1)
pool.submit(late, "pool.txt")


class Teardown:
    def __del__(self):
        (marks / "teardown.txt").write_text("module teardown ran")


kept = Teardown()
sys.argv = ["vlmpose", *sys.argv[2:]]
from vlmpose_core.cli.main import entry

entry()
"""


def run_vlmpose(marks: Path, *argv: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", PROGRAM, str(marks), *argv], capture_output=True, text=True, timeout=120
    )


def test_compare_exits_with_every_output_and_exit_hook_done_and_no_teardown(openai_server, tmp_path):
    openai_server.default = Reply(YES)
    prompts = tmp_path / "variant"
    prompts.mkdir()
    marks = tmp_path / "marks"
    marks.mkdir()
    out = tmp_path / "out"
    proc = run_vlmpose(
        marks,
        "prompts",
        "compare",
        str(FIXTURE),
        "--role",
        "evaluator",
        "--prompts",
        str(prompts),
        "--model",
        "openai/exit-test",
        "--api-base",
        openai_server.url,
        "--out",
        str(out),
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines()[-1].startswith("vlmpose prompts: 2 evaluator steps, agreement 50.0%")
    rows = [json.loads(line) for line in (out / "compare.jsonl").read_text().splitlines()]
    assert len(rows) == 2 and len(openai_server.chat_requests) == 2
    assert json.loads((out / "summary.json").read_text())["steps"] == 2
    assert (out / "report.md").read_text().endswith("\n")
    assert (out / "agreement_accuracy.png").read_bytes().startswith(b"\x89PNG")
    assert (marks / "left-open.txt").read_text() == "a line\n" * 1000
    assert {p.name: p.read_text() for p in marks.iterdir() if p.name != "left-open.txt"} == {
        "atexit.txt": "ran",
        "thread.txt": "done",
        "pool.txt": "done",
    }  # and no teardown.txt


def test_exit_code_and_one_line_error_survive_the_early_exit(tmp_path):
    proc = run_vlmpose(
        tmp_path,
        "prompts",
        "compare",
        str(FIXTURE),
        "--role",
        "evaluator",
        "--prompts",
        str(tmp_path / "missing"),
        "--model",
        "openai/x",
        "--out",
        str(tmp_path / "out"),
    )
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines() == [
        f"vlmpose prompts: error: --prompts {tmp_path / 'missing'} is not a folder; give a folder of <template>.txt files"
    ]
    assert (tmp_path / "atexit.txt").read_text() == "ran" and not (tmp_path / "teardown.txt").exists()
