"""The command line's scene options: ``--scene PATH`` / ``--rgbd DIR`` and how to load them.

:func:`add_scene_arguments` adds the options to a parser, :func:`scene_args_of` records their
values (to store in a session), and :func:`scene_from_args` loads the scene they name through
:func:`vlmpose_core.scene.io.load_scene_from_args`, which also reopens a recorded session's scene.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the scene modules import numpy; --help needs neither
    from vlmpose_core.scene.model import Scene


def add_scene_arguments(parser, *, required: bool = False) -> None:
    """Add ``--scene PATH``, ``--rgbd DIR``, ``--up``, ``--front``, ``--split`` to an argparse parser.

    required : say in the help that one of ``--scene``/``--rgbd`` must be given;
        :func:`scene_from_args` refuses a missing scene either way (one clear line).
    """
    from vlmpose_core.cli.values import path_value, positive_number

    group = parser.add_argument_group("scene (one of --scene PATH or --rgbd DIR is required)" if required else "scene")
    group.add_argument("--scene", metavar="PATH", default=None, type=path_value,
                       help="scene file or folder: .glb/.gltf, .obj/.ply, a folder of .obj (+manifest.json), "
                            "or an Open6DOR task folder")
    group.add_argument("--rgbd", metavar="DIR", default=None, type=path_value, help="RGB-D capture folder (lifted to point clouds)")
    group.add_argument("--up", metavar="AXIS", default=None, help="world up axis, e.g. +y (glTF/OBJ default) or +z")
    group.add_argument("--front", metavar="AXIS", default=None, help="world front axis (toward the default viewer)")
    group.add_argument("--split", action="store_true", help="one object per connected component of each mesh (e.g. a single scanned scene)")
    group.add_argument("--depth-scale", type=positive_number(), default=None, metavar="N",
                       help="RGB-D: depth.png units per metre (default 1000 = millimetres)")
    group.add_argument("--rgbd-option", action="append", default=[], metavar="KEY=VALUE",
                       help="RGB-D segmentation setting, e.g. dbscan_eps=0.02 or outlier=radius (repeatable; "
                            "see vlmpose_core.scene.rgbd.SegmentOptions)")


def scene_args_of(args) -> dict:
    """Every :func:`add_scene_arguments` value of parsed ``args`` (paths absolute), to record in a
    session so the scene can be loaded again exactly (:func:`vlmpose_core.scene.io.load_scene_from_args`)."""
    import argparse

    probe = argparse.ArgumentParser(add_help=False)
    add_scene_arguments(probe)
    out = {}
    for name, default in vars(probe.parse_args([])).items():  # every scene option with its default
        value = getattr(args, name, default)
        if name in ("scene", "rgbd") and value:
            value = str(Path(value).expanduser().resolve())
        out[name] = value
    return out


def scene_from_args(args) -> Scene:
    """The scene named by ``--scene`` / ``--rgbd`` of parsed ``args`` (see :func:`add_scene_arguments`)."""
    from vlmpose_core.scene.io import load_scene_from_args

    return load_scene_from_args(vars(args))
