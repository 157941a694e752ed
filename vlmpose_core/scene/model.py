"""The scene model: named objects (triangle meshes or coloured point clouds) in a world frame.

Loaders (``vlmpose_core.scene.io``) build a :class:`Scene`; the renderer, the loop, the
agents and the viewer read it. Geometry is stored in each object's own frame together
with an object->world ``pose`` (4, 4) in metres, so a pose change never touches vertices.
The scene holds the *initial* poses; the loop keeps the current ones in a mapping
``name -> (4, 4)`` that every consumer accepts as ``poses=``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Iterable, Literal, Mapping

import numpy as np

from vlmpose_core.errors import VlmposeError
from vlmpose_core.geometry.frame import WorldFrame
from vlmpose_core.geometry.pose import transform_points

if TYPE_CHECKING:  # only for the annotation: importing this module stays light
    import trimesh

Poses = Mapping[str, np.ndarray]
"""Current poses by object name; objects not in the mapping keep their initial pose."""


@dataclass
class SceneObject:
    """One named object.

    name : plain word used in instructions (``mug``, ``mug_2``).
    kind : ``"mesh"`` (``mesh`` is a trimesh.Trimesh in the object frame, with its visual:
        texture, vertex or face colours) or ``"points"`` (``points`` (N, 3) float32 in the
        object frame, ``point_colors`` (N, 3) uint8).
    pose : (4, 4) float64 initial object->world.
    semantic_axes : part name -> (3,) unit vector in the object frame (e.g. ``"handle"``,
        ``"up"``, ``"spout"``, ``"cap"``), from glTF ``extras`` or the task suite.
    scenery : True for supports such as a table or a fitted plane: rendered, never a target.
    loaded_name : the name the object had when its file was read, on a copy under another name
        (:meth:`Scene.renamed`: ``Engine.scene`` after ``Engine.rename_object``); None (or ``name``) while
        it has that name.
    """

    name: str
    kind: Literal["mesh", "points"]
    pose: np.ndarray
    mesh: "trimesh.Trimesh | None" = None
    points: np.ndarray | None = None
    point_colors: np.ndarray | None = None
    semantic_axes: dict[str, np.ndarray] = field(default_factory=dict)
    scenery: bool = False
    extras: dict = field(default_factory=dict)
    loaded_name: str | None = None

    def local_vertices(self) -> np.ndarray:
        """(N, 3) float64 vertices (or points) in the object frame."""
        if self.kind == "mesh":
            assert self.mesh is not None, "a mesh object carries its mesh (every loader sets it)"
            return np.asarray(self.mesh.vertices, dtype=float)
        return np.asarray(self.points, dtype=float)

    def world_vertices(self, pose: np.ndarray | None = None) -> np.ndarray:
        """(N, 3) float64 vertices in world metres at ``pose`` (default: the initial pose)."""
        return transform_points(self.pose if pose is None else pose, self.local_vertices())

    def world_aabb(self, pose: np.ndarray | None = None) -> np.ndarray:
        """(2, 3) float64 [min, max] corners of the world AABB at ``pose``."""
        v = self.world_vertices(pose)
        return np.stack([v.min(axis=0), v.max(axis=0)])

    def world_axis(self, part: str, pose: np.ndarray | None = None) -> np.ndarray:
        """(3,) world unit vector of a semantic axis at ``pose``."""
        if part not in self.semantic_axes:
            raise VlmposeError(
                f"object '{self.name}' has no '{part}' axis; it has: {', '.join(self.semantic_axes) or 'none'}"
            )
        R = np.asarray(self.pose if pose is None else pose, dtype=float)[:3, :3]
        v = R @ np.asarray(self.semantic_axes[part], dtype=float)
        return v / np.linalg.norm(v)


@dataclass
class Scene:
    """Objects in a world frame; ``source`` is the file or folder it came from."""

    objects: list[SceneObject]
    frame: WorldFrame = field(default_factory=WorldFrame.y_up)
    source: Path | None = None
    warnings: list[str] = field(default_factory=list)
    metadata: dict = field(default_factory=dict)
    """Loader facts other parts need, e.g. ``{"open6dor_task": "/path/to/task"}`` or ``{"rgbd": {...}}``."""

    @property
    def names(self) -> list[str]:
        return [o.name for o in self.objects]

    @property
    def movable_names(self) -> list[str]:
        """Objects that may be targets or related objects (not scenery)."""
        return [o.name for o in self.objects if not o.scenery]

    def __getitem__(self, name: str) -> SceneObject:
        for obj in self.objects:
            if obj.name == name:
                return obj
        raise VlmposeError(f"no object named '{name}' in the scene; its objects are: {', '.join(self.names)}")

    def __contains__(self, name: str) -> bool:
        return any(o.name == name for o in self.objects)

    def index(self, name: str) -> int:
        """0-based index of an object; renderer id masks use these indices."""
        return self.names.index(self[name].name)

    def pose_of(self, name: str, poses: Poses | None = None) -> np.ndarray:
        """(4, 4) current pose of ``name``: from ``poses`` when given there, else the initial one."""
        if poses is not None and name in poses:
            return np.asarray(poses[name], dtype=float)
        return np.asarray(self[name].pose, dtype=float)

    def initial_poses(self) -> dict[str, np.ndarray]:
        return {o.name: np.array(o.pose, dtype=float) for o in self.objects}

    def aabb(self, names: Iterable[str] | None = None, poses: Poses | None = None) -> np.ndarray:
        """(2, 3) world AABB of the named objects (default: all) at ``poses``."""
        chosen = list(self.names if names is None else names)
        boxes = [self[n].world_aabb(self.pose_of(n, poses)) for n in chosen]
        if not boxes:
            raise VlmposeError("cannot take the bounding box of no objects")
        return np.stack([np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0)])

    def renamed(self, names: Mapping[str, str]) -> "Scene":
        """This scene with the objects ``names`` maps (name -> new name) under their new names: a new Scene
        whose renamed objects are copies (geometry shared) keeping the name they had as ``loaded_name``.
        This scene and its objects are left as they are; with nothing to rename, this scene itself."""
        if all(names.get(o.name, o.name) == o.name for o in self.objects):
            return self
        objects = [
            o
            if names.get(o.name, o.name) == o.name
            else dataclasses.replace(o, name=names[o.name], loaded_name=o.loaded_name or o.name)
            for o in self.objects
        ]
        return dataclasses.replace(self, objects=objects)

    def check_names(self, names: Iterable[str]) -> list[str]:
        """Return ``names`` if they all exist, else raise one error listing the scene's objects."""
        names = list(names)
        missing = [n for n in names if n not in self]
        if missing:
            raise VlmposeError(
                f"no object named {', '.join(repr(m) for m in missing)} in the scene; "
                f"its objects are: {', '.join(self.names)}"
            )
        return names
