"""The session header (``session.json``): its schema, and what may be written to it (never a key).

:class:`SessionHeader` checks a header read back, so a damaged one is refused in one line naming
the field; :func:`clean_header` is what every header write goes through.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Callable, Collection, Mapping

from pydantic import BaseModel, ConfigDict, ValidationError

from vlmpose_core.engine.config import RECORDED_BEFORE, LoopConfig
from vlmpose_core.engine.session_files import MAX_HEADER_BYTES, json_value, read_limited
from vlmpose_core.engine.vocab import ROLES
from vlmpose_core.errors import VlmposeError
from vlmpose_core.scene.spec import SceneSpec
from vlmpose_core.secrets import looks_like_key, redact, redact_deep

SESSION_VERSION = 3
READABLE_VERSIONS = (1, 2, 3)
"""Version 2 adds the ``rename`` event (version 1 kept renames in the header); version 3 records the scene by
the fields of its :class:`~vlmpose_core.scene.spec.SceneSpec` (``scene.spec``; versions 1 and 2 kept the
command line's option names in ``scene.args``). All three are read."""
HEADER_FILE = "session.json"
SECRET_OPTION_WORDS = ("api_key", "authorization", "header", "token", "secret", "password")
"""Agent options whose name contains one of these are never written (api_key_env is allowed)."""


ROUTING_OPTIONS = frozenset({"api_base", "router", "api_key_env", "cache_dir"})
"""Agent options that choose where a request goes, which key it carries or which files are read and
written. A session records them (the record) but they are never taken from a session's files: they
come from this process (its command line, the viewer's Model tab). Each is the flag ``--<name>``."""
ENDPOINT_OPTIONS = frozenset({"api_base", "router"})
"""Either of these names the endpoints: one given on the command line covers a recorded other."""


def without_routing(options: Mapping[str, Any]) -> dict[str, Any]:
    """``options`` without :data:`ROUTING_OPTIONS` (what a session's recorded options may still choose)."""
    return {key: value for key, value in options.items() if key not in ROUTING_OPTIONS}


FOLDER_MODEL_PREFIX = "replay:"
"""A model name that names a folder to read (``replay:<session dir>``): from a session's files it is
routing too, until this process names the same model."""


def routing_not_given(
    models: Mapping[str, Mapping[str, Any]],
    given: Mapping[str, Any],
    is_builtin: Callable[[str], bool],
    named: Collection[str] = (),
) -> dict[str, dict[str, Any]]:
    """Role -> {routing option: recorded value} for each routing option a role's recorded options hold
    and ``given`` (this process's options) does not, and ``{"model": name}`` for a recorded model that
    reads a folder (``replay:DIR``) this process does not name (``named``); other built-in agents
    (``is_builtin``: heuristic ...) call nothing, so skipped."""
    missing: dict[str, dict[str, Any]] = {}
    for role, spec in models.items():
        name = str(spec.get("model", ""))
        if name.startswith(FOLDER_MODEL_PREFIX) and name not in named:
            missing.setdefault(role, {})["model"] = name
        if is_builtin(name):
            continue
        for key, value in (spec.get("options") or {}).items():
            covered = ENDPOINT_OPTIONS if key in ENDPOINT_OPTIONS else {key}
            if key in ROUTING_OPTIONS and value not in (None, "", []) and not any(given.get(k) for k in covered):
                missing.setdefault(role, {})[key] = value
    return missing


def routing_words(missing: Mapping[str, Mapping[str, Any]]) -> str:
    """``missing`` (:func:`routing_not_given`) as fields with their recorded values (redacted, one line), e.g.
    ```api_base` http://host/v1 (evaluator, proposer)`` (no roles named when it is every role)."""
    roles_of: dict[tuple[str, str], list[str]] = {}
    for role, options in missing.items():
        for key, value in options.items():
            shown = " ".join(map(str, value)) if isinstance(value, (list, tuple)) else str(value)
            shown = " ".join(redact(shown).split())  # one line, whatever the file holds
            roles_of.setdefault((key, shown if len(shown) <= 200 else shown[:199] + "…"), []).append(role)
    return "; ".join(
        f"`{key}` {shown}" + ("" if set(roles) == set(ROLES) else f" ({', '.join(roles)})")
        for (key, shown), roles in roles_of.items()
    )


def agent_options_for_disk(options: Mapping[str, Any]) -> dict[str, Any]:
    """Agent options safe to write: drops secret-named options (keeps ``api_key_env``, a NAME) and any
    value that looks like a key (:func:`vlmpose_core.secrets.looks_like_key`), whatever its option."""
    safe: dict[str, Any] = {}
    for key, value in options.items():
        low = key.lower()
        if low != "api_key_env" and any(word in low for word in SECRET_OPTION_WORDS):
            continue
        if looks_like_key(value if isinstance(value, str) else None):
            continue
        if isinstance(value, (str, int, float, bool, type(None))):
            safe[key] = value
        elif isinstance(value, Path):
            safe[key] = str(value)
        elif isinstance(value, (list, tuple)) and all(isinstance(v, str) and not looks_like_key(v) for v in value):
            safe[key] = list(value)  # e.g. several api_base endpoints (one pool)
    return safe


def clean_header(header: Mapping[str, Any]) -> dict[str, Any]:
    """``header`` as it may be written: models' options through :func:`agent_options_for_disk`,
    every other string through :func:`vlmpose_core.secrets.redact`."""
    out = dict(header)
    models = out.get("models")
    if isinstance(models, dict):
        out["models"] = {
            role: (
                {**spec, "options": agent_options_for_disk(spec.get("options") or {})}
                if isinstance(spec, dict) and isinstance(spec.get("options"), dict)
                else spec
            )
            for role, spec in models.items()
        }
    return redact_deep(out)


def scene_spec_json(args: SceneSpec | Mapping[str, Any] | None) -> dict[str, Any]:
    """A header's ``scene.spec``: the :class:`SceneSpec` fields of ``args`` (a SceneSpec, its fields, or a version
    1/2 ``scene.args``), paths absolute; ``{}`` when the scene was not named by a spec (made in memory)."""
    if isinstance(args, SceneSpec):
        return args.to_json()
    return SceneSpec.from_json(jsonable_scene_args(args)).to_json() if args else {}


def recorded_scene_spec(info: Mapping[str, Any]) -> dict[str, Any]:
    """The spec a header's ``scene`` records, by field (a version 1/2 header's ``args`` read as one), as it is
    on disk (paths not looked up); ``{}`` when none is recorded."""
    data = info.get("spec") if "spec" in info else info.get("args")
    return dataclasses.asdict(SceneSpec.from_json(data)) if data else {}


def jsonable_scene_args(args: Mapping[str, Any] | None) -> dict[str, Any]:
    """Scene-loading arguments (a SceneSpec's fields) as JSON values; paths made absolute."""
    scalar = (str, int, float, bool, type(None))
    out: dict[str, Any] = {}
    for key, value in (args or {}).items():
        if isinstance(value, Path):
            value = str(value.resolve())
        if isinstance(value, (list, tuple)):
            value = [str(v) for v in value]
        if isinstance(value, Mapping) and all(isinstance(v, scalar) for v in value.values()):
            value = {str(k): v for k, v in value.items()}  # rgbd_options: setting -> value
        if isinstance(value, (*scalar, list, dict)):
            out[key] = value
    return out


class RoleModel(BaseModel):
    """One role's model in the header: the name and the options (never a key)."""

    model_config = ConfigDict(extra="allow")
    model: str
    options: dict[str, Any] = {}


class SceneInfo(BaseModel):
    """How the scene is loaded again: ``source`` path, its ``spec`` (SceneSpec fields; versions 1 and 2:
    ``args``), object names, ``ref`` (portable)."""

    model_config = ConfigDict(extra="allow")
    source: str | None = None
    spec: dict[str, Any] = {}
    objects: list[str] | None = None
    ref: dict[str, Any] = {}


class SessionHeader(BaseModel):
    """What ``session.json`` must hold to be opened (unknown keys are kept)."""

    model_config = ConfigDict(extra="allow")
    version: int
    instruction: str
    models: dict[str, RoleModel]
    config: LoopConfig
    created: float | None = None
    frame: dict[str, str] | None = None
    scene_path: str | None = None
    scene: SceneInfo | None = None
    target: str | None = None
    related: list[str] | None = None
    prompt_dir: str | None = None
    renames: dict[str, str] | None = None


def read_header(path: Path) -> dict[str, Any]:
    """The header in ``path`` (a session.json) as a dict, checked against :class:`SessionHeader`.

    The returned ``config`` holds the checked values (e.g. ``"4"`` becomes 4). Anything that
    does not fit is refused in one line naming the file and the field.
    """
    damaged = f"restore {HEADER_FILE} from a copy, or start a new session in another folder"
    try:
        header = json_value(read_limited(path, MAX_HEADER_BYTES, "session header"))
    except ValueError as exc:
        raise VlmposeError(f"{path} is not JSON ({exc}); the session header is damaged: {damaged}") from None
    if not isinstance(header, dict):
        raise VlmposeError(
            f"{path} holds a JSON {type(header).__name__}, not an object; the session header is damaged: {damaged}"
        )
    version = header.get("version")
    if version not in READABLE_VERSIONS:
        raise VlmposeError(
            f"{path} has session format version {version!r}; this vlmpose reads versions "
            f"{', '.join(map(str, READABLE_VERSIONS))} (a newer vlmpose wrote it? upgrade)"
        )
    if isinstance(header.get("config"), dict):
        header = {**header, "config": {**RECORDED_BEFORE, **header["config"]}}
    if isinstance(header.get("scene"), dict):  # versions 1 and 2: the spec under the options' names
        try:
            spec = recorded_scene_spec(header["scene"])
        except VlmposeError as exc:
            raise VlmposeError(f"{path} is damaged (scene.spec: {exc}); {damaged}") from None
        header = {**header, "scene": {**{k: v for k, v in header["scene"].items() if k != "args"}, "spec": spec}}
    try:
        checked = SessionHeader.model_validate(header)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(x) for x in err['loc']) or 'header'}: {err['msg']}" for err in exc.errors()[:3]
        )
        raise VlmposeError(f"{path} is damaged ({problems}); {damaged}") from None
    except VlmposeError as exc:  # a LoopConfig value out of range
        raise VlmposeError(f"{path} is damaged (config: {exc}); {damaged}") from None
    return {**header, "config": {**header["config"], **checked.config.to_json()}}
