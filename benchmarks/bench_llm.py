"""litellm overhead per VLM call against the loopback OpenAI server (target: <= 50 ms).

Ten 1024x1024 PNG images (a noise-free synthetic render: shaded floor, gradient sky and
a few lit shapes) go in one evaluator request. Timed, median of N calls each:

- raw: ``http.client`` POST of the exact JSON body litellm sent, keep-alive connection;
- litellm: ``LiteLLMAgent`` transport (``litellm.completion`` plus vlmpose's retry and
  usage/cost handling) with the images already encoded;
- answer (for information): the whole ``LiteLLMAgent.answer`` incl. encoding the images.

Usage: ``python benchmarks/bench_llm.py [--calls 20] [--size 1024] [--images 10] [--render [SCENE]] [--grain G]``
(``--render`` uses the project's renderer on a sample scene instead of the synthetic image.)
"""

from __future__ import annotations

import argparse
import http.client
import statistics
import sys
import time
from pathlib import Path
from urllib.parse import urlparse

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from openai_server import OpenAIServer, Reply  # noqa: E402

TARGET_MS = 50.0
ANSWER = '{"Faithfulness": "No", "Image number": 3, "Reasoning": "the mug is still left of the plate"}'


def synthetic_render(size: int, seed: int) -> np.ndarray:
    """(size, size, 3) uint8: a smooth, noise-free scene-like image (floor, sky, shaded discs)."""
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    img = np.empty((size, size, 3), np.float32)
    sky = yy < 0.55
    img[sky] = np.stack([0.55 + 0.3 * yy[sky], 0.65 + 0.25 * yy[sky], 0.85 + 0 * yy[sky]], -1)
    floor = ~sky
    check = ((xx * 8).astype(int) + (yy * 8).astype(int) + seed) % 2
    shade = 0.55 + 0.1 * check[floor] - 0.2 * (yy[floor] - 0.55)
    img[floor] = np.stack([shade, shade * 0.95, shade * 0.9], -1)
    for k, (cx, cy, r, col) in enumerate(
        [(0.35, 0.6, 0.12, (0.8, 0.2, 0.2)), (0.65, 0.62, 0.09, (0.2, 0.5, 0.8)), (0.5, 0.45, 0.07, (0.9, 0.8, 0.3))]
    ):
        cx += 0.03 * np.sin(seed + k)
        d = ((xx - cx) ** 2 + (yy - cy) ** 2) / r**2
        disc = d < 1
        light = np.clip(1.1 - 0.6 * d[disc] - 0.4 * (yy[disc] - cy) / r, 0.2, 1.0)
        img[disc] = np.asarray(col, np.float32) * light[:, None]
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def real_renders(scene_name: str, n: int, size: int) -> list[np.ndarray]:
    """``n`` orbit views of a sample scene from the project's renderer, (size, size, 3) uint8 each."""
    from vlmpose_core.scene.io import load_scene, sample_scene_path
    from vlmpose_core.render.framing import orbit_cameras
    from vlmpose_core.render.renderer import Renderer

    scene = load_scene(sample_scene_path(scene_name))
    return [v.rgb for v in Renderer(scene).render(orbit_cameras(scene, n_views=n, size=size))]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=20)
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--images", type=int, default=10)
    ap.add_argument(
        "--render",
        metavar="SCENE",
        nargs="?",
        const="kitchen",
        default=None,
        help="use real renders of a sample scene (default kitchen) instead of the synthetic image",
    )
    ap.add_argument(
        "--grain",
        type=float,
        default=0.0,
        help="add deterministic per-pixel grain of this many grey levels (bigger PNGs, like textured renders)",
    )
    args = ap.parse_args()

    from vlmpose_core.engine.agent import AgentRequest, ImageInput, WorldState
    from vlmpose_core.agents.vlm import LiteLLMAgent, litellm_module
    from vlmpose_core.engine.answers import AnswerLimits
    from vlmpose_core.geometry.frame import WorldFrame

    rng = np.random.default_rng(0)
    source = "synthetic"
    pictures = [synthetic_render(args.size, i) for i in range(args.images)]
    if args.render:
        pictures, source = real_renders(args.render, args.images, args.size), f"renders of {args.render}"
    if args.grain:
        grain = rng.normal(0, args.grain, pictures[0].shape)
        pictures = [np.clip(p + grain, 0, 255).astype(np.uint8) for p in pictures]
    images = tuple(ImageInput(p, i + 1) for i, p in enumerate(pictures))
    state = WorldState(scene=None, frame=WorldFrame.y_up(), instruction="put the mug right of the plate", poses={})
    request = AgentRequest(
        kind="evaluator",
        system="You judge 3D scenes.",
        user="Instruction: put the mug right of the plate. Is the scene faithful?",
        images=images,
        memory=(),
        limits=AnswerLimits(n_images=args.images),
        state=state,
    )
    t0 = time.perf_counter()
    litellm_module()
    import_s = time.perf_counter() - t0

    with OpenAIServer(default=Reply(ANSWER, usage=(9000, 40))) as server:
        agent = LiteLLMAgent("openai/bench-vlm", api_base=server.url, max_retries=0)
        t0 = time.perf_counter()
        messages, _ = agent.build_messages(request)
        encode_s = time.perf_counter() - t0
        agent._call(messages, None)  # warm: client created, connection open
        body = server.chat_requests[-1].body
        headers = {
            k: v
            for k, v in server.chat_requests[-1].headers.items()
            if k in ("content-type", "authorization", "accept")
        }
        url = urlparse(server.url)
        conn = http.client.HTTPConnection(url.hostname, url.port, timeout=30)

        def raw_post() -> None:
            conn.request("POST", url.path + "/chat/completions", body=body, headers=headers)
            resp = conn.getresponse()
            data = resp.read()
            if resp.status != 200 or b"Faithfulness" not in data:
                raise SystemExit(f"raw post failed: HTTP {resp.status}")

        def via_litellm() -> None:
            if "Faithfulness" not in agent._call(messages, None).text:
                raise SystemExit("litellm call failed")

        raw, lite, full = [], [], []
        for _ in range(3):
            raw_post(), via_litellm()
        for _ in range(args.calls):  # interleaved so drift hits both alike
            t = time.perf_counter()
            raw_post()
            raw.append(time.perf_counter() - t)  # noqa: E702
            t = time.perf_counter()
            via_litellm()
            lite.append(time.perf_counter() - t)  # noqa: E702
        for _ in range(max(3, args.calls // 4)):
            t = time.perf_counter()
            agent.answer(request)
            full.append(time.perf_counter() - t)  # noqa: E702
        conn.close()

    raw_ms, lite_ms = statistics.median(raw) * 1e3, statistics.median(lite) * 1e3
    diff = lite_ms - raw_ms
    print(
        f"request body: {len(body) / 1e6:.1f} MB ({args.images} PNG images of {args.size}^2, {source}), "
        f"image encoding {encode_s * 1e3:.0f} ms, litellm import {import_s:.1f} s"
    )
    print(f"raw HTTP post     median of {args.calls}: {raw_ms:8.1f} ms")
    print(f"litellm (agent)   median of {args.calls}: {lite_ms:8.1f} ms")
    print(f"full answer()     median of {len(full)}: {statistics.median(full) * 1e3:8.1f} ms (incl. encoding)")
    verdict = "OK" if diff <= TARGET_MS else "OVER TARGET"
    print(
        f"litellm overhead: {diff:.1f} ms (target <= {TARGET_MS:.0f} ms, {diff / TARGET_MS:.2f}x of target) {verdict}"
    )


if __name__ == "__main__":
    main()
