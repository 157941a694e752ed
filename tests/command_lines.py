"""Command lines the tests give ``vlmpose run``, built from named pieces.

Written out, each would be a literal list the formatter lays out one argument per line: twenty-line lists
that differ in a value or two.
"""

from __future__ import annotations

from pathlib import Path

SMALL_VIEWS = ("--views", "2", "--size", "64")
"""Two views of 64 px: the smallest renders in which the kitchen's objects still show."""
MUG_BY_PLATE = ("--target", "mug", "--related", "plate")
TEACUP_BY_BOWL = ("--target", "teacup", "--related", "bowl")


def run_argv(scene: Path | str, instruction: str, out: Path | str, *flags: str) -> list[str]:
    """``run --scene SCENE --instruction INSTRUCTION FLAGS... --out OUT`` (argv after ``vlmpose``)."""
    return ["run", "--scene", str(scene), "--instruction", instruction, *flags, "--out", str(out)]


KITCHEN = Path(__file__).resolve().parents[1] / "sample_scenes" / "kitchen.glb"


def one_heuristic_iteration(out: Path) -> Path:
    """``out``: a finished session of one heuristic iteration on the kitchen (the mug right of the plate)."""
    from vlmpose_core.cli.main import main

    argv = run_argv(KITCHEN, "put the mug to the right of the plate", out, "--model", "heuristic", "--target", "mug")
    assert main([*argv, *SMALL_VIEWS, "--max-iterations", "1"]) == 0
    return out
