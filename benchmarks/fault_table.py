"""Run the fault-injection suite or the hostile-input suite and print its table of cases held.

``--suite faults`` (the default) runs tests/test_faults.py; ``--suite hostile`` runs
tests/test_hostile_*.py (sessions from elsewhere, hostile servers, bad command-line values).
docs/reliability.md quotes both tables. A case marked xfail (a known failure not yet fixed)
shows as "expected failure" until its mark is removed.

Usage: ``python benchmarks/fault_table.py [--suite faults|hostile] [--out table.md]``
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
SUITES = {  # suite -> (its test files, the variable tests/fault_table.py writes its table to)
    "faults": (["tests/test_faults.py"], "VLMPOSE_FAULT_TABLE"),
    "hostile": (
        sorted(str(p.relative_to(ROOT)) for p in (ROOT / "tests").glob("test_hostile_*.py")),
        "VLMPOSE_HOSTILE_TABLE",
    ),
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", choices=sorted(SUITES), default="faults", help="which table (default: faults)")
    ap.add_argument("--out", default=None, help="also keep the Markdown table here")
    args = ap.parse_args()
    files, variable = SUITES[args.suite]
    table = Path(args.out).resolve() if args.out else Path(tempfile.mkdtemp()) / f"{args.suite}_table.md"
    t0 = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:warnings", *files],
        cwd=ROOT,
        env={**os.environ, variable: str(table)},
        capture_output=True,
        text=True,
    )
    seconds = time.monotonic() - t0
    if not table.is_file():
        print(proc.stdout[-3000:] + proc.stderr[-3000:], file=sys.stderr)
        return 1
    print(table.read_text(), end="")
    print(f"\nsuite: {proc.stdout.strip().splitlines()[-1]} (wall {seconds:.0f} s)")
    return proc.returncode


if __name__ == "__main__":
    sys.exit(main())
