"""`vlmpose compare SESSION_A SESSION_B`: two sessions side by side, one row per iteration.

Each row holds, for A and for B, the evaluator's verdict, the geometric truth of the scene it judged
(``yes``, or ``no`` with the first failing constraint and its measurements; recorded on the step, or
computed for a session recorded before truth was kept), the action applied, the tokens and the
seconds of the iteration's model calls. Row 0 is selection (the target chosen). The first iteration
where the two differ in verdict, truth or action (actions within the prompt lab's tolerances agree),
or where one run has an iteration the other has not, is marked ``>>``. Each session's current
branch is read; nothing is written.
"""

from __future__ import annotations

from vlmpose_core.lab.alignment import AlignedRow, align, divergence_words, iteration_cells, iterations_of

HELP = "compare two sessions iteration by iteration (verdict, truth, action, tokens, time)"


def add_arguments(parser) -> None:
    parser.add_argument("sessions", nargs=2, metavar="SESSION", help="two session folders (vlmpose run --out DIR)")


def _cell(text: str) -> str:
    return " ".join(str(text).split()).replace("|", "/")


def compare_table(a, b) -> tuple[list[str], AlignedRow | None]:
    """The markdown table rows and the first divergence (None: the runs agree)
    (``a``, ``b``: :func:`vlmpose_core.lab.alignment.iterations_of` of each run)."""
    lines = [
        "| | it | A verdict | A truth | A action | A tokens | A s | B verdict | B truth | B action | B tokens | B s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    rows, first = align(a, b)
    for row in rows:
        cells = iteration_cells(row.a) + iteration_cells(row.b)
        mark = ">>" if row.first else ""
        lines.append(
            f"| {mark} | {'sel' if row.number == 0 else row.number} | " + " | ".join(_cell(c) for c in cells) + " |"
        )
    return lines, first


def run(args) -> int:
    from vlmpose_core.lab.sources import session_folders
    from vlmpose_core.agents.registry import Engine
    from vlmpose_core.errors import VlmposeError

    engines = []
    try:
        for folder in args.sessions:
            folders, bench = session_folders(folder)
            if bench is not None:
                raise VlmposeError(f"{folder} is a bench output; give one session folder (e.g. {folders[0]})")
            engines.append(Engine.open(folders[0]))
        lines = []
        for name, folder, engine in zip("AB", args.sessions, engines):
            result = engine.result()
            lines.append(
                f"{name} = `{folder}`: {engine.instruction!r}, model {result.model}, status {result.status}, "
                f"failure {result.failure or 'none'}"
            )
        table, first = compare_table(iterations_of(engines[0]), iterations_of(engines[1]))
        lines += ["", *table, ""]
        lines.append(divergence_words(first, " (>>)"))
        print("\n".join(lines))
        return 0
    finally:
        for engine in engines:
            engine.close()
