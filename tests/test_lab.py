"""The prompt lab (`vlmpose prompts compare` / `list`) against the loopback OpenAI-compatible server.

The recorded session: on the kitchen, "put the mug to the left of the plate" (the mug starts
left of it), a scripted evaluator that always says No and a scripted proposer that moves the
mug 6 axis lengths right (off the goal, into the plate), 6 back, then not at all. So, by hand:

    step  kind      pose                 truth                      recorded right?
    0     evaluate  start (goal met)     met                        No: wrong
    1     propose   start                +6 right: farther          no
    3     evaluate  moved right          not met                    No: right
    4     propose   moved right          6 back: closer             yes
    6     evaluate  back at the start    met                        No: wrong
    7     propose   start                no move: stays met         yes

The server answers by the text of the prompt it gets, so a variant's answers follow its template.
"""

from __future__ import annotations

import base64
import io
import json
import re
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from openai_server import OpenAIServer, Reply, openai_server  # noqa: F401 - fixture
from scripted_agent import NO, action, scripted_engine
from vlmpose_core.bench import plots
from vlmpose_core.cli.main import main as cli_main
from vlmpose_core.engine.prompts import default_template, template_version
from vlmpose_core.engine.session import Session
from command_lines import MUG_BY_PLATE, SMALL_VIEWS, run_argv

YES = '{"Faithfulness": "Yes", "Image number": 1, "Reasoning": "close enough"}'
STAY = (
    '{"Target object": "mug", "Reasoning": "leave it", "Translation": [0, 0, 0], '
    '"Dominant rotation axis": "z", "Angle": 0}'
)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    from vlmpose_core.scene.io import load_scene

    scene = load_scene(Path(__file__).resolve().parents[1] / "sample_scenes" / "kitchen.glb")
    root = tmp_path_factory.mktemp("lab") / "session"
    engine, _ = scripted_engine(
        scene,
        {"evaluator": [NO], "proposer": [action((6, 0, 0)), action((-6, 0, 0)), action((0, 0, 0))]},
        session_dir=root,
    )
    engine.run()
    engine.close()
    assert [r.kind for r in engine.steps] == ["evaluate", "propose", "apply"] * 3
    return root


def variant_dir(tmp_path: Path, role: str, extra: str) -> Path:
    folder = tmp_path / f"variant-{role}"
    folder.mkdir(exist_ok=True)
    (folder / f"{role}.txt").write_text(extra.strip() + "\n" + default_template(role), encoding="utf-8")  # system part
    return folder


def compare(sources, role, prompts, server, out, *extra) -> int:
    return cli_main(
        [
            "prompts",
            "compare",
            *map(str, sources),
            "--role",
            role,
            "--prompts",
            str(prompts),
            "--model",
            "openai/lab-test",
            "--api-base",
            server.url,
            "--retries",
            "0",
            "--retry-backoff",
            "0.01",
            "--out",
            str(out),
            *extra,
        ]
    )


def heuristic_compare(source: Path, prompts: Path, out: Path) -> int:
    """``vlmpose prompts compare`` of the evaluator on ``source`` by the heuristic (which reads no prompt)."""
    return cli_main(
        ["prompts", "compare", str(source), "--role", "evaluator", "--prompts", str(prompts)]
        + ["--model", "heuristic", "--out", str(out)]
    )


def system_of(request) -> str:
    return request.messages[0]["content"] if request.messages[0]["role"] == "system" else ""


def test_evaluator_variant_flips_and_scores_as_counted_by_hand(recorded, openai_server, tmp_path, capsys):
    openai_server.responder = lambda req: YES if "LENIENT" in system_of(req) else NO_TEXT
    prompts = variant_dir(tmp_path, "evaluator", "\nLENIENT: accept a scene that is close enough.\n")
    assert compare([recorded], "evaluator", prompts, openai_server, tmp_path / "out", "--concurrency", "3") == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    # variant: Yes at steps 0, 3, 6 (truth: met, not met, met) -> right, wrong, right; recorded No: wrong, right, wrong
    assert summary["steps"] == 3 and summary["agreement"] == 0.0 and summary["agreement_of"] == 3
    assert summary["flips"] == {"yes_to_no": 0, "no_to_yes": 3}
    assert summary["parse_failures"] == {"recorded": 0, "variant": 0} and summary["reasks"] == 0
    assert summary["unscored"] == 0 and "the instruction's parse and geometric checks" in summary["truth"]
    acc = summary["accuracy"]
    assert acc["n"] == 3 and acc["recorded"] == pytest.approx(1 / 3) and acc["variant"] == pytest.approx(2 / 3)
    assert acc["difference"] == pytest.approx(1 / 3)
    # Agresti-Min by hand: gained 2 (steps 0, 6), lost 1 (step 3), n 3 -> centre (2 - 1) / 5 = 0.2,
    # var ((2 + 1 + 1) - 1 / 5) / 25 = 0.152, half 1.96 * 0.38987 = 0.76413
    assert acc["ci95"] == pytest.approx([-0.56413, 0.96413], abs=1e-5)
    assert summary["tokens"] == {"prompt": 300, "completion": 60} and summary["cost"] is None  # server: 100/20 a call
    assert summary["recorded_tokens"] == {"prompt": 30, "completion": 15}  # the scripted agent: 10/5 a call
    rows = {r["step"]: r for r in map(json.loads, (tmp_path / "out" / "compare.jsonl").read_text().splitlines())}
    assert sorted(rows) == [0, 3, 6] and [rows[i]["truth"] for i in (0, 3, 6)] == [True, False, True]
    version = template_version((prompts / "evaluator.txt").read_text())
    assert all(
        r["prompt_versions"]["evaluator"] == version != r["recorded_prompt_versions"]["evaluator"]
        for r in rows.values()
    )
    # the same inputs: the recorded images (pixel for pixel) and the recorded memory turns
    session = Session.open(recorded)
    steps = {e["index"]: e for e in session.events() if e["event"] == "step"}
    matched = set()
    for req in openai_server.chat_requests:  # each call is the step whose recorded turns (0, 2 or 4) it carries
        text = "\n".join(req.texts())
        index = max(
            (i for i in (0, 3, 6) if all(m["text"] in text for m in steps[i]["memory"])),
            key=lambda i: len(steps[i]["memory"]),
        )
        matched.add(index)
        assert steps[index]["user"] in text and text.count("Iteration") == len(steps[index]["memory"])
        sent = [
            np.asarray(Image.open(io.BytesIO(base64.b64decode(u.split(",", 1)[1]))).convert("RGB"))
            for u in req.images()
        ]
        assert len(sent) == len(steps[index]["image_files"]) == 2
        assert all(np.array_equal(a, session.read_image(n)) for a, n in zip(sent, steps[index]["image_files"]))
    assert matched == {0, 3, 6}
    report = (tmp_path / "out" / "report.md").read_text()
    assert "| flips Yes -> No / No -> Yes | 0 / 3 |" in report
    assert "![Agreement and accuracy of the variant](agreement_accuracy.png)" in report
    with Image.open(tmp_path / "out" / "agreement_accuracy.png") as im:
        assert im.format == "PNG" and im.size == plots.SIZE_PX
    drawn = plots.lab_data(summary)  # the figure's bars are the summary's figures, in percent
    assert drawn["values"] == pytest.approx([0.0, 100 / 3, 200 / 3]) and drawn["difference"] == pytest.approx(100 / 3)
    assert [drawn["low"], drawn["high"]] == pytest.approx([-56.413, 96.413], abs=1e-3)
    for step in (0, 3, 6):
        assert f"`vlmpose-viewer --session {recorded} --step {step}`" in report
    assert "agreement 0.0%" in capsys.readouterr().out
    # the truth says why: the mug moved 6 L right is no longer left of the plate, and is in it
    assert rows[0]["truth_reason"] == rows[6]["truth_reason"] == "yes"
    assert rows[3]["truth_reason"].startswith("no: left of the plate: no (clearance ")
    assert "it interpenetrates the plate" in rows[3]["truth_reason"]
    row3 = next(line for line in report.splitlines() if "--step 3`" in line)
    assert "| False (no: left of the plate: no (clearance " in row3 and "interpenetrates the plate" in row3

    # prompts list: the recorded version and the variant's, with the steps and scores each got
    assert cli_main(["prompts", "list", str(recorded), str(tmp_path / "out")]) == 0
    table = capsys.readouterr().out
    shipped = template_version(default_template("evaluator", "default"))  # the recorded run's preset
    assert any(shipped in line and "recorded" in line and "1/3 (33%)" in line for line in table.splitlines())
    assert any(version in line and "variant" in line and "2/3 (67%)" in line for line in table.splitlines())


NO_TEXT = json.dumps(NO)


def test_a_recorded_call_that_got_no_answer_is_counted_apart_and_not_scored(recorded, openai_server, tmp_path):
    """A session whose evaluator call failed on the wire (a 503 after the retries) is no wrong answer."""
    failed = tmp_path / "failed"
    openai_server.script(Reply(status=503))
    assert (
        cli_main(
            run_argv(
                Path(__file__).resolve().parents[1] / "sample_scenes" / "kitchen.glb",
                "put the mug to the left of the plate",
                failed,
                "--model",
                "openai/rec-test",
                "--api-base",
                openai_server.url,
                "--retries",
                "0",
                *MUG_BY_PLATE,
                *SMALL_VIEWS,
            )
        )
        == 1
    )
    openai_server.reset()
    openai_server.responder = lambda req: YES if "LENIENT" in system_of(req) else NO_TEXT
    prompts = variant_dir(tmp_path, "evaluator", "\nLENIENT: accept a scene that is close enough.\n")
    assert compare([recorded, failed], "evaluator", prompts, openai_server, tmp_path / "out") == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["steps"] == 4
    acc = summary["accuracy"]  # the three scored steps of the recorded session only, as counted by hand above
    assert acc["n"] == 3 and acc["recorded"] == pytest.approx(1 / 3) and acc["variant"] == pytest.approx(2 / 3)
    assert acc["difference"] == pytest.approx(1 / 3)
    assert summary["parse_failures"] == {"recorded": 0, "variant": 0}
    assert summary["transport_failures"] == {"recorded": 1, "variant": 0}
    report = (tmp_path / "out" / "report.md").read_text()
    assert "| no answer at all, not scored (recorded / variant) | 1 / 0 |" in report


def test_proposer_variant_scored_by_whether_it_brings_the_goal_closer(recorded, openai_server, tmp_path):
    openai_server.responder = lambda req: STAY if "STILL" in system_of(req) else None
    prompts = variant_dir(tmp_path, "proposer", "\nSTILL: prefer small moves.\n")
    assert compare([recorded], "proposer", prompts, openai_server, tmp_path / "out") == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    # recorded: farther, closer, stays met -> F T T; variant (no move): stays met, stays off, stays met -> T F T
    assert summary["steps"] == 3 and summary["flips"] is None
    assert summary["agreement"] == pytest.approx(1 / 3)  # only step 7 (no move against no move) agrees
    acc = summary["accuracy"]
    assert (acc["n"], acc["recorded"], acc["variant"], acc["difference"]) == (
        3,
        pytest.approx(2 / 3),
        pytest.approx(2 / 3),
        0.0,
    )
    # gained 1 (step 1), lost 1 (step 4), n 3: centre 0, var (1 + 1 + 1) / 25 = 0.12, half 1.96 * 0.34641
    assert acc["ci95"] == pytest.approx([-0.67895, 0.67895], abs=1e-5)
    report = (tmp_path / "out" / "report.md").read_text()
    assert "| `session` | 1 | t [6.0, 0.0, 0.0], 0.0 deg about z | t [0.0, 0.0, 0.0], 0.0 deg about z |" in report
    rows = {r["step"]: r for r in map(json.loads, (tmp_path / "out" / "compare.jsonl").read_text().splitlines())}
    assert [rows[i]["correct"] for i in (1, 4, 7)] == [
        {"recorded": False, "variant": True},
        {"recorded": True, "variant": False},
        {"recorded": True, "variant": True},
    ]
    assert rows[4]["truth"]["before"] > 0 == rows[4]["truth"]["recorded_after"]


def test_unparseable_variant_answers_are_counted_not_fatal(recorded, openai_server, tmp_path):
    openai_server.responder = lambda req: "I would rather not say." if "GARBLE" in system_of(req) else None
    prompts = variant_dir(tmp_path, "evaluator", "\nGARBLE\n")
    assert compare([recorded], "evaluator", prompts, openai_server, tmp_path / "out", "--reasks", "1") == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["parse_failures"] == {"recorded": 0, "variant": 3} and summary["agreement"] is None
    assert summary["accuracy"]["variant"] == 0.0 and summary["accuracy"]["recorded"] == pytest.approx(1 / 3)
    assert len(openai_server.chat_requests) == 6  # each step asked, then re-asked once
    assert summary["tokens"] == {"prompt": 600, "completion": 120}


def test_a_model_failing_midway_keeps_finished_rows_and_a_rerun_continues(
    recorded, openai_server, tmp_path, capsys, monkeypatch
):
    calls = []
    monkeypatch.chdir(recorded.parent)  # the first run names the session relatively, the re-run absolutely

    def flaky(req):
        calls.append(req)
        return NO_TEXT if len(calls) <= 2 else Reply("overloaded", status=500)

    openai_server.responder = flaky
    prompts = variant_dir(tmp_path, "evaluator", "\nBe careful.\n")
    out = tmp_path / "out"
    assert compare([Path(recorded.name)], "evaluator", prompts, openai_server, out, "--concurrency", "1") == 1
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "vlmpose prompts: error: the model failed on step" in err and "run the same command again" in err
    assert "Traceback" not in err and len((out / "compare.jsonl").read_text().splitlines()) == 2
    openai_server.responder = lambda req: NO_TEXT
    before = len(openai_server.chat_requests)
    assert compare([recorded], "evaluator", prompts, openai_server, out, "--concurrency", "1") == 0
    assert len(openai_server.chat_requests) - before == 1  # only the step that failed is asked again
    rows = [json.loads(x) for x in (out / "compare.jsonl").read_text().splitlines()]
    assert sorted(r["step"] for r in rows) == [0, 3, 6]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["agreement"] == 1.0
    # every pair agrees (gained 0, lost 0, n 3): centre 0, var 1 / 25, half 1.96 * 0.2; not the point [0, 0]
    assert summary["accuracy"]["ci95"] == pytest.approx([-0.39199, 0.39199], abs=1e-5)
    # prompts list with both spellings of the session: each step and the session counted once
    assert cli_main(["prompts", "list", recorded.name, str(recorded), str(out)]) == 0
    table = [line for line in capsys.readouterr().out.splitlines() if line.startswith("evaluator")]
    assert (
        len(table) == 2 and re.search(r" recorded +3 +1 ", table[0]) and re.search(r" variant \(out\) +3 +1 ", table[1])
    ), table


def test_bad_input_is_one_line_before_any_call(recorded, openai_server, tmp_path, capsys):
    def one_line(rc: int, *words: str) -> None:
        err = capsys.readouterr().err.strip()
        assert rc == 1 and len(err.splitlines()) == 1 and "Traceback" not in err, err
        assert all(w in err for w in words), err

    good = variant_dir(tmp_path, "evaluator", "\n")
    one_line(compare([recorded], "view_choice", good, openai_server, tmp_path / "o1"), "no view_choice steps")
    bad = variant_dir(tmp_path, "proposer", "\nThe {mood} of the scene.\n")
    one_line(compare([recorded], "proposer", bad, openai_server, tmp_path / "o2"), "{mood}", "proposer")
    one_line(compare([tmp_path], "evaluator", good, openai_server, tmp_path / "o3"), "neither a session folder")
    assert openai_server.chat_requests == []


def test_a_bench_output_is_a_source_and_the_heuristic_ignores_prompts(tmp_path, capsys):
    assert (
        cli_main(
            [
                "bench",
                "--tasks",
                "2",
                "--views",
                "2",
                "--size",
                "64",
                "--concurrency",
                "2",
                "--max-iterations",
                "2",
                "--out",
                str(tmp_path / "bench"),
            ]
        )
        == 0
    )
    evaluations = 0
    for session in (tmp_path / "bench" / "sessions" / "full").iterdir():
        evaluations += sum(1 for e in Session.open(session).events() if e.get("kind") == "evaluate")
    prompts = variant_dir(tmp_path, "evaluator", "\nAnswer No unless you are certain.\n")
    assert heuristic_compare(tmp_path / "bench", prompts, tmp_path / "out") == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["steps"] == evaluations and summary["agreement"] == 1.0
    assert summary["flips"] == {"yes_to_no": 0, "no_to_yes": 0} and summary["accuracy"]["difference"] == 0.0
    assert summary["truth"] == "the benchmark's evaluator on the synthetic task's goal"


def test_an_empty_answer_is_a_parse_failure_not_a_transport_failure(recorded, openai_server, tmp_path):
    # a content filter's empty answer, with usage and without it: the run finishes and counts it
    prompts = variant_dir(tmp_path, "evaluator", "\nBLOCKED\n")
    for usage in ((100, 20), None):
        openai_server.responder = lambda req: (
            Reply("", usage=usage, finish="safety") if "BLOCKED" in system_of(req) else None
        )
        out = tmp_path / f"out-{usage is None}"
        assert compare([recorded], "evaluator", prompts, openai_server, out, "--reasks", "0") == 0
        summary = json.loads((out / "summary.json").read_text())
        assert summary["steps"] == 3 and summary["parse_failures"] == {"recorded": 0, "variant": 3}
        assert summary["accuracy"]["variant"] == 0.0 and summary["reasks"] == 0


def test_a_damaged_session_is_its_own_error_and_leaves_nothing_behind(recorded, openai_server, tmp_path, capsys):
    import shutil

    damaged = tmp_path / "damaged"
    shutil.copytree(recorded, damaged)
    (damaged / "session.json").write_text('{"version": 1, "header": ', encoding="utf-8")
    out = tmp_path / "out"
    assert compare([damaged], "evaluator", variant_dir(tmp_path, "evaluator", "\n"), openai_server, out) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err and "session.json is not JSON" in err, err
    assert "holds no evaluator steps" not in err
    assert not (out / "compare.jsonl").exists() and not (out / "lab.json").exists()
    assert openai_server.chat_requests == []


def test_an_open6dor_task_its_evaluator_skips_leaves_the_steps_unscored(tmp_path):
    from open6dor_fixture import make_task_folder
    from vlmpose_core.scene.assets import Placement, tabletop_scene

    scene = tabletop_scene([Placement("mug", 0.15, 0.0), Placement("box", -0.15, 0.05)])
    task = make_task_folder(
        tmp_path / "o6" / "task_refine_6dof" / "left" / "Place_the_mug_left",
        scene,
        target="mug",
        references=["box"],
        position_tag="left",
        rotation_instruction="it stands upright.",
        instruction="Place the mug to the left of the box on the table.",
        size=(360, 240),
    )
    config = json.loads((task / "task_config_new5.json").read_text())
    config["anno_target"]["annotation"]["it stands upright."]["stage"] = 2  # the reference skips stage-2 tasks
    (task / "task_config_new5.json").write_text(json.dumps(config))
    assert (
        cli_main(
            [
                "bench",
                "--suite",
                str(tmp_path / "o6"),
                "--model",
                "heuristic",
                "--size",
                "64",
                "--views",
                "2",
                "--max-iterations",
                "2",
                "--out",
                str(tmp_path / "bench"),
            ]
        )
        == 0
    )
    (result,) = [json.loads(x) for x in (tmp_path / "bench" / "results.jsonl").read_text().splitlines()]
    assert result["success"] is None  # the benchmark gives no verdict ...
    prompts = variant_dir(tmp_path, "evaluator", "\n")
    assert heuristic_compare(tmp_path / "bench", prompts, tmp_path / "out") == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["steps"] >= 1 and summary["unscored"] == summary["steps"]  # ... and neither does the lab
    assert summary["accuracy"] is None and "no truth is known" in summary["truth"]


def test_a_resume_with_another_server_or_image_option_is_refused(recorded, openai_server, tmp_path, capsys):
    openai_server.responder = lambda req: NO_TEXT
    prompts = variant_dir(tmp_path, "evaluator", "\n")
    out = tmp_path / "out"
    assert compare([recorded], "evaluator", prompts, openai_server, out) == 0
    capsys.readouterr()
    asked = len(openai_server.chat_requests)
    other_server = [
        "prompts",
        "compare",
        str(recorded),
        "--role",
        "evaluator",
        "--prompts",
        str(prompts),
        "--model",
        "openai/lab-test",
        "--api-base",
        "http://127.0.0.1:9/v1",
        "--out",
        str(out),
    ]
    for run, words in (
        (lambda: cli_main(other_server), "api_base"),
        (
            lambda: compare([recorded], "evaluator", prompts, openai_server, out, "--image-format", "jpeg"),
            "image_format: None there, 'jpeg' now",
        ),
    ):
        rc = run()
        err = capsys.readouterr().err.strip()
        assert rc == 1 and len(err.splitlines()) == 1 and "other settings" in err and words in err, err
    # a call-only option (timeout) may change: the finished comparison is simply found again
    assert compare([recorded], "evaluator", prompts, openai_server, out, "--timeout", "30") == 0
    assert len(openai_server.chat_requests) == asked


def test_python_api_compares_only_the_steps_kept(recorded, openai_server, tmp_path):
    """run_compare's ``keep`` (the viewer's "This branch"): only the kept steps are asked and summed."""
    from vlmpose_core.lab.compare import run_compare

    openai_server.responder = lambda req: YES if "LENIENT" in system_of(req) else NO_TEXT
    prompts = variant_dir(tmp_path, "evaluator", "\nLENIENT: accept a scene that is close enough.\n")
    summary = run_compare(
        [recorded],
        role="evaluator",
        prompts_dir=prompts,
        model="openai/lab-test",
        options={"api_base": openai_server.url, "max_retries": 0},
        out=tmp_path / "out",
        keep=lambda case: case.record.index == 3,
        stream=io.StringIO(),
    )
    # step 3 alone: truth not met, recorded No (right), variant Yes (wrong)
    assert summary["steps"] == 1 and summary["flips"] == {"yes_to_no": 0, "no_to_yes": 1}
    assert summary["accuracy"]["recorded"] == 1.0 and summary["accuracy"]["variant"] == 0.0
    assert len(openai_server.chat_requests) == 1
    assert [r["step"] for r in map(json.loads, (tmp_path / "out" / "compare.jsonl").read_text().splitlines())] == [3]


def test_a_bench_outputs_tasks_are_the_folders_bench_ran_not_folders_inside_them(recorded, tmp_path):
    """The lab finds a bench output's tasks as ``vlmpose bench`` does, stopping at a task folder: a folder
    inside one (here an old copy of the task whose config is cut short) is no task and stops nothing."""
    import shutil

    from vlmpose_core.lab.sources import open_sources

    task = tmp_path / "suite" / "task_refine_6dof" / "left" / "Place_the_mug_left"
    (task / "old").mkdir(parents=True)
    (task / "task_config_new5.json").write_text(json.dumps({"position_tag": "left"}))
    (task / "old" / "task_config_new5.json").write_text('{"position_tag": "le')
    bench = tmp_path / "bench"
    bench.mkdir()
    (bench / "bench.json").write_text(json.dumps({"suite": str(tmp_path / "suite")}))
    shutil.copytree(recorded, bench / "sessions" / "default" / "task_refine_6dof__left__Place_the_mug_left")
    sessions = open_sources([bench])
    try:
        assert [(s.task.path, s.task.problem) for s in sessions] == [(task, None)]
    finally:
        for s in sessions:
            s.close()
