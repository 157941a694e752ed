"""Benchmark: load sample_scenes/kitchen.glb (target <= 1.0 s).

Usage: python benchmarks/bench_scene_load.py [--scene PATH] [--repeats 5]

Prints two medians of ``--repeats`` runs and their ratio to the target:
- first load: in a fresh Python process, from before ``import vlmpose_core.scene.io`` (which
  imports trimesh) to the loaded Scene; interpreter start-up excluded. This is what a
  command pays.
- warm load: repeated ``load_scene`` in one process (what the viewer pays on reload).
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

TARGET_S = 1.0
ROOT = Path(__file__).resolve().parents[1]

_FIRST_LOAD = """
import time, sys
t0 = time.perf_counter()
from vlmpose_core.scene.io import load_scene
scene = load_scene(sys.argv[1])
print(time.perf_counter() - t0, len(scene.objects))
"""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", type=Path, default=ROOT / "sample_scenes" / "kitchen.glb")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)

    first = []
    for _ in range(args.repeats):
        out = subprocess.run(
            [sys.executable, "-c", _FIRST_LOAD, str(args.scene)], capture_output=True, text=True, check=True
        )
        seconds, count = out.stdout.split()
        first.append(float(seconds))

    from vlmpose_core.scene.io import load_scene

    load_scene(args.scene)
    warm = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        load_scene(args.scene)
        warm.append(time.perf_counter() - t0)

    name = args.scene.name
    for label, runs in (("first load (incl. imports)", first), ("warm load", warm)):
        med = statistics.median(runs)
        print(
            f"scene load {name} {label}: median of {len(runs)} = {med:.3f} s; "
            f"target {TARGET_S:.1f} s; ratio {med / TARGET_S:.2f} ({count} objects)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
