"""Make the README's viewer screenshots: a wrong verdict found with the truth column, and the compare view.

    .venv/bin/python scripts/readme_screenshots.py [--out docs/images]

Builds two real sessions of the bundled kitchen scene with the engine (A: a person's "No", the heuristic's
move, then a person's "Yes" the geometry refutes; B: the heuristic alone, to the end), opens
``vlmpose-viewer --session A --compare B`` and photographs it in headless Chromium (Playwright,
/usr/bin/chromium): ``truth.png`` after the X key (the first wrong step), ``compare.png`` on the Compare tab.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from headless_chromium import chromium, close_webgl_notice  # noqa: E402
from ports import free_port  # noqa: E402
from viser_client import printed_url  # noqa: E402

KITCHEN = ROOT / "sample_scenes" / "kitchen.glb"
INSTRUCTION = "Place the mug to the right of the plate, handle facing left"


def sessions(folder: Path) -> tuple[Path, Path]:
    from vlmpose_core import Engine
    from vlmpose_core.engine.records import LoopConfig
    from vlmpose_core.scene.io import load_scene

    config = LoopConfig(views=6, size=384, max_iterations=4)
    a = Engine.create(
        load_scene(KITCHEN),
        INSTRUCTION,
        session_dir=folder / "A",
        scene_args={"scene": KITCHEN},
        config=config,
        target="mug",
        related=["plate"],
    )
    a.step(answer={"Faithfulness": "No", "Image number": 1, "Reasoning": "the mug is left of the plate"})
    a.step()
    a.step()
    a.step(answer={"Faithfulness": "Yes", "Image number": 2, "Reasoning": "it looks done to me"})
    a.close()
    b = Engine.create(
        load_scene(KITCHEN),
        INSTRUCTION,
        model="heuristic",
        session_dir=folder / "B",
        scene_args={"scene": KITCHEN},
        config=config,
        target="mug",
        related=["plate"],
    )
    b.run()
    b.close()
    return folder / "A", folder / "B"


def photograph(a: Path, b: Path, out: Path) -> None:
    port = free_port()
    viewer = subprocess.Popen(
        [
            str(Path(sys.executable).with_name("vlmpose-viewer")),
            "--session",
            str(a),
            "--compare",
            str(b),
            "--port",
            str(port),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        url = printed_url(viewer.stdout, timeout=120)
        with chromium() as browser:
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            page.goto(url, wait_until="domcontentloaded", timeout=60_000)
            page.get_by_text("Yes ✗", exact=False).first.wait_for(timeout=60_000)
            page.wait_for_timeout(3000)
            close_webgl_notice(page)
            page.evaluate("document.activeElement && document.activeElement.blur()")
            page.keyboard.press("x")
            page.mouse.move(500, 450)
            page.mouse.wheel(0, -700)  # closer to the table, where the mug meets the plate
            truth = page.get_by_text("Truth of this step", exact=False).first
            truth.wait_for(timeout=30_000)
            truth.scroll_into_view_if_needed()
            page.wait_for_timeout(2500)
            page.screenshot(path=str(out / "truth.png"))
            page.get_by_role("tab", name="Compare").first.click()
            divergence = page.get_by_text("first divergence", exact=False).first
            divergence.wait_for(timeout=30_000)
            divergence.scroll_into_view_if_needed()
            page.wait_for_timeout(2500)
            page.screenshot(path=str(out / "compare.png"))
    finally:
        viewer.terminate()
        viewer.wait(30)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "images")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        photograph(*sessions(Path(tmp)), args.out)
    print(f"wrote {args.out / 'truth.png'} and {args.out / 'compare.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
