"""World frame: which world axis is up and which is front, and the words for directions.

This module is the one place that turns world axes into direction words ("left",
"front", ...). Prompts, the heuristic agent, the overlay legend and the benchmark all ask
a :class:`WorldFrame` instead of hard-coding words.

Conventions (docs/contracts.md): right = up x front.
- y-up (glTF/OBJ default): +x right, +y up, +z front.
- z-up (robotics): +x front, +y right, +z up.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Literal

import numpy as np

from vlmpose_core.errors import VlmposeError

AxisName = Literal["x", "y", "z"]
AXIS_NAMES: tuple[AxisName, ...] = ("x", "y", "z")
AXIS_COLORS_RGB: dict[str, tuple[int, int, int]] = {"x": (230, 30, 30), "y": (30, 190, 30), "z": (30, 70, 235)}
"""Overlay colour of each world axis arrow (x red, y green, z blue)."""
AXIS_COLOR_NAMES: dict[str, str] = {"x": "red", "y": "green", "z": "blue"}

DIRECTION_WORDS = ("right", "left", "up", "down", "front", "back")
"""The six direction words, in +right, -right, +up, -up, +front, -front order."""

VIEW_SIDES = ("front", "front-right", "right", "back-right", "back", "back-left", "left", "front-left")
"""The side of the scene a view looks from, by azimuth in 45° steps from the front toward the right."""
TOP_VIEW_DEG = 30.0
"""A camera within this many degrees of straight above looks from the "top"."""

_SYNONYMS = {
    "right": "right",
    "left": "left",
    "up": "up",
    "top": "up",
    "above": "up",
    "upward": "up",
    "upwards": "up",
    "down": "down",
    "bottom": "down",
    "below": "down",
    "downward": "down",
    "downwards": "down",
    "front": "front",
    "forward": "front",
    "forwards": "front",
    "toward the viewer": "front",
    "back": "back",
    "behind": "back",
    "backward": "back",
    "backwards": "back",
    "rear": "back",
}


def parse_signed_axis(spec: str) -> np.ndarray:
    """``"+z"``, ``"-x"``, ``"y"`` -> (3,) float unit vector along a world axis."""
    text = spec.strip().lower()
    sign = -1.0 if text.startswith("-") else 1.0
    name = text.lstrip("+-")
    if name not in AXIS_NAMES:
        raise VlmposeError(f"axis '{spec}' is not one of +x, -x, +y, -y, +z, -z")
    vec = np.zeros(3)
    vec[AXIS_NAMES.index(name)] = sign
    return vec


def signed_axis_name(vec: np.ndarray) -> str:
    """(3,) unit vector along a world axis -> ``"+x"`` style name."""
    vec = np.asarray(vec, dtype=float)
    i = int(np.argmax(np.abs(vec)))
    return ("+" if vec[i] > 0 else "-") + AXIS_NAMES[i]


def _triple(v: np.ndarray) -> tuple[float, float, float]:
    x, y, z = (float(c) for c in v)
    return x, y, z


@dataclass(frozen=True)
class WorldFrame:
    """Up and front world axes of a scene; both are signed world axes.

    ``up`` and ``front`` are (3,) unit vectors; ``right`` is derived as up x front.
    """

    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    front: tuple[float, float, float] = (0.0, 0.0, 1.0)

    def __post_init__(self) -> None:
        up, front = np.asarray(self.up, float), np.asarray(self.front, float)
        for name, v in (("up", up), ("front", front)):
            if v.shape != (3,) or np.count_nonzero(v) != 1 or not np.isclose(abs(v).max(), 1.0):
                raise VlmposeError(f"world frame {name} must be a signed world axis, got {v.tolist()}")
        if abs(float(up @ front)) > 1e-9:
            raise VlmposeError("world frame up and front axes must differ")

    @classmethod
    def y_up(cls) -> "WorldFrame":
        return cls((0.0, 1.0, 0.0), (0.0, 0.0, 1.0))

    @classmethod
    def z_up(cls) -> "WorldFrame":
        return cls((0.0, 0.0, 1.0), (1.0, 0.0, 0.0))

    @classmethod
    def from_spec(cls, up: str | None = None, front: str | None = None) -> "WorldFrame":
        """Frame from ``--up``/``--front`` strings; defaults follow docs/contracts.md for the given up."""
        if up is None and front is None:
            return cls.y_up()
        up_v = parse_signed_axis(up or "+y")
        if front is None:
            default = cls.z_up() if up_v[2] == 1 else cls.y_up()
            if np.allclose(up_v, default.up):
                return default
            # any axis orthogonal to up, preferring +z, then +x
            front_v = next(
                np.asarray(c, dtype=float)
                for c in ((0, 0, 1), (1, 0, 0), (0, 1, 0))
                if abs(float(np.dot(c, up_v))) < 1e-9
            )
        else:
            front_v = parse_signed_axis(front)
        return cls(_triple(up_v), _triple(front_v))

    @property
    def up_vec(self) -> np.ndarray:
        return np.asarray(self.up, dtype=float)

    @property
    def front_vec(self) -> np.ndarray:
        return np.asarray(self.front, dtype=float)

    @property
    def right_vec(self) -> np.ndarray:
        return np.cross(self.up_vec, self.front_vec)

    @property
    def up_axis_index(self) -> int:
        return int(np.argmax(np.abs(self.up_vec)))

    def direction(self, word: str) -> np.ndarray:
        """Direction word (``left``, ``behind``, ``top`` ...) -> (3,) world unit vector."""
        key = _SYNONYMS.get(word.strip().lower())
        if key is None:
            raise VlmposeError(f"'{word}' is not a direction word; use one of {', '.join(DIRECTION_WORDS)}")
        base = {"right": self.right_vec, "up": self.up_vec, "front": self.front_vec}
        if key in base:
            return base[key].copy()
        opposite = {"left": "right", "down": "up", "back": "front"}[key]
        return -base[opposite]

    def word_for(self, vec: np.ndarray) -> str:
        """(3,) world vector -> the direction word of its dominant signed axis."""
        vec = np.asarray(vec, dtype=float)
        best = max(DIRECTION_WORDS, key=lambda w: float(self.direction(w) @ vec))
        return best

    @functools.lru_cache(maxsize=256)  # noqa: B019 - frames are few, small and immutable
    def axis_words(self, axis: AxisName) -> tuple[str, str]:
        """World axis name -> (word for +axis, word for -axis), e.g. ``("right", "left")``."""
        vec = parse_signed_axis(axis)
        return self.word_for(vec), self.word_for(-vec)

    @functools.lru_cache(maxsize=256)  # noqa: B019 - built for every prompt; the frame decides it
    def describe_axes(self, colors: bool = True) -> str:
        """One sentence per axis: '+x (red) points right; -x points left.' for prompts; without
        ``colors`` (no arrows drawn on the images) the arrow colours are not named."""
        lines = []
        for axis in AXIS_NAMES:
            pos, neg = self.axis_words(axis)
            color = f" ({AXIS_COLOR_NAMES[axis]})" if colors else ""
            lines.append(f"+{axis}{color} points {_phrase(pos)}; -{axis} points {_phrase(neg)}.")
        return "\n".join(lines)

    def view_side(self, toward_camera: np.ndarray) -> str:
        """The side of the scene a camera looks from: ``toward_camera`` (3,) points from what it looks at
        to the camera. One of :data:`VIEW_SIDES` ("front", "front-right", ... clockwise seen from above),
        or "top" when the camera is within :data:`TOP_VIEW_DEG` of straight above."""
        v = np.asarray(toward_camera, dtype=float)
        v = v / max(float(np.linalg.norm(v)), 1e-12)
        if float(v @ self.up_vec) >= np.cos(np.deg2rad(TOP_VIEW_DEG)):
            return "top"
        azimuth = np.rad2deg(np.arctan2(float(v @ self.right_vec), float(v @ self.front_vec)))
        return VIEW_SIDES[int(round(azimuth / 45.0)) % len(VIEW_SIDES)]

    def extent_word(self, axis: int) -> str:
        """Word for an object's size along world axis ``axis`` (0, 1, 2): "height", "width" or "depth"."""
        vec = np.zeros(3)
        vec[axis] = 1.0
        word = self.word_for(vec)
        return {"up": "height", "down": "height", "left": "width", "right": "width"}.get(word, "depth")

    def to_json(self) -> dict:
        return {"up": signed_axis_name(self.up_vec), "front": signed_axis_name(self.front_vec)}

    @classmethod
    def from_json(cls, data: dict) -> "WorldFrame":
        return cls.from_spec(data["up"], data["front"])


def _phrase(word: str) -> str:
    return {
        "front": "to the front (toward the default viewer)",
        "back": "to the back (away from the default viewer)",
        "up": "up",
        "down": "down",
        "left": "left",
        "right": "right",
    }[word]
