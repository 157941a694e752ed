"""`vlmpose bench` on the local executor vs Ray, side by side, on this machine.

1. Throughput: ``--tasks`` (256) synthetic tasks against a loopback OpenAI-compatible server
   (``tests/openai_server.py``, real HTTP on 127.0.0.1) answering each call after ``--delay``
   (1 s), at ``--concurrency`` (32). Ideal = calls x delay / concurrency; target: the Ray run
   within 1.3x of it. Each task: evaluate, propose, evaluate (``--oracle-target``,
   ``--max-iterations 1``); renders are small (``--size``/``--views``) so the 2 cores are not
   the bottleneck: the figure is the harness's, not the renderer's.
2. Scheduling overhead: the same tasks with an instant model (delay 0): rows per second.

Both columns run the same command line but ``--executor``; the Ray run starts its own local
Ray (loopback only, no dashboard), and that start-up is inside its wall time. Each
configuration runs ``--repeats`` times; medians are printed, with the spread.

``--nodes 2`` adds a third column to 1. and 2.: the same command joining a Ray cluster of two nodes
started on this machine (``tests/loopback_ray.py``: two ``ray start`` of one CPU each, every server on
127.0.0.1) with ``--ray-address``, and the peak memory (PSS) of each node's processes (raylet, the
head's GCS, its workers) and of the driver. On 2 cores the two nodes share the same cores as one node
does: the figure is the cost of the cluster's machinery (a second raylet, object transfers between
nodes, scheduling across them), not a gain in cores.

3. ``--open6dor N``: peak memory of a run over N Open6DOR V2 task folders made by the project's
   own fixture generator (``tests/open6dor_fixture.py``: ``make_task_folder``; ``--open6dor-size``,
   small by default, 2160x1440 as Isaac renders them), heuristic agent, on each of
   ``--open6dor-executors``: the peak RSS of the ``vlmpose bench`` process itself (its VmHWM), and
   the peak PSS of its whole process tree (Ray's raylet, GCS and workers included) sampled every
   0.25 s, split at that peak into driver, workers and Ray's servers.

    python benchmarks/bench_ray.py [--tasks 256] [--delay 1] [--concurrency 32] [--repeats 3] [--nodes 2]
                                   [--open6dor 2000 [--open6dor-size 2160x1440] [--open6dor-executors local,ray]]

Measured (throughput, 2 repeats, idle machine, 2026-12-16, three runs): calls Ray 1.20x-1.24x,
local 1.50x-1.67x; whole command Ray 1.9x-2.0x (9.4-10.8 s before the first call). Last round,
before the per-process warm-up of open3d, the background image fsync, the mesh-array cache and the
early Ray start: calls Ray 1.31x, local 1.77x.

Measured (``--repeats 1 --nodes 2``, 2026-12-24, load average 7.8-10.8, both cores busy): calls local 1.99x,
Ray one node 1.65x, two nodes 1.85x ideal; whole command 40.0, 45.0, 43.2 s; instant model 7.4, 8.2, 7.3 rows/s;
peak PSS head node 874 MB, second node 709 MB, driver 194 MB RSS.

Measured (``--open6dor 100 --open6dor-size 2160x1440``, 2026-12-16, one session, load average 1.4-23),
before -> after two malloc heaps per process (``MALLOC_ARENA_MAX=2`` for Ray workers, ``mallopt`` for
the local command): Ray tree 2,195 -> 1,544 MB (workers 1,776 -> 1,185, servers ~240, driver ~120 PSS,
227 MB own peak RSS); local 1,378 -> 851 MB RSS. Also tried, not adopted: ``MALLOC_MMAP_THRESHOLD_`` of
1 or 4 MB on top (Ray tree ~1,260-1,290 MB) ran 1.2-2x slower under that load.

Measured (``--open6dor 2000 --open6dor-size 2160x1440``, 2026-12-23, machine shared with other work):
local 810 MB own peak RSS (732 MB PSS), 1,461 s; Ray tree 1,560 MB PSS (driver 122, workers 1,192,
servers 246; driver's own peak RSS 222 MB), 1,444 s; 2,000 rows and result.json files each, no errors.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from bench_concurrency import UNIVERSAL_ANSWER  # noqa: E402 - one answer valid for every role


TWO_NODES = "ray 2 nodes"
"""The column of a run on the two-node loopback cluster (``--nodes 2``)."""


def run_bench(suite: Path, out: Path, server, executor: str, args, cluster=None) -> dict:
    """One `vlmpose bench` command; wall seconds, rows, calls and the first-request -> last-answer span.
    With ``cluster`` (executor ``TWO_NODES``): on it, and the peak PSS of each node's processes (``nodes_mb``)."""
    server.reset()
    cmd = [
        sys.executable,
        "-m",
        "vlmpose_core.cli.main",
        "bench",
        "--suite",
        str(suite),
        "--model",
        "openai/scripted",
        "--api-base",
        server.url,
        "--concurrency",
        str(args.concurrency),
        "--oracle-target",
        "--max-iterations",
        str(args.max_iterations),
        "--size",
        str(args.size),
        "--views",
        str(args.views),
        "--out",
        str(out),
    ]
    env = None
    if cluster is None:
        cmd += ["--executor", executor]
    else:
        from loopback_ray import DRIVER_ENV

        cmd += ["--executor", "ray", "--ray-address", cluster.address]
        env = {**os.environ, **DRIVER_ENV}
    t0, machine0 = time.monotonic(), _machine_busy()
    proc, _, mem = run_measured(cmd, env=env, nodes=cluster.nodes if cluster else ())
    wall = time.monotonic() - t0
    machine1 = _machine_busy()
    busy = (machine1[0] - machine0[0]) / max(1e-9, machine1[1] - machine0[1])  # cores busy, every process
    if proc.returncode != 0:
        raise SystemExit(f"{executor} run failed:\n{proc.stderr[-2000:]}")
    times = [r.time for r in server.chat_requests]
    rows = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines() if x.strip()]
    delay = server.default.delay
    return {
        "wall": wall,
        "rows": len(rows),
        "errors": sum(r["status"] == "error" for r in rows),
        "calls": len(times),
        "span": max(times) - min(times) + delay,
        "startup": min(times) - t0,
        "busy": busy,
        "nodes_mb": mem["nodes"],
        "driver_mb": mem["driver"],
    }


def _machine_busy() -> tuple[float, float]:
    """(busy CPU seconds of the whole machine, elapsed seconds x cores) from /proc/stat: how loaded the machine
    was during a run, this benchmark and everything else on it."""
    fields = [float(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    tick = os.sysconf("SC_CLK_TCK")
    idle = fields[3] + fields[4]
    return (sum(fields) - idle) / tick, sum(fields) / tick / os.cpu_count()


def median_and_spread(values: list[float]) -> str:
    med = statistics.median(values)
    return f"{med:7.1f}" + (f" ({min(values):.1f}-{max(values):.1f})" if len(values) > 1 else "")


def executors(cluster) -> dict[str, list[dict]]:
    """The columns: local, ray (the command's own one-node local Ray), and the two-node cluster's if given."""
    return {"local": [], "ray": [], **({TWO_NODES: []} if cluster else {})}


def run_all(results: dict, suite: Path, tmp: Path, server, args, cluster, tag: str) -> None:
    for k in range(args.repeats):
        for executor in results:
            results[executor].append(
                run_bench(
                    suite,
                    tmp / f"{tag}-{executor.replace(' ', '-')}-{k}",
                    server,
                    executor,
                    args,
                    cluster if executor == TWO_NODES else None,
                )
            )


def print_memory(runs: list[dict]) -> None:
    """Peak PSS of each node's processes and the driver's own peak RSS, medians of the runs on the cluster."""
    per_node = [statistics.median(r["nodes_mb"][k] for r in runs) for k in range(len(runs[0]["nodes_mb"]))]
    print(
        f"{TWO_NODES}: peak memory (PSS of each node's processes) head {per_node[0]:.0f} MB, "
        + ", ".join(f"node {k + 1} {mb:.0f} MB" for k, mb in enumerate(per_node[1:], 1))
        + f"; driver's own peak RSS {statistics.median(r['driver_mb'] for r in runs):.0f} MB"
    )


def throughput(args, suite: Path, tmp: Path, cluster=None) -> None:
    from openai_server import OpenAIServer, Reply

    print(
        f"== throughput: {args.tasks} tasks, loopback model {args.delay:g} s per call, concurrency {args.concurrency}, "
        f"{args.views} views at {args.size} px, {args.repeats} repeat(s)"
    )
    results = executors(cluster)
    with OpenAIServer(default=Reply(UNIVERSAL_ANSWER, delay=args.delay, usage=(500, 40))) as server:
        run_all(results, suite, tmp, server, args, cluster, "thr")
    print(
        f"{'executor':11} {'calls':>6} {'ideal s':>8} {'span s (first call -> last answer)':>36} {'ratio':>6} "
        f"{'wall s (whole command)':>24} {'ratio':>6} {'start-up s':>10} {'machine cores busy':>18}"
    )
    for executor, runs in results.items():
        calls = statistics.median(r["calls"] for r in runs)
        ideal = calls * args.delay / args.concurrency
        span = statistics.median(r["span"] for r in runs)
        wall = statistics.median(r["wall"] for r in runs)
        errors = sum(r["errors"] for r in runs)
        print(
            f"{executor:11} {calls:6.0f} {ideal:8.1f} {median_and_spread([r['span'] for r in runs]):>36} "
            f"{span / ideal:6.3f} {median_and_spread([r['wall'] for r in runs]):>24} {wall / ideal:6.3f} "
            f"{statistics.median(r['startup'] for r in runs):10.1f} "
            f"{statistics.median(r['busy'] for r in runs):12.2f} of {os.cpu_count()}"
            + (f"  errors: {errors}" if errors else "")
        )
        if executor != "local":
            verdict = "meets" if wall / ideal <= 1.3 else ("meets (span only)" if span / ideal <= 1.3 else "misses")
            print(
                f"{executor}: whole command {wall / ideal:.3f}x ideal, calls {span / ideal:.3f}x ideal: {verdict} the "
                "1.3x target"
            )
    if cluster:
        print_memory(results[TWO_NODES])


def overhead(args, suite: Path, tmp: Path, cluster=None) -> None:
    from openai_server import OpenAIServer, Reply

    print(
        f"\n== scheduling overhead: the same {args.tasks} tasks, instant model (delay 0), concurrency {args.concurrency}"
    )
    results = executors(cluster)
    with OpenAIServer(default=Reply(UNIVERSAL_ANSWER, delay=0.0, usage=(500, 40))) as server:
        run_all(results, suite, tmp, server, args, cluster, "ovh")
    print(f"{'executor':11} {'rows/s (first call -> last answer)':>36} {'rows/s (whole command)':>24} {'wall s':>16}")
    rates = {}
    for executor, runs in results.items():
        span_rate = [r["rows"] / r["span"] for r in runs]
        wall_rate = [r["rows"] / r["wall"] for r in runs]
        rates[executor] = statistics.median(span_rate)
        print(
            f"{executor:11} {statistics.median(span_rate):36.1f} {statistics.median(wall_rate):24.1f} "
            f"{median_and_spread([r['wall'] for r in runs]):>16}"
        )
    print(
        f"ray / local rows per second: {rates['ray'] / rates['local']:.2f}"
        + (f"; {TWO_NODES} / ray: {rates[TWO_NODES] / rates['ray']:.2f}" if cluster else "")
    )
    if cluster:
        print_memory(results[TWO_NODES])


def make_open6dor_folders(n: int, root: Path, *, distinct: int = 40, size: tuple[int, int] = (360, 240)) -> None:
    """n Open6DOR V2 folders: ``distinct`` rendered by make_task_folder, the rest hard links of them (disk stays small)."""
    from open6dor_fixture import make_task_folder
    from vlmpose_core.scene.assets import Placement, tabletop_scene

    t0 = time.monotonic()
    layouts = [
        ("left", ("mug", "box")),
        ("right", ("bowl", "can")),
        ("front", ("bottle", "plate")),
        ("behind", ("teacup", "box")),
    ]
    made = []
    for i in range(n):
        tag, (target, ref) = layouts[i % len(layouts)]
        folder = root / "task_refine_pos" / tag / f"Place_the_{target}_{tag}_of_the_{ref}_{i:05d}"
        if i < distinct:  # rendered by the generator; the rest are links to these (rendering 2,000 takes minutes)
            scene = tabletop_scene([Placement(target, 0.15, 0.0 + 0.01 * (i % 5)), Placement(ref, -0.15, 0.05)])
            made.append(make_task_folder(folder, scene, target=target, references=[ref], position_tag=tag, size=size))
        else:
            shutil.copytree(made[i % distinct], folder, copy_function=os.link)
    files = [p for p in root.rglob("*") if p.is_file()]
    print(
        f"generated in {time.monotonic() - t0:.0f} s: {sum(1 for _ in root.rglob('task_config_new5.json'))} folders, "
        f"{sum(p.stat().st_size for p in files) / 1e6:.0f} MB of files as the loader reads them "
        f"({sum(p.stat().st_size for p in made[0].iterdir()) / 1e6:.1f} MB a folder)"
    )


def _tree(pid: int) -> set[int]:
    """pid and every process below it (Ray's raylet, GCS and workers of a local Ray are)."""
    from proc_tree import descendants

    return {pid} | descendants(pid)


def _proc_mb(path: str, field: str) -> float:
    """A ``field:  N kB`` line of a /proc file, MB (0 when the process is gone)."""
    try:
        for line in Path(path).read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def _pss_mb(pid: int) -> float:
    """Proportional set size (shared pages split between their users) of one process, MB."""
    return _proc_mb(f"/proc/{pid}/smaps_rollup", "Pss")


def _role(pid: int, driver: int) -> str:
    """Which part of a run a process is: the bench command itself, a Ray worker, or one of Ray's servers."""
    if pid == driver:
        return "driver"
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0].decode(errors="replace")
    except OSError:
        return "servers"
    return "workers" if cmdline.startswith("ray::") or "default_worker.py" in cmdline else "servers"


def _own_peak_mb(pid: int) -> float:
    """VmHWM of one living process (its own peak resident set, not its children's), MB."""
    return _proc_mb(f"/proc/{pid}/status", "VmHWM")


def run_measured(cmd: list[str], env: dict | None = None, nodes=()) -> tuple[subprocess.CompletedProcess, float, dict]:
    """(finished process, wall s, memory): memory has ``tree`` (peak PSS MB of the whole process tree,
    sampled each 0.25 s), ``at_peak`` (that PSS split by role: driver, workers, servers), ``driver``
    (the bench process's own peak RSS, its VmHWM; ``wait4``'s ru_maxrss would be the largest of it and
    every descendant it reaped, Ray's servers and workers included) and ``nodes`` (the peak PSS MB of
    each of ``nodes``' process trees, :class:`loopback_ray.Node`, sampled alike)."""
    import threading

    t0 = time.monotonic()
    logs = tempfile.TemporaryFile("w+"), tempfile.TemporaryFile("w+")  # files: a full pipe would stall the run
    proc = subprocess.Popen(cmd, stdout=logs[0], stderr=logs[1], text=True, env=env)
    mem = {"tree": 0.0, "at_peak": {}, "driver": 0.0, "nodes": [0.0] * len(nodes)}
    done = threading.Event()

    def sample() -> None:
        while not done.wait(0.25):
            for k, node in enumerate(nodes):
                mem["nodes"][k] = max(mem["nodes"][k], sum(_pss_mb(p) for p in node.pids()))
            split: dict[str, float] = {"driver": 0.0, "workers": 0.0, "servers": 0.0}
            for p in _tree(proc.pid):
                split[_role(p, proc.pid)] += _pss_mb(p)
            if sum(split.values()) > mem["tree"]:
                mem["tree"], mem["at_peak"] = sum(split.values()), split
            mem["driver"] = max(mem["driver"], _own_peak_mb(proc.pid))

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    _, status, _usage = os.wait4(proc.pid, 0)
    done.set()
    sampler.join()
    wall = time.monotonic() - t0
    stdout, stderr = [(f.seek(0), f.read(), f.close())[1] for f in logs]
    done_proc = subprocess.CompletedProcess(cmd, os.waitstatus_to_exitcode(status), stdout, stderr)
    return done_proc, wall, mem


def open6dor_memory(n: int, tmp: Path, *, executors: list[str], size: tuple[int, int], concurrency: int) -> None:
    """Peak memory of `vlmpose bench --suite DIR` over n Open6DOR folders from the fixture generator."""
    print(
        f"\n== Open6DOR at size: {n} task folders at {size[0]}x{size[1]} (40 rendered by make_task_folder, "
        f"the rest hard links), heuristic, --concurrency {concurrency}, executors {', '.join(executors)}"
    )
    root = tmp / f"open6dor-{size[0]}x{size[1]}"
    make_open6dor_folders(n, root, size=size)
    for executor in executors:
        out = tmp / f"o6-out-{executor}-{size[0]}"
        cmd = [
            sys.executable,
            "-m",
            "vlmpose_core.cli.main",
            "bench",
            "--suite",
            str(root),
            "--model",
            "heuristic",
            "--size",
            "64",
            "--views",
            "2",
            "--oracle-target",
            "--max-iterations",
            "1",
            "--concurrency",
            str(concurrency),
            "--executor",
            executor,
            "--out",
            str(out),
        ]
        proc, wall, mem = run_measured(cmd)
        tree_mb = mem["tree"]
        if proc.returncode != 0:
            raise SystemExit(f"open6dor {executor} run failed:\n{proc.stderr[-2000:]}")
        rows = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines() if x.strip()]
        results = sum(1 for _ in out.rglob("output/result.json"))
        print(
            f"{executor}: rows {len(rows)} (errors {sum(r['status'] == 'error' for r in rows)}), output/result.json "
            f"written: {results}, wall {wall:.0f} s ({len(rows) / wall:.1f} rows/s); peak RSS of the bench process "
            f"itself {mem['driver']:.0f} MB; peak PSS of its whole process tree {tree_mb:.0f} MB (target: under "
            f"2048 MB: {'meets' if tree_mb < 2048 else 'misses'} it), at that peak "
            + ", ".join(f"{k} {v:.0f}" for k, v in mem["at_peak"].items() if v)
            + " MB"
        )


def main() -> int:
    from vlmpose_core.bench.suite import generate_suite, write_suite

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", type=int, default=256)
    parser.add_argument("--concurrency", type=int, default=32)
    parser.add_argument("--delay", type=float, default=1.0, help="loopback model latency per call, seconds")
    parser.add_argument("--max-iterations", type=int, default=1, help="each task: (evaluate, propose) x N")
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--views", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--nodes",
        type=int,
        default=1,
        choices=(1, 2),
        help="2: also on a two-node Ray cluster started on this machine (loopback)",
    )
    parser.add_argument("--skip-throughput", action="store_true")
    parser.add_argument("--skip-overhead", action="store_true")
    parser.add_argument("--open6dor", type=int, default=0, metavar="N", help="also measure an N-folder Open6DOR run")
    parser.add_argument("--open6dor-size", default="360x240", metavar="WxH", help="its images (Isaac: 2160x1440)")
    parser.add_argument("--open6dor-executors", default="local,ray", metavar="LIST")
    parser.add_argument("--open6dor-concurrency", type=int, default=8)
    args = parser.parse_args()

    print(f"load average before: {' '.join(Path('/proc/loadavg').read_text().split()[:3])}")
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        cluster = None
        try:
            if args.nodes == 2 and not (args.skip_throughput and args.skip_overhead):
                from loopback_ray import LoopbackCluster

                (tmp / "cluster").mkdir()
                cluster = LoopbackCluster(tmp / "cluster", Path(sys.executable))
            if not args.skip_throughput:
                suite = tmp / "suite"
                write_suite(
                    generate_suite(args.tasks, seed=0), suite, seed=0, tracks=("position", "rotation", "6dof"), up="+z"
                )
                throughput(args, suite, tmp, cluster)
            if not args.skip_overhead:
                if args.skip_throughput:
                    suite = tmp / "suite"
                    write_suite(
                        generate_suite(args.tasks, seed=0),
                        suite,
                        seed=0,
                        tracks=("position", "rotation", "6dof"),
                        up="+z",
                    )
                overhead(args, suite, tmp, cluster)
        finally:
            if cluster is not None:
                cluster.stop()
        if args.open6dor:
            width, height = (int(x) for x in args.open6dor_size.lower().split("x"))
            open6dor_memory(
                args.open6dor,
                tmp,
                executors=args.open6dor_executors.split(","),
                size=(width, height),
                concurrency=args.open6dor_concurrency,
            )
    print(f"load average after: {' '.join(Path('/proc/loadavg').read_text().split()[:3])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
