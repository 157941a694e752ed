"""Which numbered image the heuristic agent picks: visibility estimated from geometry, not pixels."""

from __future__ import annotations

import numpy as np

from vlmpose_core.engine.agent import AgentRequest


def best_view(request: AgentRequest, names, relations, *, front_weight: float = 0.5) -> tuple[int, str]:
    """1-based image where ``names`` (the first one counts double) are least hidden and largest,
    plus ``front_weight`` x how near the camera is to the frame's front at about 30 degrees elevation.
    (The least visible of ``names`` counts most: for the selection view every one of them needs a label.)"""
    st = request.state
    cams = list(st.cameras)
    n = request.limits.n_images or len(request.images) or len(cams) or 1
    if not cams:
        return 1, "no camera geometry came with the images, so image 1 is used."
    scene, frame = st.scene, st.frame
    names = [x for x in names if x in scene] or scene.movable_names or scene.names
    focus = scene.aabb(names, st.poses).mean(axis=0)
    depth_only = bool(relations) and all(r.kind in ("front", "back") for r in relations)
    pref = frame.front_vec + (frame.right_vec if depth_only else 0.0)
    pref = pref / np.linalg.norm(pref)
    cams = cams[:n]
    vis = np.array([[_visible_pixels(scene, st.poses, name, cam) for name in names] for cam in cams])
    norm = vis / np.maximum(vis.max(axis=0, keepdims=True), 1e-9)
    weights = np.array([2.0] + [1.0] * (len(names) - 1))
    scores, elevs = [], []
    for i, cam in enumerate(cams):
        u = np.asarray(cam.cam_to_world, dtype=float)[:3, 3] - focus
        u = u / max(np.linalg.norm(u), 1e-9)
        elev = float(np.degrees(np.arcsin(np.clip(u @ frame.up_vec, -1, 1))))
        elevs.append(elev)
        seen = 0.6 * float(norm[i].min()) + 0.4 * float(norm[i] @ weights / weights.sum())
        scores.append(seen + front_weight * (float(u @ pref) - abs(elev - 30.0) / 60.0))
    k = int(np.argmax(scores))
    u = np.asarray(cams[k].cam_to_world, dtype=float)[:3, 3] - focus
    u = u - (u @ frame.up_vec) * frame.up_vec
    words = sorted((w for w in ("front", "back", "left", "right")), key=lambda w: -float(frame.direction(w) @ u))[:2]
    side = words[0] if float(frame.direction(words[1]) @ u) < 0.4 * np.linalg.norm(u) else "-".join(words)
    return k + 1, (
        f"image {k + 1} shows {', '.join(names)} least hidden and largest (estimated from their projected "
        f"outlines and the other objects' boxes); it looks from the {side} at {elevs[k]:.0f} degrees "
        f"elevation."
    )


def _visible_pixels(scene, poses, name: str, cam) -> float:
    """Rough visible size of ``name`` in ``cam``: pixel area of its projected box times the share
    of its sample points whose line of sight misses every other object's AABB."""
    obj = scene[name]
    v = obj.world_vertices(scene.pose_of(name, poses))
    v = v[:: max(1, len(v) // 300)]
    uv, z = cam.project(v)
    front = z > 1e-6
    if not front.any():
        return 0.0
    area = _hull_area(np.clip(uv[front], 0, [cam.width, cam.height]))
    eye = np.asarray(cam.cam_to_world, dtype=float)[:3, 3]
    hidden = np.zeros(len(v), dtype=bool)
    d = eye - v
    for other in scene.objects:
        if other.name == name or other.scenery:
            continue
        box = other.world_aabb(scene.pose_of(other.name, poses))
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (box[0] - v) / d, (box[1] - v) / d
        t1 = np.where(np.isfinite(t1), t1, -np.inf)
        t2 = np.where(np.isfinite(t2), t2, np.inf)
        tmin = np.minimum(t1, t2).max(axis=1)
        tmax = np.maximum(t1, t2).min(axis=1)
        hidden |= (tmax >= np.maximum(tmin, 1e-4)) & (tmin <= 1.0)
    return area * float(1.0 - hidden.mean())


def _hull_area(pts: np.ndarray) -> float:
    """Area of the convex hull of (N, 2) points, in their units squared."""
    import cv2

    p = np.asarray(pts, dtype=np.float32).reshape(-1, 2)
    if len(p) < 3:
        return 0.0
    return float(cv2.contourArea(cv2.convexHull(p)))
