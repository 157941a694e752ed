"""Bytes per evaluator call and estimated image tokens, --image-policy original vs auto, per provider.

One evaluator request of 10 views at 1024 px (real renders of sample_scenes/kitchen.glb from the
project's renderer) goes through ``LiteLLMAgent.answer`` to each provider's loopback emulation
(tests/provider_servers.py); the bytes are the HTTP request body the server received (median
over ``--calls`` calls; the encoding is deterministic, so they agree), the tokens are the
provider's published estimate (vlmpose_core/agents/image_policy.py) that the call recorded.
Target: no provider's token estimate rises under auto (the script exits 1 if one does).

``--grain G`` adds deterministic per-pixel grain of G grey levels (textured scenes: PNGs of several
MB each); an original request the provider must refuse is not sent and shows as ``refused``.

Usage: ``python benchmarks/bench_image_policy.py [--views 10] [--size 1024] [--calls 3] [--grain G]``
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from openai_server import Reply  # noqa: E402
from provider_servers import AnthropicServer, GeminiServer, OllamaServer, OpenAIChatServer, VLLMServer  # noqa: E402

ANSWER = '{"Faithfulness": "No", "Image number": 3, "Reasoning": "the mug is still left of the plate"}'
PROVIDERS = (  # (litellm model, server)
    ("openai/gpt-5.2", OpenAIChatServer),
    ("openai/gpt-4o", OpenAIChatServer),
    ("openai/gpt-4.1-mini", OpenAIChatServer),
    ("anthropic/claude-sonnet-4-5", AnthropicServer),
    ("gemini/gemini-2.5-flash", GeminiServer),
    ("ollama_chat/qwen2.5vl:7b", OllamaServer),
    ("hosted_vllm/OpenGVLab/InternVL3-8B", VLLMServer),
)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=10)
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--calls", type=int, default=3)
    ap.add_argument("--grain", type=float, default=0.0, help="per-pixel grain in grey levels (textured renders)")
    args = ap.parse_args()

    from bench_llm import real_renders
    from vlmpose_core.agents.vlm import LiteLLMAgent
    from vlmpose_core.engine.agent import AgentRequest, ImageInput, WorldState
    from vlmpose_core.engine.answers import AnswerLimits
    from vlmpose_core.geometry.frame import WorldFrame

    import numpy as np

    from vlmpose_core.errors import StepError

    pictures = real_renders("kitchen", args.views, args.size)
    if args.grain:
        grain = np.random.default_rng(0).normal(0, args.grain, pictures[0].shape)
        pictures = [np.clip(p + grain, 0, 255).astype(np.uint8) for p in pictures]
    state = WorldState(scene=None, frame=WorldFrame.y_up(), instruction="put the mug right of the plate", poses={})
    request = AgentRequest(
        kind="evaluator",
        system="You judge 3D scenes.",
        user="Is the scene faithful?",
        images=tuple(ImageInput(p, i + 1) for i, p in enumerate(pictures)),
        memory=(),
        limits=AnswerLimits(n_images=args.views),
        state=state,
    )
    os.environ.setdefault("BENCH_FAKE_KEY", "bench-key")
    print(
        f"{args.views} views of kitchen.glb at {args.size} px per evaluator call"
        f"{f', grain {args.grain:g}' if args.grain else ''}, median of {args.calls} calls"
    )
    print(
        f"{'model':38s} {'original MB':>11s} {'auto MB':>8s} {'bytes x':>8s} {'orig tok':>9s} {'auto tok':>9s}"
        f" {'auto s':>7s}  sent as (auto)"
    )
    risen = []
    for model, server_class in PROVIDERS:
        row = {}
        for policy in ("original", "auto"):
            kwargs = {"served": model.split("/", 1)[1]} if server_class is VLLMServer else {}
            with server_class(default=Reply(ANSWER, usage=(9000, 40)), **kwargs) as server:
                agent = LiteLLMAgent(
                    model, api_base=server.url, api_key_env="BENCH_FAKE_KEY", max_retries=0, image_policy=policy
                )
                seconds = []
                try:
                    for _ in range(args.calls):
                        t0 = time.perf_counter()
                        reply = agent.answer(request)
                        seconds.append(time.perf_counter() - t0)
                except StepError as exc:  # refused before sending: the provider would have rejected it
                    if server.requests:
                        raise
                    row[policy] = None
                    refusal = str(exc)
                    continue
                if server.violations:
                    raise SystemExit(f"{model} {policy}: the server refused: {server.violations[0]}")
                calls = [r for r in server.requests if r.method == "POST" and server.side_answer(r) is None]
                sizes = {_size(d) for _, d in server.images_sent(calls[-1])}
                media = {m.split("/")[-1] for m, _ in server.images_sent(calls[-1])}
                row[policy] = (
                    statistics.median(len(r.body) for r in calls),
                    reply.attempts[-1].image_tokens,
                    statistics.median(seconds),
                    sizes,
                    media,
                )
        if row["auto"] is None:
            raise SystemExit(f"{model} auto: {refusal}")
        ab, at, asec, sizes, media = row["auto"]
        if row["original"]:
            ob, ot = row["original"][:2]
        else:  # refused: the estimate had it been sent
            each = agent.image_rule.family.tokens(args.size, args.size)
            ob, ot = None, None if each is None else each * args.views
        if ot is not None and at is not None and at > ot:
            risen.append(model)
        shown = ", ".join(f"{w}x{h}" for w, h in sorted(sizes)) + " " + "/".join(sorted(media))
        original = f"{ob / 1e6:11.2f}" if ob else f"{'refused':>11s}"
        ratio = f"{ab / ob:8.2f}" if ob else f"{'-':>8s}"
        print(f"{model:38s} {original} {ab / 1e6:8.2f} {ratio} {_tok(ot):>9s} {_tok(at):>9s} {asec:7.2f}  {shown}")
    if risen:
        print(f"OVER TARGET: the token estimate rose under auto for {', '.join(risen)}")
        return 1
    print("target met: no provider's token estimate rose under auto")
    return 0


def _size(data: str) -> tuple[int, int]:
    import base64
    import io

    from PIL import Image

    return Image.open(io.BytesIO(base64.b64decode(data))).size


def _tok(tokens: int | None) -> str:
    return "-" if tokens is None else str(tokens)


if __name__ == "__main__":
    sys.exit(main())
