"""--image-policy: images at the size the provider uses, an encoding that fits its limits, never a
request the provider must refuse for size; the published token formulas behind the estimates."""

from __future__ import annotations

import base64
import io
import json

import numpy as np
import pytest
from PIL import Image

from openai_server import Reply
from provider_servers import AnthropicServer, GeminiServer, OpenAIChatServer
from scripted_agent import YES
from vlmpose_core.agents.image_policy import FAMILIES, Limits, ImageRule, prepare_images, rule_for, target_size
from vlmpose_core.agents.vlm import LiteLLMAgent
from vlmpose_core.cli.main import main as cli_main
from vlmpose_core.engine.agent import AgentRequest, ImageInput, WorldState
from vlmpose_core.engine.answers import AnswerLimits
from vlmpose_core.errors import StepError, VlmposeError
from vlmpose_core.geometry.frame import WorldFrame
from command_lines import MUG_BY_PLATE, run_argv


def _sizes(server, request) -> list[tuple[int, int]]:
    return [Image.open(io.BytesIO(base64.b64decode(d))).size for _, d in server.images_sent(request)]


@pytest.mark.parametrize("policy,side", [("auto", 768), ("original", 1024)])
def test_run_sends_openai_views_at_the_size_openai_uses(policy, side, kitchen_path, tmp_path, monkeypatch):
    """gpt-4o scales a 1024 px view to 768 px on its short side: auto sends 768, original 1024."""
    monkeypatch.setenv("FAKE_OPENAI_KEY", "test-key")
    with OpenAIChatServer(Reply(json.dumps(YES))) as server:
        code = cli_main(
            run_argv(
                kitchen_path,
                "put the mug left of the plate",
                tmp_path / "out",
                "--model",
                "openai/gpt-4o",
                "--api-base",
                server.url,
                "--api-key-env",
                "FAKE_OPENAI_KEY",
                *MUG_BY_PLATE,
                "--views",
                "2",
                "--size",
                "1024",
                "--image-policy",
                policy,
            )
        )
        assert server.violations == []
        (request,) = server.requests
        assert _sizes(server, request) == [(side, side)] * 2
    assert code == 0
    step = json.loads((tmp_path / "out" / "steps.jsonl").read_text().splitlines()[-1])
    (attempt,) = step["attempts"]
    assert attempt["image_tokens"] == 2 * 765  # 85 + 170 x 4 tiles per view either way: the same estimate
    assert attempt["image_bytes"] == sum(len(d) for _, d in server.images_sent(request))


def _noise(n: int, side: int) -> list[np.ndarray]:
    """Images PNG cannot compress (about 4.2 MB of base64 each at 1024 px)."""
    rng = np.random.default_rng(7)
    return [rng.integers(0, 256, (side, side, 3), dtype=np.uint8) for _ in range(n)]


def _request(images: list[np.ndarray]) -> AgentRequest:
    state = WorldState(scene=None, frame=WorldFrame.y_up(), instruction="x", poses={})
    return AgentRequest(
        kind="evaluator",
        system="You evaluate scenes.",
        user="Is it done?",
        images=tuple(ImageInput(im, number=i + 1) for i, im in enumerate(images)),
        memory=(),
        limits=AnswerLimits(n_images=len(images)),
        state=state,
    )


GOOD = '{"Faithfulness": "Yes", "Image number": 1, "Reasoning": "done"}'


def test_auto_uses_jpeg_where_png_would_break_geminis_20_mb(monkeypatch):
    monkeypatch.setenv("FAKE_GEMINI_KEY", "test-key")
    request = _request(_noise(5, 1024))  # 5 x 4.2 MB of PNG: over Gemini's 20 MB inline request limit
    with GeminiServer(Reply(GOOD)) as server:
        agent = LiteLLMAgent("gemini/gemini-2.5-flash", api_base=server.url, api_key_env="FAKE_GEMINI_KEY")
        reply = agent.answer(request)
        assert server.violations == []
        media = [m for m, _ in server.images_sent(server.requests[0])]
        assert "image/jpeg" in media and "image/png" in media  # only as many as needed went to JPEG
        assert len(server.requests[0].body) < 20 * 1024 * 1024
    assert reply.attempts[0].image_bytes == sum(len(d) for _, d in server.images_sent(server.requests[0]))

    with GeminiServer(Reply(GOOD)) as server:
        agent = LiteLLMAgent(
            "gemini/gemini-2.5-flash", api_base=server.url, api_key_env="FAKE_GEMINI_KEY", image_policy="original"
        )
        with pytest.raises(StepError) as err:
            agent.answer(request)
        assert server.requests == []  # refused before sending, not by the provider
    line = str(err.value)
    assert "\n" not in line and "20 MB per request" in line and "`image_policy` auto" in line


def test_a_reask_that_would_break_geminis_20_mb_is_not_sent(monkeypatch):
    """The first request fits with 100 bytes to spare; the re-ask adds the 64 k-character bad answer."""
    import dataclasses

    from vlmpose_core.agents.image_policy import MB, TEXT_MARGIN_BYTES

    monkeypatch.setenv("FAKE_GEMINI_KEY", "test-key")
    images = _noise(1, 1024)
    sent = sum(len(p.url) for p in prepare_images(images, rule_for("gemini/gemini-2.5-flash"), policy="original"))
    request = _request(images)
    room = 20 * MB - TEXT_MARGIN_BYTES - sent - len(request.system) - 100
    request = dataclasses.replace(request, user=request.user.ljust(room, "."))
    with GeminiServer(Reply("x" * 70_000), Reply(GOOD)) as server:
        agent = LiteLLMAgent(
            "gemini/gemini-2.5-flash", api_base=server.url, api_key_env="FAKE_GEMINI_KEY", image_policy="original"
        )
        with pytest.raises(StepError) as err:
            agent.answer(request)
        assert len(server.requests) == 1 and server.violations == []  # the re-ask was never sent
    line = str(err.value)
    assert "\n" not in line and "re-ask" in line and "20 MB per request" in line and "Gemini" in line
    assert len(err.value.attempts) == 1 and err.value.attempts[0].error  # the bad answer is kept


def test_auto_scales_claude_images_to_the_1568_px_and_1600_token_limit(monkeypatch):
    monkeypatch.setenv("FAKE_ANTHROPIC_KEY", "test-key")
    request = _request([np.full((1200, 1800, 3), 90, np.uint8)])
    with AnthropicServer(Reply(GOOD)) as server:
        agent = LiteLLMAgent("anthropic/claude-sonnet-4-5", api_base=server.url, api_key_env="FAKE_ANTHROPIC_KEY")
        reply = agent.answer(request)
        assert server.violations == []
        ((w, h),) = _sizes(server, server.requests[0])
    assert w <= 1568 and w * h / 750 <= 1600 and abs(w / h - 1.5) < 0.01
    assert reply.attempts[0].image_tokens == pytest.approx(1600, abs=5)


def test_more_images_than_the_provider_takes_is_one_line_and_nothing_is_sent(monkeypatch):
    monkeypatch.setenv("FAKE_ANTHROPIC_KEY", "test-key")
    with AnthropicServer(Reply(GOOD)) as server:
        agent = LiteLLMAgent("anthropic/claude-sonnet-4-5", api_base=server.url, api_key_env="FAKE_ANTHROPIC_KEY")
        with pytest.raises(StepError, match=r"101 images in one request, over Anthropic's 100 .*`max_images`"):
            agent.answer(_request([np.zeros((8, 8, 3), np.uint8)] * 101))
        assert server.requests == []


def test_when_even_the_smallest_jpeg_does_not_fit_the_line_says_so():
    tight = ImageRule(Limits("Tiny", "https://example.invalid/limits", max_request_bytes=200_000), FAMILIES[0][1])
    with pytest.raises(VlmposeError) as err:
        prepare_images(_noise(4, 256), tight, model="test/model")
    line = str(err.value)
    assert "even as JPEG quality 60" in line and "Tiny" in line and "https://example.invalid/limits" in line
    assert len(prepare_images(_noise(1, 256), tight)) == 1  # one image fits (as JPEG)


# The providers' own worked examples (each page cited in image_policy.py).
@pytest.mark.parametrize(
    "model,api_base,local,limits",
    [
        ("hosted_vllm/Qwen/Qwen2.5-VL-7B-Instruct", "http://127.0.0.1:8000/v1", True, "the OpenAI-compatible server"),
        ("hosted_vllm/Qwen/Qwen2.5-VL-7B-Instruct", None, True, "the OpenAI-compatible server"),
        ("openai/Qwen/Qwen2.5-VL-7B-Instruct", "http://127.0.0.1:8000/v1", True, "the OpenAI-compatible server"),
        ("openai/gpt-4o", "http://127.0.0.1:4000", True, "OpenAI"),  # OpenAI behind a proxy: OpenAI's limits
        ("openai/gpt-4o", None, False, "OpenAI"),
        ("gpt-5.2", "http://127.0.0.1:4000", False, "OpenAI"),
        ("ollama_chat/qwen2.5vl:7b", None, True, "Ollama"),
        ("anthropic/claude-sonnet-4-5", "http://127.0.0.1:4000", False, "Anthropic"),
    ],
)
def test_one_answer_to_is_this_a_local_server(model, api_base, local, limits, capsys):
    from vlmpose_core.agents.local_server import is_local_server

    assert is_local_server(model, api_base) is local
    assert rule_for(model, api_base).limits.provider == limits
    argv = ["doctor", "--model", model, "--timeout", "0.2"] + (
        ["--api-base", "http://127.0.0.1:9/v1"] if api_base else []
    )
    cli_main(argv)  # doctor's structured-output row follows the same answer
    row = next(line for line in capsys.readouterr().out.splitlines() if "structured output" in line)
    assert ("local server" in row) is local


def test_families_served_only_by_their_vendor_say_so():
    vendors = {f.name.split()[0]: f.vendor for _, f in FAMILIES}
    assert vendors["OpenAI"] == "openai" and vendors["Claude"] == "anthropic" and vendors["Gemini"] == "gemini"
    assert vendors["Qwen2.5-VL"] is None and vendors["InternVL"] is None


@pytest.mark.parametrize(
    "model,size,tokens",
    [
        ("gpt-4o", (1024, 1024), 765),  # 768x768: 4 tiles -> 85 + 170 x 4
        ("gpt-4o", (2048, 4096), 1105),  # 768x1536: 6 tiles -> 85 + 170 x 6
        ("gpt-4.1-mini", (1024, 1024), 1658),  # 32 x 32 = 1024 patches x 1.62
        ("gpt-4.1-mini", (1800, 2400), 2352),  # scaled to 1056x1408: 33 x 44 = 1452 patches x 1.62
        ("anthropic/claude-sonnet-4-5", (1092, 1092), 1590),  # the vision page's 1:1 row
        ("gemini/gemini-2.5-flash", (384, 384), 258),
    ],
)
def test_token_estimates_match_the_published_examples(model, size, tokens):
    assert rule_for(model).family.tokens(*size) == tokens


@pytest.mark.parametrize(
    "model",
    [
        "gpt-5.2",
        "gpt-4o",
        "gpt-4.1-mini",
        "o3",
        "anthropic/claude-sonnet-4-5",
        "gemini/gemini-2.5-flash",
        "hosted_vllm/Qwen/Qwen2.5-VL-7B-Instruct",
        "hosted_vllm/OpenGVLab/InternVL3-8B",
    ],
)
@pytest.mark.parametrize("size", [(1024, 1024), (1920, 1080), (640, 480), (3000, 2000)])
def test_auto_never_raises_a_token_estimate_or_enlarges(model, size):
    rule = rule_for(model)
    w, h = target_size(*size, rule, "auto", None)
    assert w <= size[0] and h <= size[1]
    assert rule.family.tokens(w, h) <= rule.family.tokens(*size)


def test_run_names_the_flags_to_change_when_a_request_has_more_images_than_the_provider_takes(
    kitchen_path, tmp_path, monkeypatch, capsys
):
    """The agent's refusal names the settings (`views`, `max_images`); `vlmpose run` says them as its flags."""
    monkeypatch.setenv("FAKE_ANTHROPIC_KEY", "test-key")
    with AnthropicServer(Reply(GOOD)) as server:
        code = cli_main(
            run_argv(
                kitchen_path,
                "put the mug left of the plate",
                tmp_path / "out",
                "--model",
                "anthropic/claude-sonnet-4-5",
                "--api-base",
                server.url,
                "--api-key-env",
                "FAKE_ANTHROPIC_KEY",
                *MUG_BY_PLATE,
                "--views",
                "101",
                "--size",
                "32",
            )
        )
        assert server.requests == []
    assert code == 1
    err = capsys.readouterr().err.strip().splitlines()
    said = [line for line in err if "over Anthropic's 100" in line]
    assert said and all("lower --views or set --max-images" in line and "`" not in line for line in said), err
    assert err[-1].startswith("vlmpose run: error: ") and "Traceback" not in "\n".join(err)
