"""Viewer start-up time: from process start to the HTTP port answering, for kitchen.glb.

Target: ready to serve <= 3 s after launch. Prints each run, the median and
the ratio median / target (below 1.0 meets it).

    python benchmarks/bench_viewer_start.py [--runs 5] [--scene sample_scenes/kitchen.glb]
"""

from __future__ import annotations

import argparse
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path

TARGET_S = 3.0
ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def one_run(scene: Path, timeout: float = 30.0) -> float:
    port = free_port()
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [
            sys.executable,
            "-m",
            "vlmpose_viewer.main",
            "--scene",
            str(scene),
            "--port",
            str(port),
            "--session",
            str(Path(tmp) / "session"),
        ]
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            while True:
                if proc.poll() is not None:
                    raise SystemExit(f"viewer exited early: {proc.stderr.read().decode(errors='replace')[-500:]}")
                try:
                    with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=0.5) as resp:
                        if resp.status == 200:
                            return time.perf_counter() - t0
                except urllib.error.HTTPError:  # the page without the launch's token: answered all the same
                    return time.perf_counter() - t0
                except OSError:
                    pass
                if time.perf_counter() - t0 > timeout:
                    raise SystemExit(f"viewer did not answer within {timeout:g} s")
                time.sleep(0.02)
        finally:
            proc.terminate()
            try:
                proc.wait(5)
            except subprocess.TimeoutExpired:
                proc.kill()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--scene", type=Path, default=ROOT / "sample_scenes" / "kitchen.glb")
    args = parser.parse_args()
    times = []
    for i in range(args.runs):
        t = one_run(args.scene)
        times.append(t)
        print(f"run {i + 1}: {t:.2f} s")
    med = statistics.median(times)
    print(
        f"viewer start (process start -> HTTP 200), {args.scene.name}: median {med:.2f} s over {args.runs} runs; "
        f"target {TARGET_S:.1f} s; ratio {med / TARGET_S:.2f}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
