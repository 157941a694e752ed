"""The benchmark's episodes on Ray (``vlmpose bench --executor ray [--ray-address ADDR]``).

The driver (the ``vlmpose bench`` process) keeps the one writer of ``results.jsonl``, exactly as
the local executor does (:func:`vlmpose_core.bench.runner.open_results`): rows come back as
each episode ends and are appended and flushed one by one, so a resume skips the same
(config, task) keys whichever executor wrote them.

Episodes run in long-lived Ray actors, one per worker process (:class:`EpisodeWorker`), each
running up to ``ceil(concurrency / workers)`` episodes at once on its own threads: model calls
wait on the network, so 32 calls can be in flight on 2 cores. What is costly to set up is
done once per worker process, not per episode: the imports (numpy, trimesh, litellm, the
engine, the physical check's open3d), the headless EGL context and the renderer's first
shader compile. Each episode still loads its own task's scene (every task has its own
scene file), but the per-corner vertex data of a mesh is computed once per process and
reused by content (:func:`vlmpose_core.render.buffers.cached_mesh_arrays`: the synthetic
scenes share their object meshes). A worker's episode threads give up the GIL for every
socket read and file write, so the process runs with a 1 ms GIL switch interval
(:data:`SWITCH_INTERVAL_S`) instead of 5 ms.

The command begins Ray's start-up (:class:`RayStart`: ``ray.init`` and the actors' warm-up)
on a thread before it generates or lists the tasks, and Ray shuts down on that thread while
the report is written. The workers started then are capped by the most tasks the suite can give
(``--tasks``) and, once the episodes left are counted, those beyond them are ended; a resume whose
every task may already be finished starts no Ray before the tasks are listed, and none at all when
nothing is left.

With no address a local Ray is started for the run and stopped after it: no dashboard, no
usage statistics, every Ray server on 127.0.0.1 (``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` makes
Ray use the loopback address as its node address; Ray reads it when imported, so :func:`import_ray`
sets it first), its temp folder and logs in Ray's own
``/tmp/ray``, never in the results folder. On an existing cluster the task folders and
``--out`` must be at the same path on every node (a shared file system), and vlmpose must be
installed in the nodes' Python. A worker whose node does not see them stops the run in one line
(:func:`check_shared`); a node lost mid-run leaves its episodes to the workers left, on the nodes that
still answer (:meth:`_WorkerPool.replace`); a head lost mid-run ends it in one line (:class:`ClusterLost`).
Every row says which node ran it (``node``).
"""

from __future__ import annotations

import gc
import logging
import math
import os
import socket
import sys
import threading
import time
from collections import deque
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Callable, Iterable, Iterator, Sized

from vlmpose_core.errors import VlmposeError
from vlmpose_core.process import MALLOC_ARENAS
from vlmpose_core.bench.runner import (
    BenchConfig,
    GuardedJobs,
    Progress,
    TaskRef,
    append_row,
    error_row,
    first_line,
    limit_scene_loads,
    open_results,
    run_task,
)

INSTALL_HINT = "--executor ray needs Ray, which is not installed; install it with: pip install 'vlmpose[ray]'"
LOOPBACK_ONLY_VAR = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
"""At "0", Ray's single-node mode: its node address, where every server listens, is 127.0.0.1."""
LOCAL_RAY_ENV = {
    "RAY_USAGE_STATS_ENABLED": "0",  # no usage statistics sent anywhere
    LOOPBACK_ONLY_VAR: "0",
    "RAY_DEDUP_LOGS": "0",
    "RAY_worker_niceness": "0",  # Ray's default, 15, starves the episodes behind any other work of the machine
}
"""Environment of a local Ray started by the command (read by Ray when it is imported). Its workers run at
the command's own priority, as the local executor's episodes do."""
SWITCH_INTERVAL_S = 0.001
"""GIL switch interval of a worker process (Python's default: 5 ms). Its episode threads give up the
GIL for every socket read and file write; one waking while another thread computes waits up to this
long to get it back, many times per episode."""
PROBE_SECONDS = 5.0
"""How long ``--ray-address`` has to accept a connection and answer an HTTP/2 greeting before the command
says nothing answers there (:func:`check_cluster_answers`)."""
_HTTP2_HELLO = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes([0, 0, 0, 4, 0, 0, 0, 0, 0])
"""The HTTP/2 connection preface and an empty SETTINGS frame: a gRPC server (Ray's GCS) answers with its SETTINGS."""
HEAD_PROBE_S = 2.0
"""How often, during a run, the driver checks that the cluster's head (its GCS) still answers
(:class:`ClusterLost`); without it a lost head leaves the command silent until Ray ends it a minute later."""
MAX_ATTEMPTS = 2
"""An episode lost with a worker process that died is run once more on a new worker, then recorded as an error."""
NODE_PROBE_S = 1.0
"""How long a node's raylet has to answer, when a worker died, for its node to count as alive
(:func:`node_states`)."""
WORKER_MALLOC_ENV = {"MALLOC_ARENA_MAX": str(MALLOC_ARENAS)}
"""Environment of every worker process (its actors' ``runtime_env``; a value already in the driver's
environment wins). glibc gives each thread that allocates its own heap ("arena"), up to 8 per core; a worker
runs Ray's threads and its episode threads, and the ~120 MB that lifting one 2160x1440 depth image takes for
a few seconds stays spread over those heaps once freed. Two heaps: measured in benchmarks/bench_ray.py."""


def import_ray(*, local: bool = False):
    """The ``ray`` module, or one line saying how to install it.

    local : a local Ray is to be started. :data:`LOCAL_RAY_ENV` goes into the environment first (a value
    the user set wins), since Ray reads it when imported; without it every Ray server listens on the
    machine's network address. A ``ray`` imported earlier is told the same (its import-time setting)."""
    if local:
        for key, value in LOCAL_RAY_ENV.items():
            os.environ.setdefault(key, value)
    try:
        import ray
    except ImportError:
        raise VlmposeError(INSTALL_HINT) from None
    if local and os.environ.get(LOOPBACK_ONLY_VAR) == "0":
        from ray._private import ray_constants

        # the variable's import-time value (Ray reads it where it chooses the node address); a private name
        ray_constants.ENABLE_RAY_CLUSTER = False
    return ray


def local_ray_options(num_cpus: int | None = None) -> dict:
    """``ray.init`` arguments of a private local Ray: its own new instance, no dashboard, quiet."""
    return {
        "address": "local",
        "num_cpus": num_cpus,
        "include_dashboard": False,
        "logging_level": logging.WARNING,
        "log_to_driver": False,
    }


def check_cluster_answers(address: str) -> None:
    """One line (VlmposeError) naming ``address`` when nothing there speaks Ray's protocol (gRPC over
    HTTP/2) within :data:`PROBE_SECONDS`: ``ray.init`` itself retries such an address for ever,
    printing nothing. ``auto`` and an address this cannot read are left to Ray; behind TLS
    (``RAY_USE_TLS``) only the TCP connection is checked."""
    where = _host_port(address)
    if where is None:
        return
    hint = "; start the cluster (ray start --head) or give the address of its head node (host:port)"
    try:
        head = _greeting(where, PROBE_SECONDS)
    except OSError as exc:
        why = (
            f"no answer within {PROBE_SECONDS:g} s"
            if isinstance(exc, TimeoutError)
            else (exc.strerror or type(exc).__name__).lower()
        )
        raise VlmposeError(f"no Ray cluster answers at --ray-address {address} ({why}){hint}") from None
    if head is not None and (len(head) < 9 or head[3] != 0x04):  # a gRPC server's first frame is its SETTINGS
        raise VlmposeError(
            f"what answers at --ray-address {address} is not a Ray cluster (it does not speak "
            f"Ray's gRPC protocol){hint}"
        )


def _greeting(where: tuple[str, int], timeout: float) -> bytes | None:
    """The first frame header (9 bytes, fewer when it closes first) that ``(host, port)`` sends back to
    :data:`_HTTP2_HELLO`, each of the connection and the answer within ``timeout`` seconds; None behind TLS
    (``RAY_USE_TLS``), where only the connection is made. Raises OSError (TimeoutError: no answer)."""
    with socket.create_connection(where, timeout=timeout) as sock:
        if os.environ.get("RAY_USE_TLS", "0").lower() not in ("0", "false", ""):
            return None
        sock.sendall(_HTTP2_HELLO)
        return _receive(sock, 9)


def _answers(where: tuple[str, int], timeout: float) -> bool:
    """Whether the gRPC server at ``(host, port)`` answers a greeting within ``timeout`` (:func:`_greeting`).

    A connection accepted is not enough: the kernel completes connections into a listening socket's queue
    while its process is stopped, or dying (a SIGKILLed process keeps its sockets until its exit is done,
    which under load takes long enough for a driver to learn first that the process's workers died)."""
    try:
        head = _greeting(where, timeout)
    except (OSError, ValueError, TypeError):  # ValueError, TypeError: no address listed
        return False
    return head is None or len(head) == 9


def _host_port(address: str) -> tuple[str, int] | None:
    """(host, port) of a ``host:port``, ``[v6]:port`` or ``ray://host:port`` address; None for others."""
    rest = address.strip()
    rest = rest[len("ray://") :] if rest.startswith("ray://") else rest
    host, sep, port = rest.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        return None
    return host.strip("[]"), int(port)


def _receive(sock: socket.socket, n: int) -> bytes:
    """Up to ``n`` bytes from ``sock`` (fewer when it closes first)."""
    data = b""
    while len(data) < n:
        chunk = sock.recv(n - len(data))
        if not chunk:
            break
        data += chunk
    return data


@contextmanager
def ray_runtime(
    address: str | None = None, *, num_cpus: int | None = None, lost: Callable[[], bool] = lambda: False
) -> Iterator:
    """Connected to Ray inside the block: the cluster at ``address``, or a local Ray started here.

    A Ray this process already joined (``ray.is_initialized()``) is used as it is and left running.
    lost : true once the cluster's head is gone; then nothing is shut down (``ray.shutdown`` would wait on it).
    """
    if address is not None:
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        check_cluster_answers(address)  # ray.init waits for an address that does not answer without end
    ray = import_ray(local=address is None)
    if ray.is_initialized():
        yield ray
        return
    try:
        if address is None:
            ray.init(**local_ray_options(num_cpus))
        else:
            ray.init(address=address, logging_level=logging.WARNING, log_to_driver=False)
    except Exception as exc:  # noqa: BLE001 - Ray raises ConnectionError, ValueError, RuntimeError ...
        why = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        where = f"the Ray cluster at --ray-address {address}" if address else "a local Ray"
        raise VlmposeError(f"could not start or join {where} ({why})") from None
    try:
        yield ray
    finally:
        if lost():
            _forget_lost_cluster(ray)
        else:
            ray.shutdown()


def _forget_lost_cluster(ray) -> None:
    """Leave a cluster whose head is gone without a word to it: Ray's exit hook (``ray.shutdown``) would
    wait on the head, then Ray would end the process a minute later (its GCS reconnect timeout)."""
    import atexit

    from ray._private import worker

    atexit.unregister(worker.shutdown)


class EpisodeWorker:
    """One Ray worker process that runs episodes on its threads (a threaded Ray actor).

    Made once per process: the imports, the EGL context and a first small render (which
    compiles the shaders) happen here, not in every episode.
    """

    def __init__(self, limits=None) -> None:
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        self._stop = threading.Event()  # never set: the driver stops a run by ending the actors
        limit_scene_loads(1)  # the process has one CPU: one scene loading at a time bounds its memory
        if limits is not None:  # every model call of this process asks the one limits actor
            from vlmpose_core.agents import rate_limits

            rate_limits.install(RayLimits(limits))
        import ray

        self.node = ray.get_runtime_context().get_node_id()
        self.warm_up_error = _warm_up()

    def run(self, ref: TaskRef, cfg: BenchConfig, session_dir: str) -> dict | None:
        """The episode's ``results.jsonl`` row (see :func:`vlmpose_core.bench.runner.run_task`), with the
        Ray node that ran it (``node``: its node id). Raises :class:`OutNotShared` when this node does not see
        the run's ``--out`` folder (or the task's folder) that the driver wrote."""
        check_shared(Path(session_dir).parents[2], ref, self.node)
        try:
            row = run_task(ref, cfg, Path(session_dir), self._stop)
        except BaseException as exc:  # pragma: no cover - run_task already catches Exception
            row = error_row(ref, cfg, f"{type(exc).__name__}: {exc}")
        return None if row is None else {**row, "node": self.node}

    def process_id(self) -> int:
        return os.getpid()

    def warm_up_report(self) -> tuple[str, str | None]:
        """(this worker's node id, why it could not prepare (``"on HOST: error"``) or None when it could)."""
        if self.warm_up_error is None:
            return self.node, None
        return self.node, f"on {socket.gethostname()}: {self.warm_up_error}"


class ClusterLost(VlmposeError):
    """The cluster's head stopped answering mid-run: the run ends, its finished rows kept."""


def head_answers(gcs_address: str, timeout: float = 2.0) -> bool:
    """Whether the head's GCS at ``host:port`` answers within ``timeout`` seconds (:func:`_answers`)."""
    where = _host_port(gcs_address)
    return where is None or _answers(where, timeout)


class OutNotShared(VlmposeError):
    """A worker's node does not see the folders the driver wrote (``--out``, the suite): they are not shared."""


NOT_SHARED_HINT = (
    "--out and the suite folder must be one shared folder (NFS, a ReadWriteMany volume) mounted at the "
    "same path on every node; finished rows are kept, run the same command again once it is"
)


def check_shared(out_dir: Path, ref: TaskRef, node: str) -> None:
    """Raise :class:`OutNotShared` unless this node sees the driver's ``results.jsonl`` in ``out_dir`` (opened
    before any episode is sent) and the task's folder: without them its session folder would be written on
    this node's own disk, out of the driver's sight."""
    where = f"the Ray node {node[:12]} on {socket.gethostname()}"
    if not (out_dir / "results.jsonl").is_file():
        raise OutNotShared(f"{where} does not see --out {out_dir} (no results.jsonl there): {NOT_SHARED_HINT}")
    if not ref.problem and not Path(ref.path).exists():
        raise OutNotShared(f"{where} does not see the task folder {ref.path}: {NOT_SHARED_HINT}")


class RayLimits:
    """A :class:`vlmpose_core.agents.rate_limits.Limiter` whose schedule lives in one Ray actor
    (a :class:`~vlmpose_core.agents.rate_limits.LimitBook`) shared by every worker process."""

    def __init__(self, actor) -> None:
        self.actor = actor

    def before_call(self, model: str, tokens: int = 0) -> None:
        import ray

        from vlmpose_core.agents.rate_limits import wait_for_turn

        wait_for_turn(
            lambda: ray.get(self.actor.turn.remote(model, tokens)), lambda: ray.get(self.actor.pause_end.remote(model))
        )

    def after_call(self, model: str, tokens: int | None, reserved: int = 0) -> None:
        if tokens is not None:
            self.actor.settle.remote(model, tokens, reserved)

    def pause(self, model: str, seconds: float) -> None:
        import ray

        ray.get(self.actor.pause.remote(model, seconds))


def _warm_up() -> str | None:
    """Import what an episode needs and create the GL context; returns why it failed (episodes report it too)."""
    try:
        from vlmpose_core.bench.physical import import_backend
        from vlmpose_core.engine.engine import Engine  # noqa: F401

        import_backend()
        from vlmpose_core.render.renderer import Renderer
        from vlmpose_core.scene.io import sample_scene_path, load_scene

        with Renderer(load_scene(sample_scene_path())):  # the EGL context and the shaders' first compile
            pass
        return None
    except Exception as exc:  # noqa: BLE001 - an episode will meet the same error and record it
        return f"{type(exc).__name__}: {exc}"


def worker_env() -> dict[str, str]:
    """The environment variables every worker process starts with (:data:`WORKER_MALLOC_ENV`)."""
    return {key: os.environ.get(key, value) for key, value in WORKER_MALLOC_ENV.items()}


def node_states(ray) -> tuple[dict[str, float], set[str]]:
    """({node id: CPUs} of the cluster's nodes that are alive, ids of the nodes the cluster still lists as alive
    whose raylet does not answer within :data:`NODE_PROBE_S` (:func:`_answers`): dying).

    Ray's own "alive" is not enough: a node killed outright (every process at once, a machine losing power)
    is marked dead only once its health checks have failed (15 s or more by default), while the driver
    learns within about a second that its workers died. Until then Ray would place a new worker there."""
    live, dying = {}, set()
    for node in ray.nodes():
        if not node.get("Alive"):
            continue
        if _answers((node.get("NodeManagerAddress"), node.get("NodeManagerPort")), NODE_PROBE_S):
            live[node["NodeID"]] = node.get("Resources", {}).get("CPU", 0)
        else:
            dying.add(node["NodeID"])
    return live, dying


def worker_layout(concurrency: int, cluster_cpus: float, jobs: int) -> tuple[int, int]:
    """(worker processes, episodes at once in each): one process per CPU at most, ``concurrency`` in all."""
    workers = max(1, min(concurrency, int(cluster_cpus) or 1, jobs))
    return workers, math.ceil(concurrency / workers)


class RayStart:
    """Ray joined (or a local Ray started) and the worker actors created, on a thread of its own.

    The command starts it first thing, so Ray's start-up and the workers' warm-up (imports, the
    GL context) overlap the command's own preparation (generating or listing the tasks); the
    first episode then finds warm workers. The thread lives until :meth:`stop` (a local Ray's
    servers end with the thread that started them), then shuts Ray down while the command
    writes its report; the process waits for it at exit. It also stops when the main thread ends
    (an error before the run), so a failed command never hangs.

    jobs : the most episodes the run can have, when known before the tasks are listed (e.g. ``--tasks``;
        fewer episodes than CPUs: fewer workers). Once the episodes left are counted,
        :func:`run_ray_pool` ends the workers beyond them (:meth:`_WorkerPool.keep`).
    """

    def __init__(
        self,
        address: str | None,
        *,
        concurrency: int,
        jobs: int | None = None,
        num_cpus: int | None = None,
        rpm: float | None = None,
        tpm: float | None = None,
    ) -> None:
        self._ready, self._stop = threading.Event(), threading.Event()
        self._result: tuple | None = None
        self._error: BaseException | None = None
        self._lost = False
        self._thread = threading.Thread(
            target=self._run, name="vlmpose-ray", daemon=False, args=(address, concurrency, jobs, num_cpus, rpm, tpm)
        )
        self._thread.start()

    def _run(self, address, concurrency, jobs, num_cpus, rpm, tpm) -> None:
        try:
            with _quiet_off_main_thread(), ray_runtime(address, num_cpus=num_cpus, lost=lambda: self._lost) as ray:
                workers, per_worker = worker_layout(
                    concurrency, ray.cluster_resources().get("CPU", 1), jobs or concurrency
                )
                limits = None
                if rpm or tpm:
                    from vlmpose_core.agents.rate_limits import LimitBook

                    limits = ray.remote(num_cpus=0)(LimitBook).remote(rpm, tpm)
                self._result = (ray, _WorkerPool(ray, workers, per_worker, limits))
                self._ready.set()
                while not self._stop.wait(0.25) and threading.main_thread().is_alive():
                    pass
                if not self._lost:  # nothing of Ray may be left to collect once it is shut down
                    self._result[1].release()
                    self._result = None
                    gc.collect()
        except BaseException as exc:  # noqa: BLE001 - handed to the caller of wait()
            self._error = exc
        finally:
            self._ready.set()

    def wait(self) -> tuple:
        """(the ``ray`` module, the worker pool) once ready; raises what starting Ray raised."""
        self._ready.wait()
        if self._error is not None:
            raise self._error
        if self._result is None:  # stopped (and Ray shut down) before anyone waited for it
            raise VlmposeError("Ray was shut down before its workers were used")
        return self._result

    def stop(self, *, join: bool = False, lost: bool = False) -> None:
        """Let the thread shut Ray down (a Ray joined by this process before is left running).

        lost : the cluster's head is gone; the thread leaves without ``ray.shutdown`` (it would wait
            on the head), and so does the process at exit."""
        self._lost = lost
        self._stop.set()
        if join:
            self._thread.join()


@contextmanager
def _quiet_off_main_thread() -> Iterator[None]:
    """Without Ray's warning that a driver started off the main thread sets no SIGTERM handler
    (a SIGTERM then ends the command at once; every finished row is already on disk)."""
    log = logging.getLogger("ray._private.worker")

    def keep(record: logging.LogRecord) -> bool:
        return "SIGTERM handler" not in record.getMessage()

    log.addFilter(keep)
    try:
        yield
    finally:
        log.removeFilter(keep)


def run_ray_pool(
    jobs: Iterable[tuple[TaskRef, BenchConfig]],
    out_dir: Path,
    *,
    concurrency: int,
    done_keys: set[tuple[str, str]],
    progress: Progress | None = None,
    address: str | None = None,
    num_cpus: int | None = None,
    rpm: float | None = None,
    tpm: float | None = None,
    on_row: Callable[[dict], None] | None = None,
    n_jobs: int | None = None,
    started: RayStart | None = None,
) -> tuple[int, bool]:
    """Run ``jobs`` on Ray actors, ``concurrency`` at once; append rows to ``results.jsonl``.

    Same contract as :func:`vlmpose_core.bench.runner.run_pool`: returns (rows written,
    interrupted); keys in ``done_keys`` are skipped; Ctrl-C ends the workers, keeps every
    finished row, and the episodes it cut are not recorded (a re-run does them again).
    num_cpus : CPUs of a local Ray started here (default: all of this machine's).
    rpm, tpm : requests / tokens per minute per model, for the whole pool (one Ray actor keeps the schedule).
    jobs are read lazily, one as a worker slot frees up; n_jobs (how many are not done; default:
    ``len(jobs)`` when it has one) caps the number of worker processes (those of ``started`` beyond
    it are ended before the first episode). A job listing that raises ends the run with
    :class:`~vlmpose_core.bench.runner.JobsFailed` once the episodes running have been written.
    started : a :class:`RayStart` begun earlier with these settings (the command's); it is stopped
        here, and Ray shuts down in the background. Without it Ray is started here and is down on return.
    """
    if concurrency < 1:
        raise VlmposeError(f"--concurrency must be at least 1, got {concurrency}")
    out_dir = Path(out_dir).resolve()  # workers may run in another folder (or on another node)
    if n_jobs is None:
        n_jobs = len(jobs) if isinstance(jobs, Sized) else concurrency
    listed = GuardedJobs(
        (replace(r, path=Path(r.path).resolve()), c) for r, c in jobs if (c.name, r.task_id) not in done_keys
    )
    todo = _Todo(listed)
    start, pool = started, None
    written, interrupted, lost = 0, False, False
    try:
        if todo:
            if start is None:
                start = RayStart(
                    address, concurrency=concurrency, jobs=max(1, n_jobs), num_cpus=num_cpus, rpm=rpm, tpm=tpm
                )
            ray, pool = start.wait()
            pool.keep(max(1, n_jobs))  # a RayStart begun before the count: no idle warm workers
            with open_results(out_dir / "results.jsonl") as fh:
                written, interrupted = _drive(ray, pool, todo, out_dir, fh, progress, on_row)
    except ClusterLost:
        lost = True
        raise
    finally:
        if pool is not None and not lost:
            pool.kill_all()  # on a joined cluster, its CPUs are free at once
            pool.release()
        if start is not None:
            start.stop(join=started is None, lost=lost)
    if not interrupted:
        listed.raise_if_failed()
    return written, interrupted


class _Todo:
    """The jobs still to submit: a lazy iterator, and in front of it the episodes to run again."""

    def __init__(self, jobs: Iterable) -> None:
        self.jobs = iter(jobs)
        self.again: deque = deque()

    def appendleft(self, item) -> None:
        self.again.appendleft(item)

    def popleft(self):
        return self.again.popleft() if self.again else next(self.jobs)

    def __bool__(self) -> bool:
        if not self.again:
            nxt = next(self.jobs, None)
            if nxt is None:
                return False
            self.again.append(nxt)
        return True


class _WorkerPool:
    """The actors, how many episodes each has in flight, and replacements for those that die."""

    def __init__(self, ray, workers: int, per_worker: int, limits=None) -> None:
        self.ray = ray
        self.per_worker = per_worker
        self.limits = limits
        self.actor_class = ray.remote(num_cpus=1, max_concurrency=per_worker, runtime_env={"env_vars": worker_env()})(
            EpisodeWorker
        )
        self.actors = [self.actor_class.remote(limits) for _ in range(workers)]
        self.load = [0] * workers
        self.nodes: list[str | None] = [None] * workers  # each actor's node, once its warm-up has answered
        self.gone: set[str] = set()  # nodes found dead or dying: their actors get no more episodes
        self.warm_ups = {actor.warm_up_report.remote(): actor for actor in self.actors}  # answered once ready
        self.warm_up_failures: set[str] = set()

    def say_warm_up(self, obj, stream) -> None:
        """A worker's warm-up answer: a failure not yet told is one line on ``stream`` (the run goes on:
        that worker's episodes meet the same error and each is its error row)."""
        actor = self.warm_ups.pop(obj, None)
        try:
            node, failure = self.ray.get(obj)
        except Exception:  # noqa: BLE001 - the worker died; its episodes say so
            return
        for i, known in enumerate(self.actors):
            if known is actor and actor is not None:
                self.nodes[i] = node
                self.gone.discard(node)  # a worker of it just answered
        if failure and failure not in self.warm_up_failures:
            self.warm_up_failures.add(failure)
            print(
                f"bench: a Ray worker could not prepare its episodes ({failure}); they will end as error rows",
                file=stream,
                flush=True,
            )

    def on_answering_nodes(self) -> list[int]:
        """Indexes of the actors not retired and not on a node found gone."""
        return [i for i, actor in enumerate(self.actors) if actor is not None and self.nodes[i] not in self.gone]

    def usable(self) -> list[int]:
        """Indexes of the actors that may be given episodes: :meth:`on_answering_nodes`, or when every one is
        on a node found gone, all that are not retired (a wrong guess may cost an episode its retry, never
        its row)."""
        return self.on_answering_nodes() or [i for i, actor in enumerate(self.actors) if actor is not None]

    def free_slot(self) -> int | None:
        """Index of the least loaded usable actor with room for one more episode, else None."""
        usable = self.usable()
        i = min(usable, key=self.load.__getitem__, default=None)
        return i if i is not None and self.load[i] < self.per_worker else None

    def replace(self, i: int) -> None:
        """A new worker in place of the dead one at ``i``, unless its node is gone: then the slot is retired
        and the workers on the other nodes take its episodes (a new worker would wait for a CPU for ever, or
        be placed on the dying node and die with the episode's one retry).

        Its node is gone when it no longer answers (:func:`node_states`); so is any node the cluster still
        lists as alive that does not answer when the dead worker's node is not known yet, and the slot is
        retired too when the live nodes have no CPU for a new worker. The last usable slot is always
        replaced: its new worker waits for a CPU (a node that joins)."""
        try:
            self.ray.kill(self.actors[i])
        except Exception:  # noqa: BLE001 - it is gone already
            pass
        live, dying = node_states(self.ray)
        self.gone |= dying | {node for node in self.nodes if node is not None and node not in live}
        node_gone = self.nodes[i] in self.gone if self.nodes[i] is not None else bool(dying)
        others = [k for k in self.on_answering_nodes() if k != i]
        if others and (node_gone or sum(live.values()) < len(others) + 1):
            self.actors[i] = None
            return
        self.actors[i], self.nodes[i] = self.actor_class.remote(self.limits), None
        self.warm_ups[self.actors[i].warm_up_report.remote()] = self.actors[i]

    def keep(self, n: int) -> None:
        """End the actors beyond the first ``n`` (a run with fewer episodes left than workers): each
        holds a CPU, an EGL context and its imports. The ones kept still have slots for ``n`` episodes."""
        for actor in self.actors[n:]:
            try:
                self.ray.kill(actor)
            except Exception:  # noqa: BLE001 - it is gone already
                pass
        kept = {id(actor) for actor in self.actors[:n]}
        self.warm_ups = {obj: actor for obj, actor in self.warm_ups.items() if id(actor) in kept}
        del self.actors[n:], self.load[n:], self.nodes[n:]

    def release(self) -> None:
        """Drop every handle and reference this pool holds into Ray. Done before Ray shuts down: a handle
        garbage-collected after ``ray.shutdown`` makes Ray end the process with status 1 ("the core worker
        has already been shutdown"), which happened now and then at the end of a finished bench."""
        self.actors, self.load, self.nodes, self.warm_ups, self.limits = [], [], [], {}, None

    def kill_all(self) -> None:
        for actor in filter(None, self.actors):
            try:
                self.ray.kill(actor)
            except Exception:  # noqa: BLE001
                pass


def _drive(
    ray,
    pool: _WorkerPool,
    todo: _Todo,
    out_dir: Path,
    fh,
    progress: Progress | None,
    on_row: Callable[[dict], None] | None,
) -> tuple[int, bool]:
    """Keep every actor's slots busy, write each row as it comes back; (rows written, interrupted)."""
    pending: dict = {}  # ObjectRef -> (actor index, actor, ref, cfg)
    attempts: dict[tuple[str, str], int] = {}
    written = 0
    gcs = _gcs_address(ray)
    next_probe = time.monotonic() + HEAD_PROBE_S

    def check_head(now: bool = False) -> None:
        """Raise ClusterLost when the head stopped answering (probed every HEAD_PROBE_S, or ``now``)."""
        nonlocal next_probe
        if not now and time.monotonic() < next_probe:
            return
        if not head_answers(gcs):
            if progress:
                progress.finish()
            raise ClusterLost(
                f"the Ray cluster's head at {gcs} stopped answering mid-run; every finished row is kept "
                f"({written} from this run): run the same command again to resume once the cluster is back"
            )
        next_probe = time.monotonic() + HEAD_PROBE_S

    def submit() -> None:
        while todo:
            i = pool.free_slot()
            if i is None:
                return
            ref, cfg = todo.popleft()
            key = (cfg.name, ref.task_id)
            attempts[key] = attempts.get(key, 0) + 1
            session = out_dir / "sessions" / cfg.name / ref.task_id
            actor = pool.actors[i]
            pending[actor.run.remote(ref, cfg, str(session))] = (i, actor, ref, cfg)
            pool.load[i] += 1

    def write(row: dict | None) -> None:
        nonlocal written
        if row is not None:
            append_row(fh, row, progress, on_row)
            written += 1

    try:
        submit()
        while pending:
            ready, _ = ray.wait([*pending, *pool.warm_ups], num_returns=1, timeout=0.5)
            check_head()
            if not ready:
                if progress:
                    progress.draw()
                continue
            for obj in ready:
                if obj in pool.warm_ups:
                    pool.say_warm_up(obj, progress.note_stream() if progress else sys.stderr)
                    continue
                i, actor, ref, cfg = pending.pop(obj)
                pool.load[i] -= 1
                write(_row_or_retry(ray, obj, pool, i, actor, ref, cfg, attempts, todo, check_head))
            submit()
    except KeyboardInterrupt:
        ready, _ = ray.wait(list(pending), num_returns=len(pending), timeout=0) if pending else ([], [])
        for obj in ready:  # rows that finished while we were stopping are kept too
            pending.pop(obj)
            try:
                write(ray.get(obj))
            except Exception:  # noqa: BLE001 - its worker died; the episode is not recorded
                pass
        pool.kill_all()
        if progress:
            progress.finish()
        return written, True
    if progress:
        progress.finish()
    return written, False


def _gcs_address(ray) -> str:
    """The head's GCS ``host:port`` this driver is connected to ('' when Ray does not say: nothing is probed)."""
    try:
        return ray.get_runtime_context().gcs_address or ""
    except Exception:  # noqa: BLE001 - e.g. a Ray Client (ray://) connection
        return ""


def _row_or_retry(
    ray,
    obj,
    pool: _WorkerPool,
    i: int,
    actor,
    ref: TaskRef,
    cfg: BenchConfig,
    attempts: dict,
    todo: _Todo,
    check_head: Callable[..., None],
) -> dict | None:
    """The finished episode's row; when its worker process died, a new worker and one more attempt.

    check_head(now=True) runs first when a worker died: the head may be what died with it, and making a
    replacement asks the head (which, gone, would hold the command until Ray ends it a minute later)."""
    try:
        return ray.get(obj)
    except ray.exceptions.RayActorError as exc:
        check_head(now=True)
        if pool.actors[i] is actor:  # the first of its episodes to come back replaces it
            pool.replace(i)
        if attempts.get((cfg.name, ref.task_id), 0) < MAX_ATTEMPTS:
            todo.appendleft((ref, cfg))
            return None
        return error_row(ref, cfg, f"the Ray worker running it died twice ({first_line(exc)})")
    except ray.exceptions.RayTaskError as exc:
        if isinstance(exc.cause, OutNotShared):  # every episode sent to that node would be lost the same way
            raise VlmposeError(str(exc.cause)) from None
        return error_row(ref, cfg, f"Ray could not run it ({first_line(exc)})")
    except ray.exceptions.RayError as exc:
        return error_row(ref, cfg, f"Ray could not run it ({first_line(exc)})")
