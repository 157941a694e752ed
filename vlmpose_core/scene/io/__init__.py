"""Scene loaders: the files people have -> :class:`~vlmpose_core.scene.model.Scene`.

``load_scene(path, *, up=None, front=None, split=False)`` reads

- ``.glb`` / ``.gltf`` (:mod:`~vlmpose_core.scene.io.gltf`): every node that carries a mesh
  is an object named by the node (else the mesh), posed by the node's world transform;
  ``extras`` give ``semantic_axes`` and ``scenery``; textures are kept.
- a directory of ``.obj`` files (+ ``.mtl`` + textures), optionally with a ``manifest.json``
  or in a ``mesh/`` / ``meshes/`` subfolder, and a single ``.obj`` / ``.ply`` / ``.stl`` /
  ``.off`` (:mod:`~vlmpose_core.scene.io.mesh`). A PLY without faces is a coloured point cloud.
- a folder of a kind with its own reader, such as an Open6DOR V2 task folder
  (:mod:`~vlmpose_core.scene.io.folder_kinds`, :mod:`~vlmpose_core.scene.io.open6dor_task`).

``split=True`` (any format) turns each mesh object into one object per connected
component (``<name>_1``, ``<name>_2`` ...), e.g. a single scanned tabletop mesh.

Frame: from the format (+y up, +z front) unless ``up``/``front`` are given
(:meth:`WorldFrame.from_spec`). Problems with the input raise :class:`SceneError` with one
line naming the file; recoverable ones (missing texture, duplicate names, odd scale) go
to ``scene.warnings``. A scene under 1e-6 m or over 1e4 m across (a wrong unit, far beyond
a warning) and an object with no size (every vertex at one point) are refused at load.

``load_scene_from_spec(spec)`` loads the scene a :class:`~vlmpose_core.scene.spec.SceneSpec` names
(``scene``, ``rgbd``, ``up``, ``front``, ``split``, ``depth_scale``, ``rgbd_options``; the command
line's ``--scene`` ... options are made from it), so a session reopens its scene exactly;
``load_scene_from_args(mapping)`` the same from recorded fields (a version 1/2 session's ``scene.args`` too).

``save_scene_glb(scene, path, poses=None)`` (:mod:`~vlmpose_core.scene.io.export`) writes a
scene (at ``poses``) as a .glb that ``load_scene`` reads back with the same names, poses and
semantic axes.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from vlmpose_core.errors import SceneError, VlmposeError
from vlmpose_core.geometry.frame import WorldFrame
from vlmpose_core.scene.io.export import save_scene_glb
from vlmpose_core.scene.io.folder_kinds import folder_kind_of, load_folder_kind
from vlmpose_core.scene.io.gltf import load_gltf
from vlmpose_core.scene.io.mesh import MESH_SUFFIXES, load_mesh_file, load_obj_dir, obj_folder, split_objects
from vlmpose_core.scene.io.messages import quiet_trimesh
from vlmpose_core.scene.spec import SceneSpec
from vlmpose_core.scene.model import Scene, SceneObject

__all__ = [
    "MESH_SUFFIXES",
    "SAMPLE_SCENES_DIR",
    "load_scene",
    "load_scene_from_args",
    "load_scene_from_spec",
    "rgbd_options_of",
    "SceneSpec",
    "sample_scene_path",
    "save_scene_glb",
]

SAMPLE_SCENES_DIR = Path(str(resources.files("vlmpose_samples")))
"""The bundled sample scenes (``kitchen.glb``, ...): the package data ``vlmpose_samples`` (``sample_scenes/``
of a source checkout)."""

ABSURD_EXTENT_M = 20.0
"""A scene larger than this (metres, AABB edge) is probably in millimetres/centimetres."""
TINY_EXTENT_M = 0.01
UNUSABLE_TINY_M = 1e-6
"""A scene whose largest AABB edge is below this (metres) cannot be rendered usefully: refused at load."""
UNUSABLE_HUGE_M = 1e4
"""A scene whose largest AABB edge is above this (metres) is refused at load (far outside a tabletop)."""


def sample_scene_path(name: str = "kitchen") -> Path:
    """Path of a bundled sample scene by stem (``kitchen`` -> ``sample_scenes/kitchen.glb``)."""
    path = SAMPLE_SCENES_DIR / (name if name.endswith(".glb") else f"{name}.glb")
    if not path.exists():
        known = ", ".join(sorted(p.stem for p in SAMPLE_SCENES_DIR.glob("*.glb"))) or "none"
        raise SceneError(f"{path}: no such sample scene; bundled scenes: {known}")
    return path


def load_scene(path: str | Path, *, up: str | None = None, front: str | None = None, split: bool = False) -> Scene:
    """Load a scene file or folder (see the module docstring for the formats).

    up, front : ``"+z"``-style world axes overriding the format's frame.
    split : make one object per connected component of each (non-scenery) mesh object.
    """
    import trimesh  # noqa: F401  (heavy; imported on first use)

    path = Path(path).expanduser()
    if not path.exists():
        raise SceneError(f"{path}: no such file or directory")
    frame = WorldFrame.from_spec(up, front)
    warnings: list[str] = []
    with quiet_trimesh():
        special = folder_kind_of(path)
        if special is not None:
            return load_folder_kind(*special, up=up, front=front)
        objects, frame = _load_objects(path, frame, up, front, warnings)
    if not objects:
        raise SceneError(f"{path}: the scene has no geometry (no meshes or points found)")
    if split:
        objects = split_objects(objects, frame, path, warnings)
    _dedupe_names(objects, path, warnings)
    for obj in objects:
        v = obj.local_vertices()
        if not np.isfinite(v).all():
            bad = int((~np.isfinite(v).all(axis=1)).sum())
            raise SceneError(
                f"{path}: object '{obj.name}' has {bad} vertices with NaN or infinite coordinates; "
                "fix or remove them in the source file"
            )
        if not np.isfinite(obj.pose).all():
            raise SceneError(f"{path}: object '{obj.name}' has a NaN or infinite transform")
    scene = Scene(objects=objects, frame=frame, source=path, warnings=warnings)
    _check_scale(scene, path)
    _check_sizes(scene, path)
    return scene


def _load_objects(
    path: Path, frame: WorldFrame, up, front, warnings: list[str]
) -> tuple[list[SceneObject], WorldFrame]:
    """(objects, frame) of a scene file or folder."""
    if path.is_dir():
        objects = load_obj_dir(obj_folder(path), frame, warnings)
    else:
        suffix = path.suffix.lower()
        if suffix in (".glb", ".gltf"):
            objects, declared = load_gltf(path, warnings)
            if declared is not None and up is None and front is None:
                frame = declared
        elif suffix in MESH_SUFFIXES:
            objects = load_mesh_file(path, frame, warnings)
        else:
            raise SceneError(
                f"{path}: unsupported scene format '{path.suffix}'; "
                f"use .glb, .gltf, {', '.join(MESH_SUFFIXES)} or a folder of .obj files"
            )
    return objects, frame


def _load_rgbd(path: Path, **options) -> Scene:
    """``rgbd.load_rgbd(path, **options)``, imported on first use (it needs Open3D)."""
    try:
        from vlmpose_core.scene import rgbd
    except ImportError as exc:
        raise VlmposeError(
            f"{path}: RGB-D input needs vlmpose_core.scene.rgbd, which is not available ({exc})"
        ) from None
    if not hasattr(rgbd, "load_rgbd"):
        raise VlmposeError(
            f"{path}: RGB-D input is not supported by this install (vlmpose_core.scene.rgbd has no load_rgbd)"
        )
    return rgbd.load_rgbd(path, **options)


# ----------------------------------------------------------------------------- checks


def _dedupe_names(objects: list[SceneObject], path: Path, warnings: list[str]) -> None:
    seen: set[str] = set()
    for obj in objects:
        if obj.name not in seen:
            seen.add(obj.name)
            continue
        base, k = obj.name, 2
        while f"{base}_{k}" in seen:
            k += 1
        obj.name = f"{base}_{k}"
        seen.add(obj.name)
        warnings.append(f"{path}: two objects are named '{base}'; renamed the later one to '{obj.name}'")


def _check_scale(scene: Scene, path: Path) -> None:
    """Refuse a scene too small or too large to render; warn about one in an unlikely unit."""
    size = scene.aabb()[1] - scene.aabb()[0]
    biggest = float(size.max())
    dims = " x ".join(f"{s:.3g}" for s in size)
    if not UNUSABLE_TINY_M <= biggest <= UNUSABLE_HUGE_M:
        raise SceneError(
            f"{path}: the scene's bounding box is {dims} m, too {'small' if biggest < 1 else 'large'} "
            f"to render (vlmpose works in metres, a scene between {UNUSABLE_TINY_M:g} and "
            f"{UNUSABLE_HUGE_M:g} m across); re-export it in metres"
        )
    if biggest > ABSURD_EXTENT_M:
        scene.warnings.append(
            f"{path}: scene bounding box is {dims} m, far larger than a tabletop; "
            "is it in millimetres or centimetres? (vlmpose expects metres)"
        )
    elif biggest < TINY_EXTENT_M:
        scene.warnings.append(
            f"{path}: scene bounding box is {dims} m, smaller than 1 cm; "
            "is it in the wrong unit? (vlmpose expects metres)"
        )


def _check_sizes(scene: Scene, path: Path) -> None:
    """Refuse an object with no size at all (every vertex at one point): it cannot be seen, framed or moved.

    A flat object (one zero edge, e.g. a sheet) is fine; see :func:`vlmpose_core.geometry.pose.axis_length`.
    """
    scene_size = float(np.ptp(scene.aabb(), axis=0).max())
    for obj in scene.objects:
        v = obj.local_vertices()
        if float(np.ptp(v, axis=0).max()) <= 1e-9 * scene_size:
            raise SceneError(
                f"{path}: object '{obj.name}' has no size (all its {len(v)} vertices are at one "
                "point); remove it from the scene or fix its geometry"
            )


# ----------------------------------------------------------------------------- recorded arguments


def rgbd_options_of(spec: SceneSpec | Mapping[str, Any]) -> dict:
    """``depth_scale`` and ``rgbd_options`` of a scene spec (or recorded scene arguments) as keyword
    options of ``rgbd.load_rgbd``."""
    spec = spec if isinstance(spec, SceneSpec) else SceneSpec.from_json(spec)
    options: dict = dict(spec.rgbd_options)
    if spec.depth_scale is not None:
        options["depth_scale"] = float(spec.depth_scale)
    return options


def load_scene_from_args(args: Mapping[str, Any]) -> Scene:
    """The scene that recorded scene arguments name (a :class:`SceneSpec`'s fields, or a version 1/2
    session's ``scene.args``; missing keys mean "not given"): see :func:`load_scene_from_spec`."""
    return load_scene_from_spec(SceneSpec.from_json(args))


def load_scene_from_spec(spec: SceneSpec) -> Scene:
    """The scene that ``spec`` names: ``scene`` (a path for :func:`load_scene`, with ``up``, ``front``,
    ``split``) or ``rgbd`` (an RGB-D folder, with ``up``, ``front``, ``depth_scale``, ``rgbd_options``)."""
    scene_path, rgbd_path, up, front = spec.scene, spec.rgbd, spec.up, spec.front
    if scene_path and rgbd_path:
        raise VlmposeError("give either `scene` (a path) or `rgbd` (a folder), not both")
    if rgbd_path:
        path = Path(rgbd_path).expanduser()
        if not path.exists():
            raise SceneError(f"{path}: no such RGB-D folder")
        return _load_rgbd(path, up=up, front=front, **rgbd_options_of(spec))
    if not scene_path:
        raise VlmposeError(
            f"no scene given; pass `scene` (a path, e.g. {SAMPLE_SCENES_DIR / 'kitchen.glb'}) or `rgbd` (a folder)"
        )
    return load_scene(scene_path, up=up, front=front, split=spec.split)
