"""Concurrency of `vlmpose prompts compare`: 200 recorded evaluator steps against a loopback server
that answers after 1 s.

Target: with ``--concurrency 16`` the comparison finishes within 1.3x of the ideal
``200 x 1 s / 16 = 12.5 s``. The recorded steps: one session on the kitchen scene (a scripted
evaluator saying No for 10 iterations, small renders: 2 views at 128 px), copied 20 times, so
every step carries its own images, memory turns and truth (the heuristic parser's goal checks
and the mesh physical check). The server (``tests/openai_server.py``, real HTTP on 127.0.0.1)
gives every call the same answer after ``--delay`` seconds.

Prints, as medians over ``--repeats`` runs of the `vlmpose prompts compare` command (a fresh
``--out`` each): seconds from the first request to the last answer (the call phase: the lab's
throughput), the whole command's wall seconds (start-up, litellm import, opening the sessions,
reports and the process exit included), the ideal, and both ratios to it; the start-up before the
first request and the time from the last answer to the exit.

The start-up floor, measured in fresh interpreters between the runs: the interpreter alone, the
litellm import alone, and everything the first request needs done one after the other (the
command line's and the lab's imports, the litellm import, opening the first session). The best the
whole command can do is that floor plus the call phase's own floor (``ceil(steps / concurrency)``
rounds of ``--delay``); the last line says whether 1.3x is reachable on this machine at all.

    python benchmarks/bench_lab.py [--steps 200] [--concurrency 16] [--delay 1] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import math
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

NO = json.dumps({"Faithfulness": "No", "Image number": 1, "Reasoning": "scripted"})

FLOOR_STEPS = {
    "interpreter": "",
    "litellm import": "import vlmpose_core.offline, litellm",
    "floor": (
        "import vlmpose_core.cli.main, vlmpose_core.lab.compare, vlmpose_core.agents.vlm, litellm\n"
        "from vlmpose_core.lab.sources import iter_sessions\n"
        "next(iter_sessions([sys.argv[1]]))"
    ),
}
"""What each start-up figure runs in a fresh interpreter; each prints the monotonic clock when done."""


TEARDOWN_EXIT = "import sys\nfrom vlmpose_core.cli.main import main\nsys.exit(main(sys.argv[1:]))"
"""The command as it ended before vlmpose_core/process.py: main() returned to sys.exit."""


def seconds_to(code: str, *argv: str) -> float:
    """Wall seconds from starting a fresh interpreter to the end of ``code`` (its exit not counted)."""
    program = f"import sys, time\n{code}\nprint(time.monotonic())"
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-c", program, *argv], capture_output=True, text=True, check=True)
    return float(proc.stdout.split()[-1]) - t0


def recorded_sessions(folder: Path, steps: int, per_session: int = 10) -> list[Path]:
    """Session folders holding ``steps`` evaluator steps (one recorded session, copied)."""
    from scripted_agent import NO as SCRIPTED_NO, action, scripted_engine
    from vlmpose_core.scene.io import load_scene

    scene = load_scene(ROOT / "sample_scenes" / "kitchen.glb")
    first = folder / "session-00"
    engine, _ = scripted_engine(
        scene,
        {"evaluator": [SCRIPTED_NO], "proposer": [action((0.2, 0, 0))]},
        session_dir=first,
        max_iterations=per_session - 1,
        final_check=True,
    )
    engine.run()
    engine.close()
    copies = [first]
    for i in range(1, -(-steps // per_session)):
        copies.append(Path(shutil.copytree(first, folder / f"session-{i:02d}")))
    return copies


def main() -> int:
    from openai_server import OpenAIServer, Reply

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--concurrency", type=int, default=16)
    parser.add_argument("--delay", type=float, default=1.0, help="server latency per call, seconds")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--with-teardown",
        action="store_true",
        help="also run the command ending with the interpreter's own teardown (main() returned to "
        "sys.exit), interleaved, to show what the prompt exit saves",
    )
    args = parser.parse_args()

    spans, walls, counts, firsts = [], [], [], []
    floors: dict[str, list[float]] = {name: [] for name in FLOOR_STEPS}
    teardown_walls: list[float] = []
    teardown_tails: list[float] = []
    with tempfile.TemporaryDirectory() as tmp:
        sources = recorded_sessions(Path(tmp) / "sources", args.steps)
        prompts = Path(tmp) / "variant"
        prompts.mkdir()
        (prompts / "evaluator.txt").write_text("Be strict.\n" + (ROOT / "static_prompts" / "evaluator.txt").read_text())
        with OpenAIServer(default=Reply(NO, delay=args.delay, usage=(500, 40))) as server:
            for run in range(args.repeats):
                for name, code in FLOOR_STEPS.items():  # interleaved with the runs: the same load
                    floors[name].append(seconds_to(code, str(sources[0])))
                argv = [
                    "prompts",
                    "compare",
                    *map(str, sources),
                    "--role",
                    "evaluator",
                    "--prompts",
                    str(prompts),
                    "--model",
                    "openai/scripted",
                    "--api-base",
                    server.url,
                    "--concurrency",
                    str(args.concurrency),
                ]
                if args.with_teardown:
                    server.reset()
                    out = Path(tmp) / f"teardown-{run}"
                    t0 = time.monotonic()
                    proc = subprocess.run(
                        [sys.executable, "-c", TEARDOWN_EXIT, *argv, "--out", str(out)], capture_output=True, text=True
                    )
                    teardown_walls.append(time.monotonic() - t0)
                    teardown_tails.append(
                        teardown_walls[-1] - (max(r.time for r in server.chat_requests) - t0) - args.delay
                    )
                server.reset()
                out = Path(tmp) / f"out-{run}"
                t0 = time.monotonic()
                proc = subprocess.run(
                    [sys.executable, "-m", "vlmpose_core.cli.main", *argv, "--out", str(out)],
                    capture_output=True,
                    text=True,
                )
                walls.append(time.monotonic() - t0)
                if proc.returncode != 0:
                    print(proc.stderr[-2000:], file=sys.stderr)
                    return 1
                times = [r.time for r in server.chat_requests]
                counts.append(len(times))
                spans.append(max(times) - min(times) + args.delay)
                firsts.append(min(times) - t0)
                summary = json.loads((out / "summary.json").read_text())
    ideal = summary["steps"] * args.delay / args.concurrency
    span, wall, first = statistics.median(spans), statistics.median(walls), statistics.median(firsts)
    runs = lambda values: ", ".join(f"{v:.2f}" for v in values)  # noqa: E731
    verdict = lambda ratio: "meets" if ratio <= 1.3 else "misses"  # noqa: E731
    print(
        f"recorded evaluator steps: {summary['steps']} in {len(sources)} sessions, calls per run: {counts}, "
        f"concurrency: {args.concurrency}, server delay: {args.delay:g} s, runs: {args.repeats}, "
        f"load average at the end: {os.getloadavg()[0]:.1f}"
    )
    print(f"ideal (steps x delay / concurrency): {ideal:.1f} s")
    print(
        f"call phase (first request -> last answer), median: {span:.2f} s (runs: {runs(spans)})   "
        f"ratio to ideal: {span / ideal:.3f}   ({verdict(span / ideal)} the 1.3 target)"
    )
    print(
        f"whole command, median: {wall:.2f} s (runs: {runs(walls)})   ratio to ideal: {wall / ideal:.3f}   "
        f"({verdict(wall / ideal)} the 1.3 target)"
    )
    print(
        f"  start-up before the first request: {first:.2f} s; last answer -> process exit: {wall - first - span:.2f} s"
    )
    if teardown_walls:
        print(
            f"  the same command ending with the interpreter's teardown, median: whole "
            f"{statistics.median(teardown_walls):.2f} s (runs: {runs(teardown_walls)}), last answer -> process exit "
            f"{statistics.median(teardown_tails):.2f} s (runs: {runs(teardown_tails)})"
        )
    floor = {name: statistics.median(values) for name, values in floors.items()}
    print(
        f"start-up floor, median: {floor['floor']:.2f} s (runs: {runs(floors['floor'])}): the imports of the "
        f"command line, the lab and litellm, and the first session opened, one after the other; of it the "
        f"interpreter {floor['interpreter']:.2f} s and the litellm import alone {floor['litellm import']:.2f} s"
    )
    best = floor["floor"] + math.ceil(args.steps / args.concurrency) * args.delay
    print(
        f"best whole command on this machine (floor + {math.ceil(args.steps / args.concurrency)} rounds of "
        f"{args.delay:g} s): {best:.2f} s, ratio {best / ideal:.3f}: 1.3x is "
        f"{'reachable' if best / ideal <= 1.3 else 'out of reach while the litellm import costs what it does'}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
