"""Command-line options shared by `vlmpose run` and `vlmpose bench`: the model and its
connection, the agent's call settings, and the loop settings with the paper's ablations."""

from __future__ import annotations

import argparse

from vlmpose_core.agents import call_options as co
from vlmpose_core.cli.values import checked, finite_float, loop_setting, model_name, not_blank, path_value, url

_text = checked(str, not_blank, what="a value")
AGENT_FLAGS = (  # (flag, dest, agent option, argparse type or choices, metavar, help); bounds: agents/call_options.py
    (
        "--timeout",
        "timeout",
        "timeout",
        checked(finite_float, lambda v: co.positive(v, "--timeout", float, co.MOST_TIMEOUT_S), what="seconds"),
        "SEC",
        "seconds each model call may take in all, connect to last byte (default: the agent's, 120)",
    ),
    (
        "--retries",
        "retries",
        "max_retries",
        checked(int, lambda v: co.count(v, "--retries", co.MOST_RETRIES), what="a whole number"),
        "N",
        "retries on timeouts / 429 / 5xx / connection errors",
    ),
    (
        "--reasks",
        "reasks",
        "max_reasks",
        checked(int, lambda v: co.count(v, "--reasks", co.MOST_REASKS), what="a whole number"),
        "N",
        "re-asks when an answer does not parse",
    ),
    (
        "--retry-backoff",
        "retry_backoff",
        "retry_base_seconds",
        checked(finite_float, lambda v: co.non_negative(v, "--retry-backoff", co.MOST_WAIT_S), what="seconds"),
        "SEC",
        "first wait before a retry, doubled each time (default 1; a server's Retry-After wins, up to 60 s "
        "or 3 x --timeout)",
    ),
    (
        "--image-format",
        "image_format",
        "image_format",
        co.IMAGE_FORMATS,
        "png|jpeg",
        "png or jpeg for images sent to the model",
    ),
    (
        "--jpeg-quality",
        "jpeg_quality",
        "jpeg_quality",
        checked(int, lambda v: co.jpeg_quality(v, "--jpeg-quality"), what="a whole number"),
        "N",
        "JPEG quality 1-100",
    ),
    (
        "--image-policy",
        "image_policy",
        "image_policy",
        co.IMAGE_POLICIES,
        "auto|original",
        "auto (default): images at the size the provider uses, JPEG where PNG would break its limits; "
        "original: as rendered",
    ),
    (
        "--max-images",
        "max_images",
        "max_images",
        checked(int, lambda v: co.positive(v, "--max-images", int), what="a whole number"),
        "N",
        "most images per call (for servers that limit it)",
    ),
    (
        "--max-image-side",
        "max_image_side",
        "max_image_side",
        checked(int, lambda v: co.positive(v, "--max-image-side", int), what="a whole number"),
        "N",
        "downscale images sent to the model to this side",
    ),
    ("--reasoning-effort", "reasoning_effort", "reasoning_effort", _text, "LEVEL", "reasoning effort where supported"),
    (
        "--structured-output",
        "structured_output",
        "structured_output",
        co.STRUCTURED_OUTPUTS,
        "auto|on|off",
        "JSON-schema output: auto (where litellm says the provider has it), on, off",
    ),
    (
        "--cache-dir",
        "cache_dir",
        "cache_dir",
        path_value,
        "DIR",
        "response cache folder (identical requests answered from disk)",
    ),
)


def add_model_arguments(parser: argparse.ArgumentParser) -> None:
    """--model, --api-base, --api-key-env and the agent's call settings."""
    parser.add_argument(
        "--model",
        default="heuristic",
        type=model_name,
        metavar="NAME",
        help="litellm model name, or heuristic / human / replay:<session dir> (default: heuristic)",
    )
    parser.add_argument(
        "--api-base",
        default=None,
        action="append",
        type=url,
        metavar="URL",
        help="OpenAI-compatible server (vLLM, LM Studio); give it several times for a balanced pool with failover",
    )
    parser.add_argument(
        "--router",
        default=None,
        type=path_value,
        metavar="FILE",
        help="litellm Router config (YAML/JSON) with the model's endpoints (instead of --api-base)",
    )
    parser.add_argument(
        "--api-key-env",
        default=None,
        metavar="VAR",
        help="NAME of the environment variable holding the API key (never the key itself)",
    )
    for flag, dest, _opt, kind, metavar, text in AGENT_FLAGS:
        values = {"choices": kind} if isinstance(kind, tuple) else {"type": kind}
        parser.add_argument(flag, dest=dest, default=None, metavar=metavar, help=text, **values)
    parser.add_argument(
        "--no-stream",
        dest="stream",
        action="store_false",
        default=None,
        help="ask each model call for its whole answer at once instead of as a stream (the "
        "recorded answer, tokens and cost are the same; the viewer then shows no partial text)",
    )


LOOP_FLAGS = ("max_iterations", "views", "size", "multiview", "axes", "euler", "memory", "preset", "top_view")
"""The loop settings ``vlmpose run``, ``vlmpose bench`` and the viewer share (``run`` adds the rest)."""


def add_config_arguments(
    parser: argparse.ArgumentParser, names: tuple[str, ...], help: dict[str, str] | None = None
) -> None:
    """One flag per :class:`~vlmpose_core.engine.config.LoopConfig` field in ``names`` (in that order),
    made from the field: its flag (:func:`~vlmpose_core.cli.fields.flag_of`), type, default, bounds and
    help (``help``: a command's own words for a field, before the bounds and default). The value is
    the field's (``dest`` is its name); :func:`loop_config_of` reads them back."""
    from vlmpose_core.cli.fields import as_flags, flag_of
    from vlmpose_core.engine.config import loop_fields

    fields = {f.name: f for f in loop_fields()}
    for name in names:
        spec, default = fields[name].metadata["setting"], fields[name].default
        text, flag = as_flags((help or {}).get(name, spec.help)), flag_of(name)
        if fields[name].type == "bool":
            parser.add_argument(flag, dest=name, action="store_false" if default else "store_true", help=text)
        elif spec.choices is not None:
            parser.add_argument(
                flag, dest=name, choices=spec.choices, default=default, help=f"{text} (default {default})"
            )
        else:
            number = fields[name].type == "int"
            shown = f"{spec.bounds[0]:g}-{spec.bounds[1]:g}, " if spec.bounds and spec.show_bounds else ""
            parser.add_argument(
                flag,
                dest=name,
                type=loop_setting(name, int if number else float),
                default=default,
                metavar=spec.metavar,
                help=f"{text} ({shown}default {default:g})",
            )


def add_loop_arguments(parser: argparse.ArgumentParser) -> None:
    """--max-iterations, --views, --size, the four ablation switches, --preset and --top-view."""
    add_config_arguments(parser, LOOP_FLAGS)


def loop_config_of(args: argparse.Namespace, **changes):
    """The LoopConfig of parsed ``args`` (a field without a flag in ``args`` takes its default), with ``changes``."""
    from vlmpose_core.engine.config import LoopConfig, loop_fields

    values = {f.name: getattr(args, f.name) for f in loop_fields() if hasattr(args, f.name)}
    return LoopConfig(**{**values, **changes})


def agent_options(args: argparse.Namespace) -> dict:
    """Options for ``agents.registry.make_agent`` from the parsed flags (only the ones given).

    Refuses, before anything is written, an ``--api-key-env`` that is not a variable NAME
    and a model name that looks like an API key (the message never repeats the value).
    """
    from pathlib import Path

    from vlmpose_core.errors import VlmposeError
    from vlmpose_core.secrets import check_api_key_env, looks_like_key

    for flag in ("model", "evaluator_model", "proposer_model"):
        if looks_like_key(getattr(args, flag, None)):
            raise VlmposeError(
                f"the value of --{flag.replace('_', '-')} looks like an API key; give a model name "
                "and put the key in an environment variable named by --api-key-env"
            )
    check_api_key_env(args.api_key_env)
    bases = args.api_base or []
    if bases and getattr(args, "router", None):
        raise VlmposeError("give the endpoints either with --api-base or in the --router file, not both")
    options = {
        "api_base": bases[0] if len(bases) == 1 else (bases or None),
        "api_key_env": args.api_key_env,
        "router": str(Path(args.router).expanduser().resolve()) if getattr(args, "router", None) else None,
    }
    for _flag, dest, opt, _typ, _metavar, _text in AGENT_FLAGS:
        options[opt] = getattr(args, dest, None)
    if getattr(args, "stream", None) is False:
        options["stream"] = False
    return {k: v for k, v in options.items() if v is not None}
