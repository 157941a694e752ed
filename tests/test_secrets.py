"""No API key reaches a session, result, cache, bench output, log or stderr.

Real CLI runs on the bundled kitchen scene; model calls go over real HTTP to the loopback
OpenAI-compatible server through litellm. Every key here is fake.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from openai_server import OpenAIServer, Reply
from vlmpose_core.cli.main import main
from vlmpose_core.secrets import REDACTED, looks_like_key, redact
from command_lines import SMALL_VIEWS, TEACUP_BY_BOWL, run_argv

LONG_KEY = "sk-proj-Zx81kQ3vLm0pRt7sWy2bNc5dFh9jGa4e"
SHORT_KEY = "sk-abc123DEF456ghi789"  # 21 characters: was echoed on stderr
ENV_KEY = "hunter2hunter"  # a key that is also a valid variable NAME; caught as the value of *_API_KEY
ANSWER = {"Faithfulness": "Yes", "Image number": 1, "Reasoning": "the teacup is behind the bowl"}


def run_args(kitchen_path: Path, out: Path, *extra: str) -> list[str]:
    return run_argv(
        kitchen_path,
        "Put the teacup behind the bowl",
        out,
        *TEACUP_BY_BOWL,
        *SMALL_VIEWS,
        "--max-iterations",
        "1",
        *extra,
    )


def files_text(root: Path) -> str:
    """Every file under ``root``, as text (bytes that are not UTF-8 replaced)."""
    return "\n".join(p.read_text(errors="replace") for p in sorted(root.rglob("*")) if p.is_file())


@pytest.mark.parametrize("value", [LONG_KEY, SHORT_KEY, ENV_KEY], ids=["long", "short", "env-value"])
@pytest.mark.parametrize("command", ["run", "bench"])
def test_a_key_given_as_api_key_env_is_refused_before_anything_is_written(
    command, value, kitchen_path, tmp_path, capfd, monkeypatch
):
    monkeypatch.setenv("VLMPOSE_FAKE_API_KEY", ENV_KEY)
    out = tmp_path / "out"
    argv = (
        run_args(kitchen_path, out)
        if command == "run"
        else ["bench", "--tasks", "2", "--views", "2", "--size", "64", "--out", str(out)]
    )
    argv += ["--model", "openai/x", "--api-base", "http://127.0.0.1:9/v1", "--api-key-env", value]
    assert main(argv) == 1
    stdout, stderr = capfd.readouterr()
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, lines
    assert "looks like a key itself; pass the NAME of the environment variable" in lines[0]
    assert value not in stderr + stdout
    assert not out.exists()  # nothing written: no session.json holding the key


def test_an_api_key_env_that_is_no_name_is_refused_without_echo(kitchen_path, tmp_path, capfd):
    out = tmp_path / "out"
    assert main(run_args(kitchen_path, out, "--model", "openai/x", "--api-key-env", "my key var")) == 1
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "must be the NAME of an environment variable" in err[0] and "my key var" not in err[0]
    assert not out.exists()


def test_a_key_given_as_the_model_name_is_refused_without_echo(kitchen_path, tmp_path, capfd):
    out = tmp_path / "out"
    assert main(run_args(kitchen_path, out, "--model", LONG_KEY)) == 1
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "the value of --model looks like an API key" in err[0] and LONG_KEY not in err[0]
    assert not out.exists()


def test_a_session_holding_a_key_is_cleaned_by_the_next_run(kitchen_path, tmp_path, capfd):
    """A session.json written by an older vlmpose with the key in its options loses it on the next run."""
    out = tmp_path / "s"
    assert main(run_args(kitchen_path, out)) == 0
    header = json.loads((out / "session.json").read_text())
    for spec in header["models"].values():
        spec["options"]["api_key_env"] = LONG_KEY
    (out / "session.json").write_text(json.dumps(header))
    assert main(run_args(kitchen_path, out)) == 0
    assert LONG_KEY not in files_text(out)
    assert all(
        "api_key_env" not in spec["options"]
        for spec in json.loads((out / "session.json").read_text())["models"].values()
    )


def test_a_key_the_model_echoes_is_stored_nowhere(kitchen_path, tmp_path, capfd, monkeypatch):
    """The model's answer quotes the key in use and another key; neither reaches steps.jsonl, the cache or stderr."""
    monkeypatch.setenv("VLMPOSE_FAKE_API_KEY", LONG_KEY)
    other = "sk-live-Qw7Er2Ty9Ui4Op1As6Df3Gh8"
    echoed = {**ANSWER, "Reasoning": f"my key is {LONG_KEY} and {other}; the teacup is behind the bowl"}
    out = tmp_path / "s"
    with OpenAIServer(default=Reply(json.dumps(echoed))) as server:
        rc = main(
            run_args(
                kitchen_path,
                out,
                "--model",
                "openai/echo",
                "--api-base",
                server.url,
                "--api-key-env",
                "VLMPOSE_FAKE_API_KEY",
                "--cache-dir",
                str(tmp_path / "cache"),
            )
        )
    stdout, stderr = capfd.readouterr()
    assert rc == 0, stderr
    assert server.chat_requests[0].headers["authorization"] == f"Bearer {LONG_KEY}"  # the key was used ...
    written = files_text(tmp_path)
    for secret in (LONG_KEY, other):
        assert secret not in written + stdout + stderr  # ... and stored nowhere
    assert REDACTED in (out / "steps.jsonl").read_text()
    assert "the teacup is behind the bowl" in (out / "steps.jsonl").read_text()  # the rest of the answer is kept


def test_a_refused_key_reaches_neither_stderr_nor_the_session(kitchen_path, tmp_path):
    """HTTP 401 whose body quotes the key (as some providers do), litellm at DEBUG log level."""
    with OpenAIServer(default=Reply(f"Incorrect API key provided: {LONG_KEY}", status=401)) as server:
        env = {**os.environ, "VLMPOSE_FAKE_API_KEY": LONG_KEY, "LITELLM_LOG": "DEBUG"}
        out = tmp_path / "s"
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "vlmpose_core.cli.main",
                *run_args(
                    kitchen_path,
                    out,
                    "--model",
                    "openai/x",
                    "--api-base",
                    server.url,
                    "--api-key-env",
                    "VLMPOSE_FAKE_API_KEY",
                ),
            ],
            capture_output=True,
            text=True,
            env=env,
            timeout=120,
        )
    assert proc.returncode == 1
    assert "refused the API key (HTTP 401)" in proc.stderr.strip().splitlines()[-1]
    assert "Traceback" not in proc.stderr
    everything = proc.stdout + proc.stderr + files_text(out)
    assert LONG_KEY not in everything and LONG_KEY[-8:] not in everything


def test_bench_checks_the_model_once_before_any_task(tmp_path, capfd, monkeypatch):
    monkeypatch.delenv("VLMPOSE_UNSET_API_KEY", raising=False)
    out = tmp_path / "b"
    rc = main(
        [
            "bench",
            "--tasks",
            "2",
            "--views",
            "2",
            "--size",
            "64",
            "--model",
            "openai/x",
            "--api-base",
            "http://127.0.0.1:9/v1",
            "--api-key-env",
            "VLMPOSE_UNSET_API_KEY",
            "--out",
            str(out),
        ]
    )
    lines = capfd.readouterr().err.strip().splitlines()
    assert rc == 1
    assert len(lines) == 1 and "environment variable VLMPOSE_UNSET_API_KEY is not set" in lines[0]
    assert not (out / "sessions").exists()


def test_bench_fails_when_every_task_errored_and_keeps_keys_out(tmp_path, capfd, monkeypatch):
    monkeypatch.setenv("VLMPOSE_FAKE_API_KEY", LONG_KEY)
    out = tmp_path / "b"
    with OpenAIServer(default=Reply(f"Incorrect API key provided: {LONG_KEY}", status=401)) as server:
        rc = main(
            [
                "bench",
                "--tasks",
                "2",
                "--views",
                "2",
                "--size",
                "64",
                "--max-iterations",
                "1",
                "--oracle-target",
                "--concurrency",
                "2",
                "--model",
                "openai/x",
                "--api-base",
                server.url,
                "--api-key-env",
                "VLMPOSE_FAKE_API_KEY",
                "--out",
                str(out),
            ]
        )
    stdout, stderr = capfd.readouterr()
    assert rc == 1
    assert "every task ended in an error" in stderr.strip().splitlines()[-1]
    rows = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines() if x.strip()]
    assert len(rows) == 2 and all(r["status"] == "error" for r in rows)
    assert LONG_KEY not in stdout + stderr + files_text(out)


@pytest.mark.parametrize(
    "text",
    [
        LONG_KEY,
        SHORT_KEY,
        "AIzaSyA1b2C3d4E5f6G7h8I9j0KlMnOpQrStUv",
        "ghp_a1B2c3D4e5F6g7H8i9J0k1L2m3N4o5P6q7R8",
        "Zx81kQ3vLm0pRt7sWy2bNc5dFh9jGa4eT6uY",
        f"my key is {SHORT_KEY}, thanks",
    ],
)
def test_key_shapes_are_recognised_and_redacted(text):
    assert looks_like_key(text)
    assert REDACTED in redact(text) and "sk-abc" not in redact(text)


@pytest.mark.parametrize(
    "text",
    [
        "OPENAI_API_KEY",
        "gpt-5.2",
        "openai/Qwen2.5-VL-72B-Instruct",
        "heuristic",
        "replay:/tmp/session-20261216",
        "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855",  # a sha256 digest
        "the_mug_is_left_of_the_plate_Version2",
        "ThisIsAVeryLongIdentifierName2ForTesting",
        "/tmp/pytest-of-root/pytest-12/test_something_long_name0/session/images/step0003_view01.png",
        "Place the mug to the right of the plate, handle facing left",
        "the bearer of the plate; the API key (HTTP 401)",
    ],
)
def test_ordinary_text_is_not_taken_for_a_key(text):
    assert not looks_like_key(text)
    assert redact(text) == text


def test_the_value_of_a_key_variable_is_a_key_at_any_length(monkeypatch):
    monkeypatch.setenv("SOME_SERVICE_TOKEN", "abc123")
    assert looks_like_key("abc123") and redact("token abc123 here") == f"token {REDACTED} here"
    assert not looks_like_key("abc124")


def test_the_viewer_warns_who_can_drive_it_when_bound_to_the_network():
    from vlmpose_viewer.main import exposure_note

    for token, who in ((True, "anyone with the printed link"), (False, "anyone who can reach this port")):
        note = exposure_note("0.0.0.0", token)
        assert "0.0.0.0" in note and who in note and "read the session" in note
        assert len(note.splitlines()) == 1


@pytest.mark.parametrize(
    "url,redacted",
    [
        ("http://user:hunter2@host:8000/v1", "http://user:[redacted key]@host:8000/v1"),
        ("https://host/v1?key=abc&model=x", "https://host/v1?key=[redacted key]&model=x"),
        (
            "https://host/v1?api_key=abc&access_token=def&sig=ghi&X-Amz-Signature=jkl",
            "https://host/v1?api_key=[redacted key]&access_token=[redacted key]&sig=[redacted key]"
            "&X-Amz-Signature=[redacted key]",
        ),
        ("http://127.0.0.1:8000/v1?design=a&user=me", "http://127.0.0.1:8000/v1?design=a&user=me"),
        ("see http://u:p4ss@h/v1, then", "see http://u:[redacted key]@h/v1, then"),
        ("http://myproxypass2024@127.0.0.1:9/v1", "http://[redacted key]@127.0.0.1:9/v1"),  # a user alone is a token
        (
            "http://h/v1?pass=hunter2&session=s1&code=c2",
            "http://h/v1?pass=[redacted key]&session=[redacted key]&code=[redacted key]",
        ),
        ("http://h/v1;token=abc;x=1", "http://h/v1;token=[redacted key];x=1"),
    ],
)
def test_urls_lose_their_credentials_and_keep_the_rest(url, redacted):
    from vlmpose_core.secrets import redact_deep

    assert redact(url) == redacted
    assert redact_deep({"api_base": [url]}) == {"api_base": [redacted]}


def test_a_basic_authorization_header_is_redacted():
    assert redact("Authorization: Basic dXNlcjpwYXNzd29yZA==") == "Authorization: Basic [redacted key]"
