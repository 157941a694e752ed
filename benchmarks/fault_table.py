"""Run the fault-injection suite (tests/test_faults.py) and print its table of cases survived.

docs/reliability.md quotes this table. A case marked xfail (a known failure not yet fixed)
shows as "expected failure" until its mark is removed.

Usage: ``python benchmarks/fault_table.py [--out fault_table.md]``
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="also keep the Markdown table here")
    args = ap.parse_args()
    table = Path(args.out).resolve() if args.out else Path(tempfile.mkdtemp()) / "fault_table.md"
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:warnings", "tests/test_faults.py"],
                          cwd=ROOT, env={**os.environ, "VLMPOSE_FAULT_TABLE": str(table)},
                          capture_output=True, text=True)
    seconds = time.monotonic() - t0
    if not table.is_file():
        print(proc.stdout[-3000:] + proc.stderr[-3000:], file=sys.stderr)
        return 1
    print(table.read_text(), end="")
    print(f"\nsuite: {proc.stdout.strip().splitlines()[-1]} (wall {seconds:.0f} s)")
    return proc.returncode


if __name__ == "__main__":
    sys.exit(main())
