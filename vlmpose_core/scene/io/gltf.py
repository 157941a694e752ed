"""glTF / GLB reading: the file's header, its nodes as objects, their extras and images.

Every node that carries a mesh is an object named by the node (else the mesh); the node's
world transform becomes ``SceneObject.pose`` (scale is baked into the geometry so poses stay
rigid) and the geometry stays in the node's frame. Node (or mesh) ``extras`` give
``semantic_axes`` and ``scenery``; the scene extras may declare the world frame
(``vlmpose_frame``). Textures are kept (trimesh gives glTF materials as PBR ``baseColorTexture``).
"""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Any

import numpy as np

from vlmpose_core.errors import SceneError, VlmposeError
from vlmpose_core.geometry.frame import WorldFrame
from vlmpose_core.scene.io.messages import first_line
from vlmpose_core.scene.io.references import is_data_uri, referenced_file
from vlmpose_core.scene.model import SceneObject
from vlmpose_core.scene.visuals import fix_visual, point_colors_of, warn_if_no_pillow


def _gltf_header(path: Path) -> dict:
    """The glTF JSON of a .glb/.gltf, checking a .glb's container for truncation."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise SceneError(f"{path}: cannot read the file ({exc.strerror or exc})") from None
    if path.suffix.lower() == ".glb":
        if len(data) < 20 or data[:4] != b"glTF":
            raise SceneError(f"{path}: not a binary glTF file (bad header); re-export it as .glb")
        total = struct.unpack("<I", data[8:12])[0]
        if len(data) < total:
            raise SceneError(f"{path}: file is truncated ({len(data)} of {total} bytes); re-export or re-download it")
        n = struct.unpack("<I", data[12:16])[0]
        raw = data[20 : 20 + n]
    else:
        raw = data
    try:
        header = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SceneError(f"{path}: corrupt glTF JSON ({exc.__class__.__name__}: {exc})") from None
    if not isinstance(header, dict):
        raise SceneError(f"{path}: corrupt glTF JSON (top level is not an object)")
    return header


def load_gltf(path: Path, warnings: list[str]) -> tuple[list[SceneObject], WorldFrame | None]:
    """Objects of a glTF file and the world frame it declares (scene extras ``vlmpose_frame``), if any."""
    import trimesh
    from trimesh.util import unique_name

    header = _gltf_header(path)
    nodes = header.get("nodes") or []
    meshes_json = header.get("meshes") or []
    _check_gltf_images(path, header, warnings)
    try:
        with np.errstate(all="ignore"):  # corrupt buffers are reported below, not as numpy warnings
            loaded = trimesh.load(str(path), force="scene", process=False)
    except SceneError:
        raise
    except Exception as exc:  # trimesh raises many types on bad input
        raise SceneError(f"{path}: cannot read glTF ({exc.__class__.__name__}: {first_line(exc)})") from None
    assert isinstance(loaded, trimesh.Scene), "force='scene' always gives a Scene"

    # trimesh names graph nodes with trimesh.util.unique_name over the raw node names;
    # repeat it to map each graph node back to its glTF node index
    name_index: dict[str, int] = {}
    counts: dict = {}
    for i, n in enumerate(nodes):
        name_index[unique_name(n.get("name", str(i)), name_index, counts=counts)] = i

    graph = loaded.graph
    objects: dict[int | str, dict] = {}
    order: list[int | str] = []
    for node in graph.transforms.node_data:
        geom_name = graph.transforms.node_data[node].get("geometry")
        if geom_name is None or geom_name not in loaded.geometry:
            continue
        key: int | str = name_index.get(node, node)
        if node not in name_index:  # one primitive of a multi-primitive mesh: belongs to its parent node
            parent = graph.transforms.parents.get(node)
            if parent is not None:
                key = name_index.get(parent, node)
        if key not in objects:
            objects[key] = {"node": node, "parts": []}
            order.append(key)
        world, _ = graph.get(node)
        objects[key]["parts"].append((np.asarray(world, dtype=float), loaded.geometry[geom_name]))

    # glTF node order (trimesh's traversal order is not the file's)
    order.sort(key=lambda k: (0, k, "") if isinstance(k, int) else (1, 0, str(k)))
    result: list[SceneObject] = []
    for key in order:
        entry = objects[key]
        node_json = nodes[key] if isinstance(key, int) and key < len(nodes) else {}
        mesh_json = {}
        if isinstance(node_json.get("mesh"), int) and node_json["mesh"] < len(meshes_json):
            mesh_json = meshes_json[node_json["mesh"]]
        name = (
            node_json.get("name") or mesh_json.get("name") or str(entry["node"])
        ).strip() or f"object_{len(result) + 1}"
        extras = {}
        for source in (mesh_json.get("extras"), node_json.get("extras")):
            if isinstance(source, dict):
                extras.update(source)
        obj = _object_from_parts(path, name, entry["parts"], extras, warnings)
        if obj is not None:
            result.append(obj)
    return result, _declared_frame(path, header, warnings)


def _declared_frame(path: Path, header: dict, warnings: list[str]) -> WorldFrame | None:
    try:
        spec = header["scenes"][header.get("scene", 0)]["extras"]["vlmpose_frame"]
    except (KeyError, IndexError, TypeError):
        return None
    try:
        return WorldFrame.from_spec(spec.get("up"), spec.get("front"))
    except (VlmposeError, AttributeError):
        warnings.append(f"{path}: unreadable vlmpose_frame {spec!r} in the scene extras; using +y up")
        return None


def gltf_references(path: Path, header: dict) -> list[tuple[str, str, Path]]:
    """``(kind, relative name, file)`` of each buffer and image a ``.gltf`` names by URI (``data:`` URIs
    aside); a URI leading outside the file's folder is refused (:func:`references.referenced_file`)."""
    out = []
    for kind in ("buffer", "image"):
        for item in header.get(kind + "s") or []:
            uri = item.get("uri") if isinstance(item, dict) else None
            if isinstance(uri, str) and uri and not is_data_uri(uri):
                out.append((kind, *referenced_file(path, uri, f"{kind} file")))
    return out


def gltf_companions(path: Path) -> list[tuple[str, Path]]:
    """The files a ``.gltf`` names that exist, as ``(relative name, file)`` (a ``.glb`` holds its own)."""
    if path.suffix.lower() != ".gltf" or not path.is_file():
        return []
    return [(rel, file) for _, rel, file in gltf_references(path, _gltf_header(path)) if file.is_file()]


def _check_gltf_images(path: Path, header: dict, warnings: list[str]) -> None:
    if header.get("images"):
        warn_if_no_pillow(path, warnings)
    for kind, rel, file in gltf_references(path, header):
        if file.exists():
            continue
        if kind == "buffer":
            raise SceneError(f"{path}: its buffer file '{rel}' is missing; put it next to the .gltf or export a .glb")
        warnings.append(f"{path}: texture '{rel}' not found; using the material's flat colour")


def _object_from_parts(path: Path, name: str, parts: list, extras: dict, warnings: list[str]) -> SceneObject | None:
    """Object from (world (4,4), geometry) parts of one node; the first part's frame is the object frame."""
    import trimesh

    if not all(np.isfinite(world).all() for world, _ in parts):
        raise SceneError(f"{path}: object '{name}' has a NaN or infinite node transform; fix it in the source file")
    pose = _rigid_part(parts[0][0])
    inv = np.linalg.inv(pose)
    meshes, points, colors = [], [], []
    for world, geom in parts:
        local = inv @ world  # part frame -> object frame (includes any scale)
        if isinstance(geom, trimesh.Trimesh):
            if len(geom.faces) == 0:
                continue
            faces = np.asarray(geom.faces)
            if faces.min() < 0 or faces.max() >= len(geom.vertices):
                raise SceneError(
                    f"{path}: object '{name}' is corrupt (its triangles refer to vertex {int(faces.max())} "
                    f"but it has {len(geom.vertices)} vertices); re-export the file"
                )
            m = geom.copy()
            if not np.allclose(local, np.eye(4)):
                m.apply_transform(local)
            meshes.append(fix_visual(m, path, name, warnings))
        elif isinstance(geom, trimesh.PointCloud):
            pts = np.asarray(geom.vertices, dtype=float) @ local[:3, :3].T + local[:3, 3]
            points.append(pts)
            colors.append(point_colors_of(geom))
    axes = _semantic_axes(extras.get("semantic_axes"), path, name, warnings)
    scenery = bool(extras.get("scenery", False))
    other = {k: v for k, v in extras.items() if k not in ("semantic_axes", "scenery")}
    if meshes:
        mesh = meshes[0] if len(meshes) == 1 else trimesh.util.concatenate(meshes)
        assert isinstance(mesh, trimesh.Trimesh), "the parts are meshes, so is their concatenation"
        return SceneObject(
            name=name, kind="mesh", pose=pose, mesh=mesh, semantic_axes=axes, scenery=scenery, extras=other
        )
    if points:
        return SceneObject(
            name=name,
            kind="points",
            pose=pose,
            points=np.concatenate(points).astype(np.float32),
            point_colors=np.concatenate(colors),
            semantic_axes=axes,
            scenery=scenery,
            extras=other,
        )
    return None


def _rigid_part(matrix: np.ndarray) -> np.ndarray:
    """Nearest rigid (4, 4) pose of a (4, 4) affine (same translation); the rest (scale/shear) goes into geometry."""
    A = matrix[:3, :3]
    U, _, Vt = np.linalg.svd(A)
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    pose = np.eye(4)
    pose[:3, :3] = R if not np.allclose(A, R, atol=1e-9) else A
    pose[:3, 3] = matrix[:3, 3]
    return pose


def _semantic_axes(raw: Any, path: Path, name: str, warnings: list[str]) -> dict[str, np.ndarray]:
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        warnings.append(f"{path}: object '{name}': semantic_axes is not a mapping; ignored")
        return {}
    axes = {}
    for part, vec in raw.items():
        v = np.asarray(vec, dtype=float).reshape(-1) if isinstance(vec, (list, tuple)) else np.zeros(0)
        if v.shape != (3,) or not np.isfinite(v).all() or np.linalg.norm(v) < 1e-9:
            warnings.append(f"{path}: object '{name}': semantic axis '{part}' is not a 3-vector; ignored")
            continue
        axes[str(part)] = v / np.linalg.norm(v)
    return axes
