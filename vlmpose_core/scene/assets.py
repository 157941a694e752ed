"""Procedural object library: tabletop objects built from lathe profiles, tubes and boxes.

Every builder returns an :class:`Asset`: a ``trimesh.Trimesh`` in the object's own frame
(metres, +y up, the object resting on y = 0, centred on its body axis in x/z), coloured
per vertex, plus its semantic axes (object-frame unit vectors such as ``"up"``,
``"handle"``, ``"spout"``, ``"cap"``) and whether it is scenery (a table).

Public surface
--------------
``OBJECT_BUILDERS : dict[str, Callable[..., Asset]]``
    Plain word -> builder (``mug``, ``teapot``, ``teacup``, ``plate``, ``bowl``,
    ``bottle``, ``marker``, ``spoon``, ``knife``, ``box``, ``ball``, ``cube``, ``can``,
    ``table``). Builders take keyword options only (``color=(r, g, b)`` everywhere, sizes
    where it makes sense) and are deterministic.
``Placement`` and ``tabletop_scene(placements, *, table=True) -> Scene``
    Lay named assets on a table: each placement gives the builder word, the world x/z of
    the object's AABB centre on the table top, a yaw about +y and a resting rotation
    (``"upright"``, ``"upside_down"``, ``"side"``, ``"side_back"`` or a (3, 3) matrix). The
    object is dropped so its lowest point touches the table top. Names default to the
    builder word, numbered ``_2``, ``_3`` when repeated. Write the result with
    ``vlmpose_core.scene.io.save_scene_glb(scene, path)``.
    A placement may instead carry a full ``pose`` (4, 4), used as is.
``write_tabletop_glb(placements, path)``
    The same scene written as a .glb (what ``scripts/build_sample_scenes.py`` does).
``pose_on_table(asset, x, z, ...) -> (4, 4)``
    The pose used by ``tabletop_scene``, for callers that place objects themselves.

The world frame is the y-up frame of docs/contracts.md: +x right, +y up, +z front (toward the viewer).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import trimesh

from vlmpose_core.errors import VlmposeError
from vlmpose_core.geometry.frame import WorldFrame
from vlmpose_core.geometry.pose import rotation_about_axis
from vlmpose_core.scene.model import Scene, SceneObject

TABLE_TOP = 0.75
"""Height of the default table's top surface above the floor, metres."""
TABLE_SIZE = (1.2, 0.8)
"""Default table top extent (x width, z depth), metres."""

RGB = tuple[int, int, int]


@dataclass
class Asset:
    """A procedural object: ``mesh`` in its own frame and its semantic axes.

    mesh : trimesh.Trimesh, metres, +y up, base on y = 0, vertex colours.
    semantic_axes : part name -> (3,) object-frame unit vector (plain lists of floats).
    scenery : True for supports (the table).
    """

    kind: str
    mesh: trimesh.Trimesh
    semantic_axes: dict[str, list[float]] = field(default_factory=dict)
    scenery: bool = False


# ----------------------------------------------------------------------------- primitives

_Z_TO_Y = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]])
"""Rotation taking trimesh's revolve axis (+z) to +y (and +y to -z)."""


def _paint(mesh: trimesh.Trimesh, color: Sequence[int]) -> trimesh.Trimesh:
    rgba = np.array([*color[:3], 255], dtype=np.uint8)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.tile(rgba, (len(mesh.vertices), 1)))
    return mesh


def _lathe(profile: Sequence[Sequence[float]], color: RGB, sections: int = 48) -> trimesh.Trimesh:
    """Surface of revolution about +y.

    profile : (n, 2) float (radius, height) in metres, in order around the cross-section;
        starting and ending on the axis (radius 0) gives a closed solid.
    """
    prof = np.asarray(profile, dtype=float)
    mesh = trimesh.creation.revolve(prof, sections=sections)
    mesh.apply_transform(_Z_TO_Y)
    if mesh.is_volume and mesh.volume < 0:
        mesh.invert()
    mesh.metadata.clear()
    return _paint(mesh, color)


def _tube(path: np.ndarray, radius: float | np.ndarray, color: RGB, sides: int = 14) -> trimesh.Trimesh:
    """Closed tube swept along a polyline.

    path : (n, 3) float points in metres (n >= 2).
    radius : float or (n,) float radius at each path point, metres.
    """
    path = np.asarray(path, dtype=float)
    radii = np.broadcast_to(np.asarray(radius, dtype=float), (len(path),))
    tangents = np.gradient(path, axis=0)
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    ref = np.array([0.0, 0.0, 1.0]) if abs(tangents[0] @ [0, 0, 1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    angles = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    rings = []
    normal = ref - (ref @ tangents[0]) * tangents[0]
    for p, t, r in zip(path, tangents, radii):
        normal = normal - (normal @ t) * t  # parallel transport keeps the rings from twisting
        normal /= np.linalg.norm(normal)
        binormal = np.cross(t, normal)
        rings.append(p + r * (np.outer(np.cos(angles), normal) + np.outer(np.sin(angles), binormal)))
    verts = np.concatenate(rings + [path[:1], path[-1:]])
    n, s = len(path), sides
    faces = []
    for i in range(n - 1):
        for j in range(s):
            a, b = i * s + j, i * s + (j + 1) % s
            c, d = a + s, b + s
            faces += [[a, b, d], [a, d, c]]
    start, end = n * s, n * s + 1
    for j in range(s):
        faces.append([start, (j + 1) % s, j])
        faces.append([end, (n - 1) * s + j, (n - 1) * s + (j + 1) % s])
    mesh = trimesh.Trimesh(verts, np.asarray(faces), process=False)
    if mesh.volume < 0:
        mesh.invert()
    return _paint(mesh, color)


def _box(extents: Sequence[float], center: Sequence[float], color: RGB) -> trimesh.Trimesh:
    T = np.eye(4)
    T[:3, 3] = center
    mesh = trimesh.creation.box(extents=extents, transform=T)
    mesh.unmerge_vertices()  # one vertex per face corner: flat shading keeps the edges crisp
    mesh.metadata.clear()
    return _paint(mesh, color)


def _ellipsoid(radii: Sequence[float], center: Sequence[float], color: RGB, subdivisions: int = 3) -> trimesh.Trimesh:
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions)
    mesh.apply_scale(radii)
    mesh.apply_translation(center)
    mesh.metadata.clear()
    return _paint(mesh, color)


def _join(parts: Sequence[trimesh.Trimesh]) -> trimesh.Trimesh:
    mesh = trimesh.util.concatenate(list(parts))
    assert isinstance(mesh, trimesh.Trimesh), "the parts are meshes, so is their concatenation"
    mesh.metadata.clear()
    return mesh


def _arc(center_xy: Sequence[float], radii_xy: Sequence[float], a0: float, a1: float, n: int = 20) -> np.ndarray:
    """(n, 3) points on an elliptic arc in the object's x-y plane (z = 0), angles in degrees."""
    a = np.deg2rad(np.linspace(a0, a1, n))
    return np.stack(
        [center_xy[0] + radii_xy[0] * np.cos(a), center_xy[1] + radii_xy[1] * np.sin(a), np.zeros(n)], axis=1
    )


def _bezier(p0, p1, p2, p3, n: int = 20) -> np.ndarray:
    """(n, 3) points of a cubic Bezier curve with 2D control points in the object's x-y plane (z = 0)."""
    t = np.linspace(0.0, 1.0, n)[:, None]
    P = [np.asarray(p, dtype=float) for p in (p0, p1, p2, p3)]
    xy = (1 - t) ** 3 * P[0] + 3 * (1 - t) ** 2 * t * P[1] + 3 * (1 - t) * t**2 * P[2] + t**3 * P[3]
    return np.concatenate([xy, np.zeros((n, 1))], axis=1)


def _cup_profile(r_bottom: float, r_top: float, height: float, wall: float, floor: float, foot: float = 0.0) -> list:
    """Closed lathe profile of an open vessel (outer wall up, rim, inner wall down, floor)."""
    prof = [(0.0, 0.0), (r_bottom - foot, 0.0)]
    if foot:
        prof += [(r_bottom - foot, 0.004), (r_bottom, 0.006)]
    prof += [(r_top, height), (r_top - wall, height), (r_bottom - wall, floor), (0.0, floor)]
    return prof


# ----------------------------------------------------------------------------- objects

UP = [0.0, 1.0, 0.0]
PLUS_X = [1.0, 0.0, 0.0]
MINUS_X = [-1.0, 0.0, 0.0]


def mug(*, radius: float = 0.04, height: float = 0.095, color: RGB = (40, 95, 175)) -> Asset:
    """Cylindrical mug with an open top (a real cavity) and a loop handle on +x."""
    body = _lathe(_cup_profile(radius, radius, height, 0.005, 0.008), color)
    path = _arc((radius - 0.003, height * 0.52), (0.03, 0.028), -80, 80)
    handle = _tube(path, 0.0065, color)
    return Asset("mug", _join([body, handle]), {"up": UP, "handle": PLUS_X})


def teacup(*, radius: float = 0.045, height: float = 0.06, color: RGB = (238, 230, 212)) -> Asset:
    """Wide, shallow cup on a foot ring with a small handle on +x and a gold rim."""
    r_bot = radius * 0.62
    body = _lathe(_cup_profile(r_bot, radius, height, 0.003, 0.007, foot=0.006), color)
    rim = _lathe(
        [
            (radius + 0.0008, height - 0.006),
            (radius + 0.0012, height + 0.0005),
            (radius - 0.0035, height + 0.0005),
            (radius - 0.0035, height - 0.006),
        ],
        (200, 160, 60),
    )
    mid_r = (r_bot + radius) / 2
    path = _arc((mid_r + 0.004, height * 0.55), (0.02, 0.017), -75, 75)
    handle = _tube(path, 0.004, color)
    return Asset("teacup", _join([body, rim, handle]), {"up": UP, "handle": PLUS_X})


def teapot(*, radius: float = 0.075, color: RGB = (70, 140, 150)) -> Asset:
    """Round-bellied teapot: spout on +x, handle on -x, lid with a knob on top."""
    R, h = radius, radius * 1.6
    a0, a1 = 0.52, np.pi - 0.45
    a = np.linspace(a0, a1, 22)
    ys = h * (np.cos(a0) - np.cos(a)) / (np.cos(a0) - np.cos(a1))
    rs = R * np.sin(a)
    body = _lathe([(0.0, 0.0)] + list(zip(rs, ys)) + [(0.0, h)], color)

    def surface(y: float) -> float:
        return float(np.interp(y, ys, rs))

    lid_r = rs[-1] + 0.004
    lid = _lathe(
        [(0.0, h - 0.002), (lid_r, h - 0.002), (lid_r * 0.9, h + 0.008), (lid_r * 0.3, h + 0.014), (0.0, h + 0.015)],
        color,
    )
    knob = _ellipsoid((0.012, 0.011, 0.012), (0.0, h + 0.022, 0.0), (40, 80, 90))
    y0 = 0.32 * h
    spout_path = _bezier(
        (surface(y0) - 0.012, y0), (surface(y0) + 0.04, y0 + 0.01), (R * 1.3, h * 0.7), (R * 1.55, h * 0.95), 18
    )
    spout = _tube(spout_path, np.linspace(0.016, 0.007, 18), color)
    yt, yb = 0.8 * h, 0.3 * h
    handle_path = _bezier(
        (-surface(yt) + 0.006, yt),
        (-surface(yt) - 0.06, yt + 0.01),
        (-surface(yb) - 0.06, yb - 0.005),
        (-surface(yb) + 0.006, yb),
        20,
    )
    handle = _tube(handle_path, 0.008, color)
    return Asset("teapot", _join([body, lid, knob, spout, handle]), {"up": UP, "spout": PLUS_X, "handle": MINUS_X})


def plate(*, radius: float = 0.12, color: RGB = (242, 242, 236)) -> Asset:
    """Flat dinner plate with a raised rim."""
    prof = [
        (0.0, 0.0),
        (radius * 0.62, 0.0),
        (radius * 0.66, 0.003),
        (radius, 0.018),
        (radius - 0.004, 0.02),
        (radius * 0.64, 0.007),
        (0.0, 0.007),
    ]
    return Asset("plate", _lathe(prof, color, sections=64), {"up": UP})


def bowl(*, radius: float = 0.08, height: float = 0.06, color: RGB = (200, 75, 55)) -> Asset:
    """Round bowl on a short foot, open on top."""
    wall, foot, floor = 0.005, 0.008, 0.013
    a0 = 0.45
    a = np.linspace(a0, np.pi / 2, 14)
    rise = (np.cos(a0) - np.cos(a)) / np.cos(a0)
    outer = list(zip(radius * np.sin(a), foot + (height - foot) * rise))
    inner = list(zip((radius - wall) * np.sin(a), floor + (height - floor) * rise))[::-1]
    prof = [(0.0, 0.0), (radius * 0.42, 0.0), (radius * 0.42, foot)] + outer + inner + [(0.0, floor)]
    return Asset("bowl", _lathe(prof, color, sections=56), {"up": UP})


def bottle(
    *, radius: float = 0.034, height: float = 0.25, color: RGB = (35, 130, 75), cap_color: RGB = (210, 40, 40)
) -> Asset:
    """Glass bottle: body, shoulder, neck, and a coloured screw cap on top (+y)."""
    neck_r, body_h, neck_top = radius * 0.38, height * 0.64, height * 0.9
    t = np.linspace(0, np.pi / 2, 8)
    shoulder = [(neck_r + (radius - neck_r) * np.cos(a), body_h + (height * 0.2) * np.sin(a)) for a in t]
    prof = [(0.0, 0.0), (radius * 0.95, 0.0), (radius, 0.005)] + shoulder + [(neck_r, neck_top), (0.0, neck_top)]
    body = _lathe(prof, color)
    cap = _lathe(
        [(0.0, neck_top - 0.002), (neck_r * 1.2, neck_top - 0.002), (neck_r * 1.2, height), (0.0, height)], cap_color
    )
    return Asset("bottle", _join([body, cap]), {"up": UP, "cap": UP})


def marker(
    *, radius: float = 0.009, length: float = 0.135, color: RGB = (245, 245, 245), cap_color: RGB = (30, 30, 30)
) -> Asset:
    """Whiteboard marker standing on its end; the cap (dark) is the +y end."""
    barrel = _lathe(
        [(0.0, 0.0), (radius * 0.8, 0.0), (radius, 0.004), (radius, length * 0.72), (0.0, length * 0.72)], color
    )
    band = _lathe(
        [
            (0.0, length * 0.05),
            (radius + 0.0006, length * 0.05),
            (radius + 0.0006, length * 0.25),
            (0.0, length * 0.25),
        ],
        cap_color,
    )
    cap = _lathe(
        [
            (0.0, length * 0.7),
            (radius * 1.15, length * 0.7),
            (radius * 1.15, length * 0.97),
            (radius * 0.8, length),
            (0.0, length),
        ],
        cap_color,
    )
    clip = _box((0.003, length * 0.18, 0.004), (radius * 1.15 + 0.0015, length * 0.86, 0.0), cap_color)
    return Asset("marker", _join([barrel, band, cap, clip]), {"up": UP, "cap": UP})


def spoon(*, length: float = 0.17, color: RGB = (185, 188, 198)) -> Asset:
    """Table spoon lying flat: the bowl (head) toward +x, the handle toward -x."""
    head_len = length * 0.3
    handle = _box((length * 0.68, 0.004, 0.012), (-length * 0.5 + length * 0.34, 0.004, 0.0), color)
    t = np.linspace(0.0, np.pi / 2, 8)
    shell = [(np.sin(a), 1 - np.cos(a)) for a in t]
    inner = [(0.92 * r, y + 0.18) for r, y in shell][::-1]
    head = _lathe([(0.0, 0.0)] + shell[1:] + inner[:-1] + [(0.0, 0.18)], color, sections=32)
    head.apply_scale([head_len / 2, 0.012, 0.024 / 1.0 / 1.0])
    head.apply_translation([length * 0.5 - head_len / 2, 0.0, 0.0])
    return Asset("spoon", _join([handle, head]), {"up": UP, "head": PLUS_X, "handle": MINUS_X})


def knife(*, length: float = 0.21, color: RGB = (200, 202, 210), handle_color: RGB = (45, 35, 30)) -> Asset:
    """Table knife lying flat: blade toward +x, handle toward -x, cutting edge toward +z."""
    handle_len = length * 0.42
    handle = _box((handle_len, 0.012, 0.018), (-length / 2 + handle_len / 2, 0.006, 0.0), handle_color)
    blade_len = length - handle_len
    x0 = -length / 2 + handle_len
    outline = np.array(
        [
            [x0, -0.009],
            [x0 + blade_len * 0.85, -0.011],
            [x0 + blade_len, 0.0],
            [x0 + blade_len * 0.9, 0.008],
            [x0, 0.009],
        ]
    )
    verts, faces = [], []
    for y in (0.003, 0.006):
        verts += [[p[0], y, p[1]] for p in outline]
    n = len(outline)
    for i in range(1, n - 1):
        faces += [[0, i + 1, i], [n, n + i, n + i + 1]]
    for i in range(n):
        j = (i + 1) % n
        faces += [[i, j, n + j], [i, n + j, n + i]]
    blade = trimesh.Trimesh(np.array(verts), np.array(faces), process=False)
    if blade.volume < 0:
        blade.invert()
    blade = _paint(blade, color)
    return Asset(
        "knife", _join([handle, blade]), {"up": UP, "blade": PLUS_X, "handle": MINUS_X, "edge": [0.0, 0.0, 1.0]}
    )


def box(*, size: Sequence[float] = (0.14, 0.09, 0.11), color: RGB = (176, 128, 78)) -> Asset:
    """Closed cardboard box with a strip of tape across its top and down its +z/-z sides."""
    sx, sy, sz = size
    body = _box(size, (0.0, sy / 2, 0.0), color)
    tape_color = (215, 190, 140)
    tape = [
        _box((0.035, 0.002, sz + 0.002), (0.0, sy + 0.001, 0.0), tape_color),
        _box((0.035, sy * 0.35, 0.002), (0.0, sy * (1 - 0.175), sz / 2 + 0.001), tape_color),
        _box((0.035, sy * 0.35, 0.002), (0.0, sy * (1 - 0.175), -sz / 2 - 0.001), tape_color),
    ]
    return Asset("box", _join([body] + tape), {"up": UP, "front": [0.0, 0.0, 1.0]})


def ball(*, radius: float = 0.035, color: RGB = (225, 180, 30)) -> Asset:
    """Solid ball resting on y = 0."""
    return Asset("ball", _ellipsoid((radius,) * 3, (0.0, radius, 0.0), color), {"up": UP})


def cube(*, size: float = 0.05, color: RGB = (150, 60, 170)) -> Asset:
    """Toy block (a cube)."""
    return Asset("cube", _box((size,) * 3, (0.0, size / 2, 0.0), color), {"up": UP})


def can(*, radius: float = 0.033, height: float = 0.12, color: RGB = (200, 30, 45)) -> Asset:
    """Drink can: coloured body, silver rims top and bottom."""
    metal = (195, 195, 200)
    body = _lathe([(0.0, 0.008), (radius, 0.008), (radius, height - 0.01), (0.0, height - 0.01)], color)
    base = _lathe([(0.0, 0.0), (radius * 0.85, 0.0), (radius, 0.008), (radius, 0.0085), (0.0, 0.0085)], metal)
    top = _lathe([(0.0, height - 0.0105), (radius, height - 0.0105), (radius * 0.88, height), (0.0, height)], metal)
    return Asset("can", _join([body, base, top]), {"up": UP, "top": UP})


def table(*, size: Sequence[float] = TABLE_SIZE, height: float = TABLE_TOP, color: RGB = (150, 106, 66)) -> Asset:
    """Four-legged table; its top surface is at ``height`` (scenery)."""
    w, d = size
    th, leg = 0.04, 0.05
    parts = [_box((w, th, d), (0.0, height - th / 2, 0.0), color)]
    leg_color: RGB = (int(color[0] * 0.8), int(color[1] * 0.8), int(color[2] * 0.8))
    for sx in (-1, 1):
        for sz in (-1, 1):
            parts.append(
                _box((leg, height - th, leg), (sx * (w / 2 - leg), (height - th) / 2, sz * (d / 2 - leg)), leg_color)
            )
    return Asset("table", _join(parts), {"up": UP}, scenery=True)


OBJECT_BUILDERS: dict[str, Callable[..., Asset]] = {
    "mug": mug,
    "teapot": teapot,
    "teacup": teacup,
    "plate": plate,
    "bowl": bowl,
    "bottle": bottle,
    "marker": marker,
    "spoon": spoon,
    "knife": knife,
    "box": box,
    "ball": ball,
    "cube": cube,
    "can": can,
    "table": table,
}
"""Plain word -> builder; every builder takes keyword options only and is deterministic."""


def build(kind: str, **options) -> Asset:
    """Build one asset by its plain word (a key of :data:`OBJECT_BUILDERS`)."""
    if kind not in OBJECT_BUILDERS:
        raise VlmposeError(f"unknown object kind '{kind}'; known: {', '.join(OBJECT_BUILDERS)}")
    return OBJECT_BUILDERS[kind](**options)


# ----------------------------------------------------------------------------- layout

REST_ROTATIONS: dict[str, np.ndarray] = {
    "upright": np.eye(3),
    "upside_down": rotation_about_axis("z", 180.0),
    "side": rotation_about_axis("z", 90.0),  # object +y -> world -x, lying on its side
    "side_back": rotation_about_axis("x", -90.0),  # object +y -> world -z (top toward the back)
}
"""Named resting rotations (object -> world, before the yaw about +y)."""


def pose_on_table(
    asset: Asset,
    x: float,
    z: float,
    *,
    yaw_deg: float = 0.0,
    rest: str | np.ndarray = "upright",
    table_top: float = TABLE_TOP,
) -> np.ndarray:
    """(4, 4) object->world pose putting ``asset`` on the table top.

    x, z : world position (metres) of the centre of the object's world AABB.
    yaw_deg : rotation about world +y applied after ``rest`` (degrees, right-hand rule).
    rest : a key of :data:`REST_ROTATIONS` or a (3, 3) rotation.
    The object is lifted so its lowest vertex touches ``table_top``.
    """
    if isinstance(rest, str):
        if rest not in REST_ROTATIONS:
            raise VlmposeError(f"unknown rest '{rest}'; use one of {', '.join(REST_ROTATIONS)} or a 3x3 matrix")
        R0 = REST_ROTATIONS[rest]
    else:
        R0 = np.asarray(rest, dtype=float).reshape(3, 3)
    R = rotation_about_axis("y", yaw_deg) @ R0
    v = np.asarray(asset.mesh.vertices) @ R.T
    lo, hi = v.min(axis=0), v.max(axis=0)
    pose = np.eye(4)
    pose[:3, :3] = R
    pose[:3, 3] = [x - (lo[0] + hi[0]) / 2, table_top - lo[1], z - (lo[2] + hi[2]) / 2]
    return np.round(pose, 12) + 0.0


@dataclass
class Placement:
    """One object of a tabletop layout (see :func:`tabletop_scene`)."""

    kind: str
    x: float
    z: float
    yaw_deg: float = 0.0
    rest: str | np.ndarray = "upright"
    name: str | None = None
    options: dict = field(default_factory=dict)
    pose: np.ndarray | None = None
    """(4, 4) object->world; when given it is used as is and x, z, yaw_deg, rest are ignored."""


def tabletop_scene(
    placements: Sequence[Placement],
    *,
    table: bool = True,
    table_size: Sequence[float] = TABLE_SIZE,
    table_top: float = TABLE_TOP,
) -> Scene:
    """Scene of a table (scenery, named ``table``) with the placed assets resting on it.

    Names: ``placement.name`` or the builder word, numbered ``_2``, ``_3`` ... on repeats.
    Poses follow :func:`pose_on_table`; geometry stays in each object's frame.
    """
    objects: list[SceneObject] = []
    if table:
        t = OBJECT_BUILDERS["table"](size=tuple(table_size), height=table_top)
        objects.append(_scene_object("table", t, np.eye(4)))
    counts: dict[str, int] = {}
    used = {o.name for o in objects}
    for p in placements:
        asset = build(p.kind, **p.options)
        base = p.name or p.kind
        counts[base] = counts.get(base, 0) + 1
        name = base if counts[base] == 1 else f"{base}_{counts[base]}"
        if name in used:
            raise VlmposeError(f"two placements are both named '{name}'; give each a distinct name")
        used.add(name)
        if p.pose is not None:
            pose = np.asarray(p.pose, dtype=float)
            if pose.shape != (4, 4) or not np.isfinite(pose).all():
                raise VlmposeError(f"placement '{name}': pose must be a finite 4x4 matrix, got shape {pose.shape}")
        else:
            pose = pose_on_table(asset, p.x, p.z, yaw_deg=p.yaw_deg, rest=p.rest, table_top=table_top)
        objects.append(_scene_object(name, asset, pose))
    return Scene(objects=objects, frame=WorldFrame.y_up())


def write_tabletop_glb(placements: Sequence[Placement], path, **options):
    """:func:`tabletop_scene` written to ``path`` as .glb (deterministic); returns the path."""
    from vlmpose_core.scene.io import save_scene_glb

    return save_scene_glb(tabletop_scene(placements, **options), path)


def _scene_object(name: str, asset: Asset, pose: np.ndarray) -> SceneObject:
    axes = {k: np.asarray(v, dtype=float) for k, v in asset.semantic_axes.items()}
    return SceneObject(
        name=name,
        kind="mesh",
        pose=np.asarray(pose, dtype=float),
        mesh=asset.mesh,
        semantic_axes=axes,
        scenery=asset.scenery,
        extras={"kind": asset.kind},
    )
