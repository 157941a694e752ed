"""`vlmpose evaluate TASK_DIR ...`: score Open6DOR V2 task folders' ``output/result.json``.

Prints one JSON line per task (``task``, ``track``, ``level``, ``position_success``,
``rotation_success``, ``success``, ``rotation_deviation_deg``, ``error``, ``note``) and, on
stderr, the success rate per track. A folder that holds no task is searched recursively
for ``task_config_new5.json``. Criteria and every choice made where the reference
evaluator is ambiguous: ``vlmpose_core/open6dor/evaluate.py``; ``--rules reference`` follows the
reference code there instead (and prints its rates), for comparing with published tables.
"""

from __future__ import annotations

HELP = "score Open6DOR V2 task folders (task_config_new5.json + output/result.json)"


def add_arguments(parser) -> None:
    parser.add_argument(
        "task_dirs", nargs="+", metavar="TASK_DIR", help="Open6DOR V2 task folder(s), or folders containing them"
    )
    parser.add_argument(
        "--track",
        choices=("position", "rotation", "6dof"),
        default=None,
        help="score every folder as this track (default: from the folder path, else the fields)",
    )
    parser.add_argument(
        "--rules",
        choices=("corrected", "reference"),
        default="corrected",
        help="corrected (default): our reading where the reference evaluator is ambiguous; "
        "reference: its behaviour, for comparing with published Open6DOR tables",
    )


def run(args) -> int:
    import json
    import sys
    from pathlib import Path

    from vlmpose_core.open6dor.evaluate import find_task_folders, reference_rates, score_task_folder
    from vlmpose_core.errors import VlmposeError

    folders = []
    for raw in args.task_dirs:
        path = Path(raw)
        if not path.is_dir():
            raise VlmposeError(f"{path} is not a folder; give Open6DOR V2 task folders (with task_config_new5.json)")
        found = find_task_folders(path)
        if not found:
            raise VlmposeError(f"no task_config_new5.json in or under {path}; is this an Open6DOR V2 task folder?")
        folders += found
    totals: dict[str, list[int]] = {}
    lines = []
    for folder in folders:
        line = score_task_folder(folder, track=args.track, rules=args.rules)
        lines.append(line)
        line["path"] = str(folder)
        print(json.dumps(line), flush=True)
        if line["success"] is not None:
            t = totals.setdefault(line["track"], [0, 0])
            t[0] += int(bool(line["success"]))
            t[1] += 1
    if args.rules == "reference":  # the rates as the reference computes and names them
        for track, rates in reference_rates(lines).items():
            print(
                f"{track} (reference rules): " + ", ".join(f"{name} acc {rate:.4f}" for name, rate in rates.items()),
                file=sys.stderr,
            )
        return 0
    for track, (ok, n) in sorted(totals.items()):
        print(f"{track}: {ok}/{n} succeeded ({ok / n:.1%}, corrected rules)", file=sys.stderr)
    return 0
