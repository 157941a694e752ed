"""A session exported as a shareable recording (app/recording.py) plays from a plain static server.

A real short heuristic session of kitchen.glb is exported with ``vlmpose-viewer --session DIR
--export-recording OUT``; the folder is served by ``python -m http.server`` (a separate process,
as a person would run it); the page and the ``.viser`` file are fetched over HTTP, the file is
decoded as viser's client decodes it (an 8-byte size, zstd, an 8-byte length, msgpack), and its
messages are played in time order: at each step's time the target stands at that step's recorded
pose and the label names the step. Headless chromium then opens the folder and plays it beside the step report.
"""

from __future__ import annotations

import io
import os
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import msgspec.msgpack
import numpy as np
import pytest
import zstandard

sys.path.insert(0, str(Path(__file__).resolve().parent))
from headless_chromium import CHROMIUM, chromium  # noqa: E402
from ports import free_port  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
INSTRUCTION = "Place the mug to the right of the plate, handle facing left"


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """(session folder, its chain) of a finished heuristic run."""
    from vlmpose_core.agents.registry import Engine
    from vlmpose_core.engine.records import LoopConfig
    from vlmpose_core.scene.io import load_scene, sample_scene_path

    folder = tmp_path_factory.mktemp("rec") / "session"
    engine = Engine.create(
        load_scene(sample_scene_path("kitchen")),
        INSTRUCTION,
        model="heuristic",
        config=LoopConfig(views=2, size=64),
        session_dir=folder,
        scene_args={"scene": sample_scene_path("kitchen")},
    )
    engine.run()
    chain = engine.chain()
    engine.close()
    return folder, chain


@pytest.fixture(scope="module")
def served(session, tmp_path_factory):
    """The exported folder, the CLI's output, and the URL of ``python -m http.server`` serving it."""
    out = tmp_path_factory.mktemp("share") / "recording"
    proc = subprocess.run(
        [sys.executable, "-m", "vlmpose_viewer.main", "--session", str(session[0]), "--export-recording", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr
    port = free_port()
    server = subprocess.Popen(
        [sys.executable, "-m", "http.server", str(port), "--bind", "127.0.0.1", "--directory", str(out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 20
    while True:
        try:
            urllib.request.urlopen(url + "/", timeout=1).close()
            break
        except OSError:
            if time.monotonic() > deadline:
                server.kill()
                raise
            time.sleep(0.05)
    yield out, proc.stdout, url
    server.terminate()
    server.wait(5)


def fetch(url: str) -> bytes:
    with urllib.request.urlopen(url, timeout=10) as resp:
        assert resp.status == 200
        return resp.read()


def decode_viser(data: bytes) -> dict:
    """A ``.viser`` file as viser's client reads it (PlaybackDecode.ts), binary buffers left as placeholders."""
    size = int.from_bytes(data[:8], "little")
    inner = zstandard.ZstdDecompressor().decompress(data[8:], max_output_size=size)
    length = int.from_bytes(inner[:8], "little")
    return msgspec.msgpack.decode(inner[8 : 8 + length])


def scene_at(messages: list, t: float) -> dict:
    """Node name -> {"position", "wxyz", "text", "created"} after playing the messages up to time ``t``."""
    nodes: dict = {}
    for when, m in messages:
        if when > t + 1e-9:
            break
        name = m.get("name")
        if name is None:
            continue
        node = nodes.setdefault(name, {"position": (0.0, 0.0, 0.0), "wxyz": (1.0, 0.0, 0.0, 0.0)})
        if m["type"] == "SetPositionMessage":
            node["position"] = tuple(m["position"])
        elif m["type"] == "SetOrientationMessage":
            node["wxyz"] = tuple(m["wxyz"])
        elif m["type"] == "SceneNodeUpdateMessage":
            node.update(m["updates"])
        elif "props" in m:
            node["created"] = m["type"]
            node.update({k: v for k, v in m["props"].items() if k in ("text",)})
    return nodes


def test_export_prints_the_folder_and_how_to_serve_it(served):
    out, stdout, _ = served
    assert str(out) in stdout and f"python -m http.server 8000 --bind 127.0.0.1 --directory {out}" in stdout
    assert sorted(p.name for p in out.iterdir()) == [
        "README.txt",
        "images",
        "index.html",
        "recording.viser",
        "steps.html",
        "viser.html",
    ]


def test_served_recording_holds_the_target_pose_and_label_of_every_step(served, session):
    from vlmpose_viewer.scene_view import viser_to_pose

    _, _, url = served
    index = fetch(url + "/").decode()
    assert "viser.html?playbackPath=recording.viser" in index
    assert b"<title>Viser</title>" in fetch(url + "/viser.html")
    recording = decode_viser(fetch(url + "/recording.viser"))
    import viser

    assert recording["viserVersion"] == viser.__version__
    chain = session[1]
    assert recording["durationSeconds"] == pytest.approx(len(chain))
    messages = recording["messages"]
    assert [t for t, _ in messages] == sorted(t for t, _ in messages)
    target = next(r.target for r in chain if r.target)
    for k, rec in enumerate(chain):
        nodes = scene_at(messages, float(k))
        assert nodes["/vlmpose_step"]["text"].startswith(f"#{rec.index} "), (k, nodes["/vlmpose_step"])
        pose = rec.pose_after if rec.pose_after is not None else rec.pose_before
        if pose is None:  # before selection the target is where the scene put it
            continue
        mug = nodes[f"/scene/{target}"]
        np.testing.assert_allclose(viser_to_pose(mug["wxyz"], mug["position"]), pose, atol=1e-5)
    proposals = sum(r.kind == "propose" for r in chain)
    assert proposals >= 2
    last = scene_at(messages, float(len(chain)))
    assert all(f"/ghosts/iter_{i}" in last for i in range(proposals))
    first_pose = np.asarray(next(r.pose_before for r in chain if r.pose_before is not None))
    final_pose = np.asarray(chain[-1].pose_after)
    assert np.linalg.norm(final_pose[:3, 3] - first_pose[:3, 3]) > 0.05  # the recording shows a real move


def test_bad_export_input_is_one_line(session, tmp_path):
    for args, words in (
        (["--export-recording", str(tmp_path / "a")], "needs the session"),
        (["--session", str(tmp_path), "--export-recording", str(tmp_path / "b")], "not a session"),
        (["--session", str(session[0]), "--export-recording", str(session[0])], "not an empty"),
    ):
        proc = subprocess.run(
            [sys.executable, "-m", "vlmpose_viewer.main", *args], capture_output=True, text=True, timeout=60, cwd=ROOT
        )
        lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
        assert proc.returncode == 1 and len(lines) == 1 and words in lines[0], proc.stderr
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


@pytest.mark.skipif(not os.path.exists(CHROMIUM), reason="needs /usr/bin/chromium")
def test_recording_plays_in_a_browser_without_errors(served, session):
    pytest.importorskip("playwright.sync_api")
    from PIL import Image

    _, _, url = served
    errors: list[str] = []
    with chromium() as browser:
        page = browser.new_page(viewport={"width": 1100, "height": 700})
        page.on("console", lambda msg: msg.type == "error" and errors.append(msg.text))
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        page.goto(url + "/", wait_until="domcontentloaded", timeout=30_000)  # the player beside the report
        page.frame_locator("#report").get_by_text("Branch 0").first.wait_for(timeout=30_000)
        player = page.frame(name="player")
        assert player is not None and player.url.endswith("/viser.html?playbackPath=recording.viser")
        player.wait_for_selector("canvas", timeout=60_000)
        clock = player.locator("input").first  # the player's time (s): one step per second
        player.wait_for_function("el => parseFloat(el.value) >= 1.5", arg=clock.element_handle(), timeout=60_000)
        box = player.locator("canvas").first.bounding_box()
        deadline, spread = time.monotonic() + 30, 0.0  # a loaded machine draws the meshes a little later
        while spread <= 10.0 and time.monotonic() < deadline:
            img = np.asarray(Image.open(io.BytesIO(page.screenshot())).convert("RGB")).astype(float)
            spread = img[
                int(box["y"]) : int(box["y"] + box["height"]), int(box["x"]) : int(box["x"] + box["width"])
            ].std()
    assert errors == []
    assert spread > 10.0, "the player drew a blank canvas"
