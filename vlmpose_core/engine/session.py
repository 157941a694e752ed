"""The on-disk session: a versioned folder written as the loop goes, readable back.

Layout of a session folder::

    session.json     {"version": 2 (1 is read too), "created", "instruction", "frame": {"up", "front"},
                      "scene_path", "scene": {"source", "args", "objects", "ref"}, "config" (LoopConfig),
                      "target", "related" (given names or None), "prompt_dir",
                      "models": {role: {"model", "options"}}}  (options never hold a key);
                     "ref" finds the scene on another machine: {"arg", "path", "relative",
                     "sha256", "embedded"} (:func:`scene_reference`, :func:`resolve_session_scene`)
    steps.jsonl      append-only events, one JSON object a line, each with an "event" tag:
                     "step" (a StepRecord), "override", "branch", "checkout", "stop",
                     "set_agent", "set_template", "config"
    images/          PNG files referenced by name from step records
    scene/           the scene file or folder itself, when embedded (``--embed-scene``, :func:`embed_scene`)
    result.json      written by ``vlmpose run`` (DESIGN.md schema)
    .lock            flock'ed by the one process writing the session (readers never lock)

Every file but ``steps.jsonl`` is written atomically (temporary file + ``os.replace``), so a
crash leaves either the old or the new file, never half of one. ``steps.jsonl`` only grows: one
line appended (and fsync'ed) per event. A crash or a full disk can leave its last line cut short;
readers skip such a torn tail, and the next writer cuts it off (keeping the bytes in
``steps.jsonl.torn-<time>``) and says so in one line. Any other damage (a line in the middle
that is not a JSON object, a header that does not fit :class:`SessionHeader`) is refused with one
line naming the file and line. A step in flight at a crash is simply not recorded and is pending
again on reopen. No API key or Authorization header is ever written: the header keeps only
the *name* of the environment variable (``api_key_env``), and every string written passes
through :func:`vlmpose_core.secrets.redact` first.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np

from pydantic import BaseModel, ConfigDict, ValidationError

from vlmpose_core.errors import VlmposeError
from vlmpose_core.secrets import looks_like_key, redact_deep
from vlmpose_core.engine.records import LoopConfig

SESSION_VERSION = 2
READABLE_VERSIONS = (1, 2)
"""Version 2 adds the ``rename`` event (version 1 kept renames in the header); both are read."""
HEADER_FILE = "session.json"
EVENTS_FILE = "steps.jsonl"
IMAGES_DIR = "images"
LOCK_FILE = ".lock"
SCENE_DIR = "scene"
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
    """A session folder. Use :meth:`create` for a new one and :meth:`open` to read one back.

    repaired : one line saying what was cut from a torn ``steps.jsonl`` tail (None if nothing was).
    """

    def __init__(self, root: Path, header: dict[str, Any]) -> None:
        self.root = Path(root)
        self.header = header
        self.repaired: str | None = None
        self._records: list[tuple[int, dict[str, Any]]] = []  # (1-based line number, event)
        self._lines_read = 0  # lines of steps.jsonl seen (complete ones and a kept unterminated one)
        self._lock = None
        self._scrub_header = False  # the header on disk holds a key: rewrite it clean on the first write

    def _writable(self) -> None:
        """Take the folder's write lock on the first write, so two processes never write one session.

        The lock (``flock`` on ``.lock``) is released when the process ends, even on a crash.
        Several Session objects of one process share it (the viewer may reopen a session it wrote).
        Once the lock is held, a torn tail of ``steps.jsonl`` is cut off (:meth:`_settle_tail`).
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
        self._settle_tail()
        if self._scrub_header:  # the cleaned header, its version kept
            self._scrub_header = False
            atomic_write_json(self.root / HEADER_FILE, self.header)

    def _settle_tail(self) -> None:
        """Make ``steps.jsonl`` end with a newline after its last complete record (the writer does this).

        A last line without its newline that is a whole JSON object gets the newline; anything
        else there (what a cut-short write leaves) is moved to ``steps.jsonl.torn-<time>`` and
        cut off, reported in one line on stderr and in :attr:`repaired`.
        """
        path = self.root / EVENTS_FILE
        if not path.is_file():
            return
        data = path.read_bytes()
        keep = data.rfind(b"\n") + 1
        tail = data[keep:]
        if not tail:
            return
        if _event_or_none(tail) is not None:
            _append_synced(path, b"\n")
            return
        backup = path.with_name(f"{EVENTS_FILE}.torn-{time.strftime('%Y%m%d-%H%M%S')}")
        while backup.exists():
            backup = backup.with_name(backup.name + "+")
        atomic_write_bytes(backup, tail)
        with path.open("r+b") as fh:
            fh.truncate(keep)
            fh.flush()
            os.fsync(fh.fileno())
        self.repaired = (f"cut a torn last line ({len(tail)} bytes, what a crash or a full disk leaves) from "
                         f"{path}; the cut bytes are in {backup.name}")
        print(f"vlmpose: {self.repaired}", file=sys.stderr, flush=True)

    def repair(self) -> str | None:
        """Take the write lock now and cut a torn tail (see :meth:`_settle_tail`); the notice, if any.

        Writers do this on their first write anyway; calling it first reports the cut before any step.
        """
        self._writable()
        return self.repaired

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
        """Start a new session in ``root`` (which must not hold one yet); never overwrites ``steps.jsonl``."""
        root = Path(root)
        cls.check_new(root)
        head = clean_header({"version": SESSION_VERSION, "created": time.time(), **dict(header)})
        (root / IMAGES_DIR).mkdir(parents=True, exist_ok=True)
        session = cls(root, head)
        session._writable()
        try:
            (root / EVENTS_FILE).open("xb").close()  # "x": fails rather than overwrite
        except FileExistsError:
            session.close()
            raise VlmposeError(f"{root / EVENTS_FILE} appeared while the session was being created; "
                               "choose another folder") from None
        atomic_write_json(root / HEADER_FILE, head)
        return session

    @staticmethod
    def check_new(root: Path) -> None:
        """Refuse (one line) a folder a new session cannot start in: one holding a session, or the
        ``steps.jsonl`` of one whose header is gone (never overwritten)."""
        root = Path(root)
        if (root / HEADER_FILE).exists():
            raise VlmposeError(f"{root} already holds a session; open it to resume, or choose another --out")
        if (root / EVENTS_FILE).exists():
            raise VlmposeError(f"{root} holds {EVENTS_FILE} but no {HEADER_FILE} (the steps of a session whose "
                               f"header is gone); restore {HEADER_FILE} from a copy to resume it, or choose "
                               "another folder (--out, --session)")

    @classmethod
    def exists(cls, root: Path) -> bool:
        return (Path(root) / HEADER_FILE).is_file()

    @classmethod
    def open(cls, root: Path) -> "Session":
        """Read a session folder back (any version this code knows); damaged files are refused in one line."""
        root = Path(root)
        path = root / HEADER_FILE
        if not path.is_file():
            raise VlmposeError(f"{root} is not a vlmpose session (no {HEADER_FILE}); pass a folder written by "
                               "'vlmpose run --out' or the viewer")
        header = read_header(path)
        session = cls(root, clean_header(header))
        session._scrub_header = session.header != header
        events = root / EVENTS_FILE
        if events.is_file():
            session._records, session._lines_read = parse_events(events.read_bytes(), events)
        return session

    def events(self) -> Iterator[dict[str, Any]]:
        """The events in the order written (a torn last line is left out)."""
        for _, event in self._records:
            yield event

    def numbered_events(self) -> Iterator[tuple[int, dict[str, Any]]]:
        """``(line number in steps.jsonl, 1-based; event)`` pairs, so a reader can name a bad line."""
        yield from self._records

    def append(self, event: Mapping[str, Any]) -> None:
        """Append one event as one line of ``steps.jsonl`` (flushed and fsync'ed); never rewrites the file.

        A write that fails half-way (e.g. a full disk) is cut back off, so the file stays whole.
        """
        self._writable()
        line = (json.dumps(redact_deep(dict(event)), default=_json_default) + "\n").encode()
        path = self.root / EVENTS_FILE
        try:
            _append_synced(path, line)
        except OSError as exc:
            raise VlmposeError(f"cannot write {path} ({exc.strerror or exc}); the session keeps every step "
                               "before this one: free some space and run again to resume") from None
        self._lines_read += 1
        self._records.append((self._lines_read, json.loads(line)))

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


def _append_synced(path: Path, data: bytes) -> None:
    """Append ``data`` to ``path`` and fsync; a write that fails part-way is cut back off."""
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        size = os.fstat(fd).st_size
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view):]
            os.fsync(fd)
        except OSError:
            os.ftruncate(fd, size)
            raise
    finally:
        os.close(fd)


def _event_or_none(line: bytes) -> dict[str, Any] | None:
    """The JSON object on one line of ``steps.jsonl``, or None if the line is not one."""
    try:
        value = json.loads(line)
    except ValueError:  # JSONDecodeError, and UnicodeDecodeError for bytes that are not UTF-8
        return None
    return value if isinstance(value, dict) else None


def parse_events(data: bytes, path: Path) -> tuple[list[tuple[int, dict[str, Any]]], int]:
    """``([(line number, event), ...], lines read)`` of the bytes of a ``steps.jsonl``.

    Blank lines are skipped. The bytes after the last newline are a record if they are a whole
    JSON object, else a torn tail, left out (the writer cuts it off). Any other line that is not
    a JSON object is damage: refused in one line naming the file and the line.
    """
    lines = data.split(b"\n")
    tail = lines.pop()  # b"" when the file ends with a newline
    records: list[tuple[int, dict[str, Any]]] = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        event = _event_or_none(line)
        if event is None:
            raise VlmposeError(f"{path} line {number} is not a JSON object (the file is damaged); restore it "
                               f"from a copy, or delete line {number} and the lines after it to go back to the "
                               "steps before, or start anew in another folder")
        records.append((number, event))
    event = _event_or_none(tail) if tail.strip() else None
    if event is not None:
        records.append((len(lines) + 1, event))
        return records, len(lines) + 1
    return records, len(lines)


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
    every other string through :func:`vlmpose_core.secrets.redact`."""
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


def _scene_files(path: Path, exclude: Path | None = None) -> list[tuple[str, Path]]:
    """``(relative name, file)`` of a scene, sorted: the file itself, or every file of a folder.

    In a folder, hidden names, a top-level ``output/`` (where an Open6DOR task gets its
    prediction written) and ``exclude`` (a session folder kept inside the scene folder) are left out.
    """
    if path.is_file():
        return [(path.name, path)]
    skip = None if exclude is None else Path(exclude).resolve()
    if skip is not None and not skip.is_relative_to(path.resolve()):
        skip = None  # only a session folder *inside* the scene folder is left out (not the scene inside a session)
    files = []
    for item in path.rglob("*"):
        rel = item.relative_to(path)
        if (not item.is_file() or any(part.startswith(".") for part in rel.parts) or rel.parts[0] == "output"
                or (skip is not None and item.resolve().is_relative_to(skip))):
            continue
        files.append((rel.as_posix(), item))
    return sorted(files)


def _file_sha256(path: Path) -> hashlib._Hash:
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest


def scene_hash(path: str | Path, exclude: Path | None = None) -> str:
    """sha256 (hex) of a scene: of the file itself (as ``sha256sum`` prints it), or, for a folder
    (OBJ folder, RGB-D capture, Open6DOR task), of each file's name and sha256 in sorted order."""
    path = Path(path)
    if path.is_file():
        return _file_sha256(path).hexdigest()
    digest = hashlib.sha256()
    for rel, item in _scene_files(path, exclude):
        digest.update(rel.encode() + b"\0" + _file_sha256(item).digest())
    return digest.hexdigest()


def _scene_arg(scene_args: Mapping[str, Any] | None) -> str:
    """Which scene argument names the scene's file or folder: ``rgbd`` or ``scene``."""
    return "rgbd" if (scene_args or {}).get("rgbd") else "scene"


def scene_reference(scene_source: str | Path | None, scene_args: Mapping[str, Any] | None,
                    session_root: Path) -> dict[str, Any]:
    """How a session finds its scene again on any machine (``header["scene"]["ref"]``).

    ``{"arg": "scene" | "rgbd", "path": absolute, "relative": path from the session folder (None
    if there is none), "sha256": scene_hash, "embedded": None}``; ``{}`` for a scene made in memory.
    """
    arg = _scene_arg(scene_args)
    source = scene_source or (scene_args or {}).get(arg)
    if not source or not Path(source).exists():
        return {}
    path = Path(source).expanduser().resolve()
    try:
        relative = os.path.relpath(path, Path(session_root).resolve())
    except ValueError:  # another drive
        relative = None
    return {"arg": arg, "path": str(path), "relative": relative, "sha256": scene_hash(path, session_root),
            "embedded": None}


def _changed(root: Path, path: Path, recorded: str, found: str) -> VlmposeError:
    return VlmposeError(f"the scene of session {root} changed: {path} has sha256 {found[:12]}, the session was "
                        f"recorded on {recorded[:12]}; put the recorded scene back, or start anew in another folder")


def resolve_session_scene(header: Mapping[str, Any], root: Path) -> Path | None:
    """The scene file or folder of a session: its embedded copy, else the recorded relative path, else
    the absolute one, the first that exists with the recorded sha256. None if the header names none.

    Refuses in one line (both hashes) when the scene exists but its content changed. Sessions
    without a hash (older ones) get their recorded path as it is.
    """
    root = Path(root)
    info = header.get("scene") or {}
    ref = info.get("ref") or {}
    recorded = (info.get("args") or {}).get(ref.get("arg") or _scene_arg(info.get("args"))) or info.get("source")
    candidates = [root / ref["embedded"] if ref.get("embedded") else None,
                  root / ref["relative"] if ref.get("relative") else None,
                  Path(ref["path"]) if ref.get("path") else None,
                  Path(recorded) if recorded else None]
    existing: list[Path] = []
    for path in candidates:
        if path is not None and path.exists() and path.resolve() not in [p.resolve() for p in existing]:
            existing.append(path)
    if not ref.get("sha256"):
        return existing[0] if existing else (Path(recorded) if recorded else None)
    first_mismatch = None
    for path in existing:
        found = scene_hash(path, root)
        if found == ref["sha256"]:
            return path
        first_mismatch = first_mismatch or (path, found)
    if first_mismatch is not None:
        raise _changed(root, first_mismatch[0], ref["sha256"], first_mismatch[1])
    raise VlmposeError(f"the scene of session {root} is not at {ref.get('path')} any more (nor embedded in the "
                       "session); pass it with --scene, or re-record with --embed-scene to keep it in the session")


def check_session_scene(header: Mapping[str, Any], root: Path, scene_source: str | Path | None) -> None:
    """Refuse (one line, both hashes) a scene given for a session whose recorded content differs."""
    ref = (header.get("scene") or {}).get("ref") or {}
    if not ref.get("sha256") or scene_source is None or not Path(scene_source).exists():
        return
    found = scene_hash(scene_source, root)
    if found != ref["sha256"]:
        raise _changed(Path(root), Path(scene_source), ref["sha256"], found)


def session_scene_args(header: Mapping[str, Any], root: Path, path: Path | None = ...) -> dict[str, Any]:  # type: ignore[assignment]
    """The recorded scene arguments with the scene's path as :func:`resolve_session_scene` finds it
    (``path``: already resolved)."""
    info = header.get("scene") or {}
    args = dict(info.get("args") or {})
    if path is ...:
        path = resolve_session_scene(header, root)
    if args and path is not None:
        args[(info.get("ref") or {}).get("arg") or _scene_arg(args)] = str(path)
    return args


def load_session_scene(header: Mapping[str, Any], root: Path):
    """The scene of a session, loaded from its recorded arguments (or its source path), found as
    :func:`resolve_session_scene` says (embedded copy, relative path, absolute path)."""
    path = resolve_session_scene(header, root)
    args = session_scene_args(header, root, path)
    try:
        from vlmpose_core.scene.io import load_scene, load_scene_from_args
    except ImportError as exc:
        raise VlmposeError(f"cannot load the session's scene: {exc}") from None
    if args:
        return load_scene_from_args(args)
    if path is not None:
        frame = header.get("frame") or {}
        return load_scene(path, up=frame.get("up"), front=frame.get("front"))
    raise VlmposeError(f"session {root} does not record its scene; pass the scene explicitly")


def embed_scene(session: Session, scene_path: str | Path) -> Path:
    """Copy the scene file or folder into ``<session>/scene/`` and record it in the header, so the
    folder alone (zipped, moved, sent) reopens anywhere. Returns the copy; does nothing when the
    session already holds a copy. A ``.gltf`` brings the files its buffers and images name.
    """
    source = Path(scene_path).expanduser().resolve()
    header = dict(session.header)
    info = dict(header.get("scene") or {})
    ref = dict(info.get("ref") or {}) or scene_reference(source, info.get("args"), session.root)
    if ref.get("embedded") and (session.root / ref["embedded"]).exists():
        return session.root / ref["embedded"]
    if not source.exists():
        raise VlmposeError(f"cannot embed the scene: {source} does not exist")
    found = scene_hash(source, session.root)
    if ref.get("sha256") and found != ref["sha256"]:
        raise _changed(session.root, source, ref["sha256"], found)
    session._writable()
    target = session.root / SCENE_DIR / source.name
    staging = Path(tempfile.mkdtemp(prefix=".scene.", dir=session.root))
    try:
        for rel, item in _scene_files(source, session.root) + _gltf_companions(source):
            (staging / source.name / rel if source.is_dir() else staging / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(item, staging / source.name / rel if source.is_dir() else staging / rel)
        if (session.root / SCENE_DIR).exists():
            shutil.rmtree(session.root / SCENE_DIR)
        os.replace(staging, session.root / SCENE_DIR)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    ref.update(sha256=found, embedded=target.relative_to(session.root).as_posix())
    info["ref"] = ref
    session.write_header({**header, "scene": info})
    return target


def _gltf_companions(path: Path) -> list[tuple[str, Path]]:
    """Files a ``.gltf`` names by relative URI (buffers, images), as ``(relative name, file)``."""
    if path.suffix.lower() != ".gltf" or not path.is_file():
        return []
    try:
        doc = json.loads(path.read_bytes())
    except ValueError:
        return []
    out = []
    for item in (doc.get("buffers") or []) + (doc.get("images") or []):
        uri = item.get("uri") if isinstance(item, dict) else None
        if uri and ":" not in uri and (path.parent / uri).is_file():
            out.append((uri, path.parent / uri))
    return out


class RoleModel(BaseModel):
    """One role's model in the header: the name and the options (never a key)."""

    model_config = ConfigDict(extra="allow")
    model: str
    options: dict[str, Any] = {}


class SceneInfo(BaseModel):
    """How the scene is loaded again: ``source`` path, scene ``args``, object names, ``ref`` (portable)."""

    model_config = ConfigDict(extra="allow")
    source: str | None = None
    args: dict[str, Any] = {}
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
        header = json.loads(path.read_bytes())
    except OSError as exc:
        raise VlmposeError(f"{path} cannot be read ({exc.strerror or exc})") from None
    except ValueError as exc:
        raise VlmposeError(f"{path} is not JSON ({exc}); the session header is damaged: {damaged}") from None
    if not isinstance(header, dict):
        raise VlmposeError(f"{path} holds a JSON {type(header).__name__}, not an object; the session header is "
                           f"damaged: {damaged}")
    version = header.get("version")
    if version not in READABLE_VERSIONS:
        raise VlmposeError(f"{path} has session format version {version!r}; this vlmpose reads versions "
                           f"{', '.join(map(str, READABLE_VERSIONS))} (a newer vlmpose wrote it? upgrade)")
    try:
        checked = SessionHeader.model_validate(header)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(str(x) for x in err['loc']) or 'header'}: {err['msg']}"
                             for err in exc.errors()[:3])
        raise VlmposeError(f"{path} is damaged ({problems}); {damaged}") from None
    except VlmposeError as exc:  # a LoopConfig value out of range
        raise VlmposeError(f"{path} is damaged (config: {exc}); {damaged}") from None
    return {**header, "config": {**header["config"], **checked.config.to_json()}}
