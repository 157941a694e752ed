"""The command line's scene options: ``--scene PATH`` / ``--rgbd DIR`` ..., made from the scene spec.

:func:`add_scene_arguments` adds one option per field of
:class:`~vlmpose_core.scene.spec.SceneSpec` (its help and metavar, the flag :func:`flag_of` the
field), :func:`scene_spec_of` reads them back as a SceneSpec (to store in a session), and
:func:`scene_from_args` loads the scene they name.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the scene modules import numpy; --help needs neither
    from vlmpose_core.scene.spec import SceneSpec
    from vlmpose_core.scene.model import Scene


def _argument(spec_field: dataclasses.Field) -> dict[str, Any]:
    """argparse keywords of one SceneSpec field (a path, a switch, a positive number, repeated KEY=VALUE)."""
    from vlmpose_core.cli.values import path_value, positive_number

    meta, kind = spec_field.metadata, spec_field.type
    words: dict[str, Any] = {"dest": spec_field.name, "help": meta["help"]}
    if kind == "bool":
        return {**words, "action": "store_true"}
    words["metavar"] = meta["metavar"]
    if kind.startswith("dict"):
        return {**words, "action": "append", "default": []}  # KEY=VALUE texts, read by scene_spec_of
    words["default"] = spec_field.default
    if meta["path"]:
        return {**words, "type": path_value}
    if kind.startswith("float"):
        return {**words, "type": positive_number()}
    return words


def add_scene_arguments(parser, *, required: bool = False) -> None:
    """Add ``--scene PATH``, ``--rgbd DIR``, ``--up``, ``--front``, ``--split``, ``--depth-scale``,
    ``--rgbd-option`` (one per SceneSpec field) to an argparse parser.

    required : say in the help that one of ``--scene``/``--rgbd`` must be given;
        :func:`scene_from_args` refuses a missing scene either way (one clear line).
    """
    from vlmpose_core.cli.fields import flag_of
    from vlmpose_core.scene.spec import SceneSpec

    group = parser.add_argument_group("scene (one of --scene PATH or --rgbd DIR is required)" if required else "scene")
    for spec_field in dataclasses.fields(SceneSpec):
        group.add_argument(flag_of(spec_field.name), **_argument(spec_field))


def scene_spec_of(args) -> SceneSpec:
    """The :class:`SceneSpec` of parsed ``args`` (an option not in ``args`` takes the field's default)."""
    from vlmpose_core.scene.spec import SceneSpec, rgbd_option_pairs

    values = {f.name: getattr(args, f.name) for f in dataclasses.fields(SceneSpec) if hasattr(args, f.name)}
    if isinstance(values.get("rgbd_options"), list):  # --rgbd-option KEY=VALUE ... (a bad one: one line)
        values["rgbd_options"] = rgbd_option_pairs(values["rgbd_options"])
    return SceneSpec(**values)


def scene_args_of(args) -> dict:
    """The scene spec of parsed ``args`` as a session records it (field names, paths absolute)."""
    return scene_spec_of(args).to_json()


def scene_from_args(args) -> Scene:
    """The scene named by ``--scene`` / ``--rgbd`` of parsed ``args`` (see :func:`add_scene_arguments`)."""
    from vlmpose_core.scene.io import load_scene_from_spec

    return load_scene_from_spec(scene_spec_of(args))
