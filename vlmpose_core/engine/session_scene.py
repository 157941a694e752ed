"""Where a session's scene is: its content hash, its paths, an embedded copy, and loading it again.

A session records its scene by sha256 (of the file, or of a folder's files in sorted order) and by
path, absolute and relative to the session folder; ``--embed-scene`` (and the viewer's export)
copies the scene into ``<session>/scene/`` so the folder alone reopens on another machine.
Reopening looks at the embedded copy, then the relative path, then the absolute one, and takes the
first whose hash matches; a scene whose hash changed is refused in one line naming both hashes.
"""

from __future__ import annotations

import hashlib
import itertools
import os
import shutil
import stat
import tempfile
from pathlib import Path
from typing import Any, Mapping

from vlmpose_core.engine.session import Session
from vlmpose_core.engine.session_files import SessionFileError, check_regular, confined, inside_folder
from vlmpose_core.engine.session_header import recorded_scene_spec
from vlmpose_core.errors import VlmposeError
from vlmpose_core.scene.io.gltf import gltf_companions

SCENE_DIR = "scene"
"""Where an embedded scene lives inside a session folder."""


def _scene_files(path: Path, exclude: Path | None = None) -> list[tuple[str, Path]]:
    """``(relative name, file)`` of a scene, sorted: the file itself, or every file of a folder.

    In a folder, hidden names, a top-level ``output/`` (where an Open6DOR task gets its
    prediction written) and ``exclude`` (a session folder kept inside the scene folder) are left out.
    """
    if path.is_file():
        return [(path.name, path)]
    skip = None if exclude is None else Path(exclude).resolve()
    if skip is not None and not skip.is_relative_to(path.resolve()):
        skip = None  # only a session folder *inside* the scene folder is left out (not the scene inside a session)
    files = []
    for item in path.rglob("*"):
        rel = item.relative_to(path)
        if (
            not item.is_file()
            or any(part.startswith(".") for part in rel.parts)
            or rel.parts[0] == "output"
            or (skip is not None and item.resolve().is_relative_to(skip))
        ):
            continue
        files.append((rel.as_posix(), item))
    return sorted(files)


def _file_sha256(path: Path) -> hashlib._Hash:
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest


def scene_hash(path: str | Path, exclude: Path | None = None) -> str:
    """sha256 (hex) of a scene: of the file itself (as ``sha256sum`` prints it), or, for a folder
    (OBJ folder, RGB-D capture, Open6DOR task), of each file's name and sha256 in sorted order."""
    path = Path(path)
    if path.is_file():
        return _file_sha256(path).hexdigest()
    digest = hashlib.sha256()
    for rel, item in _scene_files(path, exclude):
        digest.update(rel.encode() + b"\0" + _file_sha256(item).digest())
    return digest.hexdigest()


def _scene_arg(scene_args: Mapping[str, Any] | None) -> str:
    """Which scene argument names the scene's file or folder: ``rgbd`` or ``scene``."""
    return "rgbd" if (scene_args or {}).get("rgbd") else "scene"


def scene_reference(
    scene_source: str | Path | None, scene_args: Mapping[str, Any] | None, session_root: Path
) -> dict[str, Any]:
    """How a session finds its scene again on any machine (``header["scene"]["ref"]``).

    ``{"arg": "scene" | "rgbd", "path": absolute, "relative": path from the session folder (None
    if there is none), "sha256": scene_hash, "embedded": None}``; ``{}`` for a scene made in memory.
    """
    arg = _scene_arg(scene_args)
    source = scene_source or (scene_args or {}).get(arg)
    if not source or not Path(source).exists():
        return {}
    path = Path(source).expanduser().resolve()
    try:
        relative = os.path.relpath(path, Path(session_root).resolve())
    except ValueError:  # another drive
        relative = None
    return {
        "arg": arg,
        "path": str(path),
        "relative": relative,
        "sha256": scene_hash(path, session_root),
        "embedded": None,
    }


def _changed(root: Path, path: Path, recorded: str, found: str) -> VlmposeError:
    return VlmposeError(
        f"the scene of session {root} changed: {path} has sha256 {found[:12]}, the session was "
        f"recorded on {recorded[:12]}; put the recorded scene back, or start anew in another folder"
    )


def resolve_session_scene(header: Mapping[str, Any], root: Path) -> Path | None:
    """The scene file or folder of a session: its embedded copy, else the recorded relative path, else
    the absolute one, the first that exists with the recorded sha256. None if the header names none.

    Refuses in one line (both hashes) when the scene exists but its content changed. Sessions
    without a hash (older ones) get their recorded path as it is.
    """
    root = Path(root)
    info = header.get("scene") or {}
    ref = info.get("ref") or {}
    spec = recorded_scene_spec(info)
    recorded = spec.get(ref.get("arg") or _scene_arg(spec)) or info.get("source")
    candidates = [
        lambda: _embedded_copy(root, ref["embedded"]) if ref.get("embedded") else None,
        lambda: _outside_scene(root / _name(ref["relative"], "scene.ref.relative")) if ref.get("relative") else None,
        lambda: _outside_scene(Path(_name(ref["path"], "scene.ref.path"))) if ref.get("path") else None,
        lambda: _outside_scene(Path(_name(recorded, "scene path"))) if recorded else None,
    ]
    seen: list[Path] = []
    first_mismatch = None
    for candidate in candidates:  # one by one: nothing after the first match is looked at
        path = candidate()
        if path is None or path.resolve() in seen:
            continue
        seen.append(path.resolve())
        if not ref.get("sha256"):
            return path
        found = scene_hash(path, root)
        if found == ref["sha256"]:
            return path
        first_mismatch = first_mismatch or (path, found)
    if not ref.get("sha256"):
        return Path(_name(recorded, "scene path")) if recorded else None
    if first_mismatch is not None:
        raise _changed(root, first_mismatch[0], ref["sha256"], first_mismatch[1])
    raise VlmposeError(
        f"the scene of session {root} is not at {ref.get('path')} any more (nor embedded in the "
        "session); pass it as `scene`, or re-record with `embed_scene` to keep it in the session"
    )


MAX_SCENE_FILE_BYTES = 8 << 30
"""Largest single scene file a session may name (a big scanned mesh is a few GB)."""
MAX_SCENE_FOLDER_FILES = 20_000
"""Most files and folders a scene folder a session names may hold (so ``..`` up to a home folder is not walked)."""
SCENE_SUFFIXES = (".glb", ".gltf", ".obj", ".ply", ".stl", ".off")
"""File scenes a session may name (``load_scene``'s formats); folders are OBJ, RGB-D or Open6DOR scenes."""


def _name(value: Any, field: str) -> str:
    if not isinstance(value, str) or not value or "\0" in value:
        raise SessionFileError(
            f"the session header's {field} {str(value)[:80]!r} is not a path; the session "
            "header is damaged: restore it from a copy"
        )
    return value


def _embedded_copy(root: Path, name: Any) -> Path:
    """The embedded scene ``name`` (``scene/...``), confined to ``<root>/scene/``, every file in it regular."""
    name = _name(name, "scene.ref.embedded")
    if not name.startswith(SCENE_DIR + "/"):
        raise SessionFileError(
            f"the session's embedded scene {name!r} is not inside {Path(root) / SCENE_DIR}; the "
            "session header is damaged or was made to read other files: use another copy"
        )
    path = confined(root, SCENE_DIR, name.removeprefix(SCENE_DIR + "/"), "the session's embedded scene")
    if not path.exists():
        raise SessionFileError(
            f"the session's embedded scene {path} is missing; restore the session folder from "
            "a copy, or pass the scene as `scene`"
        )
    if path.is_file() and path.suffix.lower() not in SCENE_SUFFIXES:
        raise SessionFileError(
            f"the session's embedded scene {path} is not a scene file ({', '.join(SCENE_SUFFIXES)} "
            "or a folder); the session header is damaged or was made to read other files: use "
            "another copy"
        )
    _check_tree(path, inside_folder(root, SCENE_DIR, "the session's embedded scene"), "the session's embedded scene")
    return path


def _outside_scene(path: Path) -> Path | None:
    """A scene path the header names outside the session, if it exists: a folder, or a regular scene file
    (a FIFO, device, a file of no scene format such as ``/etc/shadow`` is refused, never opened)."""
    if not path.exists():
        return None
    if path.is_dir():
        _check_tree(path, None, "the session's scene")
        return path
    if path.suffix.lower() not in SCENE_SUFFIXES:
        raise SessionFileError(
            f"the session's scene {path} is not a scene file ({', '.join(SCENE_SUFFIXES)} or a "
            "folder); the session header is damaged or was made to read other files: pass the "
            "scene as `scene`, or use another copy of the session"
        )
    check_regular(path, path.stat(), MAX_SCENE_FILE_BYTES, "the session's scene")
    return path


def _check_tree(folder: Path, inside: Path | None, what: str) -> None:
    """Refuse a scene folder holding anything but folders and regular files (or, with ``inside``, a link out),
    a file over :data:`MAX_SCENE_FILE_BYTES` or sparse, or more than that in all."""
    total = 0
    for count, item in enumerate(itertools.chain([folder], folder.rglob("*"))):
        if count > MAX_SCENE_FOLDER_FILES:
            raise SessionFileError(
                f"{what} {folder} holds more than {MAX_SCENE_FOLDER_FILES:,} files, more than a "
                "scene folder does; the session header names a folder that is no scene: pass the "
                "scene as `scene`, or use another copy of the session"
            )
        if inside is not None and not item.resolve().is_relative_to(inside):
            raise SessionFileError(
                f"{what} {item} is a link to {item.resolve()}, outside {inside}; the session "
                "folder is damaged or was made to read other files: use another copy"
            )
        try:
            st = item.stat()
        except OSError:  # a dangling link: nothing to read (the hash and the loader pass it by)
            continue
        mode = st.st_mode
        if not (stat.S_ISDIR(mode) or stat.S_ISREG(mode)):
            raise SessionFileError(
                f"{what} {item} is not a regular file (a FIFO, device or socket); the session "
                "folder is damaged or was made so: use another copy"
            )
        if stat.S_ISREG(mode):  # hashed and loaded whole: bounded, never a sparse file's holes
            check_regular(item, st, MAX_SCENE_FILE_BYTES, what)
            total += st.st_size
            if total > MAX_SCENE_FILE_BYTES:
                raise SessionFileError(
                    f"{what} {folder} holds more than {MAX_SCENE_FILE_BYTES:,} bytes, more than a "
                    "scene does; use another copy of the session"
                )


def check_session_scene(header: Mapping[str, Any], root: Path, scene_source: str | Path | None) -> None:
    """Refuse (one line, both hashes) a scene given for a session whose recorded content differs."""
    ref = (header.get("scene") or {}).get("ref") or {}
    if not ref.get("sha256") or scene_source is None or not Path(scene_source).exists():
        return
    found = scene_hash(scene_source, root)
    if found != ref["sha256"]:
        raise _changed(Path(root), Path(scene_source), ref["sha256"], found)


def session_scene_args(header: Mapping[str, Any], root: Path, path: Path | None = ...) -> dict[str, Any]:  # type: ignore[assignment]
    """The recorded scene spec (SceneSpec fields) with the scene's path as :func:`resolve_session_scene` finds
    it (``path``: already resolved)."""
    info = header.get("scene") or {}
    args = recorded_scene_spec(info)
    if path is ...:
        path = resolve_session_scene(header, root)
    if args and path is not None:
        key = (info.get("ref") or {}).get("arg") or _scene_arg(args)
        args = {k: v for k, v in args.items() if k not in ("scene", "rgbd")}  # no second path from the header
        args["scene" if key != "rgbd" else "rgbd"] = str(path)
    return args


def load_session_scene(header: Mapping[str, Any], root: Path):
    """The scene of a session, loaded from its recorded arguments (or its source path), found as
    :func:`resolve_session_scene` says (embedded copy, relative path, absolute path)."""
    path = resolve_session_scene(header, root)
    args = session_scene_args(header, root, path)
    try:
        from vlmpose_core.scene.io import load_scene, load_scene_from_args
    except ImportError as exc:
        raise VlmposeError(f"cannot load the session's scene: {exc}") from None
    if args:
        return load_scene_from_args(args)
    if path is not None:
        frame = header.get("frame") or {}
        return load_scene(path, up=frame.get("up"), front=frame.get("front"))
    raise VlmposeError(f"session {root} does not record its scene; pass the scene explicitly")


def embed_scene(session: Session, scene_path: str | Path) -> Path:
    """Copy the scene file or folder into ``<session>/scene/`` and record it in the header, so the
    folder alone (zipped, moved, sent) reopens anywhere. Returns the copy; does nothing when the
    session already holds a copy. A ``.gltf`` brings the files its buffers and images name.
    """
    source = Path(scene_path).expanduser().resolve()
    header = dict(session.header)
    info = dict(header.get("scene") or {})
    ref = dict(info.get("ref") or {}) or scene_reference(source, recorded_scene_spec(info), session.root)
    if ref.get("embedded") and (session.root / _name(ref["embedded"], "scene.ref.embedded")).exists():
        return _embedded_copy(session.root, ref["embedded"])
    if not source.exists():
        raise VlmposeError(f"cannot embed the scene: {source} does not exist")
    found = scene_hash(source, session.root)
    if ref.get("sha256") and found != ref["sha256"]:
        raise _changed(session.root, source, ref["sha256"], found)
    session._writable()
    target = session.root / SCENE_DIR / source.name
    staging = Path(tempfile.mkdtemp(prefix=".scene.", dir=session.root))
    try:
        for rel, item in _scene_files(source, session.root) + gltf_companions(source):
            (staging / source.name / rel if source.is_dir() else staging / rel).parent.mkdir(
                parents=True, exist_ok=True
            )
            shutil.copy2(item, staging / source.name / rel if source.is_dir() else staging / rel)
        if (session.root / SCENE_DIR).exists():
            shutil.rmtree(session.root / SCENE_DIR)
        os.replace(staging, session.root / SCENE_DIR)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    ref.update(sha256=found, embedded=target.relative_to(session.root).as_posix())
    info["ref"] = ref
    session.write_header({**header, "scene": info})
    return target
