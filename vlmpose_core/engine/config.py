"""The loop settings: :class:`LoopConfig`, the one schema of them (names, types, defaults, bounds, help).

Everything that offers or checks a loop setting reads it from here: the command line's flags are made
from the fields (its ``add_config_arguments``), a session header's
``config`` is a LoopConfig's fields, and the viewer's number fields take :data:`LOOP_BOUNDS`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

from pydantic import TypeAdapter, ValidationError

from vlmpose_core.engine.vocab import PRESETS, Preset
from vlmpose_core.render import framing
from vlmpose_core.errors import VlmposeError

_ADAPTERS: dict[type, TypeAdapter] = {}


def validated(cls: type, data: dict[str, Any], what: str):
    """``cls`` from JSON data, wrong types refused in one line naming the fields (``what``: "loop settings")."""
    adapter = _ADAPTERS.get(cls) or _ADAPTERS.setdefault(cls, TypeAdapter(cls))
    try:
        return adapter.validate_python(data)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in err['loc']) or what}: "
            f"{err['msg'].removeprefix('Value error, ')} (got {str(err.get('input'))[:40]!r})"
            for err in exc.errors()[:3]
        )
        raise VlmposeError(f"the {what} is malformed: {problems}") from None


@dataclass(frozen=True)
class Setting:
    """What a loop setting is, beside its type and default (a LoopConfig field's ``metadata["setting"]``).

    help : what it does, in a few words (the command line's help, before the bounds and default).
    metavar : the short name of its value on the command line (``K``, ``PX``); None for switches.
    bounds : (lowest, highest) allowed, or None.
    show_bounds : whether the help states the bounds (a whole number's do).
    choices : the values it may take, or None.
    """

    help: str
    metavar: str | None = None
    bounds: tuple[float, float] | None = None
    show_bounds: bool = True
    choices: tuple[str, ...] | None = None


def setting(default: Any, help: str, **more: Any) -> Any:
    """A LoopConfig field with ``default`` and its :class:`Setting`."""
    return field(default=default, metadata={"setting": Setting(help, **more)})


@dataclass(frozen=True)
class LoopConfig:
    """Everything that shapes a run besides scene, instruction and models.

    views : K, number of views per evaluation (and for view choice).
    size : square image size in pixels.
    elevation_deg : camera elevation above the horizontal plane of the world frame.
    max_iterations : maximum proposer actions (paper: 5).
    multiview, axes, euler, memory : the four ablation switches (True = paper default).
    evaluator_axes : also draw the axis overlay on the evaluator's views (paper: optional).
    final_check : evaluate once more after the last allowed action (off: paper call counts).
    preset : what the model is shown (``vocab.PRESETS``); settings recorded without it are ``paper``.
    top_view : one more evaluator image looking straight down (``default`` preset only), also given to
        the proposer.

    Each field's ``metadata["setting"]`` (:class:`Setting`) holds its help and bounds; the fields are
    checked when made, so a LoopConfig out of bounds does not exist.
    """

    views: int = setting(framing.VIEWS, "views per evaluation", metavar="K", bounds=(1, 360))
    size: int = setting(framing.SIZE_PX, "image size in pixels", metavar="PX", bounds=(32, 4096))
    elevation_deg: float = setting(
        framing.ELEVATION_DEG, "camera elevation", metavar="DEG", bounds=(-90.0, 90.0), show_bounds=False
    )
    max_iterations: int = setting(5, "most actions", metavar="N", bounds=(0, 100))
    multiview: bool = setting(True, "ablation: the evaluator sees one view")
    axes: bool = setting(True, "ablation: no axis overlay, axes described in text")
    euler: bool = setting(False, "ablation: Euler angles instead of one axis")
    memory: bool = setting(True, "ablation: no context memory")
    evaluator_axes: bool = setting(False, "draw the axis overlay for the evaluator too")
    final_check: bool = setting(False, "evaluate once more after the last allowed action (off: paper call counts)")
    preset: Preset = setting(
        "default",
        "what the model is shown: paper = the paper's images and wording, default = "
        "views that name their side, one unit for both roles, readable arrows",
        choices=PRESETS,
    )
    top_view: bool = setting(
        False,
        "one more image looking straight down, the scene's front at the bottom (for the "
        "evaluator, and the proposer beside its view); not with `preset` paper",
    )

    def __post_init__(self) -> None:
        for name in LOOP_BOUNDS:
            check_loop_bound(name, getattr(self, name))
        low, high = setting_of("elevation_deg").bounds or (-math.inf, math.inf)
        if not math.isfinite(float(self.elevation_deg)) or not low <= float(self.elevation_deg) <= high:
            raise VlmposeError(
                f"`elevation_deg` must be a finite angle within ±{high:g} degrees, got {self.elevation_deg}"
            )
        if self.preset not in PRESETS:
            raise VlmposeError(f"`preset` must be one of {', '.join(PRESETS)}, got {self.preset!r}")
        if self.top_view and self.preset == "paper":
            raise VlmposeError("`top_view` is a view of the default preset; drop `preset` paper to use it")

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> "LoopConfig":
        """From a session header's ``config`` (unknown keys ignored; wrong types: VlmposeError naming them)."""
        if not isinstance(data, Mapping):
            raise VlmposeError(f"the loop settings must be a JSON object, got {type(data).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        known = {**RECORDED_BEFORE, **{k: v for k, v in data.items() if k in names}}
        return validated(cls, known, "loop settings")


def loop_fields() -> tuple[dataclasses.Field, ...]:
    """LoopConfig's fields, in order."""
    return dataclasses.fields(LoopConfig)


def setting_of(name: str) -> Setting:
    """The :class:`Setting` of LoopConfig's field ``name``."""
    return next(f.metadata["setting"] for f in loop_fields() if f.name == name)


def default_of(name: str) -> Any:
    """The default of LoopConfig's field ``name``."""
    return next(f.default for f in loop_fields() if f.name == name)


RECORDED_BEFORE = {"preset": "paper"}
"""LoopConfig fields that settings recorded before the field existed take (instead of the field's default)."""


LOOP_BOUNDS: dict[str, tuple[int, int]] = {
    f.name: (int(f.metadata["setting"].bounds[0]), int(f.metadata["setting"].bounds[1]))
    for f in loop_fields()
    if f.type == "int" and f.metadata["setting"].bounds is not None
}
"""Allowed (lowest, highest) of the whole-number loop settings (``views``, ``size``, ``max_iterations``), from
their fields: what the command line's flags, a session header's ``config`` and the viewer's fields use."""


def check_loop_bound(name: str, value: Any) -> None:
    """Refuse (one line) a value of ``views``, ``size`` or ``max_iterations`` outside :data:`LOOP_BOUNDS`."""
    low, high = LOOP_BOUNDS[name]
    if not low <= int(value) <= high:
        unit = " pixels" if name == "size" else ""
        raise VlmposeError(f"`{name}` must be between {low} and {high}{unit}, got {value}")
