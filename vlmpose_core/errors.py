"""Exceptions that carry a message a user can act on.

Every error meant for a person derives from :class:`VlmposeError`; the command-line
entry points print ``str(error)`` as one line and exit non-zero, never a traceback.
"""

from __future__ import annotations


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
