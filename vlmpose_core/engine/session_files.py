"""Reading a session's files as untrusted input: confined to the folder, regular files only, bounded.

A session folder may come from anyone (zipped, mailed, downloaded), so every name it holds is
checked before anything is opened:

- :func:`confined` resolves a name from a session file inside one of its folders (``images/``,
  ``scene/``): an absolute name, a ``..`` part, or a symlink leading out is refused;
- :func:`read_limited` reads a regular file only (a FIFO, device or socket is refused without
  blocking: the file is opened non-blocking and checked with ``fstat``), at most ``limit``
  bytes, and refuses a sparse file (far fewer blocks on disk than its size says) before reading;
- :func:`json_value` parses one JSON text and refuses nesting deeper than :data:`MAX_JSON_DEPTH`
  (instead of a ``RecursionError``).

Each refusal is one :class:`~vlmpose_core.errors.VlmposeError` line naming the file.
"""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path
from typing import Any, Iterable

from vlmpose_core.errors import VlmposeError

MAX_EVENTS_BYTES = 256 << 20
"""Largest ``steps.jsonl`` read (a long session of a thousand steps is a few tens of MB)."""
MAX_LINE_BYTES = 16 << 20
"""Longest line of ``steps.jsonl`` (one event); also the most of a torn tail that is kept."""
MAX_HEADER_BYTES = 4 << 20
"""Largest ``session.json``."""
MAX_IMAGE_BYTES = 64 << 20
"""Largest recorded PNG (a 4096 px view is about 50 MB uncompressed)."""
MAX_JSON_DEPTH = 64
"""Deepest nesting of arrays and objects in one event or header (real ones stay under 10)."""
SPARSE_MIN_BYTES = 1 << 20
"""Files at least this large whose blocks on disk cover under 1/8 of their size are refused as sparse."""


class SessionFileError(VlmposeError):
    """A file or name of a session that is refused (outside the session, not a regular file, too large)."""


def _untrusted_note() -> str:
    return "the session folder is damaged or was made to read other files; remove that entry or use another copy"


def confined(root: Path, folder: str, name: Any, what: str) -> Path:
    """``root/folder/name`` resolved, refused (one line) unless it stays inside ``root/folder``.

    ``name`` comes from a session file: it must be a relative name without ``..``; symlinks are
    followed only while they stay inside the folder.
    """
    base = Path(root) / folder
    if not isinstance(name, str) or not name or "\0" in name:
        raise SessionFileError(f"{what} {name!r} is not a file name inside {base}; {_untrusted_note()}")
    rel = Path(name)
    if rel.is_absolute() or ".." in rel.parts:
        raise SessionFileError(f"{what} {name!r} points outside {base} (an absolute name or '..'); {_untrusted_note()}")
    inside = inside_folder(root, folder, what)
    path = (base / rel).resolve()
    if not path.is_relative_to(inside):
        raise SessionFileError(f"{what} {base / rel} is a link to {path}, outside {base}; {_untrusted_note()}")
    return path


def inside_folder(root: Path, folder: str, what: str) -> Path:
    """``root/folder`` resolved, refused (one line) when it is itself a link or lies outside ``root``
    (an ``images/`` that links to another folder would take every name in it along)."""
    base = Path(root) / folder
    if folder in ("", "."):  # the session folder itself: named by the person, a link to it is theirs
        return base.resolve()
    if base.is_symlink():
        raise SessionFileError(
            f"{what}: {base} is a link to {base.resolve()}, not a folder of the session; {_untrusted_note()}"
        )
    inside = base.resolve()
    if not inside.is_relative_to(Path(root).resolve()):
        raise SessionFileError(f"{what}: {base} lies outside the session folder {root}; {_untrusted_note()}")
    return inside


def check_regular(path: Path, st: os.stat_result, limit: int, what: str) -> None:
    """Refuse (one line) a file that is not regular, larger than ``limit`` or sparse."""
    if not stat.S_ISREG(st.st_mode):
        raise SessionFileError(
            f"{what} {path} is not a regular file (a FIFO, device, socket or folder); {_untrusted_note()}"
        )
    if st.st_size > limit:
        raise SessionFileError(
            f"{what} {path} is {st.st_size:,} bytes, more than the {limit:,} a session file "
            f"may hold; {_untrusted_note()}"
        )
    if is_sparse(st):
        raise SessionFileError(
            f"{what} {path} is a sparse file ({st.st_size:,} bytes, {st.st_blocks * 512:,} on "
            f"disk): holes, not recorded data; {_untrusted_note()}"
        )


def is_sparse(st: os.stat_result) -> bool:
    """A file that says it is large but holds few blocks (``truncate -s 2G``); never read whole."""
    blocks = getattr(st, "st_blocks", None)
    return blocks is not None and st.st_size >= SPARSE_MIN_BYTES and blocks * 512 * 8 < st.st_size


def open_regular(path: Path, limit: int, what: str) -> int:
    """A file descriptor of ``path`` opened for reading, after :func:`check_regular` on the open file.

    Opened non-blocking, so a FIFO (which would wait for a writer) is refused at once.
    """
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise SessionFileError(f"{what} {path} is missing") from None
    except OSError as exc:
        raise SessionFileError(f"{what} {path} cannot be read ({exc.strerror or exc})") from None
    try:
        check_regular(path, os.fstat(fd), limit, what)
        os.set_blocking(fd, True)
    except BaseException:
        os.close(fd)
        raise
    return fd


def read_limited(path: Path, limit: int, what: str) -> bytes:
    """The bytes of the regular file ``path`` (at most ``limit``; see :func:`open_regular`)."""
    fd = open_regular(path, limit, what)
    try:
        with os.fdopen(fd, "rb") as fh:
            data = fh.read(limit + 1)
    except OSError as exc:
        raise SessionFileError(f"{what} {path} cannot be read ({exc.strerror or exc})") from None
    if len(data) > limit:  # it grew while being read
        raise SessionFileError(
            f"{what} {path} is more than the {limit:,} bytes a session file may hold; {_untrusted_note()}"
        )
    return data


class TooDeep(ValueError):
    """JSON nested deeper than :data:`MAX_JSON_DEPTH`."""


def json_value(text: bytes | str, max_depth: int = MAX_JSON_DEPTH) -> Any:
    """``json.loads(text)``, with nesting deeper than ``max_depth`` raised as :class:`TooDeep`
    (a ValueError, like a syntax error) rather than a RecursionError or a value too deep to walk.
    ``NaN`` and ``Infinity`` (which Python's json reads, though JSON has no such numbers) are refused."""
    try:
        value = json.loads(text, parse_constant=_no_constant)
    except RecursionError:
        raise TooDeep(f"JSON nested deeper than {max_depth} levels") from None
    if _depth_over(value, max_depth):
        raise TooDeep(f"JSON nested deeper than {max_depth} levels")
    return value


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a JSON number")


def _depth_over(value: Any, limit: int) -> bool:
    stack = [(value, 1)]
    while stack:
        item, depth = stack.pop()
        children: Iterable[Any]
        if isinstance(item, dict):
            children = item.values()
        elif isinstance(item, list):
            children = item
        else:
            continue
        if depth > limit:
            return True
        stack.extend((child, depth + 1) for child in children if isinstance(child, (dict, list)))
    return False
