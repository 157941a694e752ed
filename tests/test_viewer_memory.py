"""The viewer's memory at the default image size: what it keeps per step, and what it gives back."""

from __future__ import annotations

import io
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_viewer import KITCHEN, press_step, start_app, wait_ready  # noqa: E402
from viser_client import ViserTestClient  # noqa: E402

PAGE_MAX_PX = 512
"""The largest image the page shows (the supporting view)."""


@pytest.mark.skipif(not KITCHEN.exists(), reason="needs sample_scenes/kitchen.glb")
def test_step_images_are_kept_at_the_size_the_page_shows_not_at_1024_px(tmp_path):
    from PIL import Image

    app = start_app(tmp_path / "session", views=2, size=1024)
    c = ViserTestClient(app.url)
    try:
        wait_ready(c)
        press_step(c, "### #0 View choice")
        kept = app.images(app.engine.chain()[-1])
        assert len(kept) == 2 and all(max(im.shape[:2]) == PAGE_MAX_PX for im in kept), [im.shape for im in kept]
        _, support = c.component("Chosen view 1", "Image")
        assert Image.open(io.BytesIO(support["props"]["_data"])).size == (
            PAGE_MAX_PX,
            PAGE_MAX_PX,
        )  # as sharp as before
    finally:
        c.close()
        app.close()


FRAGMENTED_HEAP = """
import sys
import numpy as np
from vlmpose_core.process import give_back_free_memory
def rss_mib():
    fields = dict(line.split(":", 1) for line in open("/proc/self/status") if ":" in line)
    return int(fields["VmRSS"].split()[0]) / 1024
first = np.ones(3 << 20, np.uint8)
del first  # glibc now serves blocks this large from its heaps
before = rss_mib()
images, kept = [], []
for _ in range(40):  # 120 MB of step images, a small array kept between each (a step's record, its text)
    images.append(np.ones(3 << 20, np.uint8))
    kept.append(np.ones(200_000, np.uint8))
del images
if sys.argv[1] == "viewer":  # what the viewer does after each redraw
    give_back_free_memory()
print(round(rss_mib() - before))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc")
def test_freed_step_images_go_back_to_the_system_in_the_viewer_process():
    def resident_after_free(kind: str) -> int:
        done = subprocess.run(
            [sys.executable, "-c", FRAGMENTED_HEAP, kind], capture_output=True, text=True, timeout=60, check=True
        )
        return int(done.stdout.strip())

    assert resident_after_free("default") > 60  # glibc keeps the freed images' pages
    assert resident_after_free("viewer") < 20
