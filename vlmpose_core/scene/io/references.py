"""Files a scene file names (a glTF's buffers and images, an OBJ's material files and textures, a
manifest's entries): each must be a relative name inside the folder of the file that names it.

A scene from elsewhere is untrusted input: a ``.gltf`` whose buffer is ``/home/you/.ssh/id_rsa`` or
``../../secret`` would otherwise be read into the scene, drawn into the images a model is sent, and
copied into a session made with ``--embed-scene``.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from vlmpose_core.errors import SceneError

_SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:")
"""``data:``, ``http:``, ``file:``, and a Windows drive (``C:``) all start so."""


def is_data_uri(uri: str) -> bool:
    return uri.startswith("data:")


def referenced_file(owner: Path, name: str, what: str) -> tuple[str, Path]:
    """``(relative name, path)`` of the file ``owner`` names as ``name``; a glTF URI is taken as written, not
    percent-decoded, as the loader (trimesh) opens it.

    The name must be relative, free of a scheme, and (links followed) stay inside ``owner``'s folder;
    otherwise :class:`SceneError` names ``owner``, ``what`` it is and what to do. The file need not exist.
    """
    folder = owner.parent
    rel = os.path.normpath(name.replace("\\", "/")) if name.strip() else ""
    if (
        not rel
        or _SCHEME.match(name)
        or os.path.isabs(rel)
        or rel == ".."
        or rel.startswith("../")
        or not (folder / rel).resolve().is_relative_to(folder.resolve())
    ):
        raise SceneError(
            f"{owner}: its {what} '{name}' is not a file beside it (a scene file reads only files in "
            "its own folder); copy that file next to it and name it by a relative path, or export a .glb"
        )
    return Path(rel).as_posix(), folder / rel
