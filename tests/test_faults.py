"""Fault injection: what `vlmpose run` survives.

Every case is a real `vlmpose run` on the bundled kitchen scene (``--views 2 --size 64``),
with the model behind the loopback OpenAI-compatible server (real HTTP through litellm)
scripted to fail: provider faults, malformed answers, a kill -9 of the process at seeded
random points followed by a resume, and damaged session files. Each case asserts what a
user sees: the run recovers by itself or ends with one clear line, stderr holds no
traceback, and the session folder can still be opened (or, when damaged, is left as it was).

The table of cases survived is printed at the end of the run (tests/fault_table.py) and
written to ``fault_table.md`` in pytest's temporary folder.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from ports import free_port
from fault_table import fault_case
from openai_server import OpenAIServer, Reply
from vlmpose_core.cli.main import main
from command_lines import run_argv

INSTRUCTION = "Put the teacup behind the bowl"
YES = {"Faithfulness": "Yes", "Image number": 1, "Reasoning": "the teacup is behind the bowl"}
MOVE = {
    "Faithfulness": "No",
    "Image number": 1,
    "Reasoning": "the teacup must go back",
    "Translation": [0.0, 0.0, -1.0],
    "Dominant rotation axis": "y",
    "Angle": 10,
}
SMALL = ["--views", "2", "--size", "64", "--max-iterations", "2"]
FAST_RETRIES = ["--retries", "2", "--retry-backoff", "0.05", "--reasks", "1", "--timeout", "5"]
KILL_SEED = 11


def text(answer) -> str:
    return answer if isinstance(answer, str) else json.dumps(answer)


@dataclass
class Outcome:
    """What a user sees of one `vlmpose run`: exit code, output, and the --out folder."""

    rc: int
    stdout: str
    stderr: str
    out: Path

    @property
    def last_line(self) -> str:
        lines = self.stderr.strip().splitlines()
        return lines[-1] if lines else ""

    def steps(self) -> list[dict]:
        return [e for e in events(self.out) if e.get("event") == "step"]


def events(out: Path) -> list[dict]:
    return [json.loads(x) for x in (out / "steps.jsonl").read_text(encoding="utf-8").splitlines() if x.strip()]


def run_args(kitchen_path: Path, out: Path, *extra: str, target: bool = True) -> list[str]:
    args = run_argv(kitchen_path, INSTRUCTION, out, *SMALL, *extra)
    return args + (["--target", "teacup", "--related", "bowl"] if target else [])


def vlm_args(url: str) -> list[str]:
    return ["--model", "openai/fault", "--api-base", url, *FAST_RETRIES]


def cli(capfd, argv: list[str], out: Path) -> Outcome:
    """`vlmpose <argv>` in this process (litellm is imported once for the whole suite)."""
    capfd.readouterr()
    rc = main(argv)
    stdout, stderr = capfd.readouterr()
    return Outcome(rc, stdout, stderr, out)


def check_chain(out: Path, *, one_branch: bool = False) -> list[dict]:
    """Every line of steps.jsonl parses, step indexes run 0..n-1, parents point back (on one branch: to i-1)."""
    steps = [e for e in events(out) if e.get("event") == "step"]
    assert [s["index"] for s in steps] == list(range(len(steps)))
    for s in steps:
        if one_branch:
            assert s["branch"] == 0 and s["parent"] == (s["index"] - 1 if s["index"] else None), s["index"]
        else:
            assert s["parent"] is None or 0 <= s["parent"] < s["index"]
    return steps


def check_readable(out: Path) -> None:
    from vlmpose_core.agents.registry import Engine

    engine = Engine.open(out)
    try:
        assert engine.instruction == INSTRUCTION
    finally:
        engine.close()


def check_recovered(o: Outcome) -> dict:
    """The run went on by itself and finished; the session is whole."""
    assert o.rc == 0, o.stderr[-2000:]
    assert "Traceback" not in o.stderr
    result = json.loads((o.out / "result.json").read_text())
    assert result["status"] in ("faithful", "max_iterations")
    check_chain(o.out)
    check_readable(o.out)
    return result


def check_failed_cleanly(o: Outcome, needle: str) -> None:
    """The run ended with one clear line; the session keeps what was done and can be reopened."""
    assert o.rc == 1
    assert "Traceback" not in o.stderr
    assert o.last_line.startswith("vlmpose run: error: ") and needle in o.last_line, o.last_line
    assert json.loads((o.out / "result.json").read_text())["status"] == "error"
    check_chain(o.out)
    check_readable(o.out)


# ----------------------------------------------------------------------------- provider faults

RECOVERS = [  # (case, replies before the good answers, retries the first call needed)
    ("HTTP 500 once, then an answer", [Reply(status=500)], 1),
    ("HTTP 503 twice, then an answer", [Reply(status=503), Reply(status=503)], 2),
    ("HTTP 429 with Retry-After, then an answer", [Reply(status=429, retry_after=0.3)], 1),
    ("timeout once (server sleeps past --timeout)", [Reply(text(YES), delay=2.5)], 1),
    ("connection reset mid-body once", [Reply(text(YES), reset=True)], 1),
]


@pytest.mark.parametrize("case, faults, retries", RECOVERS, ids=[c[0] for c in RECOVERS])
def test_provider_fault_is_retried_and_the_run_recovers(
    case, faults, retries, kitchen_path, tmp_path, capfd, record_property
):
    fault_case(record_property, "provider faults", case)
    with OpenAIServer(*faults, default=Reply(text(YES))) as server:
        argv = run_args(kitchen_path, tmp_path / "s", *vlm_args(server.url))
        if "timeout" in case:
            argv += ["--timeout", "1"]
        o = cli(capfd, argv, tmp_path / "s")
        times = [r.time for r in server.chat_requests]
    check_recovered(o)
    first = o.steps()[0]
    assert first["error"] is None and first["attempts"][0]["retries"] == retries
    if "Retry-After" in case:
        assert times[1] - times[0] >= 0.28  # waited what the server asked, not the 0.05 s backoff


FAILS = [  # (case, server default reply or None for nothing listening, extra flags, the line says)
    ("HTTP 500 on every call", Reply(status=500), [], "server error (HTTP 500) after 3 attempts"),
    ("HTTP 401 (bad key)", Reply("invalid api key", status=401), [], "the server refused the API key (HTTP 401)"),
    (
        "timeout on every call",
        Reply(text(YES), delay=1.5),
        ["--timeout", "0.4", "--retries", "1"],
        "no answer within the 0.4 s timeout",
    ),
    (
        "connection reset mid-body on every call",
        Reply(text(YES), reset=True),
        [],
        "closed the connection in the middle of its answer",
    ),
    ("nothing listening on the port", None, [], "cannot connect to http://127.0.0.1:"),
]


@pytest.mark.parametrize("case, reply, extra, needle", FAILS, ids=[c[0] for c in FAILS])
def test_provider_fault_that_persists_ends_in_one_clear_line(
    case, reply, extra, needle, kitchen_path, tmp_path, capfd, record_property
):
    fault_case(record_property, "provider faults", case)
    out = tmp_path / "s"
    if reply is None:
        o = cli(capfd, run_args(kitchen_path, out, *vlm_args(f"http://127.0.0.1:{free_port()}/v1"), *extra), out)
        assert "is the server running?" in o.last_line
    else:
        with OpenAIServer(default=reply) as server:
            o = cli(capfd, run_args(kitchen_path, out, *vlm_args(server.url), *extra), out)
            calls = len(server.chat_requests)
        if "401" in case:
            assert calls == 1  # a refused key is not retried
        if "reset" in case:
            assert "cannot connect" not in o.last_line and "is the server running" not in o.last_line
    check_failed_cleanly(o, needle)


# ----------------------------------------------------------------------------- malformed answers

REASKED = [  # (case, the first answer); the model is re-asked once and then answers well
    ("not JSON", "I think the teacup is already behind the bowl."),
    ("JSON with missing keys", {"Reasoning": "looks fine"}),
    ("wrong types", {"Faithfulness": ["Yes"], "Image number": {"n": 1}, "Reasoning": 3}),
    ("image number out of range", {**YES, "Image number": 7}),
    ("empty answer", ""),
    ("two JSON objects (ambiguous)", text(YES) + "\n" + text(MOVE)),
    ("true given as the image number", {**YES, "Image number": True}),
]


@pytest.mark.parametrize("case, answer", REASKED, ids=[c[0] for c in REASKED])
def test_malformed_answer_is_reasked_and_the_run_recovers(case, answer, kitchen_path, tmp_path, capfd, record_property):
    fault_case(record_property, "malformed answers", case)
    with OpenAIServer(Reply(text(answer)), default=Reply(text(YES))) as server:
        o = cli(capfd, run_args(kitchen_path, tmp_path / "s", *vlm_args(server.url)), tmp_path / "s")
        reask = server.chat_requests[1].texts() if len(server.chat_requests) > 1 else []
    check_recovered(o)
    attempts = o.steps()[0]["attempts"]
    assert len(attempts) == 2 and attempts[0]["error"] and attempts[1]["error"] is None
    assert attempts[0]["error"] in reask[-1]  # the model was told what was wrong


def test_code_fenced_answer_is_accepted_as_it_is(kitchen_path, tmp_path, capfd, record_property):
    fault_case(record_property, "malformed answers", "code-fenced JSON")
    fenced = "Here you go:\n```json\n" + text(YES) + "\n```"
    with OpenAIServer(Reply(fenced), default=Reply(text(YES))) as server:
        o = cli(capfd, run_args(kitchen_path, tmp_path / "s", *vlm_args(server.url)), tmp_path / "s")
    check_recovered(o)
    assert len(o.steps()[0]["attempts"]) == 1


def test_answers_that_never_parse_end_in_one_clear_line(kitchen_path, tmp_path, capfd, record_property):
    fault_case(record_property, "malformed answers", "no usable answer after the re-asks")
    with OpenAIServer(default=Reply("no idea")) as server:
        o = cli(capfd, run_args(kitchen_path, tmp_path / "s", *vlm_args(server.url)), tmp_path / "s")
    check_failed_cleanly(o, "gave no usable answer in 2 tries")


def test_a_lone_surrogate_in_an_answer_does_not_break_the_next_request(kitchen_path, tmp_path, capfd, record_property):
    fault_case(record_property, "malformed answers", "lone UTF-16 surrogate in the reasoning")
    half_emoji = json.dumps({**MOVE, "Reasoning": "\ud83d"})  # the text holds the escape \ud83d
    with OpenAIServer(Reply(half_emoji), Reply(text(MOVE)), default=Reply(text(YES))) as server:
        o = cli(capfd, run_args(kitchen_path, tmp_path / "s", *vlm_args(server.url)), tmp_path / "s")
        memory = server.chat_requests[1].texts()  # the next request, which carries the evaluator's reasoning
    check_recovered(o)
    assert o.steps()[1]["kind"] == "propose" and o.steps()[1]["error"] is None
    assert any("\ufffd" in t for t in memory)  # sent as a replacement character
    (tmp_path / "s" / "steps.jsonl").read_bytes().decode("utf-8")  # valid UTF-8 on disk


def test_a_5_mb_answer_is_neither_stored_nor_quoted_back_whole(kitchen_path, tmp_path, capfd, record_property):
    fault_case(record_property, "malformed answers", "5 MB answer")
    huge = "The teacup. " * (5 * 1024 * 1024 // 12)
    with OpenAIServer(Reply(huge), default=Reply(text(YES))) as server:
        o = cli(capfd, run_args(kitchen_path, tmp_path / "s", *vlm_args(server.url)), tmp_path / "s")
        reask_size = len(server.chat_requests[1].body)
    check_recovered(o)
    assert reask_size < 1_000_000
    assert (tmp_path / "s" / "steps.jsonl").stat().st_size < 1_000_000


# ----------------------------------------------------------------------------- kill -9 and resume


@dataclass
class KillPoint:
    """Kill the run once ``lines`` records are in steps.jsonl (heuristic) or the server has
    received ``requests`` calls (a VLM mid-call), plus ``delay`` seconds."""

    name: str
    model: str  # "heuristic" or "vlm"
    lines: int = 0
    requests: int = 0
    delay: float = 0.0

    @property
    def label(self) -> str:
        where = f"after {self.lines} records" if self.model == "heuristic" else f"during model call {self.requests}"
        return f"kill -9 {where} + {self.delay * 1000:.0f} ms ({self.model}), then resume"


def kill_points() -> list[KillPoint]:
    """One mid-call VLM kill point and three heuristic ones, seeded (a VLM process pays ~5 s of
    litellm import, twice per point, so there is one of those)."""
    rng = random.Random(KILL_SEED)
    points = [KillPoint("vlm-0", "vlm", requests=rng.randint(1, 4), delay=rng.uniform(0.0, 0.15))]
    points += [
        KillPoint(f"heuristic-{i}", "heuristic", lines=n, delay=rng.uniform(0, 0.06))
        for i, n in enumerate(sorted(rng.sample(range(7), 3)))
    ]  # three different step counts
    return points


KILL_POINTS = kill_points()


def _subprocess_run(argv: list[str], trigger, timeout: float = 120) -> tuple[int, str, bool]:
    """Run `vlmpose <argv>`; when ``trigger()`` turns true, SIGKILL it. (returncode, stderr, killed)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "vlmpose_core.cli.main", *argv],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    killed = False
    if trigger is not None:
        deadline = time.monotonic() + timeout
        while proc.poll() is None and time.monotonic() < deadline:
            if trigger():
                proc.send_signal(signal.SIGKILL)
                killed = True
                break
            time.sleep(0.002)
    _out, err = proc.communicate(timeout=timeout)
    return proc.returncode, err, killed


def _lines_trigger(out: Path, lines: int, delay: float):
    state = {"at": None}

    def trigger() -> bool:
        if state["at"] is None:
            path = out / "steps.jsonl"
            try:
                n = path.read_bytes().count(b"\n") if path.exists() else -1
            except OSError:
                n = -1
            if (lines == 0 and (out / "session.json").exists()) or (lines > 0 and n >= lines):
                state["at"] = time.monotonic()
        return state["at"] is not None and time.monotonic() - state["at"] >= delay

    return trigger


def _requests_trigger(server: OpenAIServer, requests: int, delay: float):
    def trigger() -> bool:
        calls = server.chat_requests
        return len(calls) >= requests and time.monotonic() - calls[requests - 1].time >= delay

    return trigger


def _one_kill(point: KillPoint, kitchen_path: Path, root: Path) -> dict:
    out = root / point.name
    if point.model == "heuristic":
        argv = run_args(kitchen_path, out, target=False)
        killed_rc, killed_err, killed = _subprocess_run(argv, _lines_trigger(out, point.lines, point.delay))
        rc, err, _ = _subprocess_run(argv, None)
    else:
        with OpenAIServer(default=Reply(text(MOVE), delay=0.4)) as server:  # kill points fall inside the 0.4 s
            argv = run_args(kitchen_path, out, *vlm_args(server.url))
            killed_rc, killed_err, killed = _subprocess_run(
                argv, _requests_trigger(server, point.requests, point.delay)
            )
            rc, err, _ = _subprocess_run(argv, None)
    return {"killed": killed, "killed_rc": killed_rc, "killed_err": killed_err, "rc": rc, "err": err, "out": out}


@pytest.fixture(scope="module")
def kill_runs(kitchen_path, tmp_path_factory):
    """Every kill point run at once (subprocesses, so litellm's import is paid in parallel)."""
    root = tmp_path_factory.mktemp("kill")
    with ThreadPoolExecutor(max_workers=2) as pool:  # the VLM point on one worker, the others on the second
        futures = {p.name: pool.submit(_one_kill, p, kitchen_path, root) for p in KILL_POINTS}
        return {name: f.result() for name, f in futures.items()}


@pytest.fixture(scope="module")
def reference_poses(kitchen_path, tmp_path_factory):
    """Final target pose of an uninterrupted run, per model (the scripted answers are fixed, so it is the same)."""
    root = tmp_path_factory.mktemp("reference")
    poses = {}
    main(run_args(kitchen_path, root / "heuristic", target=False))
    poses["heuristic"] = json.loads((root / "heuristic" / "result.json").read_text())["final_pose"]
    with OpenAIServer(default=Reply(text(MOVE))) as server:
        main(run_args(kitchen_path, root / "vlm", *vlm_args(server.url)))
    poses["vlm"] = json.loads((root / "vlm" / "result.json").read_text())["final_pose"]
    return poses


@pytest.mark.parametrize("point", KILL_POINTS, ids=[p.name for p in KILL_POINTS])
def test_kill_9_then_resume_finishes_with_a_whole_session(point, kill_runs, reference_poses, record_property):
    fault_case(record_property, "kill -9 and resume", point.label)
    run = kill_runs[point.name]
    assert run["killed"] and run["killed_rc"] == -signal.SIGKILL, (run["killed_rc"], run["killed_err"][-1000:])
    assert run["rc"] == 0, run["err"][-2000:]
    assert "Traceback" not in run["err"]
    out = run["out"]
    result = json.loads((out / "result.json").read_text())
    assert result["status"] in ("faithful", "max_iterations")
    steps = check_chain(out, one_branch=True)
    assert result["iterations"] == sum(s["kind"] == "apply" for s in steps)
    assert np.allclose(result["final_pose"], reference_poses[point.model], atol=1e-9)  # nothing lost or doubled
    check_readable(out)


# ----------------------------------------------------------------------------- damaged session files


@pytest.fixture(scope="module")
def finished_session(kitchen_path, tmp_path_factory):
    out = tmp_path_factory.mktemp("finished") / "s"
    assert main(run_args(kitchen_path, out, target=False)) == 0
    return out


def _tear_tail(out: Path) -> None:
    data = (out / "steps.jsonl").read_bytes().rstrip(b"\n")
    last = data.rfind(b"\n") + 1
    (out / "steps.jsonl").write_bytes(data[: last + (len(data) - last) // 2])  # half of the last record


def _edit_header(change):
    def damage(out: Path) -> None:
        header = json.loads((out / "session.json").read_text())
        (out / "session.json").write_text(json.dumps(change(header)))

    return damage


def _edit_steps(change):
    def damage(out: Path) -> None:
        lines = (out / "steps.jsonl").read_text().splitlines()
        (out / "steps.jsonl").write_text("\n".join(change(lines)) + "\n")

    return damage


def _step_index(lines: list[str], i: int, value) -> list[str]:
    i = [n for n, line in enumerate(lines) if json.loads(line).get("event") == "step"][i]  # the i-th step's line
    record = json.loads(lines[i])
    record["index"] = value
    return lines[:i] + [json.dumps(record)] + lines[i + 1 :]


DAMAGED = [  # (case, damage, file the line must name)
    ("session.json is random bytes", lambda out: (out / "session.json").write_bytes(os.urandom(300)), "session.json"),
    ('session.json is {"version": 1}', lambda out: (out / "session.json").write_text('{"version": 1}'), "session.json"),
    ("session.json 'models' is a string", _edit_header(lambda h: {**h, "models": "gpt-5.2"}), "session.json"),
    (
        'session.json views: "four"',
        _edit_header(lambda h: {**h, "config": {**h["config"], "views": "four"}}),
        "session.json",
    ),
    (
        "steps.jsonl holds a line of random bytes",
        _edit_steps(lambda ls: ls[:3] + ["\x07\x1b~~" * 20] + ls[3:]),
        "steps.jsonl",
    ),
    ("steps.jsonl holds a [1,2,3] line", _edit_steps(lambda ls: ls[:3] + ["[1, 2, 3]"] + ls[3:]), "steps.jsonl"),
    ('steps.jsonl step index "abc"', _edit_steps(lambda ls: _step_index(ls, 2, "abc")), "steps.jsonl"),
    (
        "steps.jsonl overrides a missing step",
        _edit_steps(lambda ls: ls + [json.dumps({"event": "override", "step": 99, "answer": YES, "by": "person"})]),
        "steps.jsonl",
    ),
    ("session.json missing beside steps.jsonl", lambda out: (out / "session.json").unlink(), "session.json"),
]


@pytest.mark.parametrize("case, damage, name", DAMAGED, ids=[c[0] for c in DAMAGED])
def test_a_damaged_session_file_is_one_line_and_nothing_is_overwritten(
    case, damage, name, finished_session, kitchen_path, tmp_path, capfd, record_property
):
    fault_case(record_property, "damaged session files", case)
    out = tmp_path / "s"
    shutil.copytree(finished_session, out)
    damage(out)
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    o = cli(capfd, run_args(kitchen_path, out, target=False), out)
    assert o.rc == 1 and "Traceback" not in o.stderr
    lines = o.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vlmpose run: error: ") and name in lines[0], lines
    if name == "steps.jsonl" and "missing" not in case:
        assert "line" in lines[0]
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before  # nothing overwritten


def test_a_torn_last_line_is_cut_back_and_the_run_resumes(
    finished_session, kitchen_path, tmp_path, capfd, record_property
):
    fault_case(record_property, "damaged session files", "torn last line of steps.jsonl (crash, full disk)")
    out = tmp_path / "s"
    shutil.copytree(finished_session, out)
    _tear_tail(out)
    o = cli(capfd, run_args(kitchen_path, out, target=False), out)
    assert "steps.jsonl" in o.stderr  # the cut is reported
    check_recovered(o)
    check_chain(out, one_branch=True)
    again = cli(capfd, run_args(kitchen_path, out, target=False), out)  # and the next run too
    check_recovered(again)
