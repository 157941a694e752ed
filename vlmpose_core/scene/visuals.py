"""How a scene's surfaces look: material textures and flat colours of meshes, colours of point clouds.

The loaders (:mod:`vlmpose_core.scene.io`) use these to keep what trimesh gives them
drawable (a textured mesh whose image is missing falls back to its flat colour), and the
renderer reads a mesh's texture or colour through :func:`texture_of` / :func:`flat_color_of`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def texture_of(mesh) -> "tuple[np.ndarray, Any] | None":
    """``(uv (N, 2) float, PIL image)`` of a textured mesh, for glTF (PBR) and OBJ (simple) materials; else None."""
    visual = getattr(mesh, "visual", None)
    if visual is None or visual.kind != "texture" or visual.uv is None or len(visual.uv) != len(mesh.vertices):
        return None
    image = material_image(visual.material)
    return (np.asarray(visual.uv, dtype=float), image) if image is not None else None


def flat_color_of(mesh) -> np.ndarray:
    """(4,) uint8 RGBA main colour of a mesh's material or colours (grey when it has none)."""
    visual = getattr(mesh, "visual", None)
    try:
        if visual is not None and visual.kind == "texture":
            return np.asarray(visual.material.main_color, dtype=np.uint8)
        if visual is not None and visual.kind in ("vertex", "face"):
            return np.asarray(visual.main_color, dtype=np.uint8)
    except Exception:
        pass
    return np.array([180, 180, 180, 255], dtype=np.uint8)


def material_image(material):
    """The image of a glTF PBR (``baseColorTexture``) or simple OBJ (``image``) material, or None."""
    for attr in ("baseColorTexture", "image"):
        image = getattr(material, attr, None)
        if image is not None:
            return image
    return None


def fix_visual(mesh, path: Path, name: str, warnings: list[str]):
    """Textured mesh without an image (missing file, or uv without a texture) -> flat material colour.

    Missing texture files are reported to ``warnings`` where the file names them
    (:mod:`vlmpose_core.scene.io.gltf`, :mod:`vlmpose_core.scene.io.mesh`); this only fixes the visual.
    """
    import trimesh

    visual = mesh.visual
    if visual.kind == "texture" and material_image(getattr(visual, "material", None)) is None:
        rgba = flat_color_of(mesh)
        mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.tile(rgba, (len(mesh.vertices), 1)))
    return mesh


def point_colors_of(geom) -> np.ndarray:
    """(N, 3) uint8 RGB of a trimesh point cloud's N points (grey where it has no colours)."""
    c = getattr(geom, "colors", None)
    if c is None or len(c) != len(geom.vertices):
        return np.full((len(geom.vertices), 3), 180, dtype=np.uint8)
    return np.asarray(c)[:, :3].astype(np.uint8)


def warn_if_no_pillow(path: Path, warnings: list[str]) -> None:
    """trimesh silently drops textures without Pillow: say so instead."""
    import importlib.util

    if importlib.util.find_spec("PIL") is None:
        warnings.append(f"{path}: textures need Pillow (pip install pillow); using flat colours")
