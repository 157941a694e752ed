"""Making and opening the viewer's engine and its session folders (start, Reset, a reopened session).

:func:`create_engine` and :func:`open_engine` are what the engine worker's factory calls (on the engine
thread); the rest answer questions about a session folder before or beside the engine.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

from vlmpose_core.errors import VlmposeError


def create_engine(
    scene,
    instruction: str,
    model: str,
    session_dir: Path,
    config,
    *,
    agent_options: dict | None = None,
    scene_args: dict | None = None,
    models: dict | None = None,
):
    """A new engine. ``agent_options``: the viewer's command-line agent options (``loop_options.agent_options``);
    ``models`` (role -> {"model", "options"}, e.g. the old engine's on Reset) keeps every role's model and
    options, with the command line's call settings (:func:`with_call_settings`) over them."""
    from vlmpose_core.agents.registry import Engine

    options = dict(agent_options or {})
    if not models:
        return Engine.create(
            scene,
            instruction,
            model=model,
            agent_options=options,
            session_dir=session_dir,
            config=config,
            scene_args=scene_args,
        )
    role_options = {role: with_call_settings(spec.get("options") or {}, options) for role, spec in models.items()}
    first_role, first = next(iter(models.items()))
    engine = Engine.create(
        scene,
        instruction,
        model=first["model"],
        role_models={r: spec["model"] for r, spec in models.items()},
        agent_options=role_options[first_role],
        session_dir=session_dir,
        config=config,
        scene_args=scene_args,
    )
    for role, spec in models.items():
        if role_options[role] != role_options[first_role] and role in engine.models:
            engine.set_agent(role, spec["model"], **role_options[role])
    return engine


def models_to_keep(engine, model: str, command_line: dict) -> dict:
    """Role -> {"model", "options"} a Reset keeps: each role's model with the options it is made with here
    (routing only from this process); a role whose recorded routing waits for the person
    (``Engine.routing_to_confirm``) gets the command line's ``model`` and options instead."""
    waiting = engine.routing_to_confirm
    return {
        role: (
            {"model": model, "options": dict(command_line)}
            if role in waiting
            else {"model": spec["model"], "options": engine.agent_options(role)}
        )
        for role, spec in engine.models.items()
    }


def call_settings(options: dict) -> dict:
    """The agent's call settings among ``options`` (image policy, format, timeout, ... : the shared
    ``AGENT_FLAGS``), not its connection (model, API base, key variable, router), which the Model tab may change."""
    from vlmpose_core.cli.commands.loop_options import AGENT_FLAGS

    names = {opt for _flag, _dest, opt, *_rest in AGENT_FLAGS}
    return {key: value for key, value in options.items() if key in names}


def with_call_settings(role_options: dict, command_line: dict | None) -> dict:
    """A role's options with the command line's call settings over them (as ``Engine.open`` merges them)."""
    return {**dict(role_options), **call_settings(command_line or {})}


def open_engine(session_dir: Path, scene, agent_options: dict | None = None) -> tuple[Any, str | None]:
    """Reopen a session: (engine, None), or (engine, why it is read-only) when another process writes it
    (a viewer or ``vlmpose run``: readers never lock, so its steps are shown; running it is refused).
    ``agent_options`` (the command line's) go over the recorded ones for this process only, never recorded
    (as ``vlmpose run`` does on resume)."""
    from vlmpose_core.agents.registry import Engine

    engine = Engine.open(session_dir, scene=scene, agent_options=agent_options or None)
    try:
        engine.session.repair()  # a torn last line is cut now, so the page can say so before the first step
    except VlmposeError:
        if not written_elsewhere(session_dir):
            raise
        return engine, read_only_reason(session_dir)
    return engine, None


def written_elsewhere(session_dir: Path) -> bool:
    """True when another process holds the session's write lock (``flock`` on its lock file, which every
    writer takes and the system drops when that process ends); this process's own lock never counts."""
    import fcntl

    from vlmpose_core.engine.session import LOCK_FILE

    try:
        fd = os.open(Path(session_dir) / LOCK_FILE, os.O_RDONLY | os.O_NOFOLLOW)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except OSError:
        return True
    finally:
        os.close(fd)  # closing drops the probe's own shared lock
    return False


def read_only_reason(session_dir: Path) -> str:
    """The one line a read-only viewer answers Step, Run and every other change with."""
    return (
        f"another process (a viewer or vlmpose run) is writing this session, so this viewer shows it "
        f"read-only; to run it here, end that process and open it again with vlmpose-viewer --session "
        f"{session_dir}"
    )


def new_session_dir(old: Path) -> Path:
    """A fresh sibling folder for a new run (Reset), e.g. ``kitchen-20261212-080000+081502``."""
    old = Path(old)
    base = old.name.split("+")[0]
    candidate = old.parent / f"{base}+{time.strftime('%H%M%S')}"
    n = 2
    while candidate.exists():
        candidate = old.parent / f"{base}+{time.strftime('%H%M%S')}-{n}"
        n += 1
    return candidate


def is_session(path: Path) -> bool:
    return (Path(path) / "session.json").is_file()


def session_instruction(path: Path) -> str | None:
    """The session's instruction; its whole folder is read and checked, so a damaged session is refused in
    one line before anything is served (the engine, opened in the background, reads it again)."""
    from vlmpose_core.engine.session import Session

    return Session.open(Path(path)).header.get("instruction")


def session_header(path: Path) -> dict:
    """The header (session.json) of session folder ``path``, checked as ``Session.open`` checks it, without
    reading its steps (a long session's events take seconds to parse)."""
    from vlmpose_core.engine.session import Session
    from vlmpose_core.engine.session_files import confined
    from vlmpose_core.engine.session_header import HEADER_FILE, clean_header, read_header

    root = Path(path)
    if not (root / HEADER_FILE).is_file():
        return Session.open(root).header  # refused in one line, as Session.open says it
    return clean_header(read_header(confined(root, ".", HEADER_FILE, "session header")))
