"""Command-line options shared by `vlmpose run` and `vlmpose bench`: the model and its
connection, the agent's call settings, and the loop settings with the paper's ablations."""

from __future__ import annotations

import argparse

AGENT_FLAGS = (  # (flag, dest, agent option, type, metavar, help)
    ("--timeout", "timeout", "timeout", float, "SEC", "seconds per model call (default: the agent's, 120)"),
    ("--retries", "retries", "max_retries", int, "N", "retries on timeouts / 429 / 5xx / connection errors"),
    ("--reasks", "reasks", "max_reasks", int, "N", "re-asks when an answer does not parse"),
    ("--retry-backoff", "retry_backoff", "retry_base_seconds", float, "SEC",
     "first wait before a retry, doubled each time (default 1; a server's Retry-After wins)"),
    ("--image-format", "image_format", "image_format", str, "png|jpeg", "png or jpeg for images sent to the model"),
    ("--jpeg-quality", "jpeg_quality", "jpeg_quality", int, "N", "JPEG quality 1-100"),
    ("--image-policy", "image_policy", "image_policy", str, "auto|original",
     "auto (default): images at the size the provider uses, JPEG where PNG would break its limits; "
     "original: as rendered"),
    ("--max-images", "max_images", "max_images", int, "N", "most images per call (for servers that limit it)"),
    ("--max-image-side", "max_image_side", "max_image_side", int, "N", "downscale images sent to the model to this side"),
    ("--reasoning-effort", "reasoning_effort", "reasoning_effort", str, "LEVEL", "reasoning effort where supported"),
    ("--structured-output", "structured_output", "structured_output", str, "auto|on|off",
     "JSON-schema output: auto (where litellm says the provider has it), on, off"),
    ("--cache-dir", "cache_dir", "cache_dir", str, "DIR", "response cache folder (identical requests answered from disk)"),
)


def add_model_arguments(parser: argparse.ArgumentParser) -> None:
    """--model, --api-base, --api-key-env and the agent's call settings."""
    parser.add_argument("--model", default="heuristic", metavar="NAME",
                        help="litellm model name, or heuristic / human / replay:<session dir> (default: heuristic)")
    parser.add_argument("--api-base", default=None, action="append", metavar="URL",
                        help="OpenAI-compatible server (vLLM, LM Studio); give it several times for a balanced "
                             "pool with failover")
    parser.add_argument("--router", default=None, metavar="FILE",
                        help="litellm Router config (YAML/JSON) with the model's endpoints (instead of --api-base)")
    parser.add_argument("--api-key-env", default=None, metavar="VAR",
                        help="NAME of the environment variable holding the API key (never the key itself)")
    for flag, dest, _opt, typ, metavar, text in AGENT_FLAGS:
        parser.add_argument(flag, dest=dest, type=typ, default=None, metavar=metavar, help=text)


def add_loop_arguments(parser: argparse.ArgumentParser) -> None:
    """--max-iterations, --views, --size and the four ablation switches."""
    parser.add_argument("--max-iterations", type=int, default=5, metavar="N", help="most actions (default 5)")
    parser.add_argument("--views", type=int, default=10, metavar="K", help="views per evaluation (default 10)")
    parser.add_argument("--size", type=int, default=1024, metavar="PX", help="image size in pixels (default 1024)")
    parser.add_argument("--no-multiview", action="store_true", help="ablation: the evaluator sees one view")
    parser.add_argument("--no-axes", action="store_true", help="ablation: no axis overlay, axes described in text")
    parser.add_argument("--euler", action="store_true", help="ablation: Euler angles instead of one axis")
    parser.add_argument("--no-memory", action="store_true", help="ablation: no context memory")
    add_preset_argument(parser)


def add_preset_argument(parser: argparse.ArgumentParser) -> None:
    """--preset: what the model is shown (the choices and the default are LoopConfig's)."""
    from vlmpose_core.engine.records import LoopConfig
    from vlmpose_core.engine.vocab import PRESETS

    parser.add_argument("--preset", choices=PRESETS, default=LoopConfig.preset,
                        help=f"what the model is shown: paper = the paper's images and wording, default = views "
                             f"that name their side, one unit for both roles, readable arrows "
                             f"(default {LoopConfig.preset})")
    parser.add_argument("--top-view", action="store_true",
                        help="one more image looking straight down, the scene's front at the bottom (for the "
                             "evaluator, and the proposer beside its view); not with --preset paper")


def agent_options(args: argparse.Namespace) -> dict:
    """Options for ``agents.make_agent`` from the parsed flags (only the ones given).

    Refuses, before anything is written, an ``--api-key-env`` that is not a variable NAME
    and a model name that looks like an API key (the message never repeats the value).
    """
    from pathlib import Path

    from vlmpose_core.errors import VlmposeError
    from vlmpose_core.secrets import check_api_key_env, looks_like_key

    for flag in ("model", "evaluator_model", "proposer_model"):
        if looks_like_key(getattr(args, flag, None)):
            raise VlmposeError(f"the value of --{flag.replace('_', '-')} looks like an API key; give a model name "
                               "and put the key in an environment variable named by --api-key-env")
    check_api_key_env(args.api_key_env)
    bases = args.api_base or []
    if bases and getattr(args, "router", None):
        raise VlmposeError("give the endpoints either with --api-base or in the --router file, not both")
    options = {"api_base": bases[0] if len(bases) == 1 else (bases or None), "api_key_env": args.api_key_env,
               "router": str(Path(args.router).expanduser().resolve()) if getattr(args, "router", None) else None}
    for _flag, dest, opt, _typ, _metavar, _text in AGENT_FLAGS:
        options[opt] = getattr(args, dest, None)
    return {k: v for k, v in options.items() if v is not None}
