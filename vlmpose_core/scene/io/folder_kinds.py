"""Scene folders of a kind that a package above the scene layer loads (a small plugin table).

An Open6DOR V2 task folder (it holds ``task_config_new5.json``) is a scene too: ``load_scene``
and ``load_rgbd`` accept it, so a session recorded on one reopens from the engine layer. Its
loader, :func:`vlmpose_core.open6dor.task.load_task`, sits in a layer above the scene layer,
which must not import it. :data:`FOLDER_KINDS` therefore names each loader by a
``"module:function"`` string, and :func:`load_folder_kind` imports that module with
:mod:`importlib` only when a folder of that kind is loaded (as ``engine.agent.BUILTIN_AGENTS``
does for the agents): no static import goes upward.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path

from vlmpose_core.errors import VlmposeError
from vlmpose_core.scene.model import Scene


@dataclass(frozen=True)
class FolderKind:
    """A kind of scene folder.

    marker : name of the file whose presence makes a folder this kind (the file itself may be given too).
    loader : ``"module:function"``, called as ``function(folder, up=..., front=..., **options) -> Scene``.
    """

    marker: str
    loader: str


FOLDER_KINDS: dict[str, FolderKind] = {
    "open6dor_task": FolderKind(marker="task_config_new5.json", loader="vlmpose_core.open6dor.task:load_task"),
}
"""Folder kind -> how to recognise and load it."""


def folder_kind_of(path: Path) -> tuple[str, Path] | None:
    """``(kind, folder)`` when ``path`` is a folder of a :data:`FOLDER_KINDS` kind or that kind's
    marker file (then ``folder`` is its parent); None for any other path."""
    for kind, spec in FOLDER_KINDS.items():
        if path.name == spec.marker and path.is_file():
            return kind, path.parent
        if path.is_dir() and (path / spec.marker).is_file():
            return kind, path
    return None


def load_folder_kind(kind: str, folder: Path, **options) -> Scene:
    """The scene of a ``kind`` folder, by its loader (imported now); ``options`` go to the loader."""
    module_name, _, function = FOLDER_KINDS[kind].loader.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise VlmposeError(f"{folder}: a {kind} folder needs {module_name}, which is not available ({exc})") from None
    return getattr(module, function)(folder, **options)
