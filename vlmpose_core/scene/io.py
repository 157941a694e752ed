"""Scene loaders: the files people have -> :class:`~vlmpose_core.scene.model.Scene`.

``load_scene(path, *, up=None, front=None, split=False)`` reads

- ``.glb`` / ``.gltf``: every node that carries a mesh is an object named by the node
  (else the mesh); the node's world transform becomes ``SceneObject.pose`` (scale is
  baked into the geometry so poses stay rigid) and the geometry stays in the node's frame.
  Node (or mesh) ``extras`` give ``semantic_axes`` and ``scenery``. Textures are kept
  (trimesh gives glTF materials as PBR ``baseColorTexture``).
- a directory of ``.obj`` files (+ ``.mtl`` + textures): one object per file, named by the
  file stem, or by ``manifest.json`` (``{"assets": [{"name", "obj", "mtl", "textures"}]}``)
  which also fixes the order. OBJ materials come back as simple materials (``image``).
  A folder with neither is read from its ``mesh/`` or ``meshes/`` subfolder
  (``<scene>/mesh/*.obj``); files a manifest names may also sit in that subfolder.
- a single ``.obj`` / ``.ply`` / ``.stl`` / ``.off``: one object. A PLY without faces is a
  coloured point cloud.

``split=True`` (any format) turns each mesh object into one object per connected
component (``<name>_1``, ``<name>_2`` ...), e.g. a single scanned tabletop mesh.

For OBJ/PLY objects the object frame is placed at the bottom centre of the object's AABB
(bottom along the scene's up axis) and the pose is that translation.

Frame: from the format (+y up, +z front) unless ``up``/``front`` are given
(:meth:`WorldFrame.from_spec`). Problems with the input raise :class:`SceneError` with one
line naming the file; recoverable ones (missing texture, duplicate names, odd scale) go
to ``scene.warnings``. A scene under 1e-6 m or over 1e4 m across (a wrong unit, far beyond
a warning) and an object with no size (every vertex at one point) are refused at load.

``save_scene_glb(scene, path, poses=None)`` writes a scene (at ``poses``) as a .glb that
``load_scene`` reads back with the same names, poses and semantic axes.
"""

from __future__ import annotations

import json
import logging
import struct
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from vlmpose_core.errors import SceneError, VlmposeError
from vlmpose_core.geometry.frame import WorldFrame
from vlmpose_core.scene.model import Poses, Scene, SceneObject

SAMPLE_SCENES_DIR = Path(__file__).resolve().parents[2] / "sample_scenes"
"""The bundled sample scenes (``kitchen.glb``, ...) of a source checkout."""

MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off")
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


# ----------------------------------------------------------------------------- entry point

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
    with _quiet_trimesh():
        objects, frame = _load_objects(path, frame, up, front, warnings)
        if objects is None:
            return _load_rgbd(path, up=up, front=front)
    if not objects:
        raise SceneError(f"{path}: the scene has no geometry (no meshes or points found)")
    if split:
        objects = _split_objects(objects, frame, path, warnings)
    _dedupe_names(objects, path, warnings)
    for obj in objects:
        v = obj.local_vertices()
        if not np.isfinite(v).all():
            bad = int((~np.isfinite(v).all(axis=1)).sum())
            raise SceneError(f"{path}: object '{obj.name}' has {bad} vertices with NaN or infinite coordinates; "
                             "fix or remove them in the source file")
        if not np.isfinite(obj.pose).all():
            raise SceneError(f"{path}: object '{obj.name}' has a NaN or infinite transform")
    scene = Scene(objects=objects, frame=frame, source=path, warnings=warnings)
    _check_scale(scene, path)
    _check_sizes(scene, path)
    return scene


def _load_objects(path: Path, frame: WorldFrame, up, front, warnings: list[str]):
    """(objects, frame) of a scene file or folder; (None, frame) for an RGB-D task folder."""
    if path.name == "task_config_new5.json" or (path.is_dir() and (path / "task_config_new5.json").exists()):
        return None, frame  # an Open6DOR V2 task folder
    if path.is_dir():
        objects = _load_obj_dir(_obj_folder(path), frame, warnings)
    else:
        suffix = path.suffix.lower()
        if suffix in (".glb", ".gltf"):
            objects, declared = _load_gltf(path, warnings)
            if declared is not None and up is None and front is None:
                frame = declared
        elif suffix in MESH_SUFFIXES:
            objects = _load_mesh_file(path, frame, warnings)
        else:
            raise SceneError(f"{path}: unsupported scene format '{path.suffix}'; "
                             f"use .glb, .gltf, {', '.join(MESH_SUFFIXES)} or a folder of .obj files")
    return objects, frame


@contextmanager
def _quiet_trimesh():
    """Silence trimesh's own log warnings (missing textures ...) while loading; ours go to scene.warnings."""
    logger = logging.getLogger("trimesh")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def _load_rgbd(path: Path, **options) -> Scene:
    try:
        from vlmpose_core.scene import rgbd
    except ImportError as exc:
        raise VlmposeError(f"{path}: RGB-D input needs vlmpose_core.scene.rgbd, which is not available ({exc})") from None
    if not hasattr(rgbd, "load_rgbd"):
        raise VlmposeError(f"{path}: RGB-D input is not supported by this install (vlmpose_core.scene.rgbd has no load_rgbd)")
    return rgbd.load_rgbd(path, **options)


# ----------------------------------------------------------------------------- glTF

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
        raw = data[20:20 + n]
    else:
        raw = data
    try:
        header = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SceneError(f"{path}: corrupt glTF JSON ({exc.__class__.__name__}: {exc})") from None
    if not isinstance(header, dict):
        raise SceneError(f"{path}: corrupt glTF JSON (top level is not an object)")
    return header


def _load_gltf(path: Path, warnings: list[str]) -> tuple[list[SceneObject], WorldFrame | None]:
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
        raise SceneError(f"{path}: cannot read glTF ({exc.__class__.__name__}: {_first_line(exc)})") from None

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
            key = name_index.get(parent, node)
        if key not in objects:
            objects[key] = {"node": node, "parts": []}
            order.append(key)
        world, _ = graph.get(node)
        objects[key]["parts"].append((np.asarray(world, dtype=float), loaded.geometry[geom_name]))

    # glTF node order (trimesh's traversal order is not the file's)
    order.sort(key=lambda k: (0, k, "") if isinstance(k, int) else (1, 0, str(k)))
    result = []
    for key in order:
        entry = objects[key]
        node_json = nodes[key] if isinstance(key, int) and key < len(nodes) else {}
        mesh_json = {}
        if isinstance(node_json.get("mesh"), int) and node_json["mesh"] < len(meshes_json):
            mesh_json = meshes_json[node_json["mesh"]]
        name = (node_json.get("name") or mesh_json.get("name") or str(entry["node"])).strip() or f"object_{len(result) + 1}"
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


def _pillow_missing(path: Path, warnings: list[str]) -> None:
    """trimesh silently drops textures without Pillow: say so instead."""
    import importlib.util

    if importlib.util.find_spec("PIL") is None:
        warnings.append(f"{path}: textures need Pillow (pip install pillow); using flat colours")


def _check_gltf_images(path: Path, header: dict, warnings: list[str]) -> None:
    from urllib.parse import unquote

    if header.get("images"):
        _pillow_missing(path, warnings)
    for buffer in header.get("buffers") or []:
        uri = buffer.get("uri")
        if uri and not uri.startswith("data:") and not (path.parent / unquote(uri)).exists():
            raise SceneError(f"{path}: its buffer file '{uri}' is missing; put it next to the .gltf or export a .glb")
    for image in header.get("images") or []:
        uri = image.get("uri")
        if uri and not uri.startswith("data:") and not (path.parent / unquote(uri)).exists():
            warnings.append(f"{path}: texture '{uri}' not found; using the material's flat colour")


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
                raise SceneError(f"{path}: object '{name}' is corrupt (its triangles refer to vertex {int(faces.max())} "
                                 f"but it has {len(geom.vertices)} vertices); re-export the file")
            m = geom.copy()
            if not np.allclose(local, np.eye(4)):
                m.apply_transform(local)
            meshes.append(_fix_visual(m, path, name, warnings))
        elif isinstance(geom, trimesh.PointCloud):
            pts = np.asarray(geom.vertices, dtype=float) @ local[:3, :3].T + local[:3, 3]
            points.append(pts)
            colors.append(_point_colors(geom))
    axes = _semantic_axes(extras.get("semantic_axes"), path, name, warnings)
    scenery = bool(extras.get("scenery", False))
    other = {k: v for k, v in extras.items() if k not in ("semantic_axes", "scenery")}
    if meshes:
        mesh = meshes[0] if len(meshes) == 1 else trimesh.util.concatenate(meshes)
        return SceneObject(name=name, kind="mesh", pose=pose, mesh=mesh, semantic_axes=axes, scenery=scenery, extras=other)
    if points:
        return SceneObject(name=name, kind="points", pose=pose, points=np.concatenate(points).astype(np.float32),
                           point_colors=np.concatenate(colors), semantic_axes=axes, scenery=scenery, extras=other)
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


def _point_colors(geom) -> np.ndarray:
    c = getattr(geom, "colors", None)
    if c is None or len(c) != len(geom.vertices):
        return np.full((len(geom.vertices), 3), 180, dtype=np.uint8)
    return np.asarray(c)[:, :3].astype(np.uint8)


# ----------------------------------------------------------------------------- visuals

def texture_of(mesh) -> "tuple[np.ndarray, Any] | None":
    """``(uv (N, 2) float, PIL image)`` of a textured mesh, for glTF (PBR) and OBJ (simple) materials; else None."""
    visual = getattr(mesh, "visual", None)
    if visual is None or visual.kind != "texture" or visual.uv is None or len(visual.uv) != len(mesh.vertices):
        return None
    image = _material_image(visual.material)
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


def _material_image(material):
    for attr in ("baseColorTexture", "image"):
        image = getattr(material, attr, None)
        if image is not None:
            return image
    return None


def _fix_visual(mesh, path: Path, name: str, warnings: list[str]):
    """Textured mesh without an image (missing file, or uv without a texture) -> flat material colour.

    Missing texture files are reported to ``warnings`` where the file names them
    (``_check_gltf_images``, ``_warn_missing_textures``); this only fixes the visual.
    """
    import trimesh

    visual = mesh.visual
    if visual.kind == "texture" and _material_image(getattr(visual, "material", None)) is None:
        rgba = flat_color_of(mesh)
        mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.tile(rgba, (len(mesh.vertices), 1)))
    return mesh


# ----------------------------------------------------------------------------- OBJ / PLY

def _load_mesh(path: Path):
    import trimesh

    if path.stat().st_size == 0:
        raise SceneError(f"{path}: file is empty")
    try:
        with np.errstate(all="ignore"):
            # trimesh's default vertex handling: split where uv seams are, and each part of a
            # multi-material OBJ keeps only its own vertices (maintain_order=True kept all of
            # them, so trimesh took a median of no uv indices: "All-NaN slice" warnings and a
            # guessed uv at every seam)
            geom = trimesh.load(str(path), process=False)
    except Exception as exc:
        raise SceneError(f"{path}: cannot read {path.suffix.lstrip('.').upper()} ({exc.__class__.__name__}: "
                         f"{_first_line(exc)})") from None
    if isinstance(geom, trimesh.Scene):
        meshes = [g for g in geom.dump() if isinstance(g, trimesh.Trimesh) and len(g.faces)]
        if not meshes:
            clouds = [g for g in geom.geometry.values() if isinstance(g, trimesh.PointCloud)]
            return clouds[0] if clouds else None
        geom = meshes[0] if len(meshes) == 1 else trimesh.util.concatenate(meshes)
    if isinstance(geom, trimesh.Trimesh) and len(geom.faces) == 0:
        if len(geom.vertices):
            return trimesh.PointCloud(geom.vertices, colors=getattr(geom.visual, "vertex_colors", None))
        return None
    return geom


def _obj_texture_refs(obj_path: Path) -> list[Path]:
    """Texture files named by the .mtl files an .obj refers to (for missing-texture warnings)."""
    refs = []
    try:
        lines = obj_path.read_text(errors="replace").splitlines()
    except OSError:
        return refs
    for line in lines:
        if line.startswith("mtllib "):
            mtl = obj_path.parent / line.split(None, 1)[1].strip()
            if not mtl.exists():
                continue
            for mline in mtl.read_text(errors="replace").splitlines():
                parts = mline.strip().split()
                if parts and parts[0].lower() in ("map_kd", "map_ka") and len(parts) > 1:
                    refs.append(mtl.parent / parts[-1])
    return refs


def _mesh_object(name: str, geom, frame: WorldFrame, source: Path, warnings: list[str]) -> SceneObject:
    """Object from world-coordinate geometry: object frame at the AABB bottom centre, pose a translation."""
    import trimesh

    verts = np.asarray(geom.vertices, dtype=float)
    if not np.isfinite(verts).all():
        bad = int((~np.isfinite(verts).all(axis=1)).sum())
        raise SceneError(f"{source}: object '{name}' has {bad} vertices with NaN or infinite coordinates; "
                         "fix or remove them in the source file")
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    origin = (lo + hi) / 2
    k = frame.up_axis_index
    origin[k] = lo[k] if frame.up_vec[k] > 0 else hi[k]
    pose = np.eye(4)
    pose[:3, 3] = origin
    if isinstance(geom, trimesh.PointCloud):
        return SceneObject(name=name, kind="points", pose=pose, points=(verts - origin).astype(np.float32),
                           point_colors=_point_colors(geom))
    mesh = geom.copy()
    mesh.apply_translation(-origin)
    mesh = _fix_visual(mesh, source, name, warnings)
    return SceneObject(name=name, kind="mesh", pose=pose, mesh=mesh)


def _load_mesh_file(path: Path, frame: WorldFrame, warnings: list[str]) -> list[SceneObject]:
    geom = _load_mesh(path)
    if geom is None:
        return []
    _warn_missing_textures(path, warnings)
    return [_mesh_object(path.stem, geom, frame, path, warnings)]


MIN_COMPONENT_FACES = 4
"""With ``split=True``, connected components with fewer triangles are dropped (scan noise)."""


def _split_objects(objects: list[SceneObject], frame: WorldFrame, path: Path, warnings: list[str]) -> list[SceneObject]:
    """Replace each mesh object by its connected components, named ``<name>_1``, ``<name>_2`` ...

    Components are found on a position-merged copy (so uv/normal seams do not cut a part),
    ordered by their world AABB minimum corner; each gets its own frame at its world AABB
    bottom centre with the parent's rotation. Semantic axes belong to the whole and are dropped.
    """
    import trimesh

    out: list[SceneObject] = []
    dropped = 0
    for obj in objects:
        if obj.kind != "mesh" or obj.scenery:
            out.append(obj)
            continue
        merged = trimesh.Trimesh(obj.mesh.vertices, obj.mesh.faces, process=False)
        merged.merge_vertices(merge_tex=True, merge_norm=True)
        labels = trimesh.graph.connected_component_labels(merged.face_adjacency, node_count=len(merged.faces))
        groups = [np.flatnonzero(labels == k) for k in range(int(labels.max()) + 1)] if len(labels) else []
        keep = [g for g in groups if len(g) >= MIN_COMPONENT_FACES]
        dropped += len(groups) - len(keep)
        if len(keep) <= 1:
            out.append(obj)
            continue
        R, t = obj.pose[:3, :3], obj.pose[:3, 3]
        parts = []
        for faces in keep:
            part = obj.mesh.submesh([faces], append=True, repair=False)
            world = np.asarray(part.vertices) @ R.T + t
            parts.append((world.min(axis=0), world.max(axis=0), part))
        parts.sort(key=lambda p: tuple(np.round(p[0], 6)))
        for i, (lo, hi, part) in enumerate(parts):
            origin = (lo + hi) / 2
            k = frame.up_axis_index
            origin[k] = lo[k] if frame.up_vec[k] > 0 else hi[k]
            pose = np.eye(4)
            pose[:3, :3] = R
            pose[:3, 3] = origin
            part.apply_transform(np.linalg.inv(pose) @ obj.pose)
            out.append(SceneObject(name=f"{obj.name}_{i + 1}", kind="mesh", pose=pose, mesh=part,
                                   scenery=obj.scenery, extras=dict(obj.extras)))
    if dropped:
        warnings.append(f"{path}: split dropped {dropped} fragment(s) of fewer than {MIN_COMPONENT_FACES} triangles")
    return out


def _warn_missing_textures(obj_path: Path, warnings: list[str]) -> None:
    if obj_path.suffix.lower() != ".obj":
        return
    refs = _obj_texture_refs(obj_path)
    if refs:
        _pillow_missing(obj_path, warnings)
    for ref in refs:
        if not ref.exists():
            warnings.append(f"{obj_path}: texture '{ref.name}' not found; using the material's flat colour")


OBJ_SUBFOLDERS = ("mesh", "meshes")
"""Subfolders that may hold a scene's .obj files (``<scene>/mesh/*.obj``, the paper authors' demo data)."""


def _holds_obj_scene(folder: Path) -> bool:
    return (folder / "manifest.json").exists() or any(folder.glob("*.obj")) or any(folder.glob("*.OBJ"))


def _obj_folder(folder: Path) -> Path:
    """The folder whose .obj files (or manifest.json) make the scene: ``folder``, else its mesh/ or meshes/."""
    if _holds_obj_scene(folder):
        return folder
    for name in OBJ_SUBFOLDERS:
        if (folder / name).is_dir() and _holds_obj_scene(folder / name):
            return folder / name
    return folder


def _manifest_file(folder: Path, name: str) -> Path:
    """A file a manifest names: relative to its folder, else to a mesh/ or meshes/ subfolder of it."""
    path = folder / name
    if path.exists():
        return path
    for sub in OBJ_SUBFOLDERS:
        if (folder / sub / name).exists():
            return folder / sub / name
    return path


def _load_obj_dir(folder: Path, frame: WorldFrame, warnings: list[str]) -> list[SceneObject]:
    manifest = folder / "manifest.json"
    entries: list[tuple[str, Path]] = []
    if manifest.exists():
        try:
            data = json.loads(manifest.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise SceneError(f"{manifest}: corrupt JSON ({exc})") from None
        assets = data.get("assets") if isinstance(data, dict) else None
        if not isinstance(assets, list):
            raise SceneError(f"{manifest}: expected {{\"assets\": [{{\"name\", \"obj\", \"mtl\", \"textures\"}}]}}")
        for i, item in enumerate(assets):
            if not isinstance(item, dict) or not item.get("obj"):
                raise SceneError(f"{manifest}: asset {i + 1} has no \"obj\" file")
            obj_path = _manifest_file(folder, str(item["obj"]))
            if not obj_path.exists():
                raise SceneError(f"{manifest}: asset {i + 1} names '{item['obj']}', which does not exist in {folder}")
            for key in ("mtl",):
                if item.get(key) and not _manifest_file(folder, str(item[key])).exists():
                    warnings.append(f"{manifest}: asset '{item.get('name') or obj_path.stem}': {key} "
                                    f"'{item[key]}' not found; using flat colour")
            _warn_missing_textures(obj_path, warnings)
            named_by_mtl = {ref.name for ref in _obj_texture_refs(obj_path)}
            for tex in item.get("textures") or []:
                if not _manifest_file(folder, str(tex)).exists() and Path(str(tex)).name not in named_by_mtl:
                    warnings.append(f"{manifest}: asset '{item.get('name') or obj_path.stem}': texture "
                                    f"'{tex}' not found; using the material's flat colour")
            entries.append((str(item.get("name") or obj_path.stem), obj_path))
    else:
        entries = [(p.stem, p) for p in sorted(folder.glob("*.obj")) + sorted(folder.glob("*.OBJ"))]
        if not entries:
            raise SceneError(f"{folder}: no .obj files (and no manifest.json) in this folder or in a "
                             f"{' or '.join(d + '/' for d in OBJ_SUBFOLDERS)} subfolder of it")
        for _, p in entries:
            _warn_missing_textures(p, warnings)
    objects = []
    for name, obj_path in entries:
        geom = _load_mesh(obj_path)
        if geom is None:
            warnings.append(f"{obj_path}: no geometry; skipped")
            continue
        objects.append(_mesh_object(name, geom, frame, obj_path, warnings))
    return objects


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
        raise SceneError(f"{path}: the scene's bounding box is {dims} m, too {'small' if biggest < 1 else 'large'} "
                         f"to render (vlmpose works in metres, a scene between {UNUSABLE_TINY_M:g} and "
                         f"{UNUSABLE_HUGE_M:g} m across); re-export it in metres")
    if biggest > ABSURD_EXTENT_M:
        scene.warnings.append(f"{path}: scene bounding box is {dims} m, far larger than a tabletop; "
                              "is it in millimetres or centimetres? (vlmpose expects metres)")
    elif biggest < TINY_EXTENT_M:
        scene.warnings.append(f"{path}: scene bounding box is {dims} m, smaller than 1 cm; "
                              "is it in the wrong unit? (vlmpose expects metres)")


def _check_sizes(scene: Scene, path: Path) -> None:
    """Refuse an object with no size at all (every vertex at one point): it cannot be seen, framed or moved.

    A flat object (one zero edge, e.g. a sheet) is fine; see :func:`vlmpose_core.geometry.pose.axis_length`.
    """
    scene_size = float(np.ptp(scene.aabb(), axis=0).max())
    for obj in scene.objects:
        v = obj.local_vertices()
        if float(np.ptp(v, axis=0).max()) <= 1e-9 * scene_size:
            raise SceneError(f"{path}: object '{obj.name}' has no size (all its {len(v)} vertices are at one "
                             "point); remove it from the scene or fix its geometry")


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0][:200] if text else "no details"


# ----------------------------------------------------------------------------- writing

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
        extras = {"semantic_axes": {k: [float(x) for x in np.round(v, 9)] for k, v in obj.semantic_axes.items()},
                  "scenery": bool(obj.scenery)}
        extras.update({k: v for k, v in obj.extras.items() if _jsonable(v)})
        if obj.kind == "mesh":
            geom = obj.mesh.copy()
        else:
            colors = np.concatenate([np.asarray(obj.point_colors, np.uint8)[:, :3],
                                     np.full((len(obj.points), 1), 255, np.uint8)], axis=1)
            geom = trimesh.PointCloud(np.asarray(obj.points, dtype=float), colors=colors)
        geom.metadata.clear()
        out.add_geometry(geom, node_name=obj.name, geom_name=obj.name, transform=np.asarray(pose, dtype=float),
                         metadata=extras)
    if scene.frame != WorldFrame.y_up():
        out.metadata["vlmpose_frame"] = scene.frame.to_json()
    data = out.export(file_type="glb")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    tmp.replace(path)
    return path


def _jsonable(value: Any) -> bool:
    try:
        json.dumps(value)
        return True
    except (TypeError, ValueError):
        return False


# ----------------------------------------------------------------------------- command line

def add_scene_arguments(parser, *, required: bool = False) -> None:
    """Add ``--scene PATH``, ``--rgbd DIR``, ``--up``, ``--front``, ``--split`` to an argparse parser.

    required : say in the help that one of ``--scene``/``--rgbd`` must be given;
        :func:`scene_from_args` refuses a missing scene either way (one clear line).
    """
    group = parser.add_argument_group("scene (one of --scene PATH or --rgbd DIR is required)" if required else "scene")
    group.add_argument("--scene", metavar="PATH", default=None,
                       help="scene file or folder: .glb/.gltf, .obj/.ply, a folder of .obj (+manifest.json), "
                            "or an Open6DOR task folder")
    group.add_argument("--rgbd", metavar="DIR", default=None, help="RGB-D capture folder (lifted to point clouds)")
    group.add_argument("--up", metavar="AXIS", default=None, help="world up axis, e.g. +y (glTF/OBJ default) or +z")
    group.add_argument("--front", metavar="AXIS", default=None, help="world front axis (toward the default viewer)")
    group.add_argument("--split", action="store_true", help="one object per connected component of each mesh (e.g. a single scanned scene)")
    group.add_argument("--depth-scale", type=float, default=None, metavar="N",
                       help="RGB-D: depth.png units per metre (default 1000 = millimetres)")
    group.add_argument("--rgbd-option", action="append", default=[], metavar="KEY=VALUE",
                       help="RGB-D segmentation setting, e.g. dbscan_eps=0.02 or outlier=radius (repeatable; "
                            "see vlmpose_core.scene.rgbd.SegmentOptions)")


def scene_args_of(args) -> dict:
    """Every :func:`add_scene_arguments` value of parsed ``args`` (paths absolute), to record in a
    session so the scene can be loaded again exactly (``scene_from_args(Namespace(**d))``)."""
    import argparse

    probe = argparse.ArgumentParser(add_help=False)
    add_scene_arguments(probe)
    out = {}
    for action in probe._actions:
        value = getattr(args, action.dest, action.default)
        if action.dest in ("scene", "rgbd") and value:
            value = str(Path(value).expanduser().resolve())
        out[action.dest] = value
    return out


def _rgbd_options(args) -> dict:
    """``--depth-scale`` and ``--rgbd-option KEY=VALUE`` as keyword options of ``rgbd.load_rgbd``."""
    options: dict = {}
    if getattr(args, "depth_scale", None) is not None:
        options["depth_scale"] = float(args.depth_scale)
    for item in getattr(args, "rgbd_option", None) or []:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise VlmposeError(f"--rgbd-option '{item}' is not KEY=VALUE, e.g. --rgbd-option dbscan_eps=0.02")
        value: object = text.strip()
        for convert in (int, float):
            try:
                value = convert(text)
                break
            except ValueError:
                pass
        if text.strip().lower() == "none":
            value = None
        options[key.strip()] = value
    return options


def scene_from_args(args) -> Scene:
    """The scene named by ``--scene`` / ``--rgbd`` (see :func:`add_scene_arguments`)."""
    scene_path, rgbd_path = getattr(args, "scene", None), getattr(args, "rgbd", None)
    up, front = getattr(args, "up", None), getattr(args, "front", None)
    if scene_path and rgbd_path:
        raise VlmposeError("give either --scene PATH or --rgbd DIR, not both")
    if rgbd_path:
        path = Path(rgbd_path).expanduser()
        if not path.exists():
            raise SceneError(f"{path}: no such RGB-D folder")
        return _load_rgbd(path, up=up, front=front, **_rgbd_options(args))
    if not scene_path:
        raise VlmposeError(f"no scene given; pass --scene PATH (e.g. --scene {SAMPLE_SCENES_DIR / 'kitchen.glb'}) "
                           "or --rgbd DIR")
    return load_scene(scene_path, up=up, front=front, split=bool(getattr(args, "split", False)))
