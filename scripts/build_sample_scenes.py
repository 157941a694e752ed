"""Build the bundled sample scenes in sample_scenes/ from the procedural asset library.

Usage: python scripts/build_sample_scenes.py [--out DIR]

Deterministic: running it twice writes byte-identical .glb files. World frame: metres,
+x right, +y up, +z front (toward the default viewer); the table top is at y = 0.75.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vlmpose_core.scene.assets import Placement, write_tabletop_glb

SCENES: dict[str, list[Placement]] = {
    # a laid kitchen table: every object of the library's kitchen set, spread out
    "kitchen": [
        Placement("teapot", -0.33, -0.17),
        Placement("bowl", 0.05, -0.2),
        Placement("bottle", 0.36, -0.2),
        Placement("box", 0.48, -0.02),
        Placement("plate", 0.22, 0.14),
        Placement("mug", -0.03, 0.12),
        Placement("teacup", -0.3, 0.16),
        Placement("marker", -0.08, 0.31, rest="side"),
        Placement("spoon", 0.22, 0.33),
        Placement("knife", 0.41, 0.22, yaw_deg=90.0),
    ],
    # position instructions: left/right/front/behind/between/on top/centre
    "tabletop_position": [
        Placement("box", -0.3, 0.0),
        Placement("bowl", 0.3, 0.0),
        Placement("ball", 0.05, 0.27),
        Placement("mug", 0.0, -0.25),
        Placement("cube", 0.42, 0.27),
        Placement("can", -0.38, -0.26),
    ],
    # rotation instructions: objects away from their canonical orientation
    "tabletop_rotation": [
        Placement("mug", -0.3, 0.05, rest="side"),  # lying on its side, opening toward -x
        Placement("bottle", 0.32, -0.1, rest="upside_down"),  # standing on its cap
        Placement("teapot", 0.0, -0.17, yaw_deg=90.0),  # spout toward the back
        Placement("teacup", 0.05, 0.2, yaw_deg=-90.0),  # handle toward the front
        Placement("marker", 0.36, 0.22),  # standing on its end, cap up
    ],
}


def build(out_dir: Path) -> list[Path]:
    """Write every scene of :data:`SCENES` to ``out_dir/<name>.glb``; returns the paths."""
    written = []
    for name, placements in SCENES.items():
        written.append(write_tabletop_glb(placements, out_dir / f"{name}.glb"))
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "sample_scenes")
    args = parser.parse_args(argv)
    for path in build(args.out):
        print(f"wrote {path} ({path.stat().st_size // 1024} KiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
