"""How the loaders report problems: trimesh's own log is silenced while loading (our
messages go to ``scene.warnings`` or a :class:`~vlmpose_core.errors.SceneError`), and a
trimesh exception is quoted by its first line."""

from __future__ import annotations

import logging
from contextlib import contextmanager


@contextmanager
def quiet_trimesh():
    """Silence trimesh's own log warnings (missing textures ...) while loading; ours go to scene.warnings."""
    logger = logging.getLogger("trimesh")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def first_line(exc: BaseException) -> str:
    """The first line of an exception's text, at most 200 characters (``"no details"`` when empty)."""
    text = str(exc).strip().splitlines()
    return text[0][:200] if text else "no details"
