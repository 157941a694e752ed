"""The on-disk session: a versioned folder written as the loop goes, readable back.

Layout of a session folder::

    session.json     {"version": 1, "created", "instruction", "frame": {"up", "front"},
                      "scene_path", "scene": {"source", "args", "objects"}, "config" (LoopConfig),
                      "target", "related" (given names or None), "prompt_dir",
                      "models": {role: {"model", "options"}}}  (options never hold a key)
    steps.jsonl      append-only events, one JSON object a line, each with an "event" tag:
                     "step" (a StepRecord), "override", "branch", "checkout", "stop",
                     "set_agent", "set_template", "config"
    images/          PNG files referenced by name from step records
    result.json      written by ``vlmpose run`` (DESIGN.md schema)
    .lock            flock'ed by the one process writing the session (readers never lock)

Every string written passes through :func:`vlmpose_core.secrets.redact` first.
Every write is atomic (temporary file + ``os.replace``), so a crash leaves either the old
or the new file, never half of one; a step in flight at a crash is simply not recorded
and is pending again on reopen. No API key or Authorization header is ever written: the
header keeps only the *name* of the environment variable (``api_key_env``).
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np

from .errors import VlmposeError
from .secrets import looks_like_key, redact_deep

SESSION_VERSION = 2
READABLE_VERSIONS = (1, 2)
"""Version 2 adds the ``rename`` event (version 1 kept renames in the header); both are read."""
HEADER_FILE = "session.json"
EVENTS_FILE = "steps.jsonl"
IMAGES_DIR = "images"
LOCK_FILE = ".lock"
_HELD_LOCKS: dict[str, list] = {}  # resolved root -> [locked file, number of Session objects sharing it]
SECRET_OPTION_WORDS = ("api_key", "authorization", "header", "token", "secret", "password")
"""Agent options whose name contains one of these are never written (api_key_env is allowed)."""


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temporary file in the same folder, then os.replace)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def atomic_write_json(path: Path, data: Any) -> None:
    atomic_write_bytes(Path(path), (json.dumps(data, indent=1, default=_json_default) + "\n").encode())


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


class Session:
    """A session folder. Use :meth:`create` for a new one and :meth:`open` to read one back."""

    def __init__(self, root: Path, header: dict[str, Any]) -> None:
        self.root = Path(root)
        self.header = header
        self._lines: list[bytes] = []
        self._lock = None
        self._scrub_header = False

    def _writable(self) -> None:
        """Take the folder's write lock on the first write, so two processes never write one session.

        The lock (``flock`` on ``.lock``) is released when the process ends, even on a crash.
        Several Session objects of one process share it (the viewer may reopen a session it wrote).
        """
        if self._lock is not None:
            return
        key = str(self.root.resolve())
        held = _HELD_LOCKS.get(key)
        if held is None:
            import fcntl

            fh = open(self.root / LOCK_FILE, "a+b")
            try:
                fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                fh.close()
                raise VlmposeError(f"another process is writing the session in {self.root}; wait for it to "
                                   "finish or stop it, or choose another --out") from None
            held = _HELD_LOCKS[key] = [fh, 0]
        held[1] += 1
        self._lock = key
        if self._scrub_header:  # the cleaned header, its version kept
            self._scrub_header = False
            atomic_write_json(self.root / HEADER_FILE, self.header)

    def close(self) -> None:
        """Release this object's share of the write lock."""
        if self._lock is None:
            return
        held = _HELD_LOCKS.get(self._lock)
        if held is not None:
            held[1] -= 1
            if held[1] <= 0:
                held[0].close()
                del _HELD_LOCKS[self._lock]
        self._lock = None

    @classmethod
    def create(cls, root: Path, header: Mapping[str, Any]) -> "Session":
        """Start a new session in ``root`` (which must not hold one yet)."""
        root = Path(root)
        if (root / HEADER_FILE).exists():
            raise VlmposeError(f"{root} already holds a session; open it to resume, or choose another --out")
        head = clean_header({"version": SESSION_VERSION, "created": time.time(), **dict(header)})
        (root / IMAGES_DIR).mkdir(parents=True, exist_ok=True)
        session = cls(root, head)
        session._writable()
        atomic_write_json(root / HEADER_FILE, head)
        atomic_write_bytes(root / EVENTS_FILE, b"")
        return session

    @classmethod
    def exists(cls, root: Path) -> bool:
        return (Path(root) / HEADER_FILE).is_file()

    @classmethod
    def open(cls, root: Path) -> "Session":
        """Read a session folder back (any version this code knows)."""
        root = Path(root)
        path = root / HEADER_FILE
        if not path.is_file():
            raise VlmposeError(f"{root} is not a vlmpose session (no {HEADER_FILE}); pass a folder written by "
                               "'vlmpose run --out' or the viewer")
        try:
            header = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise VlmposeError(f"{path} cannot be read ({exc}); the session is damaged") from None
        version = header.get("version")
        if version not in READABLE_VERSIONS:
            raise VlmposeError(f"{path} has session format version {version!r}; this vlmpose reads versions "
                               f"{', '.join(map(str, READABLE_VERSIONS))} (a newer vlmpose wrote it? upgrade)")
        cleaned = clean_header(header)
        session = cls(root, cleaned)
        session._scrub_header = cleaned != header  # written with a key in it: rewritten clean on the first write
        events = root / EVENTS_FILE
        if events.is_file():
            session._lines = [ln for ln in events.read_bytes().splitlines(keepends=True) if ln.strip()]
        return session

    def events(self) -> Iterator[dict[str, Any]]:
        """The events in the order written (a damaged trailing line is skipped)."""
        for _, event in self.numbered_events():
            yield event

    def numbered_events(self) -> Iterator[tuple[int, dict[str, Any]]]:
        """(1-based line number, event) in the order written (a damaged trailing line is skipped)."""
        for number, line in enumerate(self._lines, start=1):
            try:
                yield number, json.loads(line)
            except json.JSONDecodeError:
                continue

    def append(self, event: Mapping[str, Any]) -> None:
        """Append one event; the whole events file is replaced atomically."""
        self._writable()
        line = (json.dumps(redact_deep(dict(event)), default=_json_default) + "\n").encode()
        self._lines.append(line)
        atomic_write_bytes(self.root / EVENTS_FILE, b"".join(self._lines))

    def write_header(self, header: Mapping[str, Any]) -> None:
        self._writable()
        self.header = clean_header({**dict(header), "version": SESSION_VERSION})
        atomic_write_json(self.root / HEADER_FILE, self.header)

    def image_path(self, name: str) -> Path:
        return self.root / IMAGES_DIR / name

    def write_image(self, name: str, rgb: np.ndarray) -> str:
        """Save an (H, W, 3) uint8 image as PNG under ``images/``; returns its name."""
        self._writable()
        import io

        from PIL import Image

        buf = io.BytesIO()
        Image.fromarray(np.ascontiguousarray(np.asarray(rgb, dtype=np.uint8))).save(buf, format="PNG", compress_level=1)
        atomic_write_bytes(self.image_path(name), buf.getvalue())
        return name

    def read_image(self, name: str) -> np.ndarray:
        """(H, W, 3) uint8 image recorded under ``name``."""
        from PIL import Image

        path = self.image_path(name)
        if not path.is_file():
            raise VlmposeError(f"session image {path} is missing")
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"))

    def write_json(self, name: str, data: Any) -> Path:
        self._writable()
        path = self.root / name
        atomic_write_json(path, redact_deep(data))
        return path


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
    return safe


def clean_header(header: Mapping[str, Any]) -> dict[str, Any]:
    """``header`` as it may be written: models' options through :func:`agent_options_for_disk`,
    every other string through :func:`vlmpose_core.secrets.redact` (a header that is no object is returned
    as it is, for the reader to refuse)."""
    if not isinstance(header, Mapping):
        return header
    out = dict(header)
    models = out.get("models")
    if isinstance(models, dict):
        out["models"] = {role: ({**spec, "options": agent_options_for_disk(spec.get("options") or {})}
                                if isinstance(spec, dict) and isinstance(spec.get("options"), dict) else spec)
                         for role, spec in models.items()}
    return redact_deep(out)


def jsonable_scene_args(args: Mapping[str, Any] | None) -> dict[str, Any]:
    """Scene-loading arguments (``loaders.add_scene_arguments`` dests) as JSON values; paths made absolute."""
    out: dict[str, Any] = {}
    for key, value in (args or {}).items():
        if isinstance(value, Path):
            value = str(value.resolve())
        if isinstance(value, (list, tuple)):
            value = [str(v) for v in value]
        if isinstance(value, (str, int, float, bool, type(None), list)):
            out[key] = value
    return out


def load_session_scene(header: Mapping[str, Any], root: Path):
    """The scene of a session, loaded from its recorded arguments (or its source path)."""
    import argparse

    scene_info = header.get("scene") or {}
    args = scene_info.get("args") or {}
    try:
        from .loaders import load_scene, scene_from_args
    except ImportError as exc:
        raise VlmposeError(f"cannot load the session's scene: {exc}") from None
    if args:
        return scene_from_args(argparse.Namespace(**args))
    if scene_info.get("source"):
        frame = header.get("frame") or {}
        return load_scene(scene_info["source"], up=frame.get("up"), front=frame.get("front"))
    raise VlmposeError(f"session {root} does not record its scene; pass the scene explicitly")
