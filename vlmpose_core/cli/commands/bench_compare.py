"""`vlmpose bench compare RUN_A RUN_B [--rules R] [--out DIR]`: the paired comparison of two benchmark runs.

Prints the markdown of :mod:`vlmpose_core.bench.compare`; with ``--out`` also writes
``compare.json`` and ``compare.md`` there. Runs scored with different ``--rules`` are refused unless
``--rules`` says which to read both under. Reached through `vlmpose bench` (its positional words).
"""

from __future__ import annotations

import argparse


def run_bench_compare(args: argparse.Namespace) -> int:
    from vlmpose_core.bench.compare import compare_markdown, compare_runs, write_comparison
    from vlmpose_core.errors import VlmposeError

    words = list(args.compare_runs)
    if len(words) != 3 or words[0] != "compare":
        raise VlmposeError(
            f"to compare two runs: vlmpose bench compare RUN_A RUN_B [--rules R] [--out DIR]; got '{' '.join(words)}'"
        )
    result = compare_runs(words[1], words[2], rules=args.rules)
    print(compare_markdown(result), end="")
    if args.out:
        json_path, md_path = write_comparison(result, args.out)
        print(f"vlmpose bench compare: wrote {json_path} and {md_path}")
    return 0
