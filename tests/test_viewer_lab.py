"""The viewer's Prompt lab tab through the real server, viser's websocket protocol and the loopback model server.

A short real session (the heuristic: view choice, target selection, two evaluations) is asked
again from the page with an evaluator variant whose text the loopback server answers "Yes" to
(and "No" to any other): the tab's summary must show the figures `vlmpose prompts compare`
writes for the same inputs, and choosing a flipped step selects it with both answers and the diff.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from openai_server import Reply, openai_server  # noqa: E402,F401 - fixture
from test_viewer import KITCHEN, press_step, start_app, wait_ready  # noqa: E402
from viser_client import ViserTestClient  # noqa: E402
from vlmpose_core.cli.main import main as cli_main  # noqa: E402

pytestmark = pytest.mark.skipif(not KITCHEN.exists(), reason="needs sample_scenes/kitchen.glb")

YES = '{"Faithfulness": "Yes", "Image number": 1, "Reasoning": "lenient"}'
NO = '{"Faithfulness": "No", "Image number": 1, "Reasoning": "strict"}'
FIGURES = (
    "steps",
    "agreement",
    "agreement_of",
    "flips",
    "parse_failures",
    "reasks",
    "accuracy",
    "unscored",
    "tokens",
    "cost",
    "recorded_tokens",
)


def lab_summary(c: ViserTestClient) -> str | None:
    return next((md for md in c.markdown_texts() if md.startswith("**Lab summary**")), None)


def newest_run(tmp_path: Path) -> Path:
    return max((tmp_path / "session" / "lab").iterdir())


def test_lab_tab_runs_a_variant_matches_the_cli_and_opens_a_flipped_step(tmp_path, openai_server):  # noqa: F811
    openai_server.responder = lambda req: YES if "LENIENT" in (req.messages[0].get("content") or "") else NO
    app = start_app(tmp_path / "session")
    c = ViserTestClient(app.url)
    try:
        wait_ready(c)
        for title in (
            "### #0 View choice",
            "### #1 Target selection",
            "### #2 Evaluation",
            "### #3 Proposal",
            "### #4 Apply action",
            "### #5 Evaluation",
        ):
            press_step(c, title)
        template = c.value("Template text")
        c.set_value("Template text", "LENIENT: accept a scene that is close enough.\n" + template)
        c.set_value("Lab model", "openai/lab-test")
        c.set_value("Lab API base", openai_server.url)
        c.set_value("Lab concurrency", 2)
        c.wait_for(lambda cl: cl.value("Lab API base") == openai_server.url, 5, "the fields reached the server")
        c.click("Run lab")
        table = c.wait_for(lab_summary, 30, "the lab summary")
        status = next(md for md in c.markdown_texts() if md.startswith("**Lab done**"))
        out = Path(re.search(r"results in `([^`]+)`", status).group(1))
        assert out.parent.resolve() == (tmp_path / "session" / "lab").resolve()
        tab = json.loads((out / "summary.json").read_text())
        assert (out / "compare.jsonl").is_file() and (out / "report.md").is_file()
        assert (out / "prompts" / "evaluator.txt").read_text().startswith("LENIENT")
        assert len(openai_server.chat_requests) == 2  # the two evaluations, nothing else

        # the CLI on the same inputs: the same figures
        cli_out = tmp_path / "cli"
        assert (
            cli_main(
                [
                    "prompts",
                    "compare",
                    str(tmp_path / "session"),
                    "--role",
                    "evaluator",
                    "--prompts",
                    str(out / "prompts"),
                    "--model",
                    "openai/lab-test",
                    "--api-base",
                    openai_server.url,
                    "--out",
                    str(cli_out),
                ]
            )
            == 0
        )
        cli = json.loads((cli_out / "summary.json").read_text())
        assert {k: tab[k] for k in FIGURES} == {k: cli[k] for k in FIGURES}
        assert tab["steps"] == 2 and tab["tokens"] == {"prompt": 200, "completion": 40}  # 100/20 a call
        flips = cli["flips"]["no_to_yes"]
        assert flips >= 1, "the heuristic said No at least once; the variant says Yes"
        assert f"| steps | {cli['steps']} |" in table and f"| {flips} |" in table.replace(" / ", " | ")
        assert f"{cli['agreement']:.1%}" in table and "tokens prompt / completion | 200 / 40" in table

        # the flipped steps are listed; choosing one selects it with both answers and the template diff
        _, entry = c.component("Lab changed step")
        labels = [o for o in entry["props"]["options"] if o.startswith("#")]
        assert len(labels) == 2 - round(cli["agreement"] * 2) and all(o.endswith("No → Yes") for o in labels)
        first = labels[0]
        step = int(first[1:].split(":")[0])
        c.set_value("Timeline step", 0)
        c.wait_for(lambda cl: cl.value("Go to step #") == 0, 10, "step #0 selected")
        c.set_value("Lab changed step", first)
        c.wait_for(lambda cl: cl.value("Go to step #") == step, 10, f"step #{step} selected in the timeline")
        c.wait_for(
            lambda cl: any(md.startswith(f"### #{step} Evaluation") for md in cl.markdown_texts()),
            10,
            "the step's entry",
        )
        answers = next(md for md in c.markdown_texts() if md.startswith(f"**Step #{step}**"))
        assert "| No" in answers and "| Yes<br>lenient |" in answers
        assert any("+LENIENT: accept" in h for h in c.html_texts())

        # Stop: the call in flight is written, no new call is made, the figures cover what finished
        openai_server.responder = lambda req: Reply(YES, delay=1.0)
        c.set_value("Lab concurrency", 1)
        c.set_value("Lab steps", "All branches")
        calls = len(openai_server.chat_requests)
        c.click("Run lab")
        c.wait_for(lambda cl: len(openai_server.chat_requests) > calls, 10, "the first call of the run")
        c.click("Stop lab")
        c.wait_for(
            lambda cl: any(md.startswith("**Lab done** (stopped early") for md in cl.markdown_texts()),
            10,
            "the stopped run's summary",
        )
        stopped = json.loads((newest_run(tmp_path) / "summary.json").read_text())
        assert stopped["steps"] == 1 and len(openai_server.chat_requests) == calls + 1

        # a variant folder with an unknown placeholder: one line in the tab, no call
        bad = tmp_path / "bad"
        bad.mkdir()
        (bad / "evaluator.txt").write_text("Judge {no_such_placeholder}\n")
        calls = len(openai_server.chat_requests)
        c.set_value("Lab template folder", str(bad))
        c.wait_for(lambda cl: cl.value("Lab template folder") == str(bad), 5, "the folder field")
        c.click("Run lab")
        failed = c.wait_for(
            lambda cl: next((md for md in cl.markdown_texts() if md.startswith("**Lab run failed:**")), None),
            10,
            "the refusal",
        )
        assert "no_such_placeholder" in failed and "\n" not in failed and "Traceback" not in failed
        assert len(openai_server.chat_requests) == calls
    finally:
        c.close()
        app.close()


def _events(session: Path) -> list[dict]:
    return [json.loads(x) for x in (session / "steps.jsonl").read_text().splitlines() if x.strip()]


def _use_template(c: ViserTestClient, session: Path, text: str) -> None:
    """Type ``text`` into the Prompts tab and press Use edited template; wait for its event in the session."""
    before = sum(e["event"] == "set_template" for e in _events(session))
    c.set_value("Template text", text)
    c.wait_for(lambda cl: cl.value("Template text") == text, 5, "the template text reached the server")
    c.click("Use edited template")
    c.wait_for(
        lambda cl: sum(e["event"] == "set_template" for e in _events(session)) > before, 10, "the set_template event"
    )


def test_lab_diff_shows_the_text_the_step_was_asked_with_not_the_one_in_use(tmp_path, openai_server):  # noqa: F811
    openai_server.responder = lambda req: YES if "LENIENT" in (req.messages[0].get("content") or "") else NO
    session = tmp_path / "session"
    app = start_app(session)
    c = ViserTestClient(app.url)
    try:
        wait_ready(c)
        shipped = c.wait_for(lambda cl: cl.value("Template text") or None, 10, "the evaluator template")
        _use_template(c, session, "OLD RULES: judge as a strict referee.\n" + shipped)
        for title in ("### #0 View choice", "### #1 Target selection", "### #2 Evaluation"):
            press_step(c, title)
        _use_template(c, session, "NOW RULES: in use after the step, never asked.\n" + shipped)
        c.set_value("Template text", "LENIENT: accept a scene that is close enough.\n" + shipped)
        c.set_value("Lab model", "openai/lab-test")
        c.set_value("Lab API base", openai_server.url)
        c.wait_for(lambda cl: cl.value("Lab API base") == openai_server.url, 5, "the fields reached the server")
        c.click("Run lab")
        c.wait_for(lab_summary, 30, "the lab summary")
        step = next(e for e in _events(session) if e["event"] == "step" and e["kind"] == "evaluate")
        version = step["prompt_versions"]["evaluator"]
        kept = [e for e in _events(session) if e["event"] == "template_text" and e["version"] == version]
        assert len(kept) == 1 and kept[0]["text"].startswith("OLD RULES")  # the session kept the asked text

        _, entry = c.component("Lab changed step")
        label = next(o for o in entry["props"]["options"] if o.startswith(f"#{step['index']}:"))
        c.set_value("Lab changed step", label)
        diff = c.wait_for(
            lambda cl: next((h for h in cl.html_texts() if f"recorded (version {version})" in h), None),
            10,
            "the template diff of the chosen step",
        )
        assert "-OLD RULES: judge as a strict referee." in diff and "+LENIENT: accept" in diff
        assert "NOW RULES" not in diff  # the template in use now is not what the step was asked with
    finally:
        c.close()
        app.close()
