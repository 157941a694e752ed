"""The scene spec: what names a scene to load, the one schema of it (:class:`SceneSpec`).

The command line's ``--scene`` family of options is made from its fields (its ``add_scene_arguments``),
a session stores it by these field names
(``session.json``'s ``scene.spec``), and :func:`vlmpose_core.scene.io.load_scene_from_spec` loads it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Union

from pydantic import TypeAdapter, ValidationError

from vlmpose_core.errors import VlmposeError

OptionValue = Union[int, float, str, None]


def _field(default: Any, help: str, metavar: str | None = None, *, path: bool = False) -> Any:
    """A SceneSpec field with its help, the short name of its value and whether it is a path."""
    meta = {"help": help, "metavar": metavar, "path": path}
    if isinstance(default, dict):
        return field(default_factory=dict, metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class SceneSpec:
    """What names a scene to load: a ``scene`` path or an ``rgbd`` folder, and how to read it.

    Each field's ``metadata`` holds its ``help``, ``metavar`` and whether it is a ``path``.
    """

    scene: str | None = _field(
        None,
        "scene file or folder: .glb/.gltf, .obj/.ply, a folder of .obj (+manifest.json), or an Open6DOR task folder",
        "PATH",
        path=True,
    )
    rgbd: str | None = _field(None, "RGB-D capture folder (lifted to point clouds)", "DIR", path=True)
    up: str | None = _field(None, "world up axis, e.g. +y (glTF/OBJ default) or +z", "AXIS")
    front: str | None = _field(None, "world front axis (toward the default viewer)", "AXIS")
    split: bool = _field(False, "one object per connected component of each mesh (e.g. a single scanned scene)")
    depth_scale: float | None = _field(None, "RGB-D: depth.png units per metre (default 1000 = millimetres)", "N")
    rgbd_options: dict[str, OptionValue] = _field(
        {},
        "RGB-D segmentation setting, e.g. dbscan_eps=0.02 or "
        "outlier=radius (repeatable; see "
        "vlmpose_core.scene.rgbd.SegmentOptions)",
        "KEY=VALUE",
    )

    def __post_init__(self) -> None:
        if self.depth_scale is not None and not float(self.depth_scale) > 0:
            raise VlmposeError(f"`depth_scale` must be a positive number, got {self.depth_scale}")

    def to_json(self) -> dict[str, Any]:
        """The spec as a session stores it (``scene.spec``), paths absolute."""
        data = dataclasses.asdict(self)
        for name in path_fields():
            if data[name]:
                data[name] = str(Path(data[name]).expanduser().resolve())
        return data

    @classmethod
    def from_json(cls, data: Mapping[str, Any] | None) -> "SceneSpec":
        """From a recorded spec: a version 3 ``scene.spec``, or a version 1/2 header's ``scene.args`` (whose
        ``rgbd_option`` is a list of ``KEY=VALUE`` texts). Unknown keys are ignored; a wrong type is refused
        in one line naming the field."""
        if data is None:
            return cls()
        if not isinstance(data, Mapping):
            raise VlmposeError(f"the scene spec must be a JSON object, got {type(data).__name__}")
        known = {k: v for k, v in data.items() if k in scene_fields()}
        if "rgbd_option" in data and "rgbd_options" not in data:
            known["rgbd_options"] = rgbd_option_pairs(data["rgbd_option"])
        try:
            return _ADAPTER.validate_python(known)
        except ValidationError as exc:
            problems = "; ".join(
                f"{'.'.join(str(p) for p in err['loc'])}: {err['msg']} (got {str(err.get('input'))[:40]!r})"
                for err in exc.errors()[:3]
            )
            raise VlmposeError(f"the scene spec is malformed: {problems}") from None


_ADAPTER: TypeAdapter = TypeAdapter(SceneSpec)


def scene_fields() -> tuple[str, ...]:
    """SceneSpec's field names, in order."""
    return tuple(f.name for f in dataclasses.fields(SceneSpec))


def path_fields() -> tuple[str, ...]:
    """The fields that name a file or folder (``scene``, ``rgbd``)."""
    return tuple(f.name for f in dataclasses.fields(SceneSpec) if f.metadata["path"])


def rgbd_option(text: str) -> tuple[str, OptionValue]:
    """One ``KEY=VALUE`` segmentation setting as (key, value): numbers parsed, ``none`` -> None."""
    if not isinstance(text, str):
        raise VlmposeError(f"`rgbd_options` holds {str(text)[:40]!r}, not a KEY=VALUE text")
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise VlmposeError(f"`rgbd_options` '{text[:80]}' is not KEY=VALUE, e.g. dbscan_eps=0.02")
    value: OptionValue = raw.strip()
    for convert in (int, float):
        try:
            value = convert(raw)
            break
        except ValueError:
            pass
    if raw.strip().lower() == "none":
        value = None
    return key.strip(), value


def rgbd_option_pairs(items: Any) -> dict[str, OptionValue]:
    """``["KEY=VALUE", ...]`` (the command line's repeated ``--rgbd-option``, a version 1/2 session's
    ``rgbd_option``) as a dict."""
    if not isinstance(items, (list, tuple)):
        raise VlmposeError(f"`rgbd_options` must be a list of KEY=VALUE texts, got {type(items).__name__}")
    return dict(rgbd_option(item) for item in items)
