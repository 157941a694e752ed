"""The core names what a caller gave by its field (`` `views` ``, `` `session_dir` ``, see
:mod:`vlmpose_core.errors`); on the command line each is the flag that sets it."""

from __future__ import annotations

import re

FLAG_OF_FIELD = {
    "views": "--views", "size": "--size", "max_iterations": "--max-iterations", "preset": "--preset",
    "top_view": "--top-view", "instruction": "--instruction", "target": "--target", "related": "--related",
    "scene": "--scene", "rgbd": "--rgbd", "rgbd_option": "--rgbd-option", "up": "--up", "front": "--front",
    "embed_scene": "--embed-scene", "session_dir": "--out",
}
"""Field of the core -> the flag of ``vlmpose`` that gives it."""

_FIELD = re.compile(r"`(\w+)`")


def as_flags(message: str, flags: dict[str, str] | None = None) -> str:
    """``message`` with each `` `field` `` the command line has a flag for written as that flag (``flags``:
    another command's own, e.g. ``{"session_dir": "--session"}``, over :data:`FLAG_OF_FIELD`)."""
    known = {**FLAG_OF_FIELD, **(flags or {})}
    return _FIELD.sub(lambda m: known.get(m.group(1), m.group(0)), message)
