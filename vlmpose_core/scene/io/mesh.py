"""Mesh files and folders of them: OBJ / PLY / STL / OFF, a folder of .obj files, ``--split``.

- a single ``.obj`` / ``.ply`` / ``.stl`` / ``.off``: one object. A PLY without faces is a
  coloured point cloud.
- a folder of ``.obj`` files (+ ``.mtl`` + textures): one object per file, named by the file
  stem, or by ``manifest.json`` (``{"assets": [{"name", "obj", "mtl", "textures"}]}``) which
  also fixes the order. OBJ materials come back as simple materials (``image``). A folder
  with neither is read from its ``mesh/`` or ``meshes/`` subfolder (``<scene>/mesh/*.obj``);
  files a manifest names may also sit in that subfolder.

Each object's frame is placed at the bottom centre of its AABB (bottom along the scene's up
axis) and its pose is that translation. :func:`split_objects` turns mesh objects into one
object per connected component.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from vlmpose_core.errors import SceneError
from vlmpose_core.geometry.frame import WorldFrame
from vlmpose_core.scene.io.messages import first_line
from vlmpose_core.scene.io.references import referenced_file
from vlmpose_core.scene.model import SceneObject
from vlmpose_core.scene.visuals import fix_visual, point_colors_of, warn_if_no_pillow

MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off")
"""Single-file mesh formats (lower case) that ``load_scene`` reads."""


def _load_mesh(path: Path):
    """trimesh geometry of a mesh file: one Trimesh (parts concatenated), a PointCloud, or None if empty."""
    import trimesh

    if path.stat().st_size == 0:
        raise SceneError(f"{path}: file is empty")
    if path.suffix.lower() == ".obj":
        _obj_texture_refs(path)  # before trimesh opens what the file names
    try:
        with np.errstate(all="ignore"):
            # trimesh's default vertex handling: split where uv seams are, and each part of a
            # multi-material OBJ keeps only its own vertices (maintain_order=True kept all of
            # them, so trimesh took a median of no uv indices: "All-NaN slice" warnings and a
            # guessed uv at every seam)
            geom = trimesh.load(str(path), process=False)
    except Exception as exc:
        raise SceneError(
            f"{path}: cannot read {path.suffix.lstrip('.').upper()} ({exc.__class__.__name__}: {first_line(exc)})"
        ) from None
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


MTL_FILE_KEYS = ("bump", "disp", "decal", "refl", "norm")
"""Statements of a .mtl file that name a file, besides ``map_*``."""


def _obj_texture_refs(obj_path: Path) -> list[Path]:
    """Texture files named by the .mtl files an .obj refers to (for missing-texture warnings). A material
    or texture file named outside the file's folder is refused (:func:`references.referenced_file`)."""
    refs: list[Path] = []
    try:
        lines = obj_path.read_text(errors="replace").splitlines()
    except OSError:
        return refs
    for line in lines:
        if line.startswith("mtllib "):
            _, mtl = referenced_file(obj_path, line.split(None, 1)[1].strip(), "material file")
            if not mtl.is_file():
                continue
            for mline in mtl.read_text(errors="replace").splitlines():
                parts = mline.strip().split()
                if len(parts) > 1 and (parts[0].lower().startswith("map_") or parts[0].lower() in MTL_FILE_KEYS):
                    texture = referenced_file(mtl, parts[-1], "texture file")[1]
                    if parts[0].lower() in ("map_kd", "map_ka"):
                        refs.append(texture)
    return refs


def _mesh_object(name: str, geom, frame: WorldFrame, source: Path, warnings: list[str]) -> SceneObject:
    """Object from world-coordinate geometry: object frame at the AABB bottom centre, pose a translation."""
    import trimesh

    verts = np.asarray(geom.vertices, dtype=float)
    if not np.isfinite(verts).all():
        bad = int((~np.isfinite(verts).all(axis=1)).sum())
        raise SceneError(
            f"{source}: object '{name}' has {bad} vertices with NaN or infinite coordinates; "
            "fix or remove them in the source file"
        )
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    origin = (lo + hi) / 2
    k = frame.up_axis_index
    origin[k] = lo[k] if frame.up_vec[k] > 0 else hi[k]
    pose = np.eye(4)
    pose[:3, 3] = origin
    if isinstance(geom, trimesh.PointCloud):
        return SceneObject(
            name=name,
            kind="points",
            pose=pose,
            points=(verts - origin).astype(np.float32),
            point_colors=point_colors_of(geom),
        )
    mesh = geom.copy()
    mesh.apply_translation(-origin)
    mesh = fix_visual(mesh, source, name, warnings)
    return SceneObject(name=name, kind="mesh", pose=pose, mesh=mesh)


def load_mesh_file(path: Path, frame: WorldFrame, warnings: list[str]) -> list[SceneObject]:
    """The one object of a mesh file (none when it holds no geometry)."""
    geom = _load_mesh(path)
    if geom is None:
        return []
    _warn_missing_textures(path, warnings)
    return [_mesh_object(path.stem, geom, frame, path, warnings)]


MIN_COMPONENT_FACES = 4
"""With ``split=True``, connected components with fewer triangles are dropped (scan noise)."""


def split_objects(objects: list[SceneObject], frame: WorldFrame, path: Path, warnings: list[str]) -> list[SceneObject]:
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
        assert obj.mesh is not None, "a mesh object carries its mesh (every loader sets it)"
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
            assert isinstance(part, trimesh.Trimesh), "append=True joins the faces into one mesh"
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
            out.append(
                SceneObject(
                    name=f"{obj.name}_{i + 1}",
                    kind="mesh",
                    pose=pose,
                    mesh=part,
                    scenery=obj.scenery,
                    extras=dict(obj.extras),
                )
            )
    if dropped:
        warnings.append(f"{path}: split dropped {dropped} fragment(s) of fewer than {MIN_COMPONENT_FACES} triangles")
    return out


def _warn_missing_textures(obj_path: Path, warnings: list[str]) -> None:
    if obj_path.suffix.lower() != ".obj":
        return
    refs = _obj_texture_refs(obj_path)
    if refs:
        warn_if_no_pillow(obj_path, warnings)
    for ref in refs:
        if not ref.exists():
            warnings.append(f"{obj_path}: texture '{ref.name}' not found; using the material's flat colour")


OBJ_SUBFOLDERS = ("mesh", "meshes")
"""Subfolders that may hold a scene's .obj files (``<scene>/mesh/*.obj``, the paper authors' demo data)."""


def _holds_obj_scene(folder: Path) -> bool:
    return (folder / "manifest.json").exists() or any(folder.glob("*.obj")) or any(folder.glob("*.OBJ"))


def obj_folder(folder: Path) -> Path:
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


def load_obj_dir(folder: Path, frame: WorldFrame, warnings: list[str]) -> list[SceneObject]:
    """One object per .obj file of ``folder``, named and ordered by its manifest.json, else by file stem."""
    manifest = folder / "manifest.json"
    entries: list[tuple[str, Path]] = []
    if manifest.exists():
        try:
            data = json.loads(manifest.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise SceneError(f"{manifest}: corrupt JSON ({exc})") from None
        assets = data.get("assets") if isinstance(data, dict) else None
        if not isinstance(assets, list):
            raise SceneError(f'{manifest}: expected {{"assets": [{{"name", "obj", "mtl", "textures"}}]}}')
        for i, item in enumerate(assets):
            if not isinstance(item, dict) or not item.get("obj"):
                raise SceneError(f'{manifest}: asset {i + 1} has no "obj" file')
            obj_path = _manifest_file(folder, str(item["obj"]))
            if not obj_path.exists():
                raise SceneError(f"{manifest}: asset {i + 1} names '{item['obj']}', which does not exist in {folder}")
            for key in ("mtl",):
                if item.get(key) and not _manifest_file(folder, str(item[key])).exists():
                    warnings.append(
                        f"{manifest}: asset '{item.get('name') or obj_path.stem}': {key} "
                        f"'{item[key]}' not found; using flat colour"
                    )
            _warn_missing_textures(obj_path, warnings)
            named_by_mtl = {ref.name for ref in _obj_texture_refs(obj_path)}
            for tex in item.get("textures") or []:
                if not _manifest_file(folder, str(tex)).exists() and Path(str(tex)).name not in named_by_mtl:
                    warnings.append(
                        f"{manifest}: asset '{item.get('name') or obj_path.stem}': texture "
                        f"'{tex}' not found; using the material's flat colour"
                    )
            entries.append((str(item.get("name") or obj_path.stem), obj_path))
    else:
        entries = [(p.stem, p) for p in sorted(folder.glob("*.obj")) + sorted(folder.glob("*.OBJ"))]
        if not entries:
            raise SceneError(
                f"{folder}: no .obj files (and no manifest.json) in this folder or in a "
                f"{' or '.join(d + '/' for d in OBJ_SUBFOLDERS)} subfolder of it"
            )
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
