"""Concurrency of `vlmpose bench`: 64 tasks against a loopback server that answers after 2 s.

Target: with ``--concurrency 16`` the run finishes within 1.3x of the ideal
``total calls x 2 s / 16``. The server (``tests/openai_server.py``, real HTTP on
127.0.0.1) gives every request the same scripted answer, valid for every role (parsers
ignore unknown keys): view 1, label 1 as the target, "not faithful", a small move. So each
task makes 1 view-choice + 1 target-selection + N evaluator + N proposer calls
(``--max-iterations N``). Renders are small (``--size 128 --views 4``) so the two cores of
this machine are not the bottleneck; the figure measures the harness, not the renderer.

Prints: total calls, wall seconds of the `vlmpose bench` command (suite pre-generated;
this includes a fixed start-up, mostly importing litellm, ~5 s here), seconds from the
first request to the last answer (the harness's throughput), the ideal, and both ratios.

    python benchmarks/bench_concurrency.py [--tasks 64] [--concurrency 16] [--delay 2] [--max-iterations 2]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

UNIVERSAL_ANSWER = json.dumps(
    {
        "Image number": 1,
        "Reasoning": "scripted",
        "Target label": 1,
        "Target object": "object",
        "Related labels": [],
        "Related objects": [],
        "Faithfulness": "No",
        "Translation": [0.1, 0.0, 0.0],
        "Dominant rotation axis": "z",
        "Angle": 5.0,
    }
)


def main() -> int:
    from openai_server import OpenAIServer, Reply

    from vlmpose_core.bench.suite import generate_suite, write_suite

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", type=int, default=64)
    parser.add_argument("--concurrency", type=int, default=16)
    parser.add_argument("--delay", type=float, default=2.0, help="server latency per call, seconds")
    parser.add_argument("--max-iterations", type=int, default=2)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--views", type=int, default=4)
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        suite_dir = Path(tmp) / "suite"
        tasks = generate_suite(args.tasks, seed=0)
        write_suite(tasks, suite_dir, seed=0, tracks=("position", "rotation", "6dof"), up="+z")
        with OpenAIServer(default=Reply(UNIVERSAL_ANSWER, delay=args.delay, usage=(500, 40))) as server:
            cmd = [
                sys.executable,
                "-m",
                "vlmpose_core.cli.main",
                "bench",
                "--suite",
                str(suite_dir),
                "--model",
                "openai/scripted",
                "--api-base",
                server.url,
                "--concurrency",
                str(args.concurrency),
                "--max-iterations",
                str(args.max_iterations),
                "--size",
                str(args.size),
                "--views",
                str(args.views),
                "--out",
                str(Path(tmp) / "out"),
            ]
            t0 = time.monotonic()
            proc = subprocess.run(cmd, capture_output=True, text=True)
            wall = time.monotonic() - t0
            requests = server.chat_requests
        if proc.returncode != 0:
            print(proc.stderr[-2000:], file=sys.stderr)
            return 1
        rows = [json.loads(x) for x in (Path(tmp) / "out" / "results.jsonl").read_text().splitlines() if x.strip()]
    errors = [r for r in rows if r["status"] == "error"]
    calls = len(requests)
    span = (max(r.time for r in requests) - min(r.time for r in requests) + args.delay) if requests else float("nan")
    ideal = calls * args.delay / args.concurrency
    print(
        f"tasks: {len(rows)} (errors: {len(errors)}), model calls: {calls}, concurrency: {args.concurrency}, "
        f"server delay: {args.delay:g} s, renders: {args.views} views at {args.size} px"
    )
    print(f"ideal (calls x delay / concurrency): {ideal:.1f} s")
    print(
        f"first request -> last answer: {span:.1f} s   ratio to ideal: {span / ideal:.3f}   "
        f"({'meets' if span / ideal <= 1.3 else 'misses'} the 1.3 target)"
    )
    if requests:
        first = min(r.time for r in requests) - t0
        print(f"start-up before the first request: {first:.1f} s; after the last answer: {wall - first - span:.1f} s")
    print(
        f"whole `vlmpose bench` command (incl. start-up, scene loading, reports): {wall:.1f} s   "
        f"ratio to ideal: {wall / ideal:.3f}   ({'meets' if wall / ideal <= 1.3 else 'misses'} the 1.3 target)"
    )
    if errors:
        print(f"first error: {errors[0]['error']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
