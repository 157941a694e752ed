"""Benchmark: `vlmpose --help` (target <= 1 s) and a heuristic `vlmpose run`, against a baseline revision.

Usage: python benchmarks/bench_engine.py [--baseline fadcfeb] [--repeats 5]

Both commands run in fresh processes, in this checkout and in a temporary git worktree of
``--baseline`` (default: the last commit before the event-log engine), interleaved so machine
noise hits both alike. The run is ``vlmpose run --scene sample_scenes/kitchen.glb --model
heuristic --views 4 --size 256`` with a new ``--out`` each time. Prints the medians, the ratio
of ``--help`` to its 1 s target, and the ratio of this checkout's run to the baseline's
(<= 1.0 means no slower).
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HELP_TARGET_S = 1.0
INSTRUCTION = "Put the teacup behind the bowl"


def timed(cmd: list[str], code_dir: Path) -> float:
    env = {**os.environ, "PYTHONPATH": str(code_dir)}
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=code_dir, env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed in {code_dir}:\n{proc.stderr[-2000:]}")
    return seconds


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", default="fadcfeb", help="git revision to compare with (default fadcfeb)")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)

    work = Path(tempfile.mkdtemp(prefix="vlmpose-bench-engine-"))
    base = work / "baseline"
    subprocess.run(
        ["git", "worktree", "add", "--detach", str(base), args.baseline], cwd=ROOT, check=True, capture_output=True
    )
    try:
        trees = {"this checkout": ROOT, f"baseline {args.baseline}": base}
        helps: dict[str, list[float]] = {k: [] for k in trees}
        runs: dict[str, list[float]] = {k: [] for k in trees}
        scene = str(ROOT / "sample_scenes" / "kitchen.glb")
        for i in range(args.repeats):
            for name, tree in trees.items():
                helps[name].append(timed([sys.executable, "-m", "vlmpose_core.cli", "--help"], tree))
                out = work / f"out-{i}-{len(runs[name])}-{name.split()[0]}"
                runs[name].append(
                    timed(
                        [
                            sys.executable,
                            "-m",
                            "vlmpose_core.cli",
                            "run",
                            "--scene",
                            scene,
                            "--instruction",
                            INSTRUCTION,
                            "--model",
                            "heuristic",
                            "--views",
                            "4",
                            "--size",
                            "256",
                            "--out",
                            str(out),
                        ],
                        tree,
                    )
                )
        mine, theirs = (statistics.median(runs[k]) for k in trees)
        help_mine = statistics.median(helps["this checkout"])
        for name in trees:
            print(
                f"{name:>22}: vlmpose --help {statistics.median(helps[name]):.2f} s, "
                f"heuristic run {statistics.median(runs[name]):.2f} s (median of {args.repeats})"
            )
        print(f"vlmpose --help / target {HELP_TARGET_S:.0f} s = {help_mine / HELP_TARGET_S:.2f}")
        print(f"heuristic run, this checkout / baseline = {mine / theirs:.2f}")
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(base)], cwd=ROOT, capture_output=True)
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
