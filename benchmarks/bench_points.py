"""Benchmark: render 10 views of a 640x480 frame's lifted cloud (~300k points) at 512x512 (target <= 1.5 s).

Usage: python benchmarks/bench_points.py [--scene PATH] [--repeats 5] [--views 10] [--size 512]

Renders ``--scene`` (default sample_scenes/tabletop_position.glb) once as a 640x480 RGB-D
frame with our mesh renderer, lifts it with :func:`vlmpose_core.scene.rgbd.load_rgbd` (plane +
DBSCAN segmentation, statistical outlier removal) and then times ``Renderer.render`` of
``--views`` orbit cameras around all objects, ``--repeats`` times. Prints the medians and
their ratio to the target; also the lifting/segmentation time (warm median and first call)
and the first render (upload included).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

TARGET_S = 1.5
ROOT = Path(__file__).resolve().parents[1]


def _frame(scene_path: Path, folder: Path) -> int:
    """Write a 640x480 RGB-D frame of the scene into ``folder``; returns the number of pixels with depth."""
    from PIL import Image

    from vlmpose_core.scene.io import load_scene
    from vlmpose_core.geometry.camera import Camera
    from vlmpose_core.render.renderer import Renderer

    scene = load_scene(scene_path)
    lo, hi = scene.aabb(scene.movable_names or None)
    centre = (lo + hi) / 2
    up = scene.frame.up_vec
    radius = float(np.linalg.norm(hi - lo))
    eye = centre + scene.frame.front_vec * radius * 0.3 + up * radius * 0.5  # close: the table fills the frame
    cam = Camera.look_at(eye, centre, up, width=640, height=480, hfov_deg=60)
    with Renderer(scene) as r:
        view = r.render([cam], number_views=False)[0]
    Image.fromarray(view.rgb).save(folder / "color.png")
    np.save(folder / "depth.npy", view.depth)
    (folder / "camera.json").write_text(json.dumps({"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy}))
    return int((view.depth > 0).sum())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", type=Path, default=ROOT / "sample_scenes" / "tabletop_position.glb")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--views", type=int, default=10)
    parser.add_argument("--size", type=int, default=512)
    args = parser.parse_args(argv)

    from vlmpose_core.render.framing import orbit_cameras
    from vlmpose_core.render.renderer import Renderer
    from vlmpose_core.scene.rgbd import load_rgbd

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        pixels = _frame(args.scene, folder)
        t0 = time.perf_counter()
        scene = load_rgbd(folder)
        first_lift_s = time.perf_counter() - t0  # includes importing Open3D
        lifts = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            load_rgbd(folder)
            lifts.append(time.perf_counter() - t0)
    n_points = sum(len(o.points) for o in scene.objects)
    cams = orbit_cameras(scene, n_views=args.views, size=args.size)
    t0 = time.perf_counter()
    renderer = Renderer(scene)
    renderer.render(cams, number_views=True)
    first_s = time.perf_counter() - t0
    runs = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        views = renderer.render(cams, number_views=True)
        runs.append(time.perf_counter() - t0)
    renderer.close()
    covered = float(np.mean([(v.ids >= 0).mean() for v in views]))
    med = statistics.median(runs)
    print(
        f"lift + segment 640x480 frame ({pixels} pixels with depth): median {statistics.median(lifts):.3f} s "
        f"(first call, with the Open3D import: {first_lift_s:.3f} s) -> {len(scene.objects)} objects, {n_points} points"
    )
    print(f"first render (upload + {args.views} views): {first_s:.3f} s")
    print(
        f"render {args.views} views of {n_points} points at {args.size}x{args.size}: median of {len(runs)} = "
        f"{med:.3f} s; target {TARGET_S:.1f} s; ratio {med / TARGET_S:.2f} (mean coverage {covered:.0%})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
