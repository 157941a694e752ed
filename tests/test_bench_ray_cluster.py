"""`vlmpose bench --executor ray --ray-address` on a real Ray cluster of two nodes on this machine.

Each node is its own ``ray start --block`` (GCS and raylet on the head, a raylet on the second), every
server on 127.0.0.1 (``tests/loopback_ray.py``). The second node runs in a fresh venv holding vlmpose
installed from the wheel (``--no-deps``; its dependencies come from this venv's packages through a
``.pth``), started from a folder outside the checkout with no ``PYTHONPATH``: its workers import the
installed package and its bundled sample scenes, never the checkout.

The tests run in file order on one cluster: the two nodes' rows, a third node that does not share
``--out``, then a node killed mid-run, then the head killed mid-run.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from loopback_ray import DRIVER_ENV, LoopbackCluster, cmdline
from openai_server import SCRIPTED_ANSWER
from test_bench_ray import (
    LOOPBACK,
    SCRIPTED_EPISODE,
    SMALL,
    _listening_addresses,
    _pids_connected_to,
    rows_by_task,
)

ROOT = Path(__file__).resolve().parents[1]
SUITE = ["--suite", "synthetic", "--tasks", "4", "--seed", "3", "--model", "heuristic", *SMALL]


def _wheel_venv(tmp: Path) -> Path:
    """A fresh venv with vlmpose installed from a wheel built of the tracked files; its Python."""
    src, dist, venv = tmp / "src", tmp / "dist", tmp / "venv"
    files = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout.split(b"\0")
    for name in filter(None, (f.decode() for f in files)):
        if (ROOT / name).is_file():
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, src / name)
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", str(src), "-w", str(dist)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    if proc.returncode != 0 and "setuptools" in proc.stderr and "No module named" in proc.stderr:
        pytest.skip("setuptools is not installed in this environment")  # as tests/test_packaging.py
    assert proc.returncode == 0, proc.stderr[-2000:]
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    [wheel] = dist.glob("vlmpose-*.whl")
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "-q",
            "--no-deps",
            "--disable-pip-version-check",
            "--target",
            str(next(venv.glob("lib/python3.*/site-packages"))),
            str(wheel),
        ],
        check=True,
        capture_output=True,
        timeout=300,
    )
    # the dependencies (ray, numpy, ...): the site folder holding ray, not this checkout's editable install
    deps = Path(__import__("ray").__file__).parents[1]
    (next(venv.glob("lib/python3.*/site-packages")) / "deps.pth").write_text(f"{deps}\n")
    return venv / "bin" / "python"


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cluster")
    python = _wheel_venv(tmp)
    proc = subprocess.run(
        [str(python), "-c", "import vlmpose_core, sys; print(vlmpose_core.__file__)"],
        capture_output=True,
        text=True,
        cwd=tmp,
        env={"PATH": "/usr/bin:/bin"},
        timeout=60,
    )
    assert proc.stdout.startswith(str(tmp / "venv")), proc  # the wheel's package, not the checkout
    made = None
    try:
        made = LoopbackCluster(tmp, python)
        yield made
    finally:
        if made is not None:
            made.stop()


def bench(cluster: LoopbackCluster, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    env = {**os.environ, **DRIVER_ENV}
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "vlmpose_core.cli.main",
            "bench",
            *args,
            "--executor",
            "ray",
            "--ray-address",
            cluster.address,
        ],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )


def test_two_nodes_give_the_local_rows_spread_over_both_and_a_resume_does_nothing(cluster, tmp_path):
    from vlmpose_core.cli.main import main

    local = tmp_path / "local"
    assert main(["bench", *SUITE, "--out", str(local)]) == 0
    out = tmp_path / "ray"
    proc = bench(cluster, *SUITE, "--concurrency", "4", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr and "could not prepare" not in proc.stderr, proc.stderr
    assert rows_by_task(out) == rows_by_task(local)  # row for row, timing and node aside
    nodes = {r["node"] for r in map(json.loads, (out / "results.jsonl").read_text().splitlines())}
    assert nodes == {cluster.head.node_id(), cluster.worker.node_id()}  # the wheel-installed node ran episodes too
    raylet = next(cmdline(p) for p in cluster.worker.pids() if "raylet/raylet" in cmdline(p))
    assert f"--python_worker_command={cluster.worker_python} " in raylet  # its workers: the wheel venv's Python
    addresses = _listening_addresses(set().union(*(n.pids() for n in cluster.nodes)))
    assert addresses and set(addresses) <= LOOPBACK, addresses

    before = (out / "results.jsonl").read_bytes()
    proc = bench(cluster, *SUITE, "--concurrency", "4", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "resuming: 4 of 4 tasks already finished" in proc.stderr and "4/4 tasks finished" in proc.stdout
    assert (out / "results.jsonl").read_bytes() == before


def _can_unshare_mounts() -> bool:
    try:
        return subprocess.run(["unshare", "--mount", "true"], capture_output=True, timeout=10).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


@pytest.mark.skipif(not _can_unshare_mounts(), reason="needs a mount namespace of its own (unshare --mount)")
def test_a_node_that_does_not_share_out_stops_the_run_in_one_line(cluster, tmp_path):
    """A third node sees the folder holding --out empty (it is not shared with it): the first episode sent
    to it stops the run with one line naming --out, and no row is written for what it could not run
    (before, it ran the episode against a folder of its own disk: a scene-load error row per task, each
    one a task a resume would skip, and its session folders lost on that node)."""
    shared = tmp_path / "shared"
    shared.mkdir()
    private = cluster.add_worker(hide=shared)
    private_id = private.node_id()
    try:
        out = shared / "run"
        proc = bench(cluster, *SUITE, "--concurrency", "3", "--out", str(out), timeout=90)
    finally:
        private.kill()
        cluster.nodes.remove(private)
    messages = [line for line in proc.stderr.splitlines() if not line.startswith("[")]
    assert proc.returncode == 1 and messages[1:] == [messages[-1]], proc.stderr
    assert f"does not see --out {out}" in messages[-1] and "same path on every node" in messages[-1]
    assert "Traceback" not in proc.stderr
    rows = rows_by_task(out)
    assert len(rows) < 4 and not [r for r in rows.values() if r["status"] == "error"], rows
    assert private_id not in {json.loads(x).get("node") for x in (out / "results.jsonl").read_text().splitlines()}


def test_a_node_killed_mid_run_has_its_episodes_rerun_on_the_other(cluster, tmp_path):
    """The model server kills the second node (every process of it, SIGKILL) when its worker makes its first
    call: that episode runs again on the head node and every task gets its row, none an error. (Before, the
    dead worker's replacement waited for a CPU the cluster no longer had, and the episodes sent to it for ever.)"""
    out = tmp_path / "run"
    proc = bench_killing_the_second_node(cluster, out, timeout=240)  # a hang guard: under two busy loops, over 90 s
    assert proc.returncode == 0, proc.stderr
    assert_every_row_ran_on_the_head_but_one(cluster, out)


def bench_killing_the_second_node(
    cluster: LoopbackCluster,
    out: Path,
    *,
    timeout: float,
    head_busy_s: float | None = None,
    raylet_frozen: bool = False,
) -> subprocess.CompletedProcess:
    """A 6-task bench (two episodes at once, one on each node) whose model server kills ``cluster.worker``
    (every process of it, SIGKILL) at the first call of that node's worker; asserts it was killed.

    head_busy_s : the kill waits (bounded) until a call of the head's worker is in the server too, and that
        call is answered this long after the kill: the head's worker is busy while the driver learns that
        the other one died, so the episode's retry is not simply given to the head's idle worker.
    raylet_frozen : the node's raylet is stopped rather than killed (:meth:`Node.kill`)."""
    from urllib.parse import urlparse

    from openai_server import OpenAIServer, Reply

    killed, victim_called, head_held = threading.Event(), threading.Event(), threading.Event()
    lock = threading.Lock()
    victim = cluster.worker
    with OpenAIServer(default=Reply(SCRIPTED_ANSWER)) as server:
        port = urlparse(server.url).port

        def kill_the_second_node(request):
            with lock:
                if killed.is_set():
                    return None
                from_victim = not victim_called.is_set() and bool(_pids_connected_to(port) & victim.pids())
                if from_victim:
                    victim_called.set()
                if from_victim and head_busy_s is None:
                    victim.kill(raylet_frozen=raylet_frozen)
                    killed.set()
                    return Reply(SCRIPTED_ANSWER, delay=0.5)  # its caller is gone before this answer
            if head_busy_s is None:
                return None
            if from_victim:
                head_held.wait(120)
                victim.kill(raylet_frozen=raylet_frozen)
                killed.set()
            else:  # the head's worker: in this call until the other node is killed, and a while after
                head_held.set()
                killed.wait(120)
            return Reply(SCRIPTED_ANSWER, delay=head_busy_s)

        server.responder = kill_the_second_node
        proc = bench(
            cluster,
            "--tasks",
            "6",
            "--seed",
            "5",
            *SCRIPTED_EPISODE,
            "--api-base",
            server.url,
            "--concurrency",
            "2",
            "--out",
            str(out),
            timeout=timeout,
        )
    assert killed.is_set(), proc.stderr
    return proc


def assert_every_row_ran_on_the_head_but_one(cluster: LoopbackCluster, out: Path) -> None:
    """Every task of :func:`bench_killing_the_second_node` has its row, none an error, and the killed node's
    episode ran again on the head."""
    rows = rows_by_task(out)
    assert len(rows) == 6 and not [r for r in rows.values() if r["status"] == "error"], rows
    ran_on = [json.loads(x)["node"] for x in (out / "results.jsonl").read_text().splitlines()]
    assert ran_on.count(cluster.head.node_id()) >= 5, ran_on


def test_a_cluster_that_loses_its_head_mid_run_ends_in_one_line_and_keeps_finished_rows(cluster, tmp_path):
    """The head node (the GCS) is killed once two rows are written: the command ends within a bound with
    one line, the finished rows on disk, exit status non-zero."""
    if cluster.worker.proc.poll() is not None:
        cluster.worker = cluster.add_worker()
    assert_losing_the_head_ends_the_run_in_one_line(cluster, tmp_path / "run", cluster.head.kill)


def assert_losing_the_head_ends_the_run_in_one_line(cluster: LoopbackCluster, out: Path, lose: Callable[[], None]):
    """An 8-task bench whose model server calls ``lose`` (the head's end) once two rows are written: the
    command ends within 30 s of it with one line, the finished rows on disk, exit status non-zero."""
    from openai_server import OpenAIServer, Reply

    killed = threading.Event()
    with OpenAIServer(default=Reply(SCRIPTED_ANSWER)) as server:

        def kill_the_head(request):
            results = out / "results.jsonl"
            if not killed.is_set() and results.exists() and results.read_text().count("\n") >= 2:
                lose()
                killed_at.append(time.monotonic())
                killed.set()
                return Reply(SCRIPTED_ANSWER, delay=0.5)
            return None

        killed_at: list[float] = []
        server.responder = kill_the_head
        proc = bench(
            cluster,
            "--tasks",
            "8",
            "--seed",
            "5",
            *SCRIPTED_EPISODE,
            "--api-base",
            server.url,
            "--concurrency",
            "2",
            "--out",
            str(out),
            timeout=240,
        )  # a hang guard; the bound that matters is `took` below
        took = time.monotonic() - killed_at[0]  # from the head's end to the command's end
    assert killed.is_set()
    messages = [line for line in proc.stderr.splitlines() if not line.startswith("[")]  # the progress lines aside
    assert proc.returncode == 1 and messages[1:] == [messages[-1]], proc.stderr
    assert "Ray cluster's head at 127.0.0.1:" in messages[-1] and "every finished row is kept" in messages[-1]
    assert "Traceback" not in proc.stderr
    assert took < 30, took  # Ray alone: silent, then ended by its GCS reconnect timeout (60 s)
    rows = rows_by_task(out)
    assert 2 <= len(rows) < 8 and not [r for r in rows.values() if r["status"] == "error"], rows
    said = messages[-1].split("(")[-1].split(" from this run")[0]
    assert int(said) == len(rows)
