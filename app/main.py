"""``vlmpose-viewer``: load a scene, start the viser app, print its URL, serve until Ctrl-C.

A bad scene path or file is one line on stderr and exit code 1, before any server starts.
litellm is imported only when a VLM is chosen (inside the agent), never at startup.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

DEFAULT_INSTRUCTIONS = {
    "kitchen": "Place the mug to the right of the plate, handle facing left",
}
"""Instruction used when none is given, by scene file stem (solvable by the heuristic agent)."""


def build_parser() -> argparse.ArgumentParser:
    from vlmpose_core.cli.commands.loop_options import add_config_arguments, add_model_arguments
    from vlmpose_core.cli.scene_args import add_scene_arguments
    from vlmpose_core.cli.values import Parser, path_value, whole_number

    parser = Parser(
        prog="vlmpose-viewer", description="Watch, step, override and re-prompt the vlmpose loop in the browser."
    )
    add_scene_arguments(parser)
    parser.add_argument("--instruction", default=None, help="what to do, e.g. 'put the mug left of the plate'")
    add_model_arguments(parser)  # --model, its connection and the agent's call settings, as `vlmpose run` has them
    parser.set_defaults(model=None)  # unset: VLMPOSE_MODEL, else heuristic (choose_model)
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    parser.add_argument(
        "--port", type=whole_number(1, 65535), default=8080, help="port (default 8080; a taken port is refused)"
    )
    parser.add_argument(
        "--no-token",
        action="store_true",
        help="no per-launch token in the URL: any process on this machine (and, with --host, "
        "anyone who reaches the port) can drive the viewer; other web sites' pages stay refused",
    )
    parser.add_argument(
        "--session",
        metavar="DIR",
        default=None,
        type=path_value,
        help="session folder: reopened if it holds a session, else created",
    )
    parser.add_argument(
        "--compare",
        metavar="DIR",
        default=None,
        type=path_value,
        help="another session of the same scene to show beside this one (read-only): the runs "
        "aligned by iteration, both runs' poses and distances (the Compare tab)",
    )
    parser.add_argument(
        "--step",
        type=whole_number(0),
        default=None,
        metavar="N",
        help="with --session: open the timeline at step N (the #N the timeline shows)",
    )
    add_config_arguments(parser, ("max_iterations", "views", "size", "preset", "top_view"))
    parser.add_argument("--verbose", action="store_true", help="print viser's connection log")
    parser.add_argument(
        "--export-recording",
        metavar="OUT_DIR",
        default=None,
        type=path_value,
        help="with --session: write the session as a static folder a browser plays without "
        "vlmpose (serve it with python -m http.server), then exit",
    )
    return parser


def choose_model(requested: str | None) -> tuple[str, str]:
    """(model name, one-line note for the page) for ``--model`` or the environment."""
    if requested:
        return requested, f"Model: **{requested}** (change it in the Model tab)"
    env = os.environ.get("VLMPOSE_MODEL", "").strip()
    if env:
        return env, f"Model: **{env}** (from VLMPOSE_MODEL)"
    return "heuristic", (
        "Model: **heuristic** — the offline built-in agent, because no model was configured "
        "(pass --model or pick one in the Model tab; VLMs need their API key in the environment)"
    )


def exposure_note(host: str, token: bool) -> str:
    """The one-line warning for a --host other than this machine."""
    who = (
        "anyone with the printed link can drive the loop (and spend your model credits) and read the session; "
        "plain http: others on the network can read the link"
        if token
        else "with --no-token, anyone who can reach this port can drive the loop (and spend your model credits) and "
        "read the session"
    )
    return f"vlmpose-viewer: warning: bound to {host}, so other machines on the network can open it; {who}"


NO_TOKEN_NOTE = (
    "vlmpose-viewer: --no-token: the viewer asks for no token, so any process on this machine can "
    "drive it (press its buttons, choose where model calls and your key go); pages of other web "
    "sites are still refused"
)


def _check_port_free(host: str, port: int) -> None:
    """Refuse a port something else listens on (viser would quietly move to another one)."""
    import socket

    from vlmpose_core.errors import VlmposeError

    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a just-closed viewer's TIME_WAIT is no owner
        try:
            probe.bind((host, port))
        except OSError:
            raise VlmposeError(f"port {port} is taken (another viewer or server runs there); use --port N") from None


def default_session_dir(scene_path: Path | None) -> Path:
    stem = scene_path.stem if scene_path else "scene"
    return Path.cwd() / "vlmpose_sessions" / f"{stem}-{time.strftime('%Y%m%d-%H%M%S')}"


def _say_error(exc: BaseException) -> None:
    """The one line a failed start or export ends with: fields named by this command's flags, anything
    key-shaped redacted."""
    from vlmpose_core.cli.fields import as_flags
    from vlmpose_core.secrets import redact

    from .state import VIEWER_FLAGS

    print(f"vlmpose-viewer: error: {redact(as_flags(str(exc), VIEWER_FLAGS))}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    from vlmpose_core.offline import ensure_offline_defaults

    ensure_offline_defaults()
    from vlmpose_core.errors import VlmposeError

    args = build_parser().parse_args(argv)
    if args.export_recording is not None:
        return _export_recording(args)
    from vlmpose_core.process import limit_malloc_arenas

    limit_malloc_arenas()  # before the viewer's threads start (each redraw gives the heaps' free pages back)
    try:
        app = _build_app(args)
    except (VlmposeError, OSError) as exc:
        _say_error(exc)
        return 1
    app.start()
    if args.no_token:  # said before the URL, so whoever reads the URL has read these too
        print(NO_TOKEN_NOTE, file=sys.stderr, flush=True)
    if args.host not in ("127.0.0.1", "localhost", "::1"):
        print(exposure_note(args.host, not args.no_token), file=sys.stderr, flush=True)
    print(f"vlmpose-viewer: serving {app.url}  (session: {app.session_dir})", flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        print("vlmpose-viewer: stopped; the session folder keeps every finished step", file=sys.stderr)
    finally:
        app.close()
    return 0


def _export_recording(args: argparse.Namespace) -> int:
    """``--session DIR --export-recording OUT``: write the recording folder, say how to serve it."""
    from vlmpose_core.errors import VlmposeError

    try:
        if not args.session:
            raise VlmposeError("--export-recording OUT_DIR needs the session to export: --session DIR")
        from .recording import export_recording

        scene = None
        if args.scene or args.rgbd:  # else the scene the session records
            from vlmpose_core.cli.scene_args import scene_from_args

            scene = scene_from_args(args)
        exported = export_recording(args.session, args.export_recording, scene=scene)
    except (VlmposeError, OSError) as exc:
        _say_error(exc)
        return 1
    out = exported.out
    print(f"vlmpose-viewer: {exported.line()}", flush=True)
    print(f"  serve it: python -m http.server 8000 --bind 127.0.0.1 --directory {out}", flush=True)
    print(
        "  then open http://127.0.0.1:8000/ (any browser; vlmpose is not needed); "
        f"the step report {out / 'steps.html'} also opens without a server",
        flush=True,
    )
    return 0


def _build_app(args: argparse.Namespace):
    from vlmpose_core.errors import VlmposeError
    from vlmpose_core.cli.scene_args import scene_args_of, scene_from_args
    from vlmpose_core.cli.commands.loop_options import agent_options, loop_config_of

    from . import sessions

    session_dir = Path(args.session).expanduser() if args.session else None
    reopen = session_dir is not None and sessions.is_session(session_dir)
    if args.step is not None and not reopen:
        raise VlmposeError("--step N opens a saved session at step N; give the session with --session DIR")
    if session_dir is not None and reopen and not args.scene and not args.rgbd:
        _recorded_scene_arguments(args, session_dir)
    if session_dir is not None and not reopen:
        from vlmpose_core.engine.session import Session

        Session.check_new(session_dir)  # e.g. steps.jsonl without its session.json: refused, not overwritten
    scene = scene_from_args(args)  # raises VlmposeError for a bad path or file
    scene_path = Path(args.scene) if args.scene else None
    if session_dir is None:
        session_dir = default_session_dir(scene_path)
    instruction = args.instruction or DEFAULT_INSTRUCTIONS.get(scene_path.stem if scene_path else "", "")
    if reopen:
        instruction = sessions.session_instruction(session_dir) or instruction
    if not instruction:
        raise VlmposeError(
            'no instruction given; pass --instruction TEXT, e.g. --instruction "put the mug to the left of the plate"'
        )
    _check_port_free(args.host, args.port)
    config = loop_config_of(args)
    model, note = choose_model(args.model)
    from vlmpose_core.agents.registry import check_model_name

    check_model_name(model)  # a name litellm cannot route: one line now, not at the first Step (no network call)
    options = agent_options(args)  # e.g. a key given as --model or --api-key-env: one line, never repeated
    _check_agent_options(model, options, session_dir if reopen else None)
    compared = None
    if args.compare is not None:
        from .compare import open_compared

        compared = open_compared(args.compare, scene)
    from .server import ViewerApp

    scene_args = scene_args_of(args)
    return ViewerApp(
        scene,
        instruction=instruction,
        model=model,
        model_note=note,
        host=args.host,
        port=args.port,
        session_dir=session_dir,
        reopen=reopen,
        config=config,
        agent_options=options,
        verbose=args.verbose,
        scene_args=scene_args,
        open_at_step=args.step,
        require_token=not args.no_token,
        compare=compared,
        compare_dir=None if args.compare is None else Path(args.compare),
    )


def _check_agent_options(model: str, options: dict, reopened: Path | None) -> None:
    """Make the agent of each model the viewer starts with once with the command line's agent options, so
    a bad value (``--image-policy big``, an unset ``--api-key-env``) is one line before serving; for a
    reopened session, the models it records (their recorded options are not checked: a session is
    browsed without their keys)."""
    from vlmpose_core.agents.registry import make_agent

    names = [model]
    if reopened is not None:
        from vlmpose_core.engine.session_header import FOLDER_MODEL_PREFIX

        from . import sessions

        recorded = {str(spec["model"]) for spec in sessions.session_header(reopened)["models"].values()}
        # a recorded replay:DIR reads a folder the session names: not opened until the person confirms it
        names = sorted(n for n in recorded if not n.startswith(FOLDER_MODEL_PREFIX) or n == model)
    for name in names:
        make_agent(name, **options)


def _recorded_scene_arguments(args: argparse.Namespace, session_dir: Path) -> None:
    """Fill unset scene arguments from a session (e.g. an --rgbd folder and its --up), the scene
    found as the session says: its embedded copy, its relative path, its absolute path."""
    from vlmpose_core.engine.session_scene import resolve_session_scene, session_scene_args

    from . import sessions

    header, root = sessions.session_header(session_dir), Path(session_dir)  # its steps are read once, later
    path = resolve_session_scene(header, root)
    for key, value in session_scene_args(header, root, path).items():
        if not getattr(args, key, None) and value:  # unset here (None, False, []) but recorded
            setattr(args, key, value)
    if not args.scene and not args.rgbd and path is not None:
        args.scene = str(path)


def entry() -> None:
    """The ``vlmpose-viewer`` process: :func:`main`, then the prompt exit of ``vlmpose`` (threads, exit hooks
    and open files finished; no interpreter teardown: see ``vlmpose_core/process.py``)."""
    code = main()
    from vlmpose_core.process import exit_process

    exit_process(code)


if __name__ == "__main__":  # pragma: no cover
    entry()
