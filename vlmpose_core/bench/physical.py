"""The stricter physical check reported beside the Open6DOR criteria, measured on meshes.

A final pose is physically plausible when the target
1. does not interpenetrate any other object (scenery included) by more than
   ``penetration_tol`` metres: surface points of each mesh are sampled and tested for
   being inside the other (Open3D ray casting: the first hit along a ray is a back face),
   and the depth of the deepest inside point below the other surface is the penetration;
2. rests on a support: some of its lowest points lie within ``support_tol`` of another
   object's surface (not floating), and its lowest point is not below the support plane
   (the table top, or the lowest initial base of all objects when there is no table);
3. lies within the table: the centre of its world AABB is inside the table top's
   horizontal extent (skipped when the scene has no scenery object).

Point-cloud objects (RGB-D scenes) have no closed surface; for them the check reports
``None`` (not applicable).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vlmpose_core.scene.model import Poses, Scene
from vlmpose_core.geometry.pose import transform_points

PENETRATION_TOL = 0.002
"""Allowed interpenetration depth, metres."""
SUPPORT_TOL = 0.01
"""Largest gap between the target's lowest points and a supporting surface, metres."""


@dataclass
class PhysicalCheck:
    """Outcome of :func:`physical_check`; ``ok`` is None when not applicable (point clouds)."""

    ok: bool | None
    penetration_m: float | None = None
    penetrating: str | None = None
    supported: bool | None = None
    above_support: bool | None = None
    within_table: bool | None = None
    reason: str | None = None

    def to_json(self) -> dict:
        pen = None if self.penetration_m is None else round(float(self.penetration_m), 5)
        return {
            "ok": self.ok,
            "penetration_m": pen,
            "penetrating": self.penetrating,
            "supported": self.supported,
            "above_support": self.above_support,
            "within_table": self.within_table,
            "reason": self.reason,
        }


def import_backend() -> None:
    """Import open3d now (a second or more: it loads its plotting modules too), so the first
    physical check of a process is not the one that pays for it while other episodes wait."""
    import open3d  # noqa: F401


def _world_mesh(scene: Scene, name: str, poses: Poses | None):
    import trimesh

    obj = scene[name]
    mesh = obj.mesh
    assert mesh is not None, "the physical check is made on mesh objects only"
    world = trimesh.Trimesh(
        vertices=transform_points(scene.pose_of(name, poses), np.asarray(mesh.vertices)),
        faces=np.asarray(mesh.faces),
        process=False,
    )
    return world


def _tensor(a: np.ndarray):
    """An open3d tensor holding a copy of ``a`` (its dtype, on the CPU)."""
    import open3d as o3d

    return o3d.core.Tensor(a)  # type: ignore[call-overload]  # the stub makes dtype and device required; they default


def _raycaster(mesh):
    import open3d as o3d

    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(
        _tensor(np.asarray(mesh.vertices, dtype=np.float32)), _tensor(np.asarray(mesh.faces, dtype=np.uint32))
    )
    return rc


def _samples(mesh, n: int, seed: int = 0) -> np.ndarray:
    """(M, 3) float32 surface samples plus the vertices of a world mesh."""
    import trimesh

    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.concatenate([np.asarray(pts), np.asarray(mesh.vertices)]).astype(np.float32)


_RAY_DIRS = np.array([[0.577, 0.602, 0.552], [-0.682, 0.301, -0.667], [0.254, -0.939, 0.232]], dtype=np.float32)
_RAY_DIRS /= np.linalg.norm(_RAY_DIRS, axis=1, keepdims=True)


def _inside(points: np.ndarray, rc) -> np.ndarray:
    """(N,) bool: is each (N, 3) point inside the (outward-facing) mesh of ``rc``?

    Along each of three fixed directions the first surface hit must be a back face (the
    ray leaves a solid); two votes of three decide. Unlike ray-parity counting this stays
    right for meshes made of overlapping closed parts (a mug body and its handle).
    """
    n = len(points)
    rays = np.concatenate([np.repeat(points, len(_RAY_DIRS), axis=0), np.tile(_RAY_DIRS, (n, 1))], axis=1).astype(
        np.float32
    )
    hit = rc.cast_rays(_tensor(rays))
    t = hit["t_hit"].numpy()
    normals = hit["primitive_normals"].numpy()
    leaving = np.isfinite(t) & (np.einsum("ij,ij->i", normals, rays[:, 3:]) > 0)
    return leaving.reshape(n, len(_RAY_DIRS)).sum(axis=1) >= 2


def _aabb_gap(a: np.ndarray, b: np.ndarray) -> float:
    """Distance in metres between two (2, 3) [min, max] world AABBs (0 when they touch or overlap)."""
    return float(np.linalg.norm(np.maximum(0.0, np.maximum(a[0] - b[1], b[0] - a[1]))))


def _penetration(points: np.ndarray, rc) -> float:
    """Deepest distance (metres) of ``points`` (N, 3) inside the mesh of ``rc``; 0 if none inside."""
    inside = _inside(points, rc)
    if not inside.any():
        return 0.0
    d = rc.compute_distance(_tensor(points[inside])).numpy()
    return float(d.max())


def physical_check(
    scene: Scene,
    target: str,
    poses: Poses | None = None,
    *,
    samples: int = 1000,
    penetration_tol: float = PENETRATION_TOL,
    support_tol: float = SUPPORT_TOL,
) -> PhysicalCheck:
    """Is the target's pose in ``poses`` physically plausible? (see the module docstring)

    scene : the task's scene; poses : current poses (missing names = initial pose).
    """
    import open3d  # noqa: F401 - a missing open3d fails here, as it always did, before any work

    if any(o.kind != "mesh" for o in scene.objects):
        return PhysicalCheck(ok=None, reason="point-cloud scene: no closed surfaces to test")
    up = scene.frame.up_vec
    tgt = _world_mesh(scene, target, poses)
    tgt_pts = _samples(tgt, samples)
    others = [o.name for o in scene.objects if o.name != target]

    worst, worst_name, near_support = 0.0, None, False
    heights = tgt_pts @ up
    low = tgt_pts[heights <= heights.min() + 0.003]
    tgt_rc = _raycaster(tgt)
    tgt_box = np.asarray(tgt.bounds, dtype=float)
    for name in others:
        if _aabb_gap(tgt_box, scene[name].world_aabb(scene.pose_of(name, poses))) > support_tol:
            continue  # too far to touch: it can neither be penetrated nor support the target
        other = _world_mesh(scene, name, poses)
        rc = _raycaster(other)
        depth = max(_penetration(tgt_pts, rc), _penetration(_samples(other, samples), tgt_rc))
        if depth > worst:
            worst, worst_name = depth, name
        gap = float(rc.compute_distance(_tensor(low)).numpy().min())
        if gap <= support_tol:
            near_support = True

    scenery = [o.name for o in scene.objects if o.scenery]
    if scenery:
        box = scene.aabb(scenery, poses)
        support_h = float(box[1] @ up) if up.sum() > 0 else float(-(box[0] @ up))
    else:
        support_h = min(float((scene[n].world_vertices() @ up).min()) for n in scene.names)
    above = float(heights.min()) >= support_h - support_tol
    within = None
    if scenery:
        center = scene[target].world_aabb(scene.pose_of(target, poses)).mean(axis=0)
        box = scene.aabb(scenery, poses)
        horiz = [i for i in range(3) if i != scene.frame.up_axis_index]
        within = bool(all(box[0][i] <= center[i] <= box[1][i] for i in horiz))
    ok = worst <= penetration_tol and near_support and above and within is not False
    reasons = []
    if worst > penetration_tol:
        reasons.append(f"interpenetrates {worst_name} by {worst * 1000:.1f} mm")
    if not near_support:
        reasons.append("not resting on any support")
    if not above:
        reasons.append("below the support surface")
    if within is False:
        reasons.append("off the table")
    return PhysicalCheck(
        ok=bool(ok),
        penetration_m=worst,
        penetrating=worst_name if worst > penetration_tol else None,
        supported=near_support,
        above_support=above,
        within_table=within,
        reason="; ".join(reasons) or None,
    )
