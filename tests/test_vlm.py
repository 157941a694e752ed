"""LiteLLMAgent over real HTTP: the real litellm path against the loopback OpenAI server."""

from __future__ import annotations

import base64
import io
import json
import logging
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from openai_server import OpenAIServer, Reply, openai_server  # noqa: F401 - fixture
from vlmpose_core.engine.agent import AgentRequest, ImageInput, MemoryTurn, WorldState
from vlmpose_core.agents.vlm import LiteLLMAgent
from vlmpose_core.engine.answers import AnswerLimits, Evaluation, Proposal
from vlmpose_core.errors import StepError, VlmposeError
from vlmpose_core.geometry.frame import WorldFrame
from command_lines import MUG_BY_PLATE, SMALL_VIEWS, run_argv

GOOD_EVAL = '{"Faithfulness": "No", "Image number": 2, "Reasoning": "the mug is left of the plate"}'
GOOD_PROPOSAL = (
    '{"Target object": "mug", "Reasoning": "move right", "Translation": [1.0, 0, 0],'
    ' "Dominant rotation axis": "y", "Angle": 15}'
)
FAKE_KEY = "sk-test-DO-NOT-LEAK-4242424242"


def picture(seed: int, h: int = 48, w: int = 64) -> np.ndarray:
    """A small noise-free synthetic image: a colour gradient with a seed-dependent block."""
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = np.linspace(0, 255, w, dtype=np.uint8)[None, :]
    img[..., 1] = np.linspace(0, 255, h, dtype=np.uint8)[:, None]
    img[seed % h : seed % h + 8, 4:20, 2] = 255
    return img


def make_request(
    kind: str = "evaluator",
    *,
    n_images: int = 3,
    user: str = "Instruction: put the mug right of the plate.",
    memory: tuple[MemoryTurn, ...] = (),
    size: tuple[int, int] = (48, 64),
) -> AgentRequest:
    images = tuple(ImageInput(picture(i, *size), number=i + 1) for i in range(n_images))
    state = WorldState(scene=None, frame=WorldFrame.y_up(), instruction="put the mug right of the plate", poses={})
    return AgentRequest(
        kind=kind,
        system="You are an evaluator of 3D scenes.",
        user=user,
        images=images,
        memory=memory,
        limits=AnswerLimits(n_images=n_images),
        state=state,
    )


def agent_for(server: OpenAIServer, **options) -> LiteLLMAgent:
    options.setdefault("retry_base_seconds", 0.05)
    return LiteLLMAgent("openai/test-vlm", api_base=server.url, **options)


def test_request_carries_prompt_images_memory_and_key(openai_server, monkeypatch):
    monkeypatch.setenv("VLMPOSE_TEST_KEY", FAKE_KEY)
    openai_server.script(Reply(GOOD_EVAL, usage=(321, 45)))
    memory = (
        MemoryTurn("evaluator", "Not faithful: the mug is behind the plate."),
        MemoryTurn("proposer", "Moved the mug 1 unit front."),
    )
    reply = agent_for(openai_server, api_key_env="VLMPOSE_TEST_KEY").answer(make_request(memory=memory))

    assert isinstance(reply.answer, Evaluation) and reply.answer.image_number == 2 and not reply.answer.faithful
    assert reply.model == "openai/test-vlm" and len(reply.attempts) == 1
    att = reply.attempts[0]
    assert (att.prompt_tokens, att.completion_tokens, att.error, att.retries) == (321, 45, None, 0)
    assert att.cost_usd is None  # a model litellm has no price for

    (req,) = openai_server.chat_requests
    assert req.headers["authorization"] == f"Bearer {FAKE_KEY}"
    msgs = req.messages
    assert msgs[0] == {"role": "system", "content": "You are an evaluator of 3D scenes."}
    parts = msgs[1]["content"]
    assert [p["type"] for p in parts] == ["text", "image_url", "image_url", "image_url"]
    text = parts[0]["text"]
    assert "Instruction: put the mug right of the plate." in text
    assert "the mug is behind the plate" in text and "Moved the mug 1 unit front" in text
    assert text.index("Moved the mug") < text.index("Instruction:")  # memory comes before the question
    urls = req.images()
    assert len(urls) == 3 and all(u.startswith("data:image/png;base64,") for u in urls)
    decoded = np.asarray(Image.open(io.BytesIO(base64.b64decode(urls[1].split(",", 1)[1]))))
    assert np.array_equal(decoded, picture(1))  # PNG is lossless: the very pixels


def test_jpeg_downscale_and_image_cap(openai_server):
    openai_server.script(
        Reply('{"Faithfulness": "Yes", "Image number": 10, "Reasoning": "ok"}'),
        Reply('{"Faithfulness": "Yes", "Image number": 5, "Reasoning": "ok"}'),
        Reply('{"Faithfulness": "Yes", "Image number": 4, "Reasoning": "ok"}'),
    )
    agent = agent_for(openai_server, image_format="jpeg", jpeg_quality=70, max_image_side=32, max_images=4)
    reply = agent.answer(make_request(n_images=10, size=(48, 64)))

    first = openai_server.chat_requests[0]
    urls = first.images()
    assert len(urls) == 4 and all(u.startswith("data:image/jpeg;base64,") for u in urls)
    im = Image.open(io.BytesIO(base64.b64decode(urls[0].split(",", 1)[1])))
    assert im.format == "JPEG" and im.size == (32, 24)
    text = first.texts()[1]
    assert "Only images 1, 4, 7, 10 are attached" in text and "images 2, 3, 5, 6, 8, 9 were left out" in text
    # image 10 was attached: accepted
    assert reply.answer.image_number == 10 and len(reply.attempts) == 1
    # an answer naming a left-out image is re-asked
    reply = agent.answer(make_request(n_images=10))
    assert reply.answer.image_number == 4 and len(reply.attempts) == 2
    second = openai_server.chat_requests[-1]
    assert "was not attached to this request; choose one of the attached images 1, 4, 7, 10" in second.texts()[-1]
    openai_server.script(Reply('{"Faithfulness": "Yes", "Image number": 5, "Reasoning": "ok"}'))
    with pytest.raises(StepError) as info:
        agent_for(openai_server, max_images=4, max_reasks=0).answer(make_request(n_images=10))
    assert "gave no usable answer in 1 try" in str(info.value) and "5 was not attached" in str(info.value)


def test_missing_usage_is_recorded_as_unknown(openai_server):
    openai_server.script(Reply(GOOD_EVAL, usage=None))
    att = agent_for(openai_server).answer(make_request()).attempts[0]
    assert (att.prompt_tokens, att.completion_tokens, att.cost_usd) == (None, None, None)


@pytest.mark.parametrize(
    "raw",
    [
        "Here is my answer:\n```json\n" + GOOD_EVAL + "\n```\nHope this helps.",
        '{"faithfulness": "no", "image_number": 2, "reasoning": "x", "confidence": 0.9, "notes": []}',
        '{"FAITHFULNESS": "No", "Image-Number": "2", "Reasoning": "x"}',
    ],
)
def test_lenient_answers_parse_first_time(openai_server, raw):
    openai_server.script(Reply(raw))
    reply = agent_for(openai_server).answer(make_request())
    assert reply.answer.image_number == 2 and reply.answer.faithfulness == "No"
    assert len(openai_server.chat_requests) == 1 and reply.raw == raw


@pytest.mark.parametrize(
    "kind,bad,good,problem",
    [
        ("evaluator", "I think the scene looks fine.", GOOD_EVAL, "not a JSON object"),
        ("evaluator", '{"Faithfulness": "No", "Image number": 2, "Reas', GOOD_EVAL, "not a JSON object"),
        ("evaluator", '{"Faithfulness": "No", "Image number": 7, "Reasoning": "x"}', GOOD_EVAL, "out of range"),
        ("proposer", GOOD_PROPOSAL.replace("[1.0, 0, 0]", "[NaN, 0, 0]"), GOOD_PROPOSAL, "finite"),
        ("proposer", GOOD_PROPOSAL.replace('"y"', '"w"'), GOOD_PROPOSAL, "Dominant rotation axis"),
    ],
)
def test_bad_answer_is_reasked_with_the_error(openai_server, kind, bad, good, problem):
    openai_server.script(Reply(bad), Reply(good))
    reply = agent_for(openai_server).answer(make_request(kind, n_images=3 if kind == "evaluator" else 1))

    assert isinstance(reply.answer, Evaluation if kind == "evaluator" else Proposal)
    assert [a.error is None for a in reply.attempts] == [False, True]
    assert problem in reply.attempts[0].error and reply.attempts[0].raw == bad
    first, second = openai_server.chat_requests
    assert second.messages[:2] == first.messages  # same question, then the bad answer and the error
    assert second.messages[2] == {"role": "assistant", "content": bad}
    assert second.messages[3]["role"] == "user" and reply.attempts[0].error in second.messages[3]["content"]


def test_reask_limit_gives_a_one_line_step_error(openai_server):
    openai_server.script(*[Reply("no idea")] * 3)
    with pytest.raises(StepError) as info:
        agent_for(openai_server, max_reasks=2).answer(make_request())
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith("evaluator step failed: openai/test-vlm gave no usable answer in 3 tries")
    assert len(openai_server.chat_requests) == 3 and len(info.value.attempts) == 3
    assert all(a.error for a in info.value.attempts)


def retry_lines(caplog) -> list[tuple[str, str]]:
    """(level, message) of each retry the agent announced in this test ("...; retry 1/3 in 1.0 s"); the test
    sets ``caplog.set_level(logging.INFO, logger="vlmpose.vlm")``."""
    return [
        (r.levelname, r.getMessage())
        for r in caplog.get_records("call")
        if r.name == "vlmpose.vlm" and "; retry " in r.getMessage()
    ]


def retry_waits(caplog) -> list[float]:
    """Seconds the agent said it would wait before each retry (:func:`retry_lines`)."""
    return [float(line.rsplit(" in ", 1)[1].removesuffix(" s")) for _, line in retry_lines(caplog)]


def test_429_waits_for_retry_after_then_succeeds(openai_server, caplog):
    caplog.set_level(logging.INFO, logger="vlmpose.vlm")
    openai_server.script(Reply(status=429, retry_after=1), Reply(GOOD_EVAL))
    # a 5 s backoff base would show if Retry-After were ignored
    reply = agent_for(openai_server, retry_base_seconds=5.0).answer(make_request())
    first, second = openai_server.chat_requests
    ((level, line),) = retry_lines(caplog)
    assert level == "INFO" and line.endswith("retry 1/3 in 1.0 s")  # the wait the server asked for, said as such
    assert second.time - first.time >= 0.95  # and waited (a loaded machine only makes it longer)
    assert reply.attempts[0].retries == 1 and reply.attempts[0].seconds >= 0.95


def test_retry_after_is_capped(openai_server, caplog):
    caplog.set_level(logging.INFO, logger="vlmpose.vlm")
    openai_server.script(Reply(status=503, retry_after=3600), Reply(GOOD_EVAL))
    reply = agent_for(openai_server, max_retry_after=0.2).answer(make_request())
    assert len(openai_server.chat_requests) == 2 and reply.attempts[0].retries == 1
    ((level, line),) = retry_lines(caplog)
    assert level == "WARNING" and line.endswith("retry 1/3 in 0.2 s")  # capped, and the user is told


def test_500s_are_retried_with_backoff_then_succeed(openai_server):
    openai_server.script(Reply(status=500), Reply(status=502), Reply(GOOD_EVAL))
    reply = agent_for(openai_server, max_retries=3).answer(make_request())
    assert len(openai_server.chat_requests) == 3 and reply.attempts[0].retries == 2
    assert reply.answer.image_number == 2


def test_server_errors_exhaust_retries(openai_server):
    openai_server.default = Reply(status=500, content="overloaded")
    with pytest.raises(StepError) as info:
        agent_for(openai_server, max_retries=2).answer(make_request())
    assert len(openai_server.chat_requests) == 3
    assert (
        str(info.value)
        == "evaluator step failed: openai/test-vlm: server error (HTTP 500) after 3 attempts: overloaded"
    )
    (att,) = info.value.attempts
    assert att.retries == 2 and att.raw == "" and "HTTP 500" in att.error


def test_timeout_is_retried_then_a_step_error(openai_server):
    openai_server.default = Reply(GOOD_EVAL, delay=1.5)
    with pytest.raises(StepError) as info:
        agent_for(openai_server, timeout=0.3, max_retries=1).answer(make_request())
    assert "no answer within the 0.3 s timeout after 2 attempts" in str(info.value)
    assert len(openai_server.chat_requests) == 2


def test_auth_error_fails_at_once_and_never_shows_the_key(openai_server, monkeypatch, tmp_path, caplog, capfd):
    monkeypatch.setenv("VLMPOSE_TEST_KEY", FAKE_KEY)
    caplog.set_level(logging.DEBUG)
    # OpenAI-style 401 that echoes the key back
    openai_server.script(Reply(f"Incorrect API key provided: {FAKE_KEY}.", status=401))
    agent = agent_for(openai_server, api_key_env="VLMPOSE_TEST_KEY", cache_dir=tmp_path / "cache")
    with pytest.raises(StepError) as info:
        agent.answer(make_request())
    assert len(openai_server.chat_requests) == 1
    assert "refused the API key (HTTP 401)" in str(info.value) and "$VLMPOSE_TEST_KEY" in str(info.value)
    # a successful cached call, then look everywhere the key could have gone
    openai_server.script(Reply(GOOD_EVAL))
    reply = agent.answer(make_request())
    written = [p.read_text(errors="replace") for p in tmp_path.rglob("*") if p.is_file()]
    out, err = capfd.readouterr()
    texts = written + [
        str(info.value),
        caplog.text,
        out,
        err,
        repr(agent),
        repr(vars(agent)),
        json.dumps([a.__dict__ for a in info.value.attempts + reply.attempts]),
    ]
    assert written and not [t for t in texts if FAKE_KEY in t or "Bearer" in t]


def test_missing_key_variable_is_a_clear_error(monkeypatch):
    monkeypatch.delenv("VLMPOSE_UNSET_KEY", raising=False)
    with pytest.raises(VlmposeError, match="environment variable VLMPOSE_UNSET_KEY is not set"):
        LiteLLMAgent("gpt-5.2", api_key_env="VLMPOSE_UNSET_KEY")
    with pytest.raises(VlmposeError, match="looks like a key itself; pass the NAME"):
        LiteLLMAgent("gpt-5.2", api_key_env="sk-proj-abcdefghijklmnopqrstuvwxyz0123")
    with pytest.raises(VlmposeError, match="image format"):
        LiteLLMAgent("gpt-5.2", image_format="gif")


def test_connection_refused_is_retried_then_a_step_error():
    with OpenAIServer() as server:
        url = server.url  # the port is free again once the server is closed
    agent = LiteLLMAgent("openai/test-vlm", api_base=url, max_retries=1, retry_base_seconds=0.05)
    with pytest.raises(StepError, match="cannot connect to http://127.0.0.1:.* after 2 attempts"):
        agent.answer(make_request())


def test_structured_output_and_reasoning_effort(openai_server):
    # a model litellm knows to support JSON schema and reasoning effort, served by our server
    openai_server.script(Reply(GOOD_EVAL, usage=(1000, 100)))
    reply = LiteLLMAgent("gpt-5.2", api_base=openai_server.url, reasoning_effort="low").answer(make_request())
    body = openai_server.chat_requests[0].json
    assert body["response_format"]["type"] == "json_schema"
    assert "Faithfulness" in body["response_format"]["json_schema"]["schema"]["properties"]
    assert body["reasoning_effort"] == "low"
    assert reply.attempts[0].cost_usd is not None and reply.attempts[0].cost_usd > 0  # priced from the local map
    # openai/<name> on an api base: plain-text JSON unless asked
    openai_server.script(Reply(GOOD_EVAL), Reply(GOOD_EVAL))
    agent_for(openai_server).answer(make_request())
    assert "response_format" not in openai_server.chat_requests[1].json
    agent_for(openai_server, structured_output="on").answer(make_request())
    assert openai_server.chat_requests[2].json["response_format"]["json_schema"]["name"] == "evaluator"


def test_auto_structured_output_falls_back_when_rejected(openai_server):
    openai_server.script(Reply("response_format json_schema is not supported", status=400), Reply(GOOD_EVAL))
    reply = LiteLLMAgent("gpt-5.2", api_base=openai_server.url).answer(make_request())
    first, second = openai_server.chat_requests
    assert "response_format" in first.json and "response_format" not in second.json
    assert reply.answer.image_number == 2


OFFLINE_SCRIPT = textwrap.dedent("""
    import json, socket, sys
    contacted = []
    LOOPBACK = ("127.0.0.1", "localhost", "::1")
    real_getaddrinfo, real_connect = socket.getaddrinfo, socket.socket.connect
    def getaddrinfo(host, *a, **k):
        h = host.decode() if isinstance(host, bytes) else str(host)
        if h not in LOOPBACK:
            contacted.append(h); raise socket.gaierror("blocked by the offline test")
        return real_getaddrinfo(host, *a, **k)
    def connect(self, address):
        if isinstance(address, tuple) and address[0] not in LOOPBACK:
            contacted.append(address[0]); raise OSError("blocked by the offline test")
        return real_connect(self, address)
    socket.getaddrinfo, socket.socket.connect = getaddrinfo, connect
    import atexit
    atexit.register(lambda: print("CONTACTED=" + json.dumps(contacted)))

    sys.path.insert(0, sys.argv[2])
    import test_vlm
    from vlmpose_core.agents.vlm import LiteLLMAgent
    assert "litellm" not in sys.modules, "importing the agent module imported litellm"
    reply = LiteLLMAgent("openai/test-vlm", api_base=sys.argv[1]).answer(test_vlm.make_request())
    print("ANSWER=" + str(reply.answer.image_number))
""")


def _strace_works() -> bool:
    if not shutil.which("strace"):
        return False
    probe = subprocess.run(
        ["strace", "-f", "-qq", "-e", "trace=connect", "-o", os.devnull, "true"], capture_output=True, timeout=30
    )
    return probe.returncode == 0


def test_offline_no_remote_host_at_import_or_call(openai_server, tmp_path):
    """litellm 1.111 fetches its cost map with a native (non-Python) HTTP client, so the
    socket hooks in the script cannot see it; strace sees every connect() of the process."""
    openai_server.script(Reply(GOOD_EVAL))
    env = {k: v for k, v in os.environ.items() if not k.startswith(("LITELLM", "HF_HUB"))}
    cmd = [sys.executable, "-c", OFFLINE_SCRIPT, openai_server.url, str(Path(__file__).parent)]
    trace = tmp_path / "connect.trace"
    traced = _strace_works()
    if traced:
        cmd = ["strace", "-f", "-qq", "--seccomp-bpf", "-e", "trace=connect", "-o", str(trace)] + cmd
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "ANSWER=2" in proc.stdout
    assert "CONTACTED=[]" in proc.stdout, proc.stdout
    assert "remote model cost map" not in proc.stderr
    assert len(openai_server.chat_requests) == 1
    if traced:
        inet = [line for line in trace.read_text().splitlines() if "AF_INET" in line]
        remote = [line for line in inet if '"127.0.0.1"' not in line and '"::1"' not in line]
        assert inet and not remote, remote  # it did reach the loopback server, and nothing else


def test_cli_and_agent_modules_do_not_import_litellm():
    code = (
        "import sys, vlmpose_core.cli.main as c, vlmpose_core.engine.agent as b, vlmpose_core.agents.vlm; "
        "c.build_parser(); print(sorted(m for m in sys.modules if m.split('.')[0] in ('litellm', 'openai')))"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip() == "[]"


def test_make_agent_routes_litellm_names_with_options(openai_server):
    from vlmpose_core.agents.registry import make_agent

    openai_server.script(Reply('{"Image number": 1, "Reasoning": "all objects visible"}'))
    agent = make_agent("openai/test-vlm", api_base=openai_server.url, max_images=1, unrelated_option=3)
    assert isinstance(agent, LiteLLMAgent) and agent.name == "openai/test-vlm"
    assert agent.answer(make_request(kind="view_choice", n_images=3)).answer.image_number == 1
    assert len(openai_server.chat_requests[0].images()) == 1


# -- answers that are not clean text ---------------------------------------------------------
HALF_EMOJI = "\ud83d"  # a lone UTF-16 surrogate: not encodable as UTF-8


def _run_with_server(server: OpenAIServer, kitchen_path: Path, out: Path, *extra: str) -> int:
    from vlmpose_core.cli.main import main

    return main(
        run_argv(
            kitchen_path,
            "put the mug to the left of the plate",
            out,
            "--model",
            "openai/test-vlm",
            "--api-base",
            server.url,
            *MUG_BY_PLATE,
            *SMALL_VIEWS,
            *extra,
        )
    )


def _strings(value):
    """Every string (key or value) in decoded JSON."""
    if isinstance(value, str):
        yield value
    elif isinstance(value, list):
        for v in value:
            yield from _strings(v)
    elif isinstance(value, dict):
        for k, v in value.items():
            yield k
            yield from _strings(v)


def _steps_are_clean_utf8(session: Path) -> list[dict]:
    """steps.jsonl decodes as UTF-8 and every string in it encodes as UTF-8 again (no lone surrogate)."""
    records = [json.loads(line) for line in (session / "steps.jsonl").read_bytes().decode("utf-8").splitlines()]
    for rec in records:
        for text in _strings(rec):
            text.encode("utf-8")  # raises on a lone surrogate
    return records


@pytest.mark.parametrize(
    "reasoning",
    [
        f"half an emoji {HALF_EMOJI} here",  # the surrogate itself in the message content
        "half an emoji \\ud83d here",  # a JSON escape of it inside the model's JSON text
    ],
    ids=["raw", "escaped"],
)
def test_lone_surrogate_in_an_answer_does_not_break_the_run(openai_server, kitchen_path, tmp_path, reasoning):
    from scripted_agent import YES, action

    evaluation = '{"Faithfulness": "No", "Image number": 1, "Reasoning": "' + reasoning + '"}'
    openai_server.script(Reply(evaluation), Reply(json.dumps(action((0.5, 0, 0), "z", 30))), Reply(json.dumps(YES)))
    assert _run_with_server(openai_server, kitchen_path, tmp_path / "s") == 0
    assert len(openai_server.chat_requests) == 3  # no retries, no re-asks
    proposer_text = " ".join(openai_server.chat_requests[1].texts())
    assert "half an emoji \ufffd here" in proposer_text  # re-sent as U+FFFD
    records = _steps_are_clean_utf8(tmp_path / "s")
    first = next(r for r in records if r.get("kind") == "evaluate")
    assert first["answer"]["Reasoning"] == "half an emoji \ufffd here"


def test_resume_of_a_session_holding_a_lone_surrogate(openai_server, kitchen_path, tmp_path):
    """A session written before answers were sanitised holds a surrogate escape; resuming it works."""
    from scripted_agent import NO, YES, action

    out = tmp_path / "s"
    marked = dict(NO, Reasoning="MARKER-TEXT")
    openai_server.script(Reply(json.dumps(marked)), Reply(json.dumps(action((0.5, 0, 0), "z", 30))), Reply(status=401))
    assert _run_with_server(openai_server, kitchen_path, out) == 1  # stopped by an auth error at step 3
    steps = out / "steps.jsonl"
    text = steps.read_text(encoding="utf-8")
    assert "MARKER-TEXT" in text
    steps.write_text(text.replace("MARKER-TEXT", r"half an emoji \ud83d"), encoding="utf-8")  # JSON escape

    openai_server.reset()
    openai_server.script(Reply(json.dumps(YES)))
    assert _run_with_server(openai_server, kitchen_path, out) == 0
    (resumed,) = openai_server.chat_requests
    assert "half an emoji \ufffd" in " ".join(resumed.texts())  # the memory turn went out as valid text
    assert json.loads((out / "result.json").read_text())["status"] == "faithful"


def test_request_that_cannot_be_encoded_is_not_retried_as_a_server_error(openai_server):
    openai_server.script(Reply(GOOD_EVAL))
    with pytest.raises(StepError) as info:
        agent_for(openai_server).answer(make_request(user=f"Instruction: put the {HALF_EMOJI} mug right."))
    msg = str(info.value)
    assert "could not encode the request" in msg and "HTTP 500" not in msg and "attempts" not in msg
    assert openai_server.chat_requests == [] and info.value.attempts[0].retries == 0


def test_two_different_json_objects_are_reasked_as_ambiguous(openai_server):
    two = GOOD_EVAL + "\nor maybe\n" + GOOD_EVAL.replace('"No"', '"Yes"')
    openai_server.script(Reply(two), Reply(GOOD_EVAL))
    reply = agent_for(openai_server).answer(make_request())
    assert reply.answer.faithfulness == "No" and len(reply.attempts) == 2
    assert "ambiguous" in reply.attempts[0].error
    second = openai_server.chat_requests[1]
    assert second.messages[2] == {"role": "assistant", "content": two}
    assert "ambiguous" in second.messages[3]["content"]


def test_boolean_image_number_is_reasked(openai_server):
    openai_server.script(Reply('{"Faithfulness": "No", "Image number": true, "Reasoning": "x"}'), Reply(GOOD_EVAL))
    reply = agent_for(openai_server).answer(make_request())
    assert reply.answer.image_number == 2 and len(reply.attempts) == 2
    assert "whole number, not true" in reply.attempts[0].error


def test_huge_answer_is_cut_where_it_is_stored_and_quoted_back(openai_server):
    from vlmpose_core.engine.answers import MAX_ANSWER_CHARS

    huge = '{"Faithfulness": "No", "Reasoning": "' + "blah " * (5 * 1024 * 1024 // 5)  # 5 MiB, never closed
    openai_server.script(Reply(huge), Reply(GOOD_EVAL))
    reply = agent_for(openai_server).answer(make_request())
    assert reply.answer.image_number == 2 and len(reply.attempts) == 2
    note = f"… [cut: {len(huge):,} characters, kept the first {MAX_ANSWER_CHARS:,}]"
    assert note == "… [cut: 5,242,917 characters, kept the first 65,536]"
    stored = reply.attempts[0].raw
    assert stored == huge[:MAX_ANSWER_CHARS] + note
    assert len(reply.attempts[0].error) < 1000
    reask = openai_server.chat_requests[1]
    assert reask.messages[2]["content"] == stored and len(reask.body) < len(huge) / 20
