"""Scene folders of a kind with a reader of its own (a small table), recognised by a marker file.

An Open6DOR V2 task folder (it holds ``task_config_new5.json``) is a scene too: ``load_scene``
and ``load_rgbd`` accept it (:func:`vlmpose_core.scene.io.open6dor_task.load_task`), so a session
recorded on one reopens like any other.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from vlmpose_core.scene.io import open6dor_task
from vlmpose_core.scene.model import Scene


@dataclass(frozen=True)
class FolderKind:
    """A kind of scene folder.

    marker : name of the file whose presence makes a folder this kind (the file itself may be given too).
    loader : called as ``loader(folder, up=..., front=..., **options) -> Scene``.
    """

    marker: str
    loader: Callable[..., Scene]


FOLDER_KINDS: dict[str, FolderKind] = {
    "open6dor_task": FolderKind(marker=open6dor_task.CONFIG_NAME, loader=open6dor_task.load_task),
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
    """The scene of a ``kind`` folder, by its loader; ``options`` go to the loader."""
    return FOLDER_KINDS[kind].loader(folder, **options)
