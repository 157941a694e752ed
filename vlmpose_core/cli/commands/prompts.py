"""`vlmpose prompts`: the prompt lab on recorded steps.

``compare SOURCE... --role ROLE --prompts DIR --model NAME --out DIR``: re-run the steps of ROLE
with the templates of DIR (missing files: the shipped ones) on their recorded inputs and score
the variant against the recorded answers and the task's goal (``compare.jsonl``,
``summary.json``, ``report.md``; resumable). ``list SOURCE...``: the prompt versions the steps
used, with how many steps each answered and how often they were right; ``--show VERSION``
prints the text of one version (stdout; where it was found on stderr).
"""

from __future__ import annotations

import argparse

HELP = "prompt lab: compare a prompt variant on recorded steps (compare), list prompt versions (list)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from vlmpose_core.cli.commands.loop_options import add_model_arguments
    from vlmpose_core.cli.values import path_value, whole_number
    from vlmpose_core.engine.vocab import ROLES

    sub = parser.add_subparsers(dest="prompts_command", metavar="compare|list")
    compare = sub.add_parser("compare", help="re-run the steps of a role with a prompt variant and score it")
    compare.add_argument(
        "sources", nargs="+", type=path_value, metavar="SOURCE", help="session folders or vlmpose bench outputs"
    )
    compare.add_argument("--role", required=True, choices=ROLES, help="the role whose steps are asked again")
    compare.add_argument(
        "--prompts",
        required=True,
        type=path_value,
        metavar="DIR",
        help="folder of <template>.txt files (missing ones: the shipped templates)",
    )
    add_model_arguments(compare)
    compare.add_argument(
        "--concurrency", type=whole_number(1), default=8, metavar="N", help="calls at once (default 8)"
    )
    compare.add_argument("--out", required=True, type=path_value, metavar="DIR", help="output folder (resumable)")
    listing = sub.add_parser("list", help="prompt versions used by the recorded steps, with their scores")
    listing.add_argument(
        "sources", nargs="+", type=path_value, metavar="SOURCE", help="session folders or vlmpose bench outputs"
    )
    listing.add_argument("--show", metavar="VERSION", help="print the text of this template version instead")


def run(args: argparse.Namespace) -> int:
    from vlmpose_core.errors import VlmposeError

    if args.prompts_command == "compare":
        return _compare(args)
    if args.prompts_command == "list" and args.show:
        import sys

        from vlmpose_core.lab.versions import find_template_text, redaction_note

        version = args.show.strip()
        name, text, where = find_template_text(args.sources, version)
        print(f"vlmpose prompts: template '{name}', version {version} (from {where})", file=sys.stderr)
        note = redaction_note(version, text)
        if note:
            print(f"vlmpose prompts: {note}", file=sys.stderr)
        sys.stdout.write(text)
        return 0
    if args.prompts_command == "list":
        from vlmpose_core.lab.versions import list_versions, versions_table

        print(versions_table(list_versions(args.sources)))
        return 0
    raise VlmposeError("give a subcommand: vlmpose prompts compare ... or vlmpose prompts list SOURCE")


def _compare(args: argparse.Namespace) -> int:
    from vlmpose_core.agents.registry import import_litellm_in_background

    import_litellm_in_background(args.model)  # first: litellm loads while the first session is opened
    from pathlib import Path

    from vlmpose_core.cli.commands.loop_options import agent_options
    from vlmpose_core.errors import VlmposeError
    from vlmpose_core.lab.compare import run_compare

    if not Path(args.prompts).expanduser().is_dir():
        raise VlmposeError(f"--prompts {args.prompts} is not a folder; give a folder of <template>.txt files")
    summary = run_compare(
        args.sources,
        role=args.role,
        prompts_dir=Path(args.prompts).expanduser(),
        model=args.model,
        options=agent_options(args),
        out=args.out,
        concurrency=args.concurrency,
    )
    acc = summary["accuracy"]
    agreement = "n/a" if summary["agreement"] is None else f"{summary['agreement']:.1%}"
    scored = (
        "not scored (no truth known)"
        if acc is None
        else f"accuracy {acc['recorded']:.1%} -> {acc['variant']:.1%} on {acc['n']} steps"
    )
    print(
        f"vlmpose prompts: {summary['steps']} {args.role} steps, agreement {agreement}, {scored}; wrote "
        f"{Path(args.out) / 'compare.jsonl'}, summary.json, report.md"
    )
    return 0
