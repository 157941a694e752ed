"""`vlmpose bench --executor ray` on a real local Ray: same rows as the local executor, resume, loopback only.

One local Ray (2 CPUs) is started for the module the way the command starts its own when
given no address (:func:`vlmpose_core.bench.ray_pool.ray_runtime`), in a process of its own; the command
joins it with ``--ray-address``. This process never joins Ray: what a test asks Ray as a driver runs in a new
process (:func:`as_ray_driver`), since ``ray.shutdown`` leaves Ray's C++ threads running (a stats harvester
on a timer among them) in a process that goes on for minutes of other tests.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from openai_server import SCRIPTED_ANSWER
from proc_tree import STACKS_ENV, communicate_or_stacks, descendants, sigint_as_in_a_terminal
from proc_tree import cmdline as _cmdline
from waiting import wait_until

SMALL = ["--size", "96", "--views", "4"]
SCRIPTED_EPISODE = [
    "--model",
    "openai/scripted",
    "--oracle-target",
    "--max-iterations",
    "1",
    "--size",
    "64",
    "--views",
    "2",
]
"""An episode of a scripted model (``--api-base`` a loopback server): one evaluate and one propose call, small images."""
SUITE = ["--suite", "synthetic", "--tasks", "3", "--seed", "3", "--model", "heuristic", "--concurrency", "4", *SMALL]
TIMING = {"seconds", "call_seconds", "model_seconds"}
NOT_COMPARED = TIMING | {"node"}
"""Fields that differ between two runs of the same tasks: the timings, and which Ray node ran the episode."""


BENCH_LIMIT = 240
"""Seconds one bench command may take: a Ray worker takes tens of seconds to start on a busy 2-core machine."""


def bench(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    try:
        return subprocess.run(
            [sys.executable, "-m", "vlmpose_core.cli.main", "bench", *args],
            capture_output=True,
            text=True,
            timeout=BENCH_LIMIT,
            env=env,
        )
    except subprocess.TimeoutExpired as exc:  # say what it was doing, not only that it took too long
        said = exc.stderr.decode(errors="replace") if isinstance(exc.stderr, bytes) else (exc.stderr or "")
        pytest.fail(f"vlmpose bench ran past {BENCH_LIMIT} s; its stderr so far:\n{said[-4000:]}")


def rows_by_task(out: Path) -> dict[str, dict]:
    from vlmpose_core.bench.runner import read_results

    rows = read_results(out / "results.jsonl")  # as a resume reads it: a torn line is no row
    assert len(rows) == len({r["task_id"] for r in rows}), "a task was written twice"
    return {r["task_id"]: {k: v for k, v in r.items() if k not in NOT_COMPARED} for r in rows}


HOLD_A_LOCAL_RAY = """
import sys
from vlmpose_core.bench.ray_pool import ray_runtime
with ray_runtime(num_cpus=2) as ray:
    print(ray.get_runtime_context().gcs_address, flush=True)
    sys.stdin.read()  # until the module's tests are done
"""


@pytest.fixture(scope="module")
def ray_address():
    """The GCS address of a local Ray held by a child process for the module's tests; the commands that join
    it get the environment the command gives its own local Ray (:data:`LOCAL_RAY_ENV`)."""
    from vlmpose_core.bench.ray_pool import LOCAL_RAY_ENV

    saved = dict(os.environ)
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD_A_LOCAL_RAY], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        address = holder.stdout.readline().strip()  # type: ignore[union-attr]
        assert address, f"the local Ray did not start (exit status {holder.wait(timeout=30)})"
        for key, value in LOCAL_RAY_ENV.items():
            os.environ.setdefault(key, value)
        yield address
    finally:
        holder.stdin.close()  # type: ignore[union-attr]
        try:
            holder.wait(timeout=60)
        except subprocess.TimeoutExpired:
            holder.kill()
            holder.wait()
        os.environ.clear()
        os.environ.update(saved)


def as_ray_driver(address: str, fn, *args):
    """``fn(ray, *args)`` run in a new Python process joined to the cluster at ``address`` as a Ray driver;
    its result (``fn`` a function of this module, the arguments and result picklable)."""
    import multiprocessing

    with multiprocessing.get_context("spawn").Pool(1) as pool:
        return pool.apply_async(_joined, (address, fn, args)).get(timeout=BENCH_LIMIT)


def _joined(address: str, fn, args: tuple):
    from vlmpose_core.bench.ray_pool import ray_runtime

    with ray_runtime(address) as ray:
        return fn(ray, *args)


@pytest.fixture(scope="module")
def local_rows(tmp_path_factory):
    out = tmp_path_factory.mktemp("local") / "run"
    proc = bench(*SUITE, "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    return rows_by_task(out)


@pytest.fixture(scope="module")
def ray_run(ray_address, tmp_path_factory):
    out = tmp_path_factory.mktemp("ray") / "run"
    proc = bench(*SUITE, "--executor", "ray", "--ray-address", ray_address, "--out", str(out))
    return out, proc


def test_ray_gives_the_local_executors_rows(local_rows, ray_run):
    out, proc = ray_run
    assert proc.returncode == 0, proc.stderr
    assert len(local_rows) == 3 and any(r["success"] for r in local_rows.values())
    assert rows_by_task(out) == local_rows  # row for row, timing aside
    for row in local_rows.values():  # each episode's session was written by its Ray worker
        assert (out / "sessions" / row["config"] / row["task_id"] / "result.json").is_file()
    assert json.loads((out / "summary.json").read_text())["n_tasks"] == 3


def test_ray_resumes_a_cut_run(ray_address, local_rows, ray_run, tmp_path):
    out, _ = ray_run
    lines = (out / "results.jsonl").read_text().splitlines()
    kept = lines[:2]
    (out / "results.jsonl").write_text("\n".join(kept) + "\n" + lines[2][: len(lines[2]) // 2])  # a torn last line
    proc = bench(*SUITE, "--executor", "ray", "--ray-address", ray_address, "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "resuming: 2 of 3 tasks already finished" in proc.stderr
    assert (out / "results.jsonl").read_text().splitlines()[:2] == kept  # finished rows are never rewritten
    assert rows_by_task(out) == local_rows
    assert not list(out.rglob("session_*")) and not list(out.rglob("*.log"))  # Ray's files stay out of --out


LOOPBACK = {"0100007F", "00000000000000000000000001000000", "0000000000000000FFFF00000100007F"}
"""127.0.0.1, ::1 and ::ffff:127.0.0.1 as /proc/net/tcp{,6} write them."""


def _listening_addresses(pids: set[int]) -> list[str]:
    """Local addresses (hex, as in /proc/net/tcp) of the TCP sockets these processes listen on."""
    inodes = set()
    for pid in pids:
        try:
            for fd in os.listdir(f"/proc/{pid}/fd"):
                target = os.readlink(f"/proc/{pid}/fd/{fd}")
                if target.startswith("socket:["):
                    inodes.add(target[8:-1])
        except OSError:
            continue
    found = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            parts = line.split()
            if parts[3] == "0A" and parts[9] in inodes:  # LISTEN
                found.append(parts[1].split(":")[0])
    return found


def test_a_local_ray_listens_on_loopback_only(ray_address):
    assert ray_address.startswith("127.0.0.1:")
    addresses = _listening_addresses(descendants(os.getpid()) | {os.getpid()})
    assert addresses, "no Ray server sockets found"
    assert set(addresses) <= LOOPBACK, addresses


def test_executor_ray_without_ray_installed_is_one_line(tmp_path):
    code = (
        "import sys; sys.modules['ray'] = None; from vlmpose_core.cli.main import main; "
        f"sys.exit(main(['bench', '--executor', 'ray', '--model', 'heuristic', '--out', {str(tmp_path / 'o')!r}]))"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines() == [proc.stderr.strip().splitlines()[-1]]
    assert "pip install 'vlmpose[ray]'" in proc.stderr
    assert not (tmp_path / "o" / "results.jsonl").exists()


def test_rpm_and_a_429_pause_hold_across_every_ray_worker(ray_address, tmp_path):
    """Three episodes at once in two worker processes, --rpm 40 (a call each 1.5 s for the pool): the server
    never sees the burst free episodes make; after one 429 with Retry-After 4 no worker calls until it is over.

    The server sees a call when its sender has built and sent it, which on a loaded machine lags the call's
    turn by up to a second: the turns are 1.5 s apart so that such a lag reads as a late call, not as two
    turns at once (0.5 s apart, one late call and the next on time arrived 0.04 s apart)."""
    from openai_server import OpenAIServer, Reply

    out = tmp_path / "run"
    with OpenAIServer(default=Reply(SCRIPTED_ANSWER)) as server:
        server.script(Reply(status=429, retry_after=4))
        proc = bench(
            *("--tasks", "3", "--seed", "5", *SCRIPTED_EPISODE, "--api-base", server.url, "--concurrency", "3"),
            *("--rpm", "40", "--executor", "ray", "--ray-address", ray_address, "--out", str(out)),
        )
        times = [r.time for r in server.chat_requests]
    assert proc.returncode == 0, proc.stderr
    assert len(rows_by_task(out)) == 3 and len(times) >= 7  # 3 x (evaluate, propose) and the 429
    gaps = [round(b - a, 2) for a, b in zip(times, times[1:])]
    # a call already on its way when the 429 came back may still arrive within a second or so of it (a worker's
    # first call lags the most); every later turn sees the pause when its worker wakes for it, and waits
    # until 4 s after the 429. Without the pause the turns 1.5 s and 3 s after the 429's would land here.
    during_pause = [round(t - times[0], 2) for t in times[1:] if 1.5 <= t - times[0] < 3.9]
    assert not during_pause, (during_pause, gaps)
    # any 3 s hold two turns: at most one more than that arrives in it, whatever a sender's lag
    assert max(sum(1 for t in times if s <= t < s + 3.0) for s in times) <= 3, gaps


# ----------------------------------------------------------------------------- failures under Ray


def _pids_connected_to(port: int) -> set[int]:
    """Processes below this one holding an open TCP connection to 127.0.0.1:``port`` (a model server's callers)."""
    inodes = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            parts = line.split()
            if parts[3] == "01" and int(parts[2].rsplit(":", 1)[1], 16) == port:  # ESTABLISHED, remote port
                inodes.add(parts[9])
    found = set()
    for pid in descendants(os.getpid()):
        try:
            if any(os.readlink(f"/proc/{pid}/fd/{fd}")[8:-1] in inodes for fd in os.listdir(f"/proc/{pid}/fd")):
                found.add(pid)
        except OSError:
            continue
    return found


def _environ(pid: int) -> dict[str, str]:
    """The environment a process started with."""
    raw = Path(f"/proc/{pid}/environ").read_bytes()
    return dict(item.split("=", 1) for item in raw.decode(errors="replace").split("\0") if "=" in item)


@pytest.mark.timeout(2 * BENCH_LIMIT + 60)  # two bench commands, each with Ray workers to start
def test_a_worker_process_killed_mid_episode_is_retried_once_then_an_error_and_resume_redoes_the_rest(
    ray_address, tmp_path
):
    """One worker at a time; the model server kills (SIGKILL) the Ray worker process calling it on the
    first two calls: the first task's episode dies, runs again on a new worker, dies again and is an
    error row; the second task then runs on a third worker and succeeds. Every worker process started
    with two malloc heaps (MALLOC_ARENA_MAX), what bounds a worker's memory at large images, and at the
    command's priority."""
    import signal
    import threading
    from urllib.parse import urlparse

    from openai_server import OpenAIServer, Reply

    killed: list[int] = []
    arenas: list[str | None] = []
    priorities: list[int] = []
    lock = threading.Lock()
    out = tmp_path / "run"
    cmd = [
        "--tasks",
        "2",
        "--seed",
        "5",
        *SCRIPTED_EPISODE,
        "--concurrency",
        "1",
        "--executor",
        "ray",
        "--ray-address",
        ray_address,
        "--out",
        str(out),
    ]
    with OpenAIServer(default=Reply(SCRIPTED_ANSWER)) as server:
        port = urlparse(server.url).port

        def kill_the_caller(request):
            with lock:
                if len(killed) >= 2:
                    return None
                callers = [p for p in _pids_connected_to(port) if _cmdline(p).startswith("ray::")]
                assert len(callers) == 1, callers  # one worker process, in its episode's first call
                arenas.append(_environ(callers[0]).get("MALLOC_ARENA_MAX"))
                priorities.append(os.getpriority(os.PRIO_PROCESS, callers[0]))
                os.kill(callers[0], signal.SIGKILL)
                killed.append(callers[0])
            return Reply(SCRIPTED_ANSWER, delay=1.0)  # the caller is gone before this answer

        server.responder = kill_the_caller
        proc = bench(*cmd, "--api-base", server.url)
        calls_first_run = len(server.chat_requests)
        rows = rows_by_task(out)
        assert proc.returncode == 0, proc.stderr
        assert len(killed) == 2 and len(set(killed)) == 2  # the retry ran on a new worker process
        assert arenas == ["2", "2"]
        assert priorities == [os.getpriority(os.PRIO_PROCESS, 0)] * 2  # the command's own, not Ray's default 15
        assert len(rows) == 2  # every task once
        errors = [r for r in rows.values() if r["status"] == "error"]
        assert len(errors) == 1 and "the Ray worker running it died twice" in errors[0]["error"], rows
        ok = [r for r in rows.values() if r["status"] != "error"]
        assert len(ok) == 1 and ok[0]["calls"] == {"evaluator": 1, "proposer": 1}
        assert calls_first_run == 2 + 2  # two calls cut by the kills, then the second task's evaluate, propose

        lines = (out / "results.jsonl").read_text().splitlines()  # the successful task's row is lost
        kept = [x for x in lines if json.loads(x)["status"] == "error"]
        (out / "results.jsonl").write_text("\n".join(kept) + "\n")
        server.reset()
        proc = bench(*cmd, "--api-base", server.url)
        assert proc.returncode == 0, proc.stderr
        assert "resuming: 1 of 2 tasks already finished" in proc.stderr
        assert len(server.chat_requests) == 2  # only the missing task ran again
    assert (out / "results.jsonl").read_text().splitlines()[:1] == kept
    assert rows_by_task(out).keys() == rows.keys()
    assert {k: r["status"] for k, r in rows_by_task(out).items()} == {k: r["status"] for k, r in rows.items()}


SCRIPTED_SUITE = [*SUITE[: SUITE.index("--model")], "--model", "openai/scripted", "--oracle-target"]
SCRIPTED_SUITE += ["--max-iterations", "1", "--concurrency", "1", *SMALL]
"""The three synthetic tasks, one at a time, each one evaluate and one propose call to a scripted model."""


@pytest.mark.timeout(4 * BENCH_LIMIT)  # three bench commands (and the first one's exit), two with Ray workers to start
def test_ctrl_c_on_a_ray_run_keeps_finished_rows_leaves_no_ray_process_and_resumes(ray_address, tmp_path):
    """SIGINT to `vlmpose bench --executor ray` with its own local Ray (every server on loopback only),
    after its first row while the second episode waits for its model: one line on stderr, exit 130,
    the finished row kept, every process it started gone; a resume gives the rows of an uninterrupted
    local run."""
    import threading

    from openai_server import OpenAIServer, Reply

    out = tmp_path / "run"
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}  # a shell, not the fixture's Ray settings
    interrupted = threading.Event()  # the calls after the first episode's two wait until the command has ended
    first_episode = [Reply(SCRIPTED_ANSWER), Reply(SCRIPTED_ANSWER)]
    with OpenAIServer(*first_episode, default=Reply(SCRIPTED_ANSWER, hold=interrupted)) as server:
        cmd = [*SCRIPTED_SUITE, "--api-base", server.url]
        try:
            stderr = _interrupt_after_the_first_row(cmd, out, env)
        finally:
            interrupted.set()  # the held call answers now, to a command that has ended
        cut = rows_by_task(out)
        assert len(cut) == 1, cut  # the second episode was still waiting for its answer
        proc = bench(*cmd, "--executor", "ray", "--ray-address", ray_address, "--out", str(out))
        assert proc.returncode == 0, proc.stderr
        assert "resuming: 1 of 3 tasks already finished" in proc.stderr
        local = tmp_path / "local"
        proc = bench(*cmd, "--out", str(local))
        assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr, stderr
    messages = [line for line in stderr.splitlines() if not line.startswith("[")]  # the progress lines aside
    assert messages == [
        "vlmpose bench: generating 3 synthetic tasks (seed 3) ...",
        "vlmpose bench: stopped by the user; finished tasks are kept, run the same command again to resume",
    ], stderr
    uninterrupted = rows_by_task(local)
    assert len(uninterrupted) == 3 and all(uninterrupted[k] == r for k, r in cut.items())
    assert rows_by_task(out) == uninterrupted


def _interrupt_after_the_first_row(cmd: list[str], out: Path, env: dict) -> str:
    """Run ``vlmpose bench *cmd --executor ray`` with its own Ray, SIGINT it once its first row is written;
    check it exits 130 and every process it started is gone (its servers listened on loopback only).
    Returns its stderr."""
    import signal
    import time

    proc = subprocess.Popen(
        [sys.executable, "-m", "vlmpose_core.cli.main", "bench", *cmd, "--executor", "ray", "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**env, **STACKS_ENV},
        preexec_fn=sigint_as_in_a_terminal,
    )
    try:
        deadline = time.monotonic() + BENCH_LIMIT
        started: dict[int, str] = {}  # pid -> command line of every process it starts, read as they appear
        listening: set[str] = set()  # where its servers listen (the command imports Ray before starting one)
        results = out / "results.jsonl"
        while time.monotonic() < deadline and proc.poll() is None:
            seen_workers = any(line.startswith("ray::") for line in started.values())
            if seen_workers and listening and results.exists() and results.read_text().count("\n") >= 1:
                break  # looked at first: the scan below takes a while on a busy machine, the episodes go on
            # read again each time: a Ray worker takes its "ray::" name only after it starts
            started.update({p: _cmdline(p) or started.get(p, "") for p in descendants(proc.pid)})
            listening |= set(_listening_addresses(set(started) | {proc.pid}))
            time.sleep(0.05)
        else:
            proc.kill()
            pytest.fail(
                f"no first row (it ended, or ran past {BENCH_LIMIT} s); its stderr:\n{proc.communicate()[1][-4000:]}"
            )
        proc.send_signal(signal.SIGINT)
        assert any(line.startswith("ray::") for line in started.values()), started
        assert listening and listening <= LOOPBACK, listening
        _, stderr = communicate_or_stacks(proc, 60, "vlmpose bench --executor ray after its SIGINT")
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and [p for p in started if Path(f"/proc/{p}").exists()]:
        time.sleep(0.1)
    left = {p: _cmdline(p) for p in started if Path(f"/proc/{p}").exists()}
    assert not left, left  # raylet, GCS, workers: all gone with the command
    return stderr


def _synthetic_jobs(tmp_path: Path, n: int) -> list:
    """(ref, config) of ``n`` small synthetic tasks, as the command streams them."""
    from vlmpose_core.bench.runner import BenchConfig, stream_jobs
    from vlmpose_core.bench.suite import generate_suite, write_suite
    from vlmpose_core.engine.records import LoopConfig

    dirs = write_suite(
        generate_suite(n, seed=3, tracks=["position"]), tmp_path / "suite", seed=3, tracks=["position"], up="+z"
    )
    cfg = BenchConfig(name="full", loop=LoopConfig(views=4, size=96), model="heuristic")
    return list(stream_jobs(lambda: iter(dirs), [cfg], set()))


def _episode_workers(ray, job_id: str | None = None) -> dict[str, str]:
    """actor id -> state of the bench's worker actors (of one Ray job, or of all)."""
    return {
        k: a["State"]
        for k, a in ray._private.state.actors().items()
        if a["ActorClassName"] == "EpisodeWorker" and (job_id is None or a["JobID"] == job_id)
    }


def _start_before_the_count(ray, tmp_path: Path) -> tuple:
    from vlmpose_core.bench.ray_pool import RayStart, run_ray_pool

    job = ray.get_runtime_context().get_job_id()
    alive_at_rows: list[int] = []
    start = RayStart(ray.get_runtime_context().gcs_address, concurrency=4)  # as the command: no count yet
    (out := tmp_path / "out").mkdir()
    written, interrupted = run_ray_pool(
        _synthetic_jobs(tmp_path, 1),
        out,
        concurrency=4,
        done_keys=set(),
        n_jobs=1,
        started=start,
        on_row=lambda row: alive_at_rows.append(list(_episode_workers(ray, job).values()).count("ALIVE")),
    )
    # and none is left holding the cluster's CPUs (Ray ends a killed actor a moment after the call)
    wait_until(
        lambda: "ALIVE" not in _episode_workers(ray, job).values(), timeout=30, what="the last episode worker ending"
    )
    # and nothing of Ray is left to collect once the start's thread is done (where it shuts Ray down, a handle
    # collected after that made Ray end the command with status 1)
    import gc

    start.stop(join=True)
    gc.collect()
    handles = [o for o in gc.get_objects() if isinstance(o, ray.actor.ActorHandle) and "EpisodeWorker" in repr(o)]
    return written, interrupted, alive_at_rows, [repr(h) for h in handles]


def test_a_ray_start_begun_before_the_count_keeps_only_the_workers_the_episodes_left_need(ray_address, tmp_path):
    """The command starts Ray's workers before it knows how many episodes are left (a resume): with one
    left, one worker runs it and the others (each a CPU, an EGL context, its imports) are ended."""
    written, interrupted, alive_at_rows, handles = as_ray_driver(ray_address, _start_before_the_count, tmp_path)
    assert (written, interrupted, alive_at_rows) == (1, False, [1])  # min(4, 2 CPUs) workers started, 1 kept
    assert handles == [], handles


def test_executor_ray_with_tasks_1_starts_one_worker(ray_address, tmp_path):
    before = set(as_ray_driver(ray_address, _episode_workers))
    out = tmp_path / "run"
    proc = bench(
        "--suite",
        "synthetic",
        "--tasks",
        "1",
        "--seed",
        "3",
        "--model",
        "heuristic",
        "--concurrency",
        "4",
        *SMALL,
        "--executor",
        "ray",
        "--ray-address",
        ray_address,
        "--out",
        str(out),
    )
    assert proc.returncode == 0, proc.stderr
    assert len(rows_by_task(out)) == 1
    assert len(set(as_ray_driver(ray_address, _episode_workers)) - before) == 1  # 2 CPUs, --concurrency 4


def _list_one_task_then_fail(ray, tmp_path: Path) -> tuple[str, str]:
    """(the error run_ray_pool raised, the one task listed) when listing the second task fails."""
    from vlmpose_core.bench.ray_pool import run_ray_pool
    from vlmpose_core.bench.runner import JobsFailed

    (job,) = _synthetic_jobs(tmp_path, 1)

    def jobs():
        yield job
        raise OSError("the suite's disk went away")

    (out := tmp_path / "out").mkdir()
    address = ray.get_runtime_context().gcs_address
    with pytest.raises(JobsFailed) as raised:
        run_ray_pool(jobs(), out, concurrency=2, done_keys=set(), address=address, n_jobs=2)
    return str(raised.value), job[0].task_id


def test_a_failing_task_listing_stops_a_ray_run_with_one_line_and_keeps_finished_rows(ray_address, tmp_path):
    """Before, the failing job generator raised inside the driver's loop (a traceback, the rest unreported)."""
    from vlmpose_core.bench.runner import read_results

    said, task_id = as_ray_driver(ray_address, _list_one_task_then_fail, tmp_path)
    assert "listing the next task failed (OSError: the suite's disk went away)" in said, said
    (row,) = read_results(tmp_path / "out" / "results.jsonl")
    assert row["task_id"] == task_id and row["status"] != "error"


def test_resuming_a_finished_ray_run_starts_no_worker(ray_address, ray_run, tmp_path):
    import shutil

    out = tmp_path / "run"
    shutil.copytree(ray_run[0], out)
    before = set(as_ray_driver(ray_address, _episode_workers))
    proc = bench(*SUITE, "--executor", "ray", "--ray-address", ray_address, "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "resuming: 3 of 3 tasks already finished" in proc.stderr and "3/3 tasks finished" in proc.stdout
    assert set(as_ray_driver(ray_address, _episode_workers)) == before


def test_resuming_a_finished_folder_suite_without_tasks_starts_no_ray(ray_address, ray_run, tmp_path):
    """A folder suite's size is known only once listed: resuming it with every task done ends at once,
    with no Ray worker started (and so no Ray start-up paid)."""
    import shutil

    suite = tmp_path / "suite"
    shutil.copytree(ray_run[0] / "suite" / "tasks", suite)
    args = [
        "--suite",
        str(suite),
        "--model",
        "heuristic",
        "--concurrency",
        "4",
        *SMALL,
        "--executor",
        "ray",
        "--ray-address",
        ray_address,
        "--out",
        str(tmp_path / "run"),
    ]
    proc = bench(*args)
    assert proc.returncode == 0 and "3/3 tasks finished" in proc.stdout, proc.stderr
    before = set(as_ray_driver(ray_address, _episode_workers))
    proc = bench(*args)
    assert proc.returncode == 0, proc.stderr
    assert "resuming: 3 of 3 tasks already finished" in proc.stderr and "3/3 tasks finished" in proc.stdout
    assert set(as_ray_driver(ray_address, _episode_workers)) == before


def test_a_worker_that_cannot_prepare_says_so_in_one_line_and_the_run_goes_on(tmp_path):
    """Workers without a usable EGL (the command's own local Ray inherits this environment): one line names
    the node and the cause, once however many workers fail the same way; every task still gets its row."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}  # not the module's running Ray
    env["__EGL_VENDOR_LIBRARY_FILENAMES"] = str(tmp_path / "no-such-vendor.json")
    out = tmp_path / "run"
    proc = bench(
        "--suite",
        "synthetic",
        "--tasks",
        "2",
        "--seed",
        "1",
        "--model",
        "heuristic",
        *SMALL,
        "--executor",
        "ray",
        "--concurrency",
        "2",
        "--out",
        str(out),
        env=env,
    )
    said = [line for line in proc.stderr.splitlines() if "could not prepare" in line]
    assert len(said) == 1 and "EGL" in said[0], proc.stderr
    assert len(rows_by_task(out)) == 2 and "Traceback" not in proc.stderr
