"""Concurrency of `vlmpose prompts compare`: 200 recorded evaluator steps against a loopback server
that answers after 1 s.

Target (issue 13): with ``--concurrency 16`` the comparison finishes within 1.3x of the ideal
``200 x 1 s / 16 = 12.5 s``. The recorded steps: one session on the kitchen scene (a scripted
evaluator saying No for 10 iterations, small renders: 2 views at 128 px), copied 20 times, so
every step carries its own images, memory turns and truth (the heuristic parser's goal checks
and the mesh physical check). The server (``tests/openai_server.py``, real HTTP on 127.0.0.1)
gives every call the same answer after ``--delay`` seconds.

Prints, as medians over ``--repeats`` runs of the `vlmpose prompts compare` command (a fresh
``--out`` each): seconds from the first request to the last answer (the lab's throughput), the
whole command's wall seconds (start-up, litellm import, opening the sessions, reports included),
the ideal, and both ratios to it.

    python benchmarks/bench_lab.py [--steps 200] [--concurrency 16] [--delay 1] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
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


def recorded_sessions(folder: Path, steps: int, per_session: int = 10) -> list[Path]:
    """Session folders holding ``steps`` evaluator steps (one recorded session, copied)."""
    from scripted_agent import NO as SCRIPTED_NO, action, scripted_engine
    from vlmpose_core.scene.io import load_scene

    scene = load_scene(ROOT / "sample_scenes" / "kitchen.glb")
    first = folder / "session-00"
    engine, _ = scripted_engine(scene, {"evaluator": [SCRIPTED_NO], "proposer": [action((0.2, 0, 0))]},
                                session_dir=first, max_iterations=per_session - 1, final_check=True)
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
    args = parser.parse_args()

    spans, walls, counts, firsts = [], [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        sources = recorded_sessions(Path(tmp) / "sources", args.steps)
        prompts = Path(tmp) / "variant"
        prompts.mkdir()
        (prompts / "evaluator.txt").write_text("Be strict.\n" + (ROOT / "static_prompts" / "evaluator.txt").read_text())
        with OpenAIServer(default=Reply(NO, delay=args.delay, usage=(500, 40))) as server:
            for run in range(args.repeats):
                server.reset()
                cmd = [sys.executable, "-m", "vlmpose_core.cli.main", "prompts", "compare", *map(str, sources),
                       "--role", "evaluator", "--prompts", str(prompts), "--model", "openai/scripted",
                       "--api-base", server.url, "--concurrency", str(args.concurrency),
                       "--out", str(Path(tmp) / f"out-{run}")]
                t0 = time.monotonic()
                proc = subprocess.run(cmd, capture_output=True, text=True)
                walls.append(time.monotonic() - t0)
                if proc.returncode != 0:
                    print(proc.stderr[-2000:], file=sys.stderr)
                    return 1
                times = [r.time for r in server.chat_requests]
                counts.append(len(times))
                spans.append(max(times) - min(times) + args.delay)
                firsts.append(min(times) - t0)
                summary = json.loads((Path(tmp) / f"out-{run}" / "summary.json").read_text())
    ideal = args.steps * args.delay / args.concurrency
    span, wall = statistics.median(spans), statistics.median(walls)
    print(f"recorded evaluator steps: {summary['steps']} in {len(sources)} sessions, calls per run: {counts}, "
          f"concurrency: {args.concurrency}, server delay: {args.delay:g} s, runs: {args.repeats}")
    print(f"ideal (steps x delay / concurrency): {ideal:.1f} s")
    print(f"first request -> last answer, median: {span:.2f} s (runs: {', '.join(f'{s:.2f}' for s in spans)})   "
          f"ratio to ideal: {span / ideal:.3f}   ({'meets' if span / ideal <= 1.3 else 'misses'} the 1.3 target)")
    first = statistics.median(firsts)
    print(f"start-up before the first request, median: {first:.2f} s; after the last answer: "
          f"{wall - first - span:.2f} s")
    print(f"whole command, median: {wall:.2f} s (runs: {', '.join(f'{s:.2f}' for s in walls)})   "
          f"ratio to ideal: {wall / ideal:.3f}   ({'meets' if wall / ideal <= 1.3 else 'misses'} the 1.3 target)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
