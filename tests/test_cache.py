"""The on-disk response cache, alone and behind LiteLLMAgent over real HTTP."""

from __future__ import annotations

import json

import numpy as np

from openai_server import Reply, openai_server  # noqa: F401 - fixture
from vlmpose_core.engine.agent import AgentRequest, ImageInput, WorldState
from vlmpose_core.agents.cache import CachedAnswer, ResponseCache
from vlmpose_core.agents.vlm import LiteLLMAgent
from vlmpose_core.engine.answers import AnswerLimits
from vlmpose_core.geometry.frame import WorldFrame

GOOD_EVAL = '{"Faithfulness": "Yes", "Image number": 1, "Reasoning": "the mug is right of the plate"}'


def make_request(instruction: str = "put the mug right of the plate", shade: int = 0) -> AgentRequest:
    pixels = np.full((32, 32, 3), shade, np.uint8)
    state = WorldState(scene=None, frame=WorldFrame.y_up(), instruction=instruction, poses={})
    return AgentRequest(
        kind="evaluator",
        system="Judge the scene.",
        user=f"Instruction: {instruction}",
        images=(ImageInput(pixels, 1), ImageInput(pixels + 1, 2)),
        memory=(),
        limits=AnswerLimits(n_images=2),
        state=state,
    )


def test_same_question_is_answered_from_disk_without_http(openai_server, tmp_path):
    openai_server.script(Reply(GOOD_EVAL, usage=(500, 40)))
    first = LiteLLMAgent("openai/cached", api_base=openai_server.url, cache_dir=tmp_path).answer(make_request())
    assert not first.attempts[0].cached and len(openai_server.chat_requests) == 1

    # a new agent (a re-run of the session) with the same cache: no request at all
    again = LiteLLMAgent("openai/cached", api_base=openai_server.url, cache_dir=tmp_path).answer(make_request())
    assert len(openai_server.chat_requests) == 1
    att = again.attempts[0]
    assert att.cached and att.cost_usd == 0.0 and (att.prompt_tokens, att.completion_tokens) == (500, 40)
    assert again.answer == first.answer and again.raw == GOOD_EVAL


def test_different_model_text_or_image_is_a_miss(openai_server, tmp_path):
    openai_server.default = Reply(GOOD_EVAL)
    LiteLLMAgent("openai/a", api_base=openai_server.url, cache_dir=tmp_path).answer(make_request())
    LiteLLMAgent("openai/b", api_base=openai_server.url, cache_dir=tmp_path).answer(make_request())
    LiteLLMAgent("openai/a", api_base=openai_server.url, cache_dir=tmp_path).answer(make_request("put it left"))
    LiteLLMAgent("openai/a", api_base=openai_server.url, cache_dir=tmp_path).answer(make_request(shade=9))
    assert len(openai_server.chat_requests) == 4 and len(ResponseCache(tmp_path)) == 4


def test_reasks_replay_from_the_cache(openai_server, tmp_path):
    openai_server.script(Reply("not json"), Reply(GOOD_EVAL))
    first = LiteLLMAgent("openai/x", api_base=openai_server.url, cache_dir=tmp_path).answer(make_request())
    again = LiteLLMAgent("openai/x", api_base=openai_server.url, cache_dir=tmp_path).answer(make_request())
    assert len(openai_server.chat_requests) == 2
    assert [a.raw for a in again.attempts] == [a.raw for a in first.attempts] == ["not json", GOOD_EVAL]
    assert [a.cached for a in again.attempts] == [True, True]


def test_entries_are_small_json_and_corrupt_ones_are_misses(tmp_path):
    cache = ResponseCache(tmp_path / "c")
    messages = [{"role": "user", "content": [{"type": "text", "text": "hi"}]}]
    key = cache.key("gpt-5.2", messages, response_format=None)
    assert key == cache.key("gpt-5.2", json.loads(json.dumps(messages)))  # stable, None options ignored
    assert key != cache.key("gpt-5.2", messages, reasoning_effort="low")
    assert cache.get(key) is None
    path = cache.put(key, CachedAnswer(raw="{}", model="gpt-5.2", prompt_tokens=3))
    stored = json.loads(path.read_text())
    assert stored["raw"] == "{}" and "messages" not in stored and stored["created"] > 0
    assert cache.get(key).prompt_tokens == 3
    path.write_text("{truncated")
    assert cache.get(key) is None
