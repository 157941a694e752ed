"""``vlmpose`` command line: one subcommand per module in ``vlmpose_core.cli.commands``.

Each command module defines ``HELP`` (one line), ``add_arguments(parser)`` and
``run(args) -> int``. Command modules import heavy libraries only inside ``run`` so that
``vlmpose --help`` stays fast. Any :class:`VlmposeError` becomes one line on stderr.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

COMMANDS = ("render", "run", "compare", "bench", "evaluate", "prompts", "doctor")


def build_parser() -> argparse.ArgumentParser:
    from vlmpose_core.cli.values import Parser

    parser = Parser(
        prog="vlmpose",
        description="Text-guided 6D object pose rearrangement with closed-loop VLM agents.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        module = importlib.import_module(f"vlmpose_core.cli.commands.{name}")
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    from vlmpose_core.errors import VlmposeError
    from vlmpose_core.offline import ensure_offline_defaults
    from vlmpose_core.secrets import redact

    ensure_offline_defaults()
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except VlmposeError as exc:
        from vlmpose_core.cli.fields import as_flags

        print(f"vlmpose {args.command}: error: {redact(as_flags(str(exc)))}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"vlmpose {args.command}: stopped by the user; everything finished so far is kept", file=sys.stderr)
        return 130
    except OSError as exc:
        if os.environ.get("VLMPOSE_DEBUG"):
            raise
        print(f"vlmpose {args.command}: error: {redact(str(exc))}", file=sys.stderr)
        return 1


def entry() -> None:
    """The ``vlmpose`` process: :func:`main`, then the exit as soon as its outputs are complete
    (:mod:`vlmpose_core.process`; the interpreter's teardown after litellm takes seconds)."""
    code = main()
    from vlmpose_core.process import exit_process

    exit_process(code)


if __name__ == "__main__":  # pragma: no cover
    entry()
