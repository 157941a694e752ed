"""The viewer's step details name, per model call, the image bytes sent and the provider's
image-token estimate (app/state.py ``EntryView.cost_line``), on the record of a real run against
the loopback OpenAI server: the first evaluator answer does not parse, so the step made two calls."""

from __future__ import annotations

import json

from openai_server import Reply
from provider_servers import OpenAIChatServer
from scripted_agent import YES
from vlmpose_core.cli.main import main as cli_main
from vlmpose_core.engine.records import StepRecord
from command_lines import MUG_BY_PLATE, run_argv


def test_step_details_show_each_calls_image_bytes_and_token_estimate(kitchen_path, tmp_path, monkeypatch):
    from vlmpose_viewer.state import EntryView

    monkeypatch.setenv("FAKE_OPENAI_KEY", "test-key-for-the-viewer")
    with OpenAIChatServer(Reply("no JSON here"), Reply(json.dumps(YES))) as server:
        code = cli_main(
            run_argv(
                kitchen_path,
                "put the mug to the left of the plate",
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
                "96",
                "--max-iterations",
                "1",
                "--retries",
                "0",
            )
        )
        sent = [sum(len(d) for _, d in server.images_sent(r)) for r in server.requests]
    assert code == 0 and len(sent) == 2
    lines = (tmp_path / "out" / "steps.jsonl").read_text().splitlines()
    record = StepRecord.from_json(next(json.loads(x) for x in lines if json.loads(x).get("event") == "step"))
    line = EntryView(record).cost_line()
    # gpt-4o: a 96 px view is one 512 px tile, 85 + 170 tokens; two views per call
    for i, n in enumerate(sent, 1):
        assert f"call {i}: images {n / 1e3:.1f} kB sent, ~510 image tokens" in line, line
