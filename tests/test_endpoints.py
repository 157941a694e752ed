"""Several endpoints behind litellm's Router, over real HTTP to loopback OpenAI-compatible servers."""

from __future__ import annotations

import json
import logging
import subprocess
import threading
import sys

import pytest

from openai_server import SCRIPTED_ANSWER, OpenAIServer, Reply
from test_vlm import GOOD_EVAL, make_request, retry_waits
from vlmpose_core.agents.vlm import LiteLLMAgent
from vlmpose_core.errors import VlmposeError


def test_bench_with_two_api_bases_one_failing_succeeds_and_records_the_healthy_one(tmp_path):
    out = tmp_path / "run"
    with OpenAIServer(default=Reply(SCRIPTED_ANSWER)) as good, OpenAIServer(default=Reply(status=500)) as bad:
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "vlmpose_core.cli.main",
                "bench",
                "--tasks",
                "2",
                "--seed",
                "4",
                "--model",
                "openai/scripted",
                "--api-base",
                bad.url,
                "--api-base",
                good.url,
                "--oracle-target",
                "--max-iterations",
                "1",
                "--retry-backoff",
                "0.05",
                "--size",
                "64",
                "--views",
                "2",
                "--out",
                str(out),
            ],
            capture_output=True,
            text=True,
            timeout=180,
        )
        n_good, good_url, bad_url = len(good.chat_requests), good.url, bad.url
    assert proc.returncode == 0, proc.stderr
    rows = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    assert len(rows) == 2 and all(r["status"] != "error" for r in rows), [r["error"] for r in rows]
    endpoints = []
    for steps in out.glob("sessions/full/*/steps.jsonl"):
        for line in steps.read_text().splitlines():
            endpoints += [a.get("endpoint") for a in json.loads(line).get("attempts", [])]
    assert len(endpoints) == n_good >= 4  # every call answered is in a record, each by the healthy endpoint
    assert set(endpoints) == {good_url}
    session = json.loads(next(out.glob("sessions/full/*/session.json")).read_text())
    assert session["models"]["evaluator"]["options"]["api_base"] == [bad_url, good_url]  # the pool is recorded


def _failing_first(tmp_path, bad_url: str, good_url: str) -> str:
    """A Router file for openai/pool: the endpoint at ``bad_url`` first (order 1), ``good_url`` next; its
    settings ask the Router for retries of its own, which vlmpose overrides (every attempt is the agent's)."""
    config = {
        "model_list": [
            {
                "model_name": "openai/pool",
                "litellm_params": {"model": "openai/served", "api_base": bad_url, "api_key": "no-key", "order": 1},
            },
            {
                "model_name": "openai/pool",
                "litellm_params": {"model": "openai/served", "api_base": good_url, "api_key": "no-key", "order": 2},
            },
        ],
        "router_settings": {"num_retries": 2, "allowed_fails": 0, "cooldown_time": 30, "retry_after": 0},
    }
    path = tmp_path / "router.json"
    path.write_text(json.dumps(config))
    return str(path)


def test_failover_to_the_next_endpoint_and_the_failed_one_is_left_out(tmp_path):
    """A Router file whose first-priority endpoint fails: one failed call, then only the healthy one."""
    with OpenAIServer(default=Reply(GOOD_EVAL)) as good, OpenAIServer(default=Reply(status=503)) as bad:
        agent = LiteLLMAgent("openai/pool", router=_failing_first(tmp_path, bad.url, good.url), retry_base_seconds=0.05)
        replies = [agent.answer(make_request(n_images=2)) for _ in range(4)]
        assert [a.endpoint for r in replies for a in r.attempts] == [good.url] * 4
        assert len(bad.chat_requests) == 1 and len(good.chat_requests) == 4


def test_two_healthy_api_bases_share_the_calls():
    with OpenAIServer(default=Reply(GOOD_EVAL)) as a, OpenAIServer(default=Reply(GOOD_EVAL)) as b:
        agent = LiteLLMAgent("openai/shared", api_base=[a.url, b.url])
        used = [agent.answer(make_request(n_images=2)).attempts[0].endpoint for _ in range(16)]
        assert set(used) == {a.url, b.url}  # simple-shuffle: all on one of two has odds 2 ** -15
        assert len(a.chat_requests) == used.count(a.url) and len(b.chat_requests) == used.count(b.url)


def test_a_router_file_without_the_model_is_one_line(tmp_path):
    path = tmp_path / "router.yaml"
    path.write_text(
        "model_list:\n  - model_name: other\n    litellm_params: {model: openai/x, api_base: http://127.0.0.1:9/v1}\n"
    )
    with pytest.raises(VlmposeError, match=r"no deployment named 'openai/pool' \(it has: other\)"):
        LiteLLMAgent("openai/pool", router=str(path))


def test_api_base_and_router_together_is_one_line(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "vlmpose_core.cli.main",
            "bench",
            "--model",
            "openai/x",
            "--api-base",
            "http://127.0.0.1:9/v1",
            "--router",
            str(tmp_path / "r.yaml"),
            "--out",
            str(tmp_path / "o"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert "either with --api-base or in the --router file" in proc.stderr


def test_a_router_file_asking_for_a_strategy_we_do_not_follow_is_one_line(tmp_path):
    """litellm's "least-busy" (or any strategy but its shuffle) would be silently ignored: it is refused, before any call."""
    path = tmp_path / "router.yaml"
    path.write_text(
        "model_list:\n  - model_name: openai/x\n    litellm_params: {model: openai/x, api_base: http://127.0.0.1:9/v1}\n"
        "router_settings: {routing_strategy: least-busy}\n"
    )
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "vlmpose_core.cli.main",
            "bench",
            "--model",
            "openai/x",
            "--router",
            str(path),
            "--tasks",
            "1",
            "--out",
            str(tmp_path / "o"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    [line] = [x for x in proc.stderr.splitlines() if "routing_strategy" in x]
    assert "'least-busy' is not followed" in line and "simple-shuffle" in line


def _on_threads(limits, work, n: int = 4) -> None:
    """Run ``work`` on ``n`` threads at once under the process's limiter ``limits`` (removed after)."""
    import threading

    from vlmpose_core.agents import rate_limits

    rate_limits.install(limits)
    try:
        threads = [threading.Thread(target=work) for _ in range(n)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=60)
    finally:
        rate_limits.install(None)


def test_rpm_spaces_the_calls_of_every_thread_and_a_429_pauses_them_all():
    """The local executor's limiter: four threads, one schedule (--rpm 300: a call each 0.2 s)."""
    from vlmpose_core.agents import rate_limits

    with OpenAIServer(default=Reply(GOOD_EVAL)) as server:
        server.script(Reply(GOOD_EVAL), Reply(GOOD_EVAL), Reply(status=429, retry_after=1.0))
        agent = LiteLLMAgent("openai/limited", api_base=server.url, retry_base_seconds=0.05)
        agent.answer(make_request(n_images=2))  # litellm's first-call work done, so arrivals follow the turns
        _on_threads(
            rate_limits.LocalLimits(rpm=300), lambda: [agent.answer(make_request(n_images=2)) for _ in range(2)]
        )
        times = [r.time for r in server.chat_requests][1:]
    assert len(times) == 9  # 8 answers and the 429
    gaps = [round(b - a, 2) for a, b in zip(times, times[1:])]
    # the second call got the 429: a call already on its way may still arrive just after it, then nobody calls
    assert not [t for t in times if 0.4 <= t - times[1] < 0.9], gaps
    # four threads, one turn each 0.2 s: never more than the limit (+1 for the client's jitter) in a second
    assert max(sum(1 for t in times if s <= t < s + 1.0) for s in times) <= 6, gaps


def test_a_failover_to_another_endpoint_takes_its_own_turn_from_the_limiter(tmp_path):
    """--rpm 30 (a turn each 2 s) and a pool whose first endpoint fails: the attempt that fails
    over to the healthy one waits for its own turn, as every HTTP attempt does."""
    from vlmpose_core.agents import rate_limits

    with OpenAIServer(default=Reply(GOOD_EVAL)) as good, OpenAIServer(default=Reply(status=503)) as bad:
        agent = LiteLLMAgent("openai/pool", router=_failing_first(tmp_path, bad.url, good.url), retry_base_seconds=0.05)
        rate_limits.install(rate_limits.LocalLimits(rpm=30))
        try:
            reply = agent.answer(make_request(n_images=2))
        finally:
            rate_limits.install(None)
        assert [a.endpoint for a in reply.attempts] == [good.url] and reply.attempts[0].retries == 1
        [failed], [answered] = bad.chat_requests, good.chat_requests
    # the failover attempt's own turn, 2 s after the first one's (which arrives late by litellm's first-call
    # work, up to a second on a loaded machine); a failover inside the Router comes milliseconds after the failure
    assert answered.time - failed.time >= 1.0


def test_tpm_reserves_the_prompts_tokens_before_the_call_so_a_first_burst_is_spaced():
    """Four threads call at once, before any call has reported its tokens: each takes its turn with its
    prompt's estimate reserved, so --tpm spaces them (0.5 s of budget each here)."""
    from vlmpose_core.agents import rate_limits

    with OpenAIServer(default=Reply(GOOD_EVAL, usage=(10, 2))) as server:
        agent = LiteLLMAgent("openai/tpm-limited", api_base=server.url)
        request = make_request(n_images=2)
        agent.answer(request)  # litellm's first-call work done, so arrivals follow the turns
        estimate = agent.prompt_token_estimate(request)
        assert estimate > 0
        limits = rate_limits.LocalLimits(tpm=estimate * 60 / 0.5)
        turns: list[float] = []
        give_turn = limits.book.turn
        all_reserved = threading.Barrier(4)  # a thread started late must not find a call already settled

        def recorded_turn(model: str, tokens: int = 0):
            stamp = give_turn(model, tokens)
            turns.append(stamp.at)
            all_reserved.wait(timeout=60)
            return stamp

        limits.book.turn = recorded_turn
        _on_threads(limits, lambda: agent.answer(request))
        times = sorted(r.time for r in server.chat_requests[1:])
    turns.sort()
    assert len(times) == 4 and len(turns) == 4
    # the turns the four got before any had answered: 0.5 s apart (without the reservation all four
    # would share one start); each request reached the server no earlier than its turn (a loaded
    # machine only delays it, by the client's work between its turn and the request)
    assert [round(b - a, 3) for a, b in zip(turns, turns[1:])] == [0.5, 0.5, 0.5], turns
    assert all(arrived >= turn for arrived, turn in zip(times, turns)), (times, turns)


def test_a_settled_call_gives_back_unused_reserved_tokens_and_pays_for_extra_ones():
    from vlmpose_core.agents.rate_limits import Budget

    budget = Budget(tpm=6000)  # 100 tokens a second
    assert budget.reserve(0.0, 200) == 0.0
    assert budget.reserve(0.0, 0) == pytest.approx(2.0)  # the 200 reserved tokens hold the next start back
    budget = Budget(tpm=6000)
    budget.reserve(0.0, 200)
    budget.settle(0.5, 50, 200)  # used 50 of 200: 1.5 s given back
    assert budget.reserve(0.6, 100) == 0.0
    budget.settle(1.0, 400, 100)  # used 400 of 100: 3 s more, from now
    assert budget.reserve(1.0) == pytest.approx(3.6)
    budget.settle(2.0, None, 100)  # usage unknown: the reservation stands
    assert budget.reserve(2.0) == pytest.approx(2.6)


class _FakeTime:
    """A monotonic clock that only ``sleep`` (and a reply's trip) moves."""

    def __init__(self) -> None:
        self.now = 0.0

    def clock(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += max(0.0, seconds)


def test_a_turn_is_a_time_so_a_late_reply_from_the_book_does_not_push_the_call_back():
    """--rpm 120 (a turn each 0.5 s); every answer to "when is my turn?" arrives 0.1 s after it was
    given (a Ray actor's reply on a busy machine). Calls still start on the schedule, not 0.1 s after
    it; after a 429 pause of 1.5 s the next call starts when the pause ends."""
    from vlmpose_core.agents.rate_limits import LimitBook, wait_for_turn

    fake = _FakeTime()
    book = LimitBook(rpm=120, clock=fake.clock)

    def late_turn():
        stamp = book.turn("m")
        fake.now += 0.1  # the reply's trip
        return stamp

    def take_turn() -> float:
        wait_for_turn(late_turn, lambda: book.pause_end("m"), clock=fake.clock, sleep=fake.sleep)
        return round(fake.now, 6)

    starts = [take_turn() for _ in range(4)]
    assert starts == [0.1, 0.5, 1.0, 1.5]  # the first one's reply came 0.1 s late; the rest are on time
    book.pause("m", 1.5)
    assert take_turn() == 3.0


def test_a_turn_from_a_book_on_another_machine_is_placed_by_the_round_trip_not_its_clock():
    from vlmpose_core.agents.rate_limits import CLOCK_ID, Stamp

    here = Stamp(at=10.0, now=8.0)
    assert here.clock == CLOCK_ID and here.local(sent=100.0, received=100.2) == 10.0  # one clock: as it is
    there = Stamp(at=10.0, now=8.0, clock="another boot")  # its clock reads 8 when ours reads ~100.1
    assert there.local(sent=100.0, received=100.2) == pytest.approx(102.1)


class _RecordingLimits:
    """The process's limiter (no rates), with the 429 pauses it was asked for kept in ``pauses``."""

    def __init__(self) -> None:
        from vlmpose_core.agents import rate_limits

        self.limits, self.pauses = rate_limits.LocalLimits(), []

    def before_call(self, model: str, tokens: int = 0) -> None:
        self.limits.before_call(model, tokens)

    def after_call(self, model: str, tokens: int | None, reserved: int = 0) -> None:
        self.limits.after_call(model, tokens, reserved)

    def pause(self, model: str, seconds: float) -> None:
        self.pauses.append(seconds)
        self.limits.pause(model, seconds)


def _under(limiter, work):
    """``work()`` with ``limiter`` installed as the process's limiter (removed after)."""
    from vlmpose_core.agents import rate_limits

    rate_limits.install(limiter)
    try:
        return work()
    finally:
        rate_limits.install(None)


def test_a_429_on_the_first_ordered_endpoint_goes_to_the_next_at_once_and_pauses_nobody(tmp_path, caplog):
    """Router file, A (order 1) always 429 with Retry-After 20 s: the call is answered by B right after A's
    429, without waiting A's Retry-After nor pausing the model for other callers; A then rests, so later
    calls go straight to B."""
    caplog.set_level(logging.INFO, logger="vlmpose.vlm")
    with OpenAIServer(default=Reply(GOOD_EVAL)) as good, OpenAIServer(default=Reply(status=429, retry_after=20)) as bad:
        agent = LiteLLMAgent("openai/pool", router=_failing_first(tmp_path, bad.url, good.url), retry_base_seconds=5)
        limiter = _RecordingLimits()
        replies = _under(limiter, lambda: [agent.answer(make_request(n_images=2)) for _ in range(3)])
        [limited], answered, good_url = bad.chat_requests, good.chat_requests, good.url
    assert [a.endpoint for r in replies for a in r.attempts] == [good_url] * 3
    assert replies[0].attempts[0].retries == 1 and len(answered) == 3
    assert limited.time < answered[0].time and retry_waits(caplog) == [0.0]  # B at once, not after A's 20 s
    assert limiter.pauses == []  # B had room: nobody else waits for A's Retry-After


def test_a_429_on_one_of_two_api_bases_goes_to_the_other_at_once_and_pauses_nobody(caplog):
    """--api-base twice (shuffled), A always 429 with Retry-After 20 s: whenever A is picked, B answers the same
    call right after; A is tried once in all (then it rests), nothing is paused, every call succeeds."""
    caplog.set_level(logging.INFO, logger="vlmpose.vlm")
    with OpenAIServer(default=Reply(GOOD_EVAL)) as good, OpenAIServer(default=Reply(status=429, retry_after=20)) as bad:
        agent = LiteLLMAgent("openai/shuffled", api_base=[bad.url, good.url], retry_base_seconds=5)
        limiter = _RecordingLimits()
        replies = _under(limiter, lambda: [agent.answer(make_request(n_images=2)) for _ in range(16)])
        limited, answered, good_url = bad.chat_requests, good.chat_requests, good.url
    assert [a.endpoint for r in replies for a in r.attempts] == [good_url] * 16
    # picked at random among two awake endpoints: A never picked in 16 calls has odds 2 ** -16
    assert len(limited) == 1 and len(answered) == 16
    assert retry_waits(caplog) == [0.0]  # B answers the same call at once, not after A's 20 s
    assert sum(r.attempts[0].retries for r in replies) == 1
    assert limiter.pauses == []


def test_when_every_endpoint_answers_429_its_retry_after_is_honoured_and_pauses_every_caller(caplog):
    """Both endpoints of a pool 429 (Retry-After 3 s) once, then answer: the second endpoint is tried at
    once, then the next attempt waits the Retry-After, and the limiter pauses the model that long."""
    caplog.set_level(logging.INFO, logger="vlmpose.vlm")
    with OpenAIServer(default=Reply(GOOD_EVAL)) as a, OpenAIServer(default=Reply(GOOD_EVAL)) as b:
        a.script(Reply(status=429, retry_after=3))
        b.script(Reply(status=429, retry_after=3))
        agent = LiteLLMAgent("openai/all-limited", api_base=[a.url, b.url], retry_base_seconds=0.05)
        limiter = _RecordingLimits()
        reply = _under(limiter, lambda: agent.answer(make_request(n_images=2)))
        first, second, answered = sorted((r for r in a.chat_requests + b.chat_requests), key=lambda r: r.time)
        urls = {a.url, b.url}
    assert reply.attempts[0].retries == 2 and reply.attempts[0].endpoint in urls
    assert retry_waits(caplog) == [0.0, 3.0]  # the other endpoint at once, then the Retry-After
    assert answered.time - second.time > 2.5  # and it was waited (a loaded machine only makes it longer)
    assert limiter.pauses == [3.0]
