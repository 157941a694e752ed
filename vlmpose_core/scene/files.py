"""Writing a file so a reader sees the old one or the whole new one, never part of it.

The new content goes to a temporary file with a name of its own in the same folder (two writers of
one file never share it), is fsync'ed, then ``os.replace``'d onto the name: a link of that name is
replaced itself, never the file it points at. The one way vlmpose writes a file whole.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (its folder is made when missing)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    publish(write_temporary(path, data), path)


def write_temporary(path: Path, data: bytes) -> str:
    """``data`` in a new temporary file beside ``path``, not yet synced (:func:`publish` puts it in place); its
    path."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
    except BaseException:
        _unlink_quietly(tmp)
        raise
    return tmp


def publish(tmp: str, path: Path) -> None:
    """fsync the temporary file ``tmp``, then rename it to ``path``: ``path`` appears whole or not at all
    (``tmp`` is removed when that fails)."""
    try:
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        _unlink_quietly(tmp)
        raise


def _unlink_quietly(path: str) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass
