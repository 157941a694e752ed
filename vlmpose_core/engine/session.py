"""The on-disk session: a versioned folder written as the loop goes, readable back.

Layout of a session folder::

    session.json     {"version": 3 (1 and 2 are read too), "created", "instruction", "frame": {"up", "front"},
                      "scene_path", "scene": {"source", "spec" (SceneSpec fields; versions 1 and 2: "args",
                      the option names, read as the spec), "objects", "ref"}, "config" (LoopConfig fields),
                      "target", "related" (given names or None), "prompt_dir",
                      "models": {role: {"model", "options"}}}  (options never hold a key);
                     "ref" finds the scene on another machine: {"arg", "path", "relative",
                     "sha256", "embedded"} (:func:`scene_reference`, :func:`resolve_session_scene`)
    steps.jsonl      append-only events, one JSON object a line, each with an "event" tag:
                     the types of :data:`vlmpose_core.engine.events.EVENT_TYPES` (step, override,
                     branch, checkout, stop, resume, abandoned, set_agent, set_template,
                     step_templates, config, rename, template_text)
    images/          PNG files referenced by name from step records
    scene/           the scene file or folder itself, when embedded (``--embed-scene``, :func:`embed_scene`)
    result.json      written by ``vlmpose run`` (docs/contracts.md)
    .lock            flock'ed by the one process writing the session (readers never lock)

Every file but ``steps.jsonl`` is written atomically (:mod:`vlmpose_core.scene.files`), so a
crash leaves either the old or the new file, never half of one. Images are synced and renamed
into place on a background thread (the fsync overlaps the model call they were rendered for);
an event is appended only once every image written before it is in place, so no event on disk
names an image a crash could lose. ``steps.jsonl`` only grows: one
line appended (and fsync'ed) per event. A crash or a full disk can leave its last line cut short;
readers skip such a torn tail, and the next writer cuts it off (keeping the bytes in
``steps.jsonl.torn-<time>``) and says so in one line. Any other damage (a line in the middle
that is not a JSON object, a header that does not fit :class:`SessionHeader`) is refused with one
line naming the file and line. A step in flight at a crash is simply not recorded and is pending
again on reopen. No API key or Authorization header is ever written: the header keeps only
the *name* of the environment variable (``api_key_env``), and every string written passes
through :func:`vlmpose_core.secrets.redact` first.

A session folder may come from anyone: every file of it is read through
:mod:`vlmpose_core.engine.session_files` (image names stay inside ``images/``, links leading out
are refused, only regular files are opened, sizes, line lengths and JSON nesting are bounded,
sparse files are refused before they are read), and the torn-tail copy keeps at most one line's bytes.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np

from vlmpose_core.engine.session_files import (
    MAX_EVENTS_BYTES,
    MAX_IMAGE_BYTES,
    MAX_LINE_BYTES,
    SessionFileError,
    TooDeep,
    confined,
    json_value,
    read_limited,
)
from vlmpose_core.engine.session_header import HEADER_FILE, SESSION_VERSION, clean_header, read_header
from vlmpose_core.errors import VlmposeError, cannot_write, writing
from vlmpose_core.scene.files import atomic_write_bytes, publish, write_temporary
from vlmpose_core.secrets import redact_deep

EVENTS_FILE = "steps.jsonl"
IMAGES_DIR = "images"
LOCK_FILE = ".lock"
_HELD_LOCKS: dict[str, list] = {}  # resolved root -> [locked file, number of Session objects sharing it]


_SYNC_POOL = None
_SYNC_POOL_LOCK = threading.Lock()


def _sync_pool():
    """Two threads, shared by every session of the process, that make written images durable."""
    global _SYNC_POOL
    with _SYNC_POOL_LOCK:
        if _SYNC_POOL is None:
            from concurrent.futures import ThreadPoolExecutor

            _SYNC_POOL = ThreadPoolExecutor(max_workers=2, thread_name_prefix="vlmpose-fsync")
        return _SYNC_POOL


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
        self._lock: str | None = None  # the key of the lock held in _HELD_LOCKS
        self._scrub_header = False  # the header on disk holds a key: rewrite it clean on the first write
        self._publishing: list = []  # (image path, Future) of images still being synced (write_image)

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

            try:  # never through a link: a session from elsewhere cannot make this create a file outside it
                fh = os.fdopen(os.open(self.root / LOCK_FILE, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644), "r+b")
            except OSError as exc:
                raise VlmposeError(
                    f"cannot open {self.root / LOCK_FILE} ({exc.strerror or exc}); it must be a "
                    "plain file of the session (delete it if it is a link)"
                ) from None
            try:
                fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                fh.close()
                raise VlmposeError(
                    f"another process is writing the session in {self.root}; wait for it to "
                    "finish or stop it, or choose another `session_dir`"
                ) from None
            held = _HELD_LOCKS[key] = [fh, 0]
        held[1] += 1
        self._lock = key
        self._settle_tail()
        if self._scrub_header:  # the cleaned header, its version kept
            self._scrub_header = False
            with _writing(self.root / HEADER_FILE):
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
        keep, size, tail = _last_line_start(path)
        if keep == size:
            return
        if size - keep <= MAX_LINE_BYTES and _event_or_none(tail) is not None:
            _append_synced(path, b"\n")
            return
        backup = path.with_name(f"{EVENTS_FILE}.torn-{time.strftime('%Y%m%d-%H%M%S')}")
        while backup.exists():
            backup = backup.with_name(backup.name + "+")
        atomic_write_bytes(backup, tail)  # at most MAX_LINE_BYTES: a longer tail is no line of an event
        with path.open("r+b") as fh:
            fh.truncate(keep)
            fh.flush()
            os.fsync(fh.fileno())
        kept = "" if len(tail) == size - keep else f" (its first {len(tail):,} kept)"
        self.repaired = (
            f"cut a torn last line ({size - keep} bytes, what a crash or a full disk leaves) from "
            f"{path}; the cut bytes are in {backup.name}{kept}"
        )
        print(f"vlmpose: {self.repaired}", file=sys.stderr, flush=True)

    def repair(self) -> str | None:
        """Take the write lock now and cut a torn tail (see :meth:`_settle_tail`); the notice, if any.

        Writers do this on their first write anyway; calling it first reports the cut before any step.
        """
        self._writable()
        return self.repaired

    def close(self) -> None:
        """Release this object's share of the write lock (images still being synced are waited for)."""
        if self._lock is None:
            return
        try:
            self.settle_images()
        except VlmposeError:
            pass  # no event names them; the write that needed them already failed or never came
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
            raise VlmposeError(
                f"{root / EVENTS_FILE} appeared while the session was being created; choose another folder"
            ) from None
        with _writing(root / HEADER_FILE):
            atomic_write_json(root / HEADER_FILE, head)
        return session

    @staticmethod
    def check_new(root: Path) -> None:
        """Refuse (one line) a folder a new session cannot start in: one holding a session, or the
        ``steps.jsonl`` of one whose header is gone (never overwritten)."""
        root = Path(root)
        if (root / HEADER_FILE).exists():
            raise VlmposeError(f"{root} already holds a session; open it to resume, or choose another `session_dir`")
        if (root / EVENTS_FILE).exists():
            raise VlmposeError(
                f"{root} holds {EVENTS_FILE} but no {HEADER_FILE} (the steps of a session whose "
                f"header is gone); restore {HEADER_FILE} from a copy to resume it, or choose "
                "another folder (`session_dir`)"
            )

    @classmethod
    def exists(cls, root: Path) -> bool:
        return (Path(root) / HEADER_FILE).is_file()

    @classmethod
    def open(cls, root: Path) -> "Session":
        """Read a session folder back (any version this code knows); damaged files are refused in one line."""
        root = Path(root)
        path = root / HEADER_FILE
        if not path.is_file():
            raise VlmposeError(
                f"{root} is not a vlmpose session (no {HEADER_FILE}); pass a folder a run "
                "or the viewer wrote (`session_dir`)"
            )
        header = read_header(confined(root, ".", HEADER_FILE, "session header"))
        session = cls(root, clean_header(header))
        session._scrub_header = session.header != header
        events = root / EVENTS_FILE
        if os.path.lexists(events):  # whatever it is: a FIFO or a link out is refused, not skipped
            confined(root, ".", EVENTS_FILE, "session events file")
            session._records, session._lines_read = parse_events(
                read_limited(events, MAX_EVENTS_BYTES, "session events file"), events
            )
        return session

    def events(self) -> Iterator[dict[str, Any]]:
        """The events in the order written (a torn last line is left out)."""
        for _, event in self._records:
            yield event

    def numbered_events(self) -> Iterator[tuple[int, dict[str, Any]]]:
        """``(line number in steps.jsonl, 1-based; event)`` pairs, so a reader can name a bad line."""
        yield from self._records

    def append(self, *events: Mapping[str, Any], redacted: bool = False) -> None:
        """Append events, one line each, to ``steps.jsonl`` in one write (flushed and fsync'ed once);
        never rewrites the file.

        A write that fails half-way (e.g. a full disk) is cut back off, so the file stays whole and
        holds none of ``events``.
        redacted : the caller already passed the events through :func:`redact_deep` (the engine does,
            to apply what is written); they are not walked a second time.
        """
        self._writable()
        lines = [
            json.dumps(dict(event) if redacted else redact_deep(dict(event)), default=_json_default) + "\n"
            for event in events
        ]
        self.settle_images()  # every image an event can name is on disk before the event is
        path = self.root / EVENTS_FILE
        with _writing(path):
            _append_synced(path, "".join(lines).encode())
        for line in lines:
            self._lines_read += 1
            self._records.append((self._lines_read, json.loads(line)))

    def write_header(self, header: Mapping[str, Any]) -> None:
        self._writable()
        self.header = clean_header({**dict(header), "version": SESSION_VERSION})
        with _writing(self.root / HEADER_FILE):
            atomic_write_json(self.root / HEADER_FILE, self.header)

    def image_path(self, name: str) -> Path:
        """Where image ``name`` is: inside ``images/`` (a name leading out of it is refused in one line)."""
        return confined(self.root, IMAGES_DIR, name, "session image")

    def write_image(self, name: str, rgb: np.ndarray) -> str:
        """Save an (H, W, 3) uint8 image as PNG under ``images/``; returns its name.

        The file is written now and synced and renamed into place on a background thread
        (:meth:`settle_images`): it appears whole or not at all, before any event that names it.
        """
        self._writable()
        import io

        from PIL import Image

        buf = io.BytesIO()
        Image.fromarray(np.ascontiguousarray(np.asarray(rgb, dtype=np.uint8))).save(buf, format="PNG", compress_level=1)
        path = self.image_path(name)
        with _writing(path):
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = write_temporary(path, buf.getvalue())
        self._publishing.append((path, _sync_pool().submit(publish, tmp, path)))
        return name

    def settle_images(self) -> None:
        """Wait until every image written so far is synced and in place (see :meth:`write_image`).

        Images are written at once but synced on a background thread, so the fsync overlaps the
        model call the images were rendered for; :meth:`append` waits here first, so no event
        on disk ever names an image that a crash could lose. A failed write is one line.
        """
        while self._publishing:
            path, done = self._publishing.pop(0)
            try:
                done.result()
            except OSError as exc:
                for _, rest in self._publishing:  # the others still finish (or fail) on their own
                    rest.exception()
                self._publishing.clear()
                raise cannot_write(path, exc, SESSION_KEPT) from None

    def read_image(self, name: str) -> np.ndarray:
        """(H, W, 3) uint8 image recorded under ``name`` (a regular file inside ``images/``, bounded)."""
        import io

        from PIL import Image, UnidentifiedImageError

        path = self.image_path(name)
        data = read_limited(path, MAX_IMAGE_BYTES, "session image")
        try:
            with Image.open(io.BytesIO(data)) as im:
                return np.asarray(im.convert("RGB"))
        except (UnidentifiedImageError, Image.DecompressionBombError, OSError, ValueError) as exc:
            raise SessionFileError(
                f"session image {path} is not a readable image ({exc}); restore it from a copy of the session"
            ) from None

    def write_json(self, name: str, data: Any) -> Path:
        self._writable()
        path = self.root / name
        with _writing(path):
            atomic_write_json(path, redact_deep(data))
        return path


SESSION_KEPT = "the session keeps every step finished so far"


def _writing(path: Path):
    """An OSError while writing ``path`` becomes one line naming it (a full disk said as such)."""
    return writing(path, SESSION_KEPT)


def _append_synced(path: Path, data: bytes) -> None:
    """Append ``data`` to ``path`` and fsync; a write that fails part-way is cut back off."""
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        size = os.fstat(fd).st_size
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view) :]
            os.fsync(fd)
        except OSError:
            os.ftruncate(fd, size)
            raise
    finally:
        os.close(fd)


def _event_or_none(line: bytes) -> dict[str, Any] | None:
    """The JSON object on one line of ``steps.jsonl``, or None if the line is not one."""
    try:
        value = json_value(line)
    except ValueError:  # JSONDecodeError, UnicodeDecodeError for bytes that are not UTF-8, nesting too deep
        return None
    return value if isinstance(value, dict) else None


def _why_not(line: bytes) -> str:
    """`` (nested deeper than N levels)`` when that is why ``line`` is refused, else ``""``."""
    try:
        json_value(line)
    except TooDeep as exc:
        return f" ({exc})"
    except ValueError:
        pass
    return ""


def _last_line_start(path: Path) -> tuple[int, int, bytes]:
    """(offset after the last newline of ``path``, its size, at most MAX_LINE_BYTES of the bytes from there).

    Read backwards in chunks, so a file is never read whole here.
    """
    with path.open("rb") as fh:
        size = end = fh.seek(0, os.SEEK_END)
        keep = 0
        while end > 0:
            start = max(0, end - (1 << 20))
            fh.seek(start)
            found = fh.read(end - start).rfind(b"\n")
            if found >= 0:
                keep = start + found + 1
                break
            end = start
        fh.seek(keep)
        return keep, size, fh.read(min(size - keep, MAX_LINE_BYTES))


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
        if len(line) > MAX_LINE_BYTES:
            raise SessionFileError(
                f"{path} line {number} is {len(line):,} bytes, longer than the {MAX_LINE_BYTES:,} "
                "an event may take (the file is damaged or was made so); restore it from a copy, "
                "or start anew in another folder"
            )
        if not line.strip():
            continue
        event = _event_or_none(line)
        if event is None:
            raise VlmposeError(
                f"{path} line {number} is not a JSON object{_why_not(line)} (the file is damaged); restore it "
                f"from a copy, or delete line {number} and the lines after it to go back to the "
                "steps before, or start anew in another folder"
            )
        records.append((number, event))
    event = _event_or_none(tail) if tail.strip() and len(tail) <= MAX_LINE_BYTES else None
    if event is not None:
        records.append((len(lines) + 1, event))
        return records, len(lines) + 1
    return records, len(lines)
