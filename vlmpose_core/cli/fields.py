"""The core names what a caller gave by its field (`` `views` ``, `` `session_dir` ``, see
:mod:`vlmpose_core.errors`); on the command line each is the flag that sets it.

:func:`flag_of` is the one rule from a field to its flag: ``--`` and the name with dashes, a switch
that is on by default (a LoopConfig ablation) ``--no-<name>``, and the few of :data:`FLAG_OF_FIELD`.
The flags of the loop settings and the scene are made by this rule, so an error naming a field and
the flag that sets it cannot disagree.
"""

from __future__ import annotations

import functools
import re

FLAG_OF_FIELD = {"elevation_deg": "--elevation", "session_dir": "--out", "rgbd_options": "--rgbd-option"}
"""The fields whose flag is not ``--<field with dashes>``."""

OTHER_FIELDS = (
    "instruction",
    "target",
    "related",
    "embed_scene",
    "session_dir",
    "max_images",
    "image_policy",
    "image_format",
    "max_image_side",
    "jpeg_quality",
    "timeout",
    "cache_dir",
    "model",
    "api_base",
    "router",
    "api_key_env",
)
"""Fields of ``vlmpose run`` besides the loop settings and the scene: its own, the agent's call settings a
core message names (their flags, in ``loop_options.AGENT_FLAGS``, follow :func:`flag_of`), the model and
its routing."""

_FIELD = re.compile(r"`(\w+)`")


@functools.lru_cache(maxsize=1)
def _switched_off() -> frozenset[str]:
    """LoopConfig's switches that are on by default: their flag turns them off (``--no-multiview``)."""
    from vlmpose_core.engine.config import loop_fields

    return frozenset(f.name for f in loop_fields() if f.type == "bool" and f.default is True)


def flag_of(name: str) -> str:
    """The flag of ``vlmpose`` that sets the field ``name``."""
    if name in FLAG_OF_FIELD:
        return FLAG_OF_FIELD[name]
    dashed = name.replace("_", "-")
    return f"--no-{dashed}" if name in _switched_off() else f"--{dashed}"


@functools.lru_cache(maxsize=1)
def fields_with_flags() -> dict[str, str]:
    """Every field the command line has a flag for -> that flag (:func:`flag_of`): the loop settings, the
    scene spec and :data:`OTHER_FIELDS`."""
    from vlmpose_core.engine.config import loop_fields
    from vlmpose_core.scene.spec import scene_fields

    return {name: flag_of(name) for name in [*(f.name for f in loop_fields()), *scene_fields(), *OTHER_FIELDS]}


def as_flags(message: str, flags: dict[str, str] | None = None) -> str:
    """``message`` with each `` `field` `` the command line has a flag for written as that flag (``flags``:
    another command's own, e.g. ``{"session_dir": "--session"}``, over :func:`fields_with_flags`)."""
    known = {**fields_with_flags(), **(flags or {})}
    return _FIELD.sub(lambda m: known.get(m.group(1), m.group(0)), message)
