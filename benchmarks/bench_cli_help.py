"""``vlmpose --help`` wall time, median of N fresh subprocesses (target: <= 1.0 s).

Also reports which heavy libraries the help path imported (litellm, openai, open3d,
trimesh, moderngl, viser, scipy, cv2, torch), so a command module that imports one at
top level is easy to find, and the slowest top-level imports (``python -X importtime``).

Usage: ``python benchmarks/bench_cli_help.py [--runs 5]``
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import time

TARGET_S = 1.0
HEAVY = ("litellm", "openai", "open3d", "trimesh", "moderngl", "viser", "scipy", "cv2", "torch", "PIL", "numpy")
PROBE = (
    "import sys\nsys.argv = ['vlmpose', '--help']\ntry:\n    from vlmpose_core.cli.main import main; main()\n"
    "except SystemExit:\n    pass\nprint('HEAVY=' + ','.join(sorted({m.split('.')[0] for m in sys.modules} & set(%r))),"
    " file=sys.stderr)\n" % (HEAVY,)
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args()
    exe = shutil.which("vlmpose") or os.path.join(os.path.dirname(sys.executable), "vlmpose")
    if not os.path.exists(exe):
        raise SystemExit("the vlmpose command is not installed in this environment (pip install -e .)")

    times = []
    for _ in range(args.runs):
        t = time.perf_counter()
        proc = subprocess.run([exe, "--help"], capture_output=True, text=True)
        times.append(time.perf_counter() - t)
        if proc.returncode != 0 or "usage" not in proc.stdout.lower():
            raise SystemExit(f"vlmpose --help failed (exit {proc.returncode}): {proc.stderr.strip()[-500:]}")

    probe = subprocess.run([sys.executable, "-X", "importtime", "-c", PROBE], capture_output=True, text=True)
    heavy = next((line.split("=", 1)[1] for line in probe.stderr.splitlines() if line.startswith("HEAVY=")), "?")
    top = []
    for line in probe.stderr.splitlines():
        if line.startswith("import time:") and "|" in line:
            _, cum, name = line.removeprefix("import time:").split("|")
            if cum.strip().isdigit() and not name.startswith("  "):  # nested imports are indented
                top.append((int(cum), name.strip()))
    top = sorted(top, reverse=True)[:6]

    med = statistics.median(times)
    print(f"vlmpose --help median of {args.runs}: {med:.3f} s (runs: {', '.join(f'{t:.2f}' for t in times)})")
    print(f"target <= {TARGET_S:.1f} s: {med / TARGET_S:.2f}x of target {'OK' if med <= TARGET_S else 'OVER TARGET'}")
    print(f"heavy libraries imported by --help: {heavy or 'none'}")
    print("slowest top-level imports (cumulative): " + ", ".join(f"{name} {us / 1e3:.0f} ms" for us, name in top))


if __name__ == "__main__":
    main()
