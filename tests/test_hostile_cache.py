"""Hostile response-cache entries: one whose fields are not of their types is a miss, never an answer."""

from __future__ import annotations

import json

import pytest

from fault_table import hostile_case
from openai_server import Reply, openai_server  # noqa: F401 - fixture
from test_cache import GOOD_EVAL, make_request
from vlmpose_core.agents.vlm import LiteLLMAgent


@pytest.mark.parametrize("field, value", [("prompt_tokens", "lots"), ("completion_tokens", [40]), ("cost_usd", "free")])
def test_an_entry_with_a_field_of_the_wrong_type_is_asked_again(field, value, openai_server, tmp_path, record_property):
    hostile_case(
        record_property,
        "bounded input",
        f"a response-cache entry whose {field} is {value!r}: a miss, the "
        "model is asked again and the step records the server's counts",
    )
    openai_server.default = Reply(GOOD_EVAL, usage=(500, 40))
    LiteLLMAgent("openai/cached", api_base=openai_server.url, cache_dir=tmp_path).answer(make_request())
    (entry,) = tmp_path.rglob("*.json")
    data = json.loads(entry.read_text())
    entry.write_text(json.dumps({**data, field: value}))

    again = LiteLLMAgent("openai/cached", api_base=openai_server.url, cache_dir=tmp_path).answer(make_request())
    attempt = again.attempts[0]
    assert len(openai_server.chat_requests) == 2 and not attempt.cached
    assert (attempt.prompt_tokens, attempt.completion_tokens) == (500, 40)
