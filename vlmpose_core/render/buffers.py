"""Scene objects -> GPU buffers: per-corner mesh vertex data, textures and point splats.

:func:`upload_object` turns one :class:`~vlmpose_core.scene.model.SceneObject` into a dict
of GL objects the renderer draws (``kind`` "mesh", "points" or "empty"); everything else
here is plain numpy that prepares the vertex data.
"""

from __future__ import annotations

import hashlib
import threading
from typing import Any
from collections import OrderedDict

import numpy as np

from vlmpose_core.geometry.camera import Camera
from vlmpose_core.render.shaders import ShaderPrograms


def mesh_arrays(mesh) -> tuple[np.ndarray, np.ndarray | None]:
    """Flatten a trimesh into per-corner vertex data for drawing.

    Returns ``data`` (3F, 12) float32 rows ``[x y z, nx ny nz, u v, r g b a]`` (object
    frame; colours 0..1, multiplied with the texture) and ``image`` (H, W, 4) uint8 (row 0
    = top) or None. Corners whose vertex normal bends more than ~37 degrees from the face
    normal use the face normal, so boxes keep sharp edges.
    """
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    if len(f) == 0:
        return np.zeros((0, 12), np.float32), None
    fn = np.asarray(mesh.face_normals, dtype=np.float64)
    vn = np.asarray(mesh.vertex_normals, dtype=np.float64)
    corner_n = vn[f]
    sharp = (corner_n * fn[:, None, :]).sum(-1) < 0.8
    corner_n = np.where(sharp[..., None], fn[:, None, :], corner_n)
    from vlmpose_core.scene.visuals import flat_color_of, texture_of

    uv = np.zeros((len(f), 3, 2))
    image = None
    visual: Any = getattr(mesh, "visual", None)  # duck-typed: a trimesh visual (colour or texture) or none
    kind = getattr(visual, "kind", None)
    if kind == "vertex":
        col = np.asarray(visual.vertex_colors, dtype=float)[f] / 255.0
    elif kind == "face":
        col = np.repeat(np.asarray(visual.face_colors, dtype=float)[:, None, :] / 255.0, 3, axis=1)
    else:
        textured = texture_of(mesh)
        # a glTF base colour factor tints its texture; an OBJ texture replaces the diffuse colour
        factor = getattr(getattr(visual, "material", None), "baseColorFactor", None)
        rgba = (
            flat_color_of(mesh)
            if textured is None
            else (np.asarray(factor, dtype=np.uint8) if factor is not None else np.full(4, 255, np.uint8))
        )
        col = np.broadcast_to(rgba.astype(float)[:4] / 255.0, (len(f), 3, 4))
        if textured is not None:
            uv = np.nan_to_num(textured[0])[f]
            image = np.asarray(textured[1].convert("RGBA"), dtype=np.uint8)
    data = np.concatenate([v[f], corner_n, uv, col], axis=2).reshape(-1, 12)
    return data.astype(np.float32), image


_ARRAYS_CACHE: "OrderedDict[bytes, np.ndarray]" = OrderedDict()
_ARRAYS_CACHE_SIZE = 256
_ARRAYS_LOCK = threading.Lock()


def cached_mesh_arrays(mesh) -> tuple[np.ndarray, np.ndarray | None]:
    """:func:`mesh_arrays`, remembered per process by the mesh's content (vertices, faces, colours).

    The synthetic suite's scenes reuse the same object meshes, so each process flattens each
    one once. Textured meshes are not remembered. The array is shared: never write into it.
    """
    visual: Any = getattr(mesh, "visual", None)  # duck-typed: a trimesh visual (colour or texture) or none
    kind = getattr(visual, "kind", None)
    if kind not in ("vertex", "face"):
        return mesh_arrays(mesh)
    colors = visual.vertex_colors if kind == "vertex" else visual.face_colors
    key = hashlib.blake2b(
        b"".join(
            [
                kind.encode(),
                *(
                    np.ascontiguousarray(a).tobytes() + str(np.asarray(a).dtype).encode()
                    for a in (mesh.vertices, mesh.faces, colors)
                ),
            ]
        ),
        digest_size=20,
    ).digest()
    with _ARRAYS_LOCK:
        data = _ARRAYS_CACHE.get(key)
        if data is not None:
            _ARRAYS_CACHE.move_to_end(key)
            return data, None
    data, image = mesh_arrays(mesh)
    data.flags.writeable = False
    with _ARRAYS_LOCK:
        _ARRAYS_CACHE[key] = data
        while len(_ARRAYS_CACHE) > _ARRAYS_CACHE_SIZE:
            _ARRAYS_CACHE.popitem(last=False)
    return data, image


SPLAT_FACTOR = 1.1  # splat radius / point spacing that closes a cloud's surface


def point_arrays(obj) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) float32 object-frame points and (N, 3) float32 colours in 0..1 of a point object."""
    pts = np.asarray(obj.points, dtype=np.float32).reshape(-1, 3)
    if obj.point_colors is None:
        cols = np.full((len(pts), 3), 0.7, np.float32)
    else:
        cols = np.asarray(obj.point_colors, dtype=np.float32).reshape(-1, 3)
        if cols.max(initial=0) > 1.0:
            cols = cols / 255.0
    return pts, cols


def splat_radius(points: np.ndarray, sample: int = 2000) -> float:
    """Splat radius in metres that closes a cloud's surface: 1.1 x the median 4th-neighbour distance.

    That covers a regular grid (RGB-D lifting: radius 1.1 x spacing) and about 99 % of a
    uniformly random surface sample."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 2:
        return 0.005
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(0)
    pick = pts[rng.choice(len(pts), size=min(sample, len(pts)), replace=False)]
    d, _ = cKDTree(pts).query(pick, k=min(5, len(pts)))
    spacing = float(np.median(d[:, -1]))
    return max(SPLAT_FACTOR * spacing, 1e-4)


def upload_object(ctx, programs: ShaderPrograms, index: int, obj) -> dict:
    """Upload scene object number ``index`` into ``ctx`` (current); returns its draw item.

    Keys: ``kind`` ("mesh", "points" or "empty"), ``name``, ``index`` and the GL objects
    ``vbo``, ``vao``, ``svao`` (shadow pass) and ``tex`` (each None when unused); point items
    also carry ``radius`` (splat radius, metres), ``count`` and ``centre`` ((3,) object frame).
    """
    if obj.kind == "points":
        pts, cols = point_arrays(obj)
        # shuffled once, so any prefix is a uniform subsample (level of detail per view)
        order = np.random.default_rng(0).permutation(len(pts))
        pts, cols = pts[order], cols[order]
        vbo = ctx.buffer(np.concatenate([pts, cols], axis=1).astype("f4").tobytes())
        vao = ctx.vertex_array(programs.points, [(vbo, "3f 3f", "in_pos", "in_col")])
        return {
            "kind": "points",
            "vbo": vbo,
            "vao": vao,
            "svao": None,
            "tex": None,
            "radius": splat_radius(pts),
            "count": len(pts),
            "centre": pts.mean(axis=0) if len(pts) else np.zeros(3),
            "name": obj.name,
            "index": index,
        }
    arrays, image = cached_mesh_arrays(obj.mesh)
    if len(arrays) == 0:
        return {"kind": "empty", "vbo": None, "vao": None, "svao": None, "tex": None, "name": obj.name, "index": index}
    vbo = ctx.buffer(arrays.tobytes())
    prog = programs.mesh if image is None else programs.textured
    vao = ctx.vertex_array(prog, [(vbo, "3f 3f 2f 4f", "in_pos", "in_nrm", "in_uv", "in_col")], skip_errors=True)
    svao = ctx.vertex_array(programs.shadow, [(vbo, "3f 36x", "in_pos")])
    tex = None
    if image is not None:
        import moderngl

        tex = ctx.texture(image.shape[1::-1], 4, np.ascontiguousarray(image[::-1]).tobytes())
        tex.build_mipmaps()
        tex.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
    return {"kind": "mesh", "vbo": vbo, "vao": vao, "svao": svao, "tex": tex, "name": obj.name, "index": index}


def point_lod(item: dict, model: np.ndarray, cam: Camera, lod_spacing_px: float) -> tuple[int, float]:
    """How many of a cloud's (shuffled) points to draw in ``cam`` and their splat radius (metres).

    item : a "points" draw item of :func:`upload_object`; model : (4, 4) its object->world pose.
    Where the cloud is denser on screen than ``lod_spacing_px`` between points, a uniform
    prefix is drawn with proportionally larger splats: same coverage, far fewer points.
    """
    scale = float(np.cbrt(abs(np.linalg.det(model[:3, :3])))) or 1.0
    radius = float(item["radius"]) * scale
    n = int(item["count"])
    centre = model[:3, :3] @ item["centre"] + model[:3, 3]
    z = float((cam.world_to_cam[:3, :3] @ centre + cam.world_to_cam[:3, 3])[2])
    if z <= 1e-6 or n == 0:
        return n, radius
    spacing_px = (radius / SPLAT_FACTOR) * cam.fy / z
    if spacing_px >= lod_spacing_px:
        return n, radius
    fraction = (spacing_px / lod_spacing_px) ** 2
    count = max(1, min(n, int(np.ceil(n * fraction))))
    return count, radius * float(np.sqrt(n / count))
