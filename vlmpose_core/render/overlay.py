"""What is drawn on top of the scene for the model: axis arrows, view numbers, selection labels.

- :func:`axis_arrows` builds the object-centred coordinate axes (docs/contracts.md) as 3D
  geometry (three arrows, x red, y green, z blue, each starting at the centre of the
  +x/+y/+z face of the target's current world AABB, pointing outward along that world
  axis, length L, with an arrowhead). ``Renderer.render(..., axes=arrows)`` draws them into
  the 3D scene, so they are occluded and foreshortened like the objects.
- :func:`draw_view_number` writes the 1-based view number in the top-left corner.
- :func:`label_objects` outlines each visible object's mask in its label colour, frames it by a
  thin bounding box and puts a 1-based numbered label on it, for target selection; its inside is not tinted by default (even a 12 %
  tint turned the kitchen's cyan teapot green), so the colour an instruction names stays true.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable

import numpy as np

from vlmpose_core.errors import VlmposeError
from vlmpose_core.geometry.frame import AXIS_COLORS_RGB, AXIS_NAMES
from vlmpose_core.geometry.pose import axis_length
from vlmpose_core.scene.model import Poses, Scene

# Distinct tints for selection labels (RGB), cycled when there are more objects.
LABEL_PALETTE: tuple[tuple[int, int, int], ...] = (
    (255, 179, 0),
    (128, 62, 117),
    (255, 104, 0),
    (166, 189, 215),
    (193, 0, 32),
    (206, 162, 98),
    (0, 125, 52),
    (246, 118, 142),
    (0, 83, 138),
    (255, 122, 92),
    (83, 55, 122),
    (179, 40, 81),
)


DEFAULT_ARROW_THICKNESS = 0.09
"""Shaft radius of an axis arrow as a fraction of its length L."""
HEAD_RADIUS_PER_THICKNESS = 2.4
"""An arrowhead's radius over its shaft's radius."""
HEAD_LENGTH = 0.3
"""An arrowhead's length as a fraction of L."""


@dataclass
class AxisArrows:
    """Axis-arrow geometry in world metres, ready for the renderer.

    vertices : (N, 3) float32 triangle corners (every 3 rows one triangle), world frame.
    normals : (N, 3) float32 per-corner normals.
    colors : (N, 3) uint8 per-corner colours (``frame.AXIS_COLORS_RGB``).
    starts, tips : axis name -> (3,) float64 world point where the arrow starts / ends.
    directions : axis name -> (3,) float64 world unit vector of the arrow.
    length : L in metres (each arrow is one unit long for the model).
    letters : draw "x"/"y"/"z" next to each visible tip.
    thickness : shaft radius as a fraction of L (see :attr:`head_radius`).
    readable : letters with a dark outline, kept whole inside the image, and an arrow within
        :data:`END_ON_DEG` of the view direction marked ⊙ (toward the camera) or ⊗ (away), one whose
        tip an object hides drawn dashed over it, as the ``default`` preset draws them; False draws them
        as the paper preset does.
    """

    target: str
    length: float
    vertices: np.ndarray
    normals: np.ndarray
    colors: np.ndarray
    starts: dict[str, np.ndarray] = field(default_factory=dict)
    tips: dict[str, np.ndarray] = field(default_factory=dict)
    directions: dict[str, np.ndarray] = field(default_factory=dict)
    letters: bool = True
    thickness: float = DEFAULT_ARROW_THICKNESS
    readable: bool = False

    @property
    def head_radius(self) -> float:
        """Radius (metres) of each arrowhead's base, the widest part of an arrow."""
        return HEAD_RADIUS_PER_THICKNESS * self.thickness * self.length


def default_axis_length(scene: Scene, target: str) -> float:
    """Eq. 4 axis length L (metres) from ``target``'s AABB at its *initial* pose."""
    box = scene[target].world_aabb()
    return axis_length(box[1] - box[0])


def _align_z(direction: np.ndarray) -> np.ndarray:
    """(3, 3) rotation taking +z to ``direction`` (3,) unit."""
    z = direction / np.linalg.norm(direction)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def _arrow_triangles(
    start: np.ndarray,
    direction: np.ndarray,
    length: float,
    *,
    shaft_radius: float,
    head_radius: float,
    head_length: float,
    segments: int = 20,
) -> tuple[np.ndarray, np.ndarray]:
    """Closed arrow (cylinder shaft + cone head) as (N, 3) triangle corners and (N, 3) normals, world metres.

    N = 15 per segment, in this order: the shaft's side quad (2 triangles), the shaft's base cap,
    the cone's side and the cone's base cap; all segments at once (one array per corner).
    """
    R = _align_z(direction)
    a = np.linspace(0.0, 2.0 * np.pi, segments + 1)
    ring = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)  # (S+1, 3) unit circle
    shaft_len = max(length - head_length, 0.0)
    r0, r1 = ring[:-1], ring[1:]  # (S, 3) each segment's first and second rim direction
    lift = np.array([0.0, 0.0, shaft_len])
    p00, p01 = r0 * shaft_radius, r1 * shaft_radius
    p10, p11 = p00 + lift, p01 + lift
    h0, h1 = r0 * head_radius + lift, r1 * head_radius + lift
    origin, base = np.zeros_like(r0), np.broadcast_to(lift, r0.shape)
    apex = np.broadcast_to(np.array([0.0, 0.0, length]), r0.shape)
    slope = head_radius / max(head_length, 1e-9)
    n0 = np.column_stack([r0[:, 0], r0[:, 1], np.full(segments, slope)]) / np.hypot(1.0, slope)
    n1 = np.column_stack([r1[:, 0], r1[:, 1], np.full(segments, slope)]) / np.hypot(1.0, slope)
    mid = n0 + n1
    mid = mid / np.array([np.linalg.norm(m) for m in mid])[:, None]  # per row: the same rounding as one vector's
    down = np.broadcast_to(np.array([0.0, 0.0, -1.0]), r0.shape)
    tris = np.stack([p00, p01, p11, p00, p11, p10, origin, p01, p00, h0, h1, apex, base, h1, h0], axis=1)
    nrms = np.stack([r0, r1, r1, r0, r1, r0, down, down, down, n0, n1, mid, down, down, down], axis=1)
    return tris.reshape(-1, 3) @ R.T + start, nrms.reshape(-1, 3) @ R.T


def axis_arrows(
    scene: Scene,
    target: str,
    poses: Poses | None,
    length: float,
    *,
    letters: bool = True,
    thickness: float = DEFAULT_ARROW_THICKNESS,
    readable: bool = False,
) -> AxisArrows:
    """Three world-axis arrows at the target's *current* AABB (the overlay of docs/contracts.md).

    target : object name. poses : current poses (missing = initial). length : L, metres.
    thickness : shaft radius as a fraction of L (head radius :data:`HEAD_RADIUS_PER_THICKNESS` times it,
    head length :data:`HEAD_LENGTH` L). readable : see :class:`AxisArrows`.
    Returns :class:`AxisArrows` for ``Renderer.render(..., axes=...)``.
    """
    if not np.isfinite(length) or length <= 0:
        raise VlmposeError(f"axis length must be a positive number of metres, got {length}")
    box = scene[target].world_aabb(scene.pose_of(target, poses))
    centre = (box[0] + box[1]) / 2.0
    verts, norms, cols = [], [], []
    starts: dict[str, np.ndarray] = {}
    tips: dict[str, np.ndarray] = {}
    dirs: dict[str, np.ndarray] = {}
    for i, name in enumerate(AXIS_NAMES):
        d = np.zeros(3)
        d[i] = 1.0
        start = centre.copy()
        start[i] = box[1][i]
        t, n = _arrow_triangles(
            start,
            d,
            length,
            shaft_radius=thickness * length,
            head_radius=HEAD_RADIUS_PER_THICKNESS * thickness * length,
            head_length=HEAD_LENGTH * length,
        )
        verts.append(t)
        norms.append(n)
        cols.append(np.tile(np.asarray(AXIS_COLORS_RGB[name], np.uint8), (len(t), 1)))
        starts[name], tips[name], dirs[name] = start, start + d * length, d
    return AxisArrows(
        target=target,
        length=float(length),
        vertices=np.concatenate(verts).astype(np.float32),
        normals=np.concatenate(norms).astype(np.float32),
        colors=np.concatenate(cols),
        starts=starts,
        tips=tips,
        directions=dirs,
        letters=letters,
        thickness=float(thickness),
        readable=bool(readable),
    )


LETTER_OFFSET = 0.35
"""A tip's letter sits this many axis lengths beyond the tip, along the arrow."""


def arrow_extent_points(axes: AxisArrows) -> np.ndarray:
    """(N, 3) world points an image must contain to show every arrow whole with its letter: each
    tip, its arrowhead's rim and its letter's anchor."""
    points = []
    head = axes.head_radius
    for name in AXIS_NAMES:
        tip, d = axes.tips[name], axes.directions[name]
        points.append(tip + d * LETTER_OFFSET * axes.length)
        for other in AXIS_NAMES:
            if other != name:
                points += [tip + axes.directions[other] * head, tip - axes.directions[other] * head]
    return np.asarray(points)


def letter_margin_px(height: int) -> float:
    """Pixels a letter needs around its anchor (half its size plus the halo) at image ``height``."""
    return 22.0 * _text_scale(height)


def _text_scale(height: int) -> float:
    return max(height, 64) / 512.0


def draw_view_number(rgb: np.ndarray, number: int) -> np.ndarray:
    """Return a copy of ``rgb`` (H, W, 3) uint8 with ``number`` in a white box at the top-left corner."""
    import cv2

    out = np.ascontiguousarray(rgb).copy()
    s = _text_scale(out.shape[0])
    text = str(int(number))
    font, scale, thick = cv2.FONT_HERSHEY_SIMPLEX, 1.1 * s, max(1, int(round(2.2 * s)))
    (tw, th), base = cv2.getTextSize(text, font, scale, thick)
    pad = int(round(7 * s))
    x0, y0 = int(round(6 * s)), int(round(6 * s))
    x1, y1 = x0 + tw + 2 * pad, y0 + th + base + 2 * pad
    cv2.rectangle(out, (x0, y0), (x1, y1), (255, 255, 255), -1)
    cv2.rectangle(out, (x0, y0), (x1, y1), (20, 20, 20), max(1, int(round(1.5 * s))))
    cv2.putText(out, text, (x0 + pad, y0 + pad + th), font, scale, (10, 10, 10), thick, cv2.LINE_AA)
    return out


CAPTION_SEPARATOR = " · "
"""Between a view's number and its side in a caption ("1 · front")."""
CLOSE_UP = "close-up"
"""The last word of the caption of a close-up of the target's arrows ("2 · back-right · close-up")."""


def view_caption(number: int, side: str | None, *extra: str) -> str:
    """The words in a view's top-left box: "2" (paper), "2 · back-right", "2 · back-right · close-up"."""
    return CAPTION_SEPARATOR.join([str(int(number)), *([side] if side else []), *extra])


def caption_box_px(caption: str, height: int) -> tuple[int, int]:
    """(right, bottom) pixel of the box :func:`draw_view_caption` draws ``caption`` in, at image ``height``."""
    return _caption_layout(caption, height)["box"][2:]


def camera_side(camera, frame) -> str:
    """The side of the scene ``camera`` looks from (``WorldFrame.view_side`` of its viewing direction)."""
    return frame.view_side(-np.asarray(camera.cam_to_world)[:3, 2])


def _caption_layout(caption: str, height: int) -> dict:
    import cv2

    number, *rest = caption.split(CAPTION_SEPARATOR)
    s = _text_scale(height)
    font = cv2.FONT_HERSHEY_SIMPLEX
    big, big_thick = 1.1 * s, max(1, int(round(2.2 * s)))
    small, small_thick = 0.7 * s, max(1, int(round(1.6 * s)))
    (nw, nh), base = cv2.getTextSize(number, font, big, big_thick)
    gap = int(round(18 * s))
    widths = [cv2.getTextSize(word, font, small, small_thick)[0][0] for word in rest]
    pad = int(round(7 * s))
    x0, y0 = int(round(6 * s)), int(round(6 * s))
    box = (x0, y0, x0 + nw + sum(gap + w for w in widths) + 2 * pad, y0 + nh + base + 2 * pad)
    return dict(
        s=s,
        font=font,
        big=big,
        big_thick=big_thick,
        small=small,
        small_thick=small_thick,
        nw=nw,
        nh=nh,
        gap=gap,
        widths=widths,
        pad=pad,
        box=box,
        dot_y=int(round(cv2.getTextSize("x", font, small, small_thick)[0][1] / 2)),
    )


def draw_view_caption(rgb: np.ndarray, caption: str) -> np.ndarray:
    """Return a copy of ``rgb`` (H, W, 3) uint8 with ``caption`` (:func:`view_caption`) in a white box at
    the top-left corner; the number as :func:`draw_view_number` draws it, the rest smaller, each
    separator a dot (the font has no "·")."""
    import cv2

    number, *rest = caption.split(CAPTION_SEPARATOR)
    if not rest:
        return draw_view_number(rgb, int(number))
    out = np.ascontiguousarray(rgb).copy()
    lay = _caption_layout(caption, out.shape[0])
    s, font, big, big_thick, small, small_thick = (
        lay[k] for k in ("s", "font", "big", "big_thick", "small", "small_thick")
    )
    nw, nh, gap, widths, dot_y, pad = (lay[k] for k in ("nw", "nh", "gap", "widths", "dot_y", "pad"))
    x0, y0, x1, y1 = lay["box"]
    x1 = min(x1, out.shape[1] - 1)
    cv2.rectangle(out, (x0, y0), (x1, y1), (255, 255, 255), -1)
    cv2.rectangle(out, (x0, y0), (x1, y1), (20, 20, 20), max(1, int(round(1.5 * s))))
    baseline = y0 + pad + nh
    cv2.putText(out, number, (x0 + pad, baseline), font, big, (10, 10, 10), big_thick, cv2.LINE_AA)
    x = x0 + pad + nw
    for word, w in zip(rest, widths):
        cv2.circle(out, (x + gap // 2, baseline - dot_y), max(1, int(round(2.5 * s))), (10, 10, 10), -1, cv2.LINE_AA)
        x += gap
        cv2.putText(out, word, (x, baseline), font, small, (10, 10, 10), small_thick, cv2.LINE_AA)
        x += w
    return out


def draw_axis_letters(view, axes: AxisArrows) -> None:
    """Write "x"/"y"/"z" beside each arrow tip of ``view.rgb`` in place, unless an object hides the tip."""
    import cv2

    if axes.readable:
        draw_readable_letters(view, axes)
        return
    cam = view.camera
    s = _text_scale(cam.height)
    font, scale, thick = cv2.FONT_HERSHEY_SIMPLEX, 0.8 * s, max(1, int(round(2 * s)))
    rgb = np.ascontiguousarray(view.rgb)
    for name in AXIS_NAMES:
        tip = axes.tips[name]
        uv, z = cam.project(tip[None])
        u, v = uv[0]
        if z[0] <= 0 or not (0 <= u < cam.width and 0 <= v < cam.height):
            continue
        d = view.depth[int(round(min(v, cam.height - 1))), int(round(min(u, cam.width - 1)))]
        if 0 < d < z[0] - 0.02 * axes.length - 1e-3:
            continue  # an object is in front of the tip
        # place the letter a little beyond the tip, along the arrow's image direction
        uv2, _ = cam.project((tip + axes.directions[name] * LETTER_OFFSET * axes.length)[None])
        (tw, th), _ = cv2.getTextSize(name, font, scale, thick)
        px = int(round(uv2[0][0] - tw / 2))
        py = int(round(uv2[0][1] + th / 2))
        px = min(max(px, 0), cam.width - tw)
        py = min(max(py, th), cam.height - 1)
        cv2.putText(rgb, name, (px, py), font, scale, (255, 255, 255), thick + max(2, int(2 * s)), cv2.LINE_AA)
        cv2.putText(rgb, name, (px, py), font, scale, AXIS_COLORS_RGB[name], thick, cv2.LINE_AA)
    view.rgb = rgb


END_ON_DEG = 25.0
"""An arrow within this many degrees of a view's direction is drawn end-on: ⊙ or ⊗ with its letter."""


def end_on(axes: AxisArrows, camera, name: str) -> int:
    """+1 when arrow ``name`` points at ``camera`` (within :data:`END_ON_DEG`), -1 when it points away, else 0."""
    forward = camera.cam_to_world[:3, 2]
    cos = float(axes.directions[name] @ forward)
    if abs(cos) < np.cos(np.deg2rad(END_ON_DEG)):
        return 0
    return 1 if cos < 0 else -1


def _tip_hidden(view, axes: AxisArrows, point: np.ndarray) -> bool:
    """Whether an object is in front of ``point`` (inside the image) in ``view``."""
    cam = view.camera
    uv, z = cam.project(point[None])
    u, v = uv[0]
    if z[0] <= 0 or not (0 <= u < cam.width and 0 <= v < cam.height):
        return False
    d = view.depth[int(round(min(v, cam.height - 1))), int(round(min(u, cam.width - 1)))]
    return bool(0 < d < z[0] - 0.02 * axes.length - 1e-3)


def _outlined_text(rgb, text, org, scale, thick, colour, s) -> None:
    import cv2

    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(rgb, text, org, font, scale, (15, 15, 15), thick + max(4, int(round(5 * s))), cv2.LINE_AA)
    cv2.putText(rgb, text, org, font, scale, (255, 255, 255), thick + max(2, int(round(2.5 * s))), cv2.LINE_AA)
    cv2.putText(rgb, text, org, font, scale, colour, thick, cv2.LINE_AA)


def _draw_dashed_arrow(rgb: np.ndarray, cam, axes: AxisArrows, name: str, s: float) -> None:
    """Arrow ``name`` as a dashed line with an open head, over whatever hides it (outlined like the letters)."""
    import cv2

    uv, _ = cam.project(np.stack([axes.starts[name], axes.tips[name]]))
    (u0, v0), (u1, v1) = uv
    length = float(np.hypot(u1 - u0, v1 - v0))
    if length < 2:
        return
    colour, thick = AXIS_COLORS_RGB[name], max(2, int(round(3 * s)))
    dash = max(4.0, 9.0 * s)
    segments = []
    t = 0.0
    while t < length:
        a, b = t / length, min(t + dash, length) / length
        segments.append(
            (
                (int(round(u0 + a * (u1 - u0))), int(round(v0 + a * (v1 - v0)))),
                (int(round(u0 + b * (u1 - u0))), int(round(v0 + b * (v1 - v0)))),
            )
        )
        t += 2 * dash
    d = np.array([u1 - u0, v1 - v0]) / length
    n = np.array([-d[1], d[0]])
    head = max(5.0, 12.0 * s)
    tip = np.array([u1, v1])
    for side in (n, -n):
        end = tip - d * head + side * head * 0.6
        segments.append(((int(round(tip[0])), int(round(tip[1]))), (int(round(end[0])), int(round(end[1])))))
    for width, c in ((thick + max(2, int(round(2 * s))), (15, 15, 15)), (thick, colour)):
        for p0, p1 in segments:
            cv2.line(rgb, p0, p1, c, width, cv2.LINE_AA)


def draw_readable_letters(view, axes: AxisArrows) -> None:
    """The ``readable`` letters: each outlined dark, then white, in its axis colour, whole inside the image;
    an end-on arrow (:func:`end_on`) gets ⊙ (out of the image, toward the camera) or ⊗ (into it) at its tip,
    and an arrow whose tip an object hides is drawn dashed over it."""
    import cv2

    cam = view.camera
    s = _text_scale(cam.height)
    font, scale, thick = cv2.FONT_HERSHEY_SIMPLEX, 0.9 * s, max(1, int(round(2 * s)))
    rgb = np.ascontiguousarray(view.rgb)
    for name in AXIS_NAMES:
        colour = AXIS_COLORS_RGB[name]
        facing = end_on(axes, cam, name)
        tip = axes.tips[name]
        if facing == 0 and _tip_hidden(view, axes, tip):
            _draw_dashed_arrow(rgb, cam, axes, name, s)  # behind an object: drawn through it, dashed
        (tw, th), _ = cv2.getTextSize(name, font, scale, thick)
        if facing:
            uv, _ = cam.project(tip[None])
            cu, cv_ = uv[0]
            r = int(round(11 * s)) + 2
            cu = int(round(min(max(cu, r + 2), cam.width - r - 3)))
            cv_ = int(round(min(max(cv_, r + 2), cam.height - r - 3)))
            cv2.circle(rgb, (cu, cv_), r + max(2, int(round(2 * s))), (15, 15, 15), -1, cv2.LINE_AA)
            cv2.circle(rgb, (cu, cv_), r, (255, 255, 255), -1, cv2.LINE_AA)
            cv2.circle(rgb, (cu, cv_), r, colour, max(2, int(round(2.5 * s))), cv2.LINE_AA)
            if facing > 0:  # ⊙: the arrow comes out of the image toward the viewer
                cv2.circle(rgb, (cu, cv_), max(2, int(round(3.5 * s))), colour, -1, cv2.LINE_AA)
            else:  # ⊗: the arrow goes into the image, away from the viewer
                k = int(round(r * 0.62))
                for a, b in (((cu - k, cv_ - k), (cu + k, cv_ + k)), ((cu - k, cv_ + k), (cu + k, cv_ - k))):
                    cv2.line(rgb, a, b, colour, max(2, int(round(2.5 * s))), cv2.LINE_AA)
            px, py = cu + r + int(round(4 * s)), cv_ + th // 2
            if px + tw >= cam.width - 2:
                px = cu - r - int(round(4 * s)) - tw
        else:
            uv, _ = cam.project((tip + axes.directions[name] * LETTER_OFFSET * axes.length)[None])
            u2, v2 = uv[0]
            px, py = int(round(u2 - tw / 2)), int(round(v2 + th / 2))
        edge = int(round(4 * s)) + 1  # the outline too stays inside
        px = min(max(px, edge), cam.width - tw - edge)
        py = min(max(py, th + edge), cam.height - 1 - edge)
        _outlined_text(rgb, name, (px, py), scale, thick, colour, s)
    view.rgb = rgb


def _label_font(height: int) -> tuple[int, float, int]:
    import cv2

    s = _text_scale(height)
    return cv2.FONT_HERSHEY_SIMPLEX, 0.6 * s, max(1, int(round(1.6 * s)))


def _inner_point(crop: np.ndarray, origin: tuple[int, int]) -> tuple[int, int]:
    """(row, col) of the mask point farthest from the mask's border (``crop`` starts at ``origin``)."""
    import cv2

    dist = cv2.distanceTransform(np.pad(crop, 1).astype(np.uint8), cv2.DIST_L2, 3)[1:-1, 1:-1]
    r, c = np.unravel_index(int(np.argmax(dist)), dist.shape)
    return int(r + origin[0]), int(c + origin[1])


def _label_size(text: str, height: int) -> tuple[int, int]:
    """(width, height) in pixels of a selection label box holding ``text``."""
    import cv2

    font, scale, thick = _label_font(height)
    (tw, th), base = cv2.getTextSize(text, font, scale, thick)
    pad = max(2, int(round(4 * _text_scale(height))))
    return tw + 2 * pad, th + base + 2 * pad


def _label_box(
    crop: np.ndarray, origin: tuple[int, int], text: str, shape: tuple[int, int]
) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) of a selection label: at the mask point farthest from its border, so it sits on the
    object. crop : the object's mask inside its bounding box, whose top-left pixel is ``origin`` (row, col)."""
    import cv2

    H, W = shape
    font, scale, thick = _label_font(H)
    r, cidx = _inner_point(crop, origin)
    (tw, th), base = cv2.getTextSize(text, font, scale, thick)
    pad = max(2, int(round(4 * _text_scale(H))))
    x0 = int(min(max(cidx - tw // 2 - pad, 0), W - tw - 2 * pad - 1))
    y0 = int(min(max(r - th // 2 - pad, 0), H - th - base - 2 * pad - 1))
    return x0, y0, x0 + tw + 2 * pad, y0 + th + base + 2 * pad


BESIDE_SHARE = 0.2
"""In the ``default`` preset a selection label that would cover more than this share of its object's
visible mask goes beside the object, joined to it by a leader line."""


@dataclass(frozen=True)
class LabelPlacement:
    """Where a selection label goes: ``box`` (x0, y0, x1, y1); ``anchor`` (x, y), the object point a leader
    line joins it to, when it sits beside its object (None: on it)."""

    number: int
    name: str
    box: tuple[int, int, int, int]
    anchor: tuple[int, int] | None = None


def _overlap(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> bool:
    return a[0] <= b[2] and b[0] <= a[2] and a[1] <= b[3] and b[1] <= a[3]


def _beside_box(
    bbox: tuple[int, int, int, int],
    size: tuple[int, int],
    shape: tuple[int, int],
    ids: np.ndarray,
    taken: list[tuple[int, int, int, int]],
    gap: int,
) -> tuple[int, int, int, int] | None:
    """A label box of ``size`` next to the object's ``bbox`` (r0, r1, c0, c1): inside the image, clear of
    the other labels, over as few object pixels as possible (None when nothing fits)."""
    r0, r1, c0, c1 = bbox
    bw, bh = size
    H, W = shape
    rm, cm = (r0 + r1) // 2, (c0 + c1) // 2
    candidates = [
        (c1 + gap, rm - bh // 2),
        (c0 - gap - bw, rm - bh // 2),
        (cm - bw // 2, r0 - gap - bh),
        (cm - bw // 2, r1 + gap),
        (c1 + gap, r0 - gap - bh),
        (c0 - gap - bw, r0 - gap - bh),
        (c1 + gap, r1 + gap),
        (c0 - gap - bw, r1 + gap),
    ]
    best, best_cover = None, None
    for x0, y0 in candidates:
        box = (x0, y0, x0 + bw, y0 + bh)
        if x0 < 0 or y0 < 0 or box[2] >= W or box[3] >= H or any(_overlap(box, t) for t in taken):
            continue
        cover = int((ids[y0 : box[3] + 1, x0 : box[2] + 1] >= 0).sum())
        if best_cover is None or cover < best_cover:
            best, best_cover = box, cover
    return best


def label_placements(
    view, scene: Scene, names: Iterable[str] | None = None, *, min_pixels: int | None = None, beside: bool = False
) -> list[LabelPlacement]:
    """Where :func:`label_objects` puts each label, in label order (objects with ``min_pixels`` visible).

    beside : a label that would cover more than :data:`BESIDE_SHARE` of its object goes next to it.
    """
    chosen = scene.check_names(list(names) if names is not None else scene.movable_names)
    H, W = view.ids.shape
    if min_pixels is None:
        min_pixels = max(3, round(30 * H * W / 512**2))
    movable = np.isin(view.ids, [scene.index(n) for n in scene.movable_names]) if beside else None
    ids = None if movable is None else np.where(movable, 0, -1)  # set exactly when ``beside``
    out: list[LabelPlacement] = []
    for name in chosen:
        mask = view.ids == scene.index(name)
        rows, cols = np.nonzero(mask)
        if len(rows) < min_pixels:
            continue
        r0, r1, c0, c1 = int(rows.min()), int(rows.max()), int(cols.min()), int(cols.max())
        number = len(out) + 1
        crop = mask[r0 : r1 + 1, c0 : c1 + 1]
        box = _label_box(crop, (r0, c0), str(number), (H, W))
        anchor = None
        covered = int(mask[box[1] : box[3] + 1, box[0] : box[2] + 1].sum()) / len(rows)
        if ids is not None and covered > BESIDE_SHARE:
            taken = [p.box for p in out]
            gap = max(3, int(round(8 * _text_scale(H))))
            moved = _beside_box((r0, r1, c0, c1), _label_size(str(number), H), (H, W), ids, taken, gap)
            if moved is not None:
                r, c = _inner_point(crop, (r0, c0))
                box, anchor = moved, (c, r)
        out.append(LabelPlacement(number, name, box, anchor))
    return out


def label_objects(
    view,
    scene: Scene,
    names: Iterable[str] | None = None,
    *,
    alpha: float = 0.0,
    min_pixels: int | None = None,
    beside: bool = False,
) -> tuple[np.ndarray, dict[int, str]]:
    """Selection image: each visible object outlined, boxed and numbered (tinted by ``alpha``, 0: not at all).

    view : a ``render.RenderedView`` (its ``ids`` decide what is visible).
    names : objects to label (default: the non-scenery ones), in label order.
    beside : labels that would hide much of a small object sit beside it with a leader line
        (:func:`label_placements`; the ``default`` preset); False puts every label on its object.
    Returns ``rgb`` (H, W, 3) uint8 and ``labels`` 1-based label number -> object name,
    only for objects with at least ``min_pixels`` visible pixels (default: 30 at 512 x 512,
    scaled with the image area, at least 3, so small renders still label small objects).
    """
    import cv2

    out = np.ascontiguousarray(view.rgb).copy()
    H, W = view.ids.shape
    s = _text_scale(H)
    placements = label_placements(view, scene, names, min_pixels=min_pixels, beside=beside)
    labels = {p.number: p.name for p in placements}
    colours = {p.number: tuple(int(x) for x in LABEL_PALETTE[(p.number - 1) % len(LABEL_PALETTE)]) for p in placements}
    masks = {p.number: view.ids == scene.index(p.name) for p in placements}
    if alpha:
        for p in placements:
            rows, cols = np.nonzero(masks[p.number])
            colour = np.asarray(colours[p.number], np.float32)
            out[rows, cols] = ((1.0 - alpha) * out[rows, cols] + alpha * colour).astype(np.uint8)
    for p in placements:  # the thin bounding box of the selection image
        rows, cols = np.nonzero(masks[p.number])
        cv2.rectangle(out, (int(cols.min()), int(rows.min())), (int(cols.max()), int(rows.max())), colours[p.number], 1)
    for p in placements:  # the outline marks the object's mask; its inside keeps its own colour
        contours, _ = cv2.findContours(masks[p.number].astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(out, contours, -1, colours[p.number], max(2, int(round(2 * s))), cv2.LINE_AA)
    font, scale, thick = _label_font(H)
    for p in placements:
        if p.anchor is not None:  # the leader line from the label beside the object to a point inside it
            x0, y0, x1, y1 = p.box
            start = (min(max(p.anchor[0], x0), x1), min(max(p.anchor[1], y0), y1))
            cv2.line(out, start, p.anchor, (20, 20, 20), max(2, int(round(3 * s))), cv2.LINE_AA)
            cv2.line(out, start, p.anchor, colours[p.number], max(1, int(round(1.5 * s))), cv2.LINE_AA)
            cv2.circle(out, p.anchor, max(2, int(round(3 * s))), colours[p.number], -1, cv2.LINE_AA)
    for p in placements:
        text = str(p.number)
        x0, y0, x1, y1 = p.box
        pad = max(2, int(round(4 * s)))
        (tw, th), base = cv2.getTextSize(text, font, scale, thick)
        cv2.rectangle(out, (x0, y0), (x1, y1), (255, 255, 255), -1)
        cv2.rectangle(out, (x0, y0), (x1, y1), colours[p.number], max(1, int(round(1.5 * s))))
        cv2.putText(out, text, (x0 + pad, y0 + pad + th), font, scale, (0, 0, 0), thick, cv2.LINE_AA)
    return out, labels
