"""`vlmpose render`: multi-view images, object-id masks and cameras of a scene, headless.

Writes ``view_01.png ...`` (RGB, numbered, with the axis overlay when ``--axes`` is given),
``mask_01.png ...`` (16-bit PNG: 0 = background, else 1 + the object's index in the
scene, listed in ``objects.json``), ``depth_01.png ...`` only with ``--depth`` (16-bit
millimetres), and ``cameras.json``; ends with the line ``render: K views WxH in S s``.
"""

from __future__ import annotations

HELP = "render multi-view images, object masks and cameras of a scene (headless)"


def add_arguments(parser) -> None:
    from vlmpose_core.cli.commands.loop_options import add_config_arguments
    from vlmpose_core.cli.values import path_value, positive_number

    from vlmpose_core.cli.scene_args import add_scene_arguments

    add_scene_arguments(parser)
    add_config_arguments(
        parser, ("views", "size"), help={"views": "number of orbit views", "size": "image width and height in pixels"}
    )
    parser.add_argument(
        "--focus",
        nargs="+",
        default=None,
        metavar="NAME",
        help="objects the cameras frame (default: every non-scenery object)",
    )
    parser.add_argument("--axes", default=None, metavar="NAME", help="draw the coordinate-axis overlay at this object")
    add_config_arguments(parser, ("elevation_deg",), help={"elevation_deg": "camera elevation in degrees"})
    parser.add_argument(
        "--lens",
        type=positive_number(),
        default=70.0,
        metavar="MM",
        help="lens focal length in mm, 36 mm sensor (default 70)",
    )
    parser.add_argument(
        "--distance-factor",
        type=positive_number(),
        default=2.0,
        metavar="F",
        help="camera distance as a multiple of the focus AABB diagonal (default 2)",
    )
    parser.add_argument("--no-numbers", action="store_true", help="do not draw view numbers")
    parser.add_argument(
        "--labels", action="store_true", help="also write label_XX.png selection images (numbered objects)"
    )
    parser.add_argument("--depth", action="store_true", help="also write depth_XX.png (uint16 millimetres)")
    parser.add_argument(
        "--out", required=True, type=path_value, metavar="DIR", help="output folder (created if missing)"
    )


def run(args) -> int:
    import json
    import sys
    import time
    from pathlib import Path

    import cv2
    import numpy as np

    from vlmpose_core.errors import VlmposeError
    from vlmpose_core.cli.scene_args import scene_from_args
    from vlmpose_core.render.overlay import axis_arrows, default_axis_length, label_objects
    from vlmpose_core.render.framing import orbit_cameras
    from vlmpose_core.render.renderer import Renderer

    out = Path(args.out).expanduser()
    scene = scene_from_args(args)
    for warning in scene.warnings:
        print(f"vlmpose render: warning: {warning}", file=sys.stderr)
    focus = scene.check_names(args.focus) if args.focus else None
    if args.axes:
        scene.check_names([args.axes])
    try:  # only once the input is known to be good, so a mistake leaves no empty folder behind
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise VlmposeError(f"cannot create output folder {out}: {exc.strerror}") from None
    renderer = Renderer(scene)
    try:
        t0 = time.perf_counter()
        cameras = orbit_cameras(
            scene,
            focus,
            n_views=args.views,
            size=args.size,
            elevation_deg=args.elevation_deg,
            lens_mm=args.lens,
            distance_factor=args.distance_factor,
        )
        axes = axis_arrows(scene, args.axes, None, default_axis_length(scene, args.axes)) if args.axes else None
        views = renderer.render(cameras, axes=axes, number_views=not args.no_numbers)
        labelled = [label_objects(v, scene) for v in views] if args.labels else []
        elapsed = time.perf_counter() - t0
    finally:
        renderer.close()
    for v in views:
        k = f"{v.number:02d}"
        _write_png(out / f"view_{k}.png", cv2.cvtColor(v.rgb, cv2.COLOR_RGB2BGR))
        _write_png(out / f"mask_{k}.png", (v.ids + 1).astype(np.uint16))
        if args.depth:
            _write_png(out / f"depth_{k}.png", np.clip(np.round(v.depth * 1000.0), 0, 65535).astype(np.uint16))
    for v, (rgb, labels) in zip(views, labelled):
        _write_png(out / f"label_{v.number:02d}.png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    (out / "cameras.json").write_text(json.dumps({"cameras": [c.to_json() for c in cameras]}, indent=1))
    objects = {
        "mask_encoding": "uint16 PNG; 0 = background, k = scene object k-1",
        "objects": [{"mask_value": i + 1, "name": o.name, "scenery": o.scenery} for i, o in enumerate(scene.objects)],
    }
    if labelled:
        objects["labels"] = [{str(n): name for n, name in labels.items()} for _, labels in labelled]
    (out / "objects.json").write_text(json.dumps(objects, indent=1))
    print(f"render: {len(views)} views {args.size}x{args.size} in {elapsed:.2f} s")
    return 0


def _write_png(path, image) -> None:
    import cv2

    from vlmpose_core.errors import VlmposeError

    if not cv2.imwrite(str(path), image):
        raise VlmposeError(f"could not write {path}; check the folder is writable")
