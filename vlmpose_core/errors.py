"""Exceptions that carry a message a user can act on.

Every error meant for a person derives from :class:`VlmposeError`; the command-line
entry points print ``str(error)`` as one line and exit non-zero, never a traceback.

A message of the core names what its caller gave by the field's name in backticks, as the Python API
spells it (`` `views` must be between 1 and 360``, ``pass `scene` (a path)``), never by a command-line
flag: the command line prints each such name as its flag (``--views``, ``--scene``).
"""

from __future__ import annotations

import contextlib
from typing import Any, Sequence


class VlmposeError(Exception):
    """An error whose message says what was wrong and what to do about it."""


class SceneError(VlmposeError):
    """A scene file or directory that cannot be loaded (names the file and the problem)."""


class AnswerError(VlmposeError):
    """A model answer that does not match the wire format; the message is shown to the model on re-ask."""


class TemplateError(VlmposeError):
    """A prompt template that cannot be filled (names the template and the field)."""


class StepError(VlmposeError):
    """A loop step that failed for good (after retries); the session keeps everything before it."""

    attempts: Sequence[Any] = ()
    """Every call the failed step made (``engine.agent.Attempt``), set by an agent that made calls."""


def cannot_write(path, exc: OSError, kept: str) -> VlmposeError:
    """The one line for a failed write of ``path``: the file, why (a full disk said as such), what is kept
    (``kept``, e.g. "the session keeps every step before this one") and what to do."""
    import errno

    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return VlmposeError(
            f"cannot write {path}: the disk is full; {kept}: free some space and run the same command again to resume"
        )
    return VlmposeError(
        f"cannot write {path} ({exc.strerror or exc}); {kept}: fix that and run the same command again to resume"
    )


@contextlib.contextmanager
def writing(path, kept: str):
    """Inside this block an OSError becomes :func:`cannot_write`'s one line naming ``path``."""
    try:
        yield
    except OSError as exc:
        raise cannot_write(path, exc, kept) from None
