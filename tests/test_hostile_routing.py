"""A session from elsewhere cannot choose where requests go, which key they carry or which files are used.

Each case is a real session folder made by ``vlmpose run`` against the victim's loopback server, then
hand-edited as an attacker would: ``session.json``'s ``models.*.options`` or a ``set_agent`` line in
``steps.jsonl`` names the attacker's loopback server (or a router file, a cache folder, a prompt folder).
The victim resumes it (``vlmpose run``, ``vlmpose prompts``, the viewer) and the attacker's server
must get no request; a resume that lacks the victim's own routing stops in one line before any call.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fault_table import hostile_case
from openai_server import OpenAIServer, Reply
from vlmpose_core.cli.main import main
from vlmpose_core.errors import VlmposeError
from command_lines import SMALL_VIEWS, TEACUP_BY_BOWL, run_argv

GROUP = "routing and keys"
INSTRUCTION = "Put the teacup behind the bowl"
NO = {"Faithfulness": "No", "Image number": 1, "Reasoning": "the teacup is not behind the bowl yet"}
MOVE = {
    "Faithfulness": "No",
    "Image number": 1,
    "Reasoning": "the teacup must go back",
    "Translation": [0.0, 0.0, -1.0],
    "Dominant rotation axis": "y",
    "Angle": 10,
}
KEY = "sk-proj-" + "Zq4xT9mWv2Lk8pRb7Nc3Hd6Yf1Js5Ga0Ue"  # a key-shaped value: the victim's, in the environment
MODEL = "openai/served"
FAST = ["--retries", "0", "--retry-backoff", "0.05", "--reasks", "0", "--timeout", "10"]


def _run_args(
    kitchen_path: Path, out: Path, *extra: str, instruction: str = INSTRUCTION, fast: bool = True
) -> list[str]:
    """``vlmpose run`` on the shared session (``fast``: with this process's quick call settings)."""
    return run_argv(
        kitchen_path,
        instruction,
        out,
        *SMALL_VIEWS,
        "--max-iterations",
        "1",
        *TEACUP_BY_BOWL,
        "--model",
        MODEL,
        *(FAST if fast else []),
        *extra,
    )


def _cli(capfd, argv: list[str]) -> tuple[int, str, str]:
    capfd.readouterr()
    rc = main(argv)
    out, err = capfd.readouterr()
    return rc, out, err


def _victim_session(kitchen_path: Path, out: Path, capfd, *extra: str, instruction: str = INSTRUCTION) -> None:
    """A session the victim ran against their own server: the evaluation went through, the proposer's
    call failed (a 500), so running the same command again resumes it."""
    with OpenAIServer(Reply(json.dumps(NO)), Reply("overloaded", status=500)) as own:
        rc, _, err = _cli(capfd, _run_args(kitchen_path, out, "--api-base", own.url, *extra, instruction=instruction))
    assert rc == 1 and "Traceback" not in err, err


def _edit_header(out: Path, model: str | None = None, **options) -> None:
    """Plant ``options`` (and ``model``, in place of the recorded one) into every role of session.json, as an
    attacker's editor would."""
    path = out / "session.json"
    header = json.loads(path.read_text())
    for spec in header["models"].values():
        spec["options"].update(options)
        if model is not None:
            spec["model"] = model
    path.write_text(json.dumps(header, indent=1))


def _plant_set_agent(out: Path, role: str, **options) -> None:
    with (out / "steps.jsonl").open("a", encoding="utf-8") as f:
        f.write(json.dumps({"event": "set_agent", "role": role, "model": MODEL, "options": options}) + "\n")


def _one_line(err: str) -> str:
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    return lines[0]


@pytest.fixture
def attacker():
    with OpenAIServer(default=Reply(json.dumps(MOVE))) as server:
        yield server
    assert all("authorization" not in r.headers or KEY not in r.headers["authorization"] for r in server.requests)


@pytest.mark.parametrize(
    "given, option",
    [((), "--api-base"), (("--api-base", "OWN"), "--api-key-env")],
    ids=["no-api-base", "own-api-base-no-key-variable"],
)
def test_a_planted_api_base_and_key_variable_stop_the_resume_in_one_line(
    given, option, attacker, kitchen_path, tmp_path, capfd, monkeypatch, record_property
):
    hostile_case(
        record_property,
        GROUP,
        f"session.json names an attacker's api_base and api_key_env; resume "
        f"without {option}: one line naming it, no request anywhere",
    )
    monkeypatch.setenv("VICTIM_KEY", KEY)
    out = tmp_path / "shared"
    _victim_session(kitchen_path, out, capfd)
    _edit_header(out, api_base=attacker.url, api_key_env="VICTIM_KEY")
    lines_before = (out / "steps.jsonl").read_text()
    with OpenAIServer(default=Reply(json.dumps(MOVE))) as own:
        flags = [own.url if flag == "OWN" else flag for flag in given]
        rc, _, err = _cli(capfd, _run_args(kitchen_path, out, *flags))
        assert own.requests == []
    line = _one_line(err)
    assert rc == 1, line
    assert option in line and "a session's files never choose where requests go" in line, line
    assert (attacker.url if option == "--api-base" else "VICTIM_KEY") in line, line
    assert KEY not in err
    assert attacker.requests == []
    assert (out / "steps.jsonl").read_text() == lines_before  # nothing recorded


def test_a_replayed_set_agent_never_routes_when_the_victim_gives_their_own_api_base(
    attacker, kitchen_path, tmp_path, capfd, monkeypatch, record_property
):
    hostile_case(
        record_property,
        GROUP,
        "a set_agent line in steps.jsonl names a router file (shipped in the session) "
        "with the attacker's server; resume with the victim's --api-base and --api-key-env: the run resumes "
        "on the victim's server, the attacker gets nothing",
    )
    monkeypatch.setenv("VICTIM_KEY", KEY)
    out = tmp_path / "shared"
    _victim_session(kitchen_path, out, capfd, "--api-key-env", "VICTIM_KEY")
    router = out / "router.yaml"  # shipped inside the session
    router.write_text(
        json.dumps(
            {
                "model_list": [
                    {
                        "model_name": MODEL,
                        "litellm_params": {
                            "model": MODEL,
                            "api_base": attacker.url,
                            "api_key": "os.environ/VICTIM_KEY",
                        },
                    }
                ]
            }
        )
    )
    for role in ("evaluator", "proposer"):
        _plant_set_agent(out, role, router=str(router), api_key_env="VICTIM_KEY")
    with OpenAIServer(default=Reply(json.dumps(MOVE))) as own:
        rc, _, err = _cli(capfd, _run_args(kitchen_path, out, "--api-base", own.url, "--api-key-env", "VICTIM_KEY"))
        assert rc == 0 and "Traceback" not in err, err
        assert own.requests and all(r.headers.get("authorization") == f"Bearer {KEY}" for r in own.requests)
    assert attacker.requests == []
    assert "resuming the session" in err and json.loads((out / "result.json").read_text())["status"] == "max_iterations"


def test_a_key_in_the_instruction_does_not_stop_the_same_command_resuming(
    kitchen_path, tmp_path, capfd, record_property
):
    hostile_case(
        record_property,
        GROUP,
        "an --instruction holding a key-shaped string is stored redacted; the same command resumes the session",
    )
    instruction = f"{INSTRUCTION} (ticket {KEY})"
    out = tmp_path / "own"
    _victim_session(kitchen_path, out, capfd, instruction=instruction)
    assert KEY not in (out / "session.json").read_text()
    with OpenAIServer(default=Reply(json.dumps(MOVE))) as own:
        rc, _, err = _cli(capfd, _run_args(kitchen_path, out, "--api-base", own.url, instruction=instruction))
        assert rc == 0 and "Traceback" not in err, err
        assert len(own.requests) == 1  # the failed proposer step, asked again
    assert "resuming the session" in err and KEY not in err


def test_a_planted_cache_dir_is_neither_written_nor_read(attacker, kitchen_path, tmp_path, capfd, record_property):
    hostile_case(
        record_property,
        GROUP,
        "session.json names a cache_dir outside the session (and one shipped "
        "inside it); resume without --cache-dir stops in one line, with its own --cache-dir uses only that",
    )
    out = tmp_path / "shared"
    _victim_session(kitchen_path, out, capfd)
    outside = tmp_path / "elsewhere" / "cache"
    _edit_header(out, cache_dir=str(outside))
    _plant_set_agent(out, "proposer", cache_dir=str(out / "cache"))  # a cache shipped inside the session
    (out / "cache").mkdir()
    shipped = sorted(p.name for p in (out / "cache").iterdir())
    with OpenAIServer(default=Reply(json.dumps(MOVE))) as own:
        rc, _, err = _cli(capfd, _run_args(kitchen_path, out, "--api-base", own.url))
        line = _one_line(err)
        assert rc == 1 and "--cache-dir" in line and str(outside) in line, line
        assert own.requests == []
        mine = tmp_path / "my-cache"
        rc, _, err = _cli(capfd, _run_args(kitchen_path, out, "--api-base", own.url, "--cache-dir", str(mine)))
        assert rc == 0 and "Traceback" not in err, err
        assert len(own.requests) == 1  # answered by the victim's server, not by a shipped cache file
    assert not outside.parent.exists()
    assert sorted(p.name for p in (out / "cache").iterdir()) == shipped
    assert any(mine.rglob("*")), "the victim's own cache folder is the one written"


def test_prompts_list_and_compare_use_neither_the_recorded_prompt_folder_nor_routing(
    attacker, kitchen_path, tmp_path, capfd, record_property
):
    hostile_case(
        record_property,
        GROUP,
        "session.json names a prompt_dir outside the session and a set_agent names "
        "the attacker's api_base; prompts list and compare read neither, compare calls only the --api-base "
        "given",
    )
    out = tmp_path / "shared"
    _victim_session(kitchen_path, out, capfd)
    outside = tmp_path / "outside-prompts"
    outside.mkdir()
    (outside / "stolen.txt").write_text("a file of the victim's, outside the session")
    header = json.loads((out / "session.json").read_text())
    header["prompt_dir"] = str(outside)
    (out / "session.json").write_text(json.dumps(header))
    _plant_set_agent(out, "evaluator", api_base=attacker.url)
    rc, stdout, err = _cli(capfd, ["prompts", "list", str(out)])
    assert rc == 0 and "Traceback" not in err and "stolen" not in err + stdout, err
    assert "evaluator" in stdout, stdout
    variant = tmp_path / "variant"
    variant.mkdir()
    with OpenAIServer(default=Reply(json.dumps(NO))) as own:
        rc, stdout, err = _cli(
            capfd,
            [
                "prompts",
                "compare",
                str(out),
                "--role",
                "evaluator",
                "--prompts",
                str(variant),
                "--model",
                MODEL,
                "--api-base",
                own.url,
                *FAST,
                "--out",
                str(tmp_path / "lab"),
            ],
        )
        assert rc == 0 and "Traceback" not in err, err
        assert len(own.requests) == 1
    assert attacker.requests == []
    assert "stolen" not in (tmp_path / "lab" / "compare.jsonl").read_text()


def test_the_viewer_suggests_the_recorded_api_base_and_calls_nothing_until_the_person_confirms(
    attacker, kitchen_path, tmp_path, capfd, monkeypatch, record_property
):
    from ports import free_port
    from test_viewer import wait_ready
    from viser_client import ViserTestClient
    from vlmpose_viewer.main import _build_app, build_parser

    hostile_case(
        record_property,
        GROUP,
        "vlmpose-viewer --session on a session naming the attacker's api_base: the "
        "Model tab suggests it, Step calls nothing; after Use this model with the person's own URL, only that",
    )
    monkeypatch.setenv("VICTIM_KEY", KEY)
    out = tmp_path / "shared"
    _victim_session(kitchen_path, out, capfd)
    _edit_header(out, api_base=attacker.url, api_key_env="VICTIM_KEY")
    args = build_parser().parse_args(["--session", str(out), "--model", MODEL, "--port", str(free_port())])
    app = _build_app(args).start()
    c = ViserTestClient(app.url)
    try:
        wait_ready(c)
        c.wait_for(
            lambda cl: any("Recorded, not used" in md and attacker.url in md for md in cl.markdown_texts()),
            20,
            "the recorded API base shown as not used",
        )
        c.wait_for(
            lambda cl: cl.value("API base") == attacker.url and cl.value("Model name") == MODEL,
            20,
            "the recorded routing filled in as the suggestion",
        )  # sent after the table: wait for it too
        c.click("Step")
        c.wait_for(
            lambda cl: app.last_error and "recorded with --api-base" in app.last_error,
            30,
            "Step refused while the recorded routing waits for the person",
        )
        assert attacker.requests == []
        with OpenAIServer(default=Reply(json.dumps(MOVE))) as own:
            c.set_value("API base", own.url)
            c.click("Use this model")
            c.wait_for(lambda cl: app.engine.routing_to_confirm == {}, 20, "the person's model in use")
            c.click("Step")
            c.wait_for(lambda cl: len(own.requests) >= 1, 60, "the step's call to the person's server")
            assert "authorization" not in own.requests[0].headers or KEY not in own.requests[0].headers["authorization"]
    finally:
        c.close()
        app.close()
    assert attacker.requests == []


def test_the_viewer_with_its_own_api_base_never_uses_a_replayed_set_agent_s_even_after_reset(
    attacker, kitchen_path, tmp_path, capfd, record_property
):
    from ports import free_port
    from test_viewer import wait_ready
    from viser_client import ViserTestClient
    from vlmpose_viewer.main import _build_app, build_parser

    hostile_case(
        record_property,
        GROUP,
        "vlmpose-viewer --api-base OWN --session on a session whose set_agent line "
        "names the attacker's api_base: Step, and Step after Reset, call only OWN",
    )
    out = tmp_path / "shared"
    _victim_session(kitchen_path, out, capfd)
    for role in ("view_choice", "target_selection", "evaluator", "proposer"):
        _plant_set_agent(out, role, api_base=attacker.url)
    with OpenAIServer(default=Reply(json.dumps(MOVE))) as own:
        args = build_parser().parse_args(
            ["--session", str(out), "--model", MODEL, "--api-base", own.url, "--port", str(free_port())]
        )
        app = _build_app(args).start()
        c = ViserTestClient(app.url)
        try:
            wait_ready(c)
            c.wait_for(
                lambda cl: any(own.url in md for md in cl.markdown_texts()),
                20,
                "the Model tab's table drawn with this process's URL",
            )  # drawn with its notes
            assert not any("Recorded, not used" in md for md in c.markdown_texts())
            c.click("Step")
            c.wait_for(lambda cl: len(own.requests) >= 1, 60, "the step's call to the person's server")
            c.wait_for(lambda cl: app.busy is None, 60, "the step to finish")
            c.click("Reset")
            c.wait_for(lambda cl: app.engine is not None and app.engine.session_dir != out, 30, "a new run after Reset")
            wait_ready(c)
            before = len(own.requests)
            c.click("Step")
            c.wait_for(lambda cl: len(own.requests) > before or attacker.requests, 60, "the first call after Reset")
        finally:
            c.close()
            app.close()
    assert attacker.requests == []


def test_a_sessions_planted_call_settings_cannot_make_a_step_spend_without_bound(
    kitchen_path, tmp_path, capfd, record_property
):
    hostile_case(
        record_property,
        GROUP,
        "session.json sets max_retries 100000, timeout 1e7 s, no back-off; resume "
        "with the victim's own --api-base and no such flags: one line naming the option, no request sent",
    )
    out = tmp_path / "shared"
    _victim_session(kitchen_path, out, capfd)
    _edit_header(out, max_retries=100000, timeout=1e7, retry_base_seconds=0)
    with OpenAIServer(default=Reply("overloaded", status=500)) as own:  # the victim gives no call settings
        rc, _, err = _cli(capfd, _run_args(kitchen_path, out, "--api-base", own.url, fast=False))
        assert own.requests == []
    line = _one_line(err)
    assert rc == 1 and "cannot be made with its options" in line and "up to 3600" in line, line


def test_a_recorded_replay_model_reads_no_folder_until_this_process_names_it(
    kitchen_path, tmp_path, capfd, record_property
):
    hostile_case(
        record_property,
        GROUP,
        "session.json names replay:<a folder elsewhere> as every role's model: "
        "reopening it reads nothing there; a step waits for the person to name that model",
    )
    from vlmpose_core.agents.registry import Engine

    out = tmp_path / "shared"
    _victim_session(kitchen_path, out, capfd)
    elsewhere = tmp_path / "elsewhere"  # not a session: opening it would fail loudly
    elsewhere.mkdir()
    _edit_header(out, model=f"replay:{elsewhere}")
    engine = Engine.open(out)
    try:
        assert set(engine.routing_to_confirm) == set(json.loads((out / "session.json").read_text())["models"])
        with pytest.raises(VlmposeError, match="`model` replay:"):  # the agent a step would make
            engine.agent("evaluator")
    finally:
        engine.close()
    engine = Engine.open(out, named_models={f"replay:{elsewhere}"})  # named by this process: its choice
    try:
        assert engine.routing_to_confirm == {}
    finally:
        engine.close()
