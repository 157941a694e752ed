"""The support plane where the camera could not see it, and the object points lying in it.

A lifted RGB-D frame has no table where objects hid it (under them and in their shadow from the
camera), so once an object moves its old place shows a hole, and the bottom rim of an object,
which lies within the table's layer, was counted as table and stays behind as a coloured ring.
:func:`claim_rim_points` gives those rim points back to their object; :func:`fill_hidden_plane`
adds table points on a grid in the plane wherever the table's outline has none, coloured by
inpainting the table's own colours (OpenCV's Telea method), so a moved object leaves table behind.

Plane coordinates: ``(a, b)`` along two unit vectors in the plane; a grid cell is ``cell`` metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

RIM_MARGIN_M = 0.01
"""Table points this close to an object's footprint may be its rim (when their colour says so)."""
MIN_CELL_M, MAX_CELL_M = 0.002, 0.01
MAX_GRID_CELLS = 8_000_000
"""The grid grows its cells to stay under this many (a very large table at a fine spacing)."""


@dataclass(frozen=True)
class PlaneGrid:
    """A square grid in the support plane.

    origin : (3,) world point of cell (0, 0)'s corner.  u, v : (3,) unit in-plane axes.
    cell : metres per cell.  shape : (rows along v, columns along u).
    """

    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray
    cell: float
    shape: tuple[int, int]

    def cells(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) int arrays of the cells under ``points`` (N, 3), clipped to the grid."""
        rel = np.asarray(points, dtype=float) - self.origin
        cols = np.clip((rel @ self.u / self.cell).astype(int), 0, self.shape[1] - 1)
        rows = np.clip((rel @ self.v / self.cell).astype(int), 0, self.shape[0] - 1)
        return rows, cols

    def centres(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """(N, 3) world points at the centres of the given cells, in the plane."""
        return self.origin + np.outer((cols + 0.5) * self.cell, self.u) + np.outer((rows + 0.5) * self.cell, self.v)


def plane_grid(plane: np.ndarray, support: np.ndarray, spacing: float) -> PlaneGrid:
    """The grid over the support points (N, 3) in ``plane`` (4,), cells about ``spacing`` metres."""
    n = np.asarray(plane[:3], dtype=float) / np.linalg.norm(plane[:3])
    helper = np.eye(3)[int(np.argmin(np.abs(n)))]
    u = np.cross(n, helper)
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    on_plane = support - np.outer(support @ n + plane[3] / np.linalg.norm(plane[:3]), n)
    a, b = on_plane @ u, on_plane @ v
    lo_a, lo_b = float(a.min()), float(b.min())
    span_a, span_b = float(a.max()) - lo_a, float(b.max()) - lo_b
    cell = float(np.clip(spacing, MIN_CELL_M, MAX_CELL_M))
    cell = max(cell, math.sqrt(max(span_a * span_b, 1e-12) / MAX_GRID_CELLS))
    shape = (int(span_b / cell) + 1, int(span_a / cell) + 1)
    origin = on_plane[0] - (a[0] - lo_a) * u - (b[0] - lo_b) * v
    return PlaneGrid(origin=origin, u=u, v=v, cell=cell, shape=shape)


def _mask(grid: PlaneGrid, points: np.ndarray) -> np.ndarray:
    out = np.zeros(grid.shape, np.uint8)
    if len(points):
        rows, cols = grid.cells(points)
        out[rows, cols] = 1
    return out


def _dilate(mask: np.ndarray, cells: int) -> np.ndarray:
    import cv2

    if cells <= 0:
        return mask
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * cells + 1, 2 * cells + 1))
    return cv2.dilate(mask, kernel)


def chromaticity(colors: np.ndarray) -> np.ndarray:
    """(N, 3) colours divided by their brightness: the same for a surface in light and in shadow."""
    c = np.asarray(colors, dtype=float)
    return c / (c.sum(axis=-1, keepdims=True) + 1.0)


def claim_rim_points(
    points: np.ndarray, colors: np.ndarray, groups: list[np.ndarray], support: np.ndarray, grid: PlaneGrid
) -> tuple[list[np.ndarray], np.ndarray]:
    """Move table points that are an object's rim into that object's group.

    points, colors : (N, 3) world points and their uint8 colours.  groups : index arrays, one per
    object.  support : index array of the table points.  A table point is claimed when it lies
    within :data:`RIM_MARGIN_M` of the object's footprint and its :func:`chromaticity` is nearer the
    object's median than the table's (so the table in the object's shadow stays table). Returns the new groups and the table indices left.
    """
    if not len(support):
        return groups, support
    table_colour = np.median(chromaticity(colors[support]), axis=0)
    c = chromaticity(colors[support])
    rows, cols = grid.cells(points[support])
    margin = int(math.ceil(RIM_MARGIN_M / grid.cell))
    taken = np.zeros(len(support), bool)
    out = []
    for sel in groups:
        near = np.flatnonzero(_dilate(_mask(grid, points[sel]), margin)[rows, cols].astype(bool) & ~taken)
        own = np.median(chromaticity(colors[sel]), axis=0)
        rim = near[np.linalg.norm(c[near] - own, axis=1) < np.linalg.norm(c[near] - table_colour, axis=1)]
        taken[rim] = True
        out.append(np.concatenate([sel, support[rim]]))
    return out, support[~taken]


def fill_hidden_plane(
    points: np.ndarray, colors: np.ndarray, support: np.ndarray, objects: list[np.ndarray], grid: PlaneGrid
) -> tuple[np.ndarray, np.ndarray]:
    """Table points for the cells of the table's outline that no table point covers.

    The outline is the convex hull of the table's and the objects' footprints; the colours are
    the table's, inpainted into the empty cells. Returns (M, 3) float points in the plane and
    (M, 3) uint8 colours (M may be 0).
    """
    import cv2

    rows, cols = grid.cells(points[support])
    seen: np.ndarray = np.zeros(grid.shape, np.uint8)
    seen[rows, cols] = 1
    seen = cv2.morphologyEx(seen, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))  # sparse far rows are not holes
    footprint: np.ndarray = seen.copy()
    for sel in objects:
        footprint |= _mask(grid, points[sel])
    ys, xs = np.nonzero(footprint)
    outline = np.zeros(grid.shape, np.uint8)
    if len(xs) >= 3:
        hull = cv2.convexHull(np.stack([xs, ys], axis=1).astype(np.int32))
        cv2.fillConvexPoly(outline, hull, 1)
    holes = outline.astype(bool) & ~seen.astype(bool)
    if not holes.any():
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    flat = rows * grid.shape[1] + cols
    n_cells = grid.shape[0] * grid.shape[1]
    count = np.bincount(flat, minlength=n_cells).astype(float)
    sums = np.stack(
        [np.bincount(flat, weights=colors[support][:, k].astype(float), minlength=n_cells) for k in range(3)], axis=1
    )
    image = (sums / np.maximum(count, 1.0)[:, None]).reshape(*grid.shape, 3).astype(np.uint8)
    unknown = (count == 0).reshape(grid.shape).astype(np.uint8)
    painted = cv2.inpaint(image, unknown, 3, cv2.INPAINT_TELEA)
    hole_rows, hole_cols = np.nonzero(holes)
    return grid.centres(hole_rows, hole_cols), painted[hole_rows, hole_cols].astype(np.uint8)
