"""Renderer speed on this machine: kitchen.glb, 10 views with masks and the axis overlay.

Prints, each with its target and ratio:
- scene load of kitchen.glb (median of N, target <= 1.0 s);
- our renderer, 10 views at 512 and 1024 (median of N; the `vlmpose render` figure:
  cameras + overlay + render + masks; targets 0.3 s and 0.8 s);
- pyrender 0.1.45 on EGL (the authors' renderer; optional) on the same scene, cameras and
  sizes, run in a subprocess (its PyOpenGL EGL platform must not share a process with
  moderngl) -> speed ratio (target >= 3x);
- RGB-D: a 640x480 frame of the kitchen, lifted to a coloured point cloud per object,
  10 views at 512 with masks and overlay (target <= 1.5 s).

Run: ``python benchmarks/bench_render.py [--repeats 5] [--no-pyrender] [--no-points]``
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

TARGETS = {"load": 1.0, 512: 0.3, 1024: 0.8, "pyrender_ratio": 3.0, "points": 1.5}
N_VIEWS = 10
TARGET_OBJECT = "mug"


def _median(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _line(label: str, seconds: float, target: float) -> None:
    print(
        f"{label:<44s} {seconds:7.3f} s   target <= {target:.2f} s   ratio to target {seconds / target:5.2f}"
        f"   {'OK' if seconds <= target else 'MISSED'}"
    )


def _cold_load(path) -> float:
    """Seconds to import the loader and load ``path`` in a fresh interpreter (interpreter start excluded)."""
    code = (
        "import time; t = time.perf_counter(); from vlmpose_core.scene.io import load_scene; "
        f"load_scene({str(path)!r}); print(time.perf_counter() - t)"
    )
    return float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)


def bench_ours(scene, sizes, repeats: int) -> dict[int, float]:
    from vlmpose_core.render.overlay import axis_arrows, default_axis_length
    from vlmpose_core.render.framing import orbit_cameras
    from vlmpose_core.render.renderer import Renderer

    renderer = Renderer(scene)
    L = default_axis_length(scene, TARGET_OBJECT)
    out = {}
    for size in sizes:

        def once():
            cams = orbit_cameras(scene, None, n_views=N_VIEWS, size=size)
            renderer.render(cams, axes=axis_arrows(scene, TARGET_OBJECT, None, L))

        once()  # first use of this size allocates its framebuffers
        out[size] = _median(once, repeats)
    renderer.close()
    return out


def bench_points(scene, repeats: int) -> tuple[float, int]:
    """Render the kitchen as one 640x480 RGB-D frame, lift it per object, time 10 views of the clouds."""
    from vlmpose_core.render.overlay import axis_arrows, default_axis_length
    from vlmpose_core.geometry.camera import Camera
    from vlmpose_core.render.framing import orbit_cameras
    from vlmpose_core.render.renderer import Renderer
    from vlmpose_core.scene.model import Scene, SceneObject

    box = scene.aabb(scene.movable_names)
    centre = (box[0] + box[1]) / 2
    eye = centre + scene.frame.front_vec * 0.3 + scene.frame.up_vec * 0.3  # the table fills the frame
    cam = Camera.look_at(eye, centre, scene.frame.up_vec, width=640, height=480, hfov_deg=60)
    with Renderer(scene) as r:
        (frame,) = r.render([cam], number_views=False)
    rows, cols = np.nonzero(frame.ids >= 0)
    z = frame.depth[rows, cols].astype(float)
    pc = np.stack([(cols - cam.cx) / cam.fx * z, (rows - cam.cy) / cam.fy * z, z], axis=1)
    pw = pc @ cam.cam_to_world[:3, :3].T + cam.cam_to_world[:3, 3]
    objects = []
    for i, obj in enumerate(scene.objects):
        sel = frame.ids[rows, cols] == i
        if sel.sum() < 10:
            continue
        objects.append(
            SceneObject(
                obj.name,
                "points",
                np.eye(4),
                points=pw[sel].astype(np.float32),
                point_colors=frame.rgb[rows[sel], cols[sel]],
                scenery=obj.scenery,
            )
        )
    clouds = Scene(objects, scene.frame)
    n_points = int(sum(len(o.points) for o in objects))
    renderer = Renderer(clouds)
    L = default_axis_length(clouds, TARGET_OBJECT)

    def once():
        cams = orbit_cameras(clouds, None, n_views=N_VIEWS, size=512)
        renderer.render(cams, axes=axis_arrows(clouds, TARGET_OBJECT, None, L))

    once()
    seconds = _median(once, repeats)
    renderer.close()
    return seconds, n_points


def run_pyrender(scene_path: str, sizes, repeats: int) -> dict:
    """Time pyrender in a subprocess on the same scene and cameras; returns {"times": {size: s}} or {"error": str}."""
    env = dict(os.environ, PYOPENGL_PLATFORM="egl")
    with tempfile.TemporaryDirectory() as tmp:
        spec = Path(tmp) / "spec.json"
        spec.write_text(json.dumps({"scene": scene_path, "sizes": list(sizes), "repeats": repeats}))
        proc = subprocess.run(
            [sys.executable, __file__, "--pyrender-worker", str(spec)],
            capture_output=True,
            text=True,
            env=env,
            timeout=900,
        )
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()
        return {"error": tail[-1] if tail else f"exit code {proc.returncode}"}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def pyrender_worker(spec_path: str) -> int:
    """Subprocess body: the same job (10 views: RGB + depth with a shadowed key light, id mask, axis arrows) in pyrender."""
    if not hasattr(np, "infty"):
        np.infty = np.inf  # pyrender 0.1.45 still uses the alias NumPy 2 removed
    import pyrender
    import trimesh

    from vlmpose_core.scene.io import load_scene
    from vlmpose_core.render.overlay import axis_arrows, default_axis_length
    from vlmpose_core.render.framing import orbit_cameras

    spec = json.loads(Path(spec_path).read_text())
    scene = load_scene(spec["scene"])
    pr_scene = pyrender.Scene(bg_color=[0.96, 0.96, 0.95, 1.0], ambient_light=[0.35, 0.35, 0.35])
    seg_map = {}
    for i, obj in enumerate(scene.objects):
        node = pr_scene.add(pyrender.Mesh.from_trimesh(obj.mesh, smooth=True), pose=obj.pose)
        seg_map[node] = (i + 1, 0, 0)
    fr = scene.frame
    to_light = fr.up_vec + 0.45 * fr.front_vec + 0.35 * fr.right_vec
    to_light /= np.linalg.norm(to_light)
    z = to_light
    x = np.cross(fr.up_vec if abs(z @ fr.up_vec) < 0.99 else fr.front_vec, z)
    x /= np.linalg.norm(x)
    light_pose = np.eye(4)
    light_pose[:3, 0], light_pose[:3, 1], light_pose[:3, 2] = x, np.cross(z, x), z
    pr_scene.add(pyrender.DirectionalLight(intensity=3.0), pose=light_pose)
    L = default_axis_length(scene, TARGET_OBJECT)
    flip = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV camera axes -> OpenGL camera axes
    times = {}
    for size in spec["sizes"]:
        renderer = pyrender.OffscreenRenderer(size, size)

        def once():
            cams = orbit_cameras(scene, None, n_views=N_VIEWS, size=size)
            arrows = axis_arrows(scene, TARGET_OBJECT, None, L)
            tri = trimesh.Trimesh(
                arrows.vertices.reshape(-1, 3),
                np.arange(len(arrows.vertices)).reshape(-1, 3),
                vertex_colors=arrows.colors,
                process=False,
            )
            arrow_node = pr_scene.add(pyrender.Mesh.from_trimesh(tri, smooth=False))
            for cam in cams:
                node = pr_scene.add(
                    pyrender.IntrinsicsCamera(cam.fx, cam.fy, cam.cx, cam.cy, znear=0.05, zfar=20.0),
                    pose=cam.cam_to_world @ flip,
                )
                renderer.render(pr_scene, flags=pyrender.RenderFlags.SHADOWS_DIRECTIONAL)
                renderer.render(pr_scene, flags=pyrender.RenderFlags.SEG, seg_node_map=seg_map)
                pr_scene.remove_node(node)
            pr_scene.remove_node(arrow_node)

        once()  # shader compilation
        times[str(size)] = _median(once, spec["repeats"])
        renderer.delete()
    print(json.dumps({"times": times}))
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--sizes", type=int, nargs="+", default=[512, 1024])
    parser.add_argument("--no-pyrender", action="store_true", help="skip the pyrender comparison")
    parser.add_argument("--no-points", action="store_true", help="skip the RGB-D point-cloud case")
    parser.add_argument("--pyrender-worker", metavar="SPEC", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.pyrender_worker:
        return pyrender_worker(args.pyrender_worker)

    from vlmpose_core.scene.io import load_scene, sample_scene_path

    path = sample_scene_path("kitchen")
    load_scene(path)  # imports and caches warmed once
    print(f"kitchen.glb, {N_VIEWS} views with masks and axis overlay ({TARGET_OBJECT}), median of {args.repeats}")
    _line("scene load (kitchen.glb, in process)", _median(lambda: load_scene(path), args.repeats), TARGETS["load"])
    _line(
        "scene load (fresh process, imports incl.)",
        statistics.median(_cold_load(path) for _ in range(min(args.repeats, 3))),
        TARGETS["load"],
    )
    scene = load_scene(path)
    ours = bench_ours(scene, args.sizes, args.repeats)
    for size, seconds in ours.items():
        _line(
            f"ours (moderngl/EGL) {N_VIEWS} views {size}x{size}", seconds, TARGETS.get(size, 0.8 * (size / 1024) ** 2)
        )
    if not args.no_pyrender:
        result = run_pyrender(str(path), args.sizes, args.repeats)
        if "error" in result:
            print(f"pyrender 0.1.45: not run: {result['error']}")
        else:
            for size, seconds in ours.items():
                theirs = result["times"][str(size)]
                ratio = theirs / seconds
                print(
                    f"{'pyrender 0.1.45 (EGL) ' + str(N_VIEWS) + ' views ' + f'{size}x{size}':<44s} {theirs:7.3f} s   "
                    f"speed-up ours vs pyrender {ratio:5.2f}x   target >= {TARGETS['pyrender_ratio']:.0f}x   "
                    f"ratio to target {ratio / TARGETS['pyrender_ratio']:5.2f}   "
                    f"{'OK' if ratio >= TARGETS['pyrender_ratio'] else 'MISSED'}"
                )
    if not args.no_points:
        seconds, n_points = bench_points(scene, args.repeats)
        _line(f"RGB-D clouds ({n_points} points) {N_VIEWS} views 512x512", seconds, TARGETS["points"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
