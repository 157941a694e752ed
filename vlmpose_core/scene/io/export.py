"""Writing a scene as a .glb that :func:`vlmpose_core.scene.io.load_scene` reads back with the
same names, poses and semantic axes."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from vlmpose_core.geometry.frame import WorldFrame
from vlmpose_core.scene.files import atomic_write_bytes
from vlmpose_core.scene.model import Poses, Scene


def save_scene_glb(scene: Scene, path: str | Path, poses: Poses | None = None) -> Path:
    """Write ``scene`` as a .glb with each object at its pose in ``poses`` (default: initial poses).

    Every object becomes a node named by the object, its pose the node matrix, its geometry
    in the object frame, and ``extras = {"semantic_axes": {...}, "scenery": bool, ...}``.
    The output is deterministic for the same scene and poses.
    """
    import trimesh

    path = Path(path)
    out = trimesh.Scene()
    for obj in scene.objects:
        pose = scene.pose_of(obj.name, poses)
        extras = {
            "semantic_axes": {k: [float(x) for x in np.round(v, 9)] for k, v in obj.semantic_axes.items()},
            "scenery": bool(obj.scenery),
        }
        extras.update({k: v for k, v in obj.extras.items() if _jsonable(v)})
        geom: trimesh.Trimesh | trimesh.PointCloud
        if obj.kind == "mesh":
            assert obj.mesh is not None, "a mesh object carries its mesh (every loader sets it)"
            geom = obj.mesh.copy()
        else:
            assert obj.points is not None, "a point object carries its points (every loader sets them)"
            colors = np.concatenate(
                [np.asarray(obj.point_colors, np.uint8)[:, :3], np.full((len(obj.points), 1), 255, np.uint8)], axis=1
            )
            geom = trimesh.PointCloud(np.asarray(obj.points, dtype=float), colors=colors)
        geom.metadata.clear()
        out.add_geometry(
            geom, node_name=obj.name, geom_name=obj.name, transform=np.asarray(pose, dtype=float), metadata=extras
        )
    if scene.frame != WorldFrame.y_up():
        out.metadata["vlmpose_frame"] = scene.frame.to_json()
    atomic_write_bytes(path, out.export(file_type="glb"))  # replaces a link named ``path``, never writes through it
    return path


def _jsonable(value: Any) -> bool:
    try:
        json.dumps(value)
        return True
    except (TypeError, ValueError):
        return False
