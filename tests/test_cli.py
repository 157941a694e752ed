"""The `vlmpose` command line: every mistake a user makes is one line on stderr and exit 1."""

import pytest

from vlmpose_core.cli.main import main
from command_lines import run_argv


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["run", "--scene", "{kitchen}", "--out", "{tmp}/a"], "--instruction TEXT is required"),
        (
            run_argv("{kitchen}", "put the mug left of the plate", "{tmp}/b", "--target", "cup"),
            "no object named 'cup'",
        ),
        (["run", "--instruction", "x", "--out", "{tmp}/c"], "no scene given"),
        (
            run_argv("{kitchen}", "move the table", "{tmp}/g", "--target", "table"),
            "'table' is scenery",
        ),
        (["render", "--scene", "{tmp}/missing.glb", "--out", "{tmp}/d"], "missing.glb"),
        (["render", "--scene", "{kitchen}", "--up", "+w", "--out", "{tmp}/e"], "+w"),
        (["render", "--scene", "{kitchen}", "--focus", "spaceship", "--out", "{tmp}/f"], "spaceship"),
    ],
)
def test_user_mistakes_are_one_clear_line(argv, needle, kitchen_path, tmp_path, capsys):
    argv = [a.format(kitchen=kitchen_path, tmp=tmp_path) for a in argv]
    assert main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert needle in err[0] and "Traceback" not in err[0]
    out = argv[argv.index("--out") + 1]
    assert not __import__("pathlib").Path(out).exists()  # a mistake leaves nothing behind


def test_resuming_with_other_settings_is_refused_and_the_same_command_resumes(kitchen_path, tmp_path, capsys):
    base = run_argv(
        kitchen_path,
        "Put the teacup behind the bowl",
        tmp_path / "s",
        "--size",
        "64",
        "--views",
        "2",
        "--max-iterations",
        "1",
    )
    assert main(base) == 0
    steps = (tmp_path / "s" / "steps.jsonl").read_text()
    capsys.readouterr()
    for extra, needle in (
        (["--euler"], "--euler not given (now given)"),
        (["--up", "+z"], "frame up +y"),
        (["--no-multiview"], "--no-multiview not given (now given)"),
        (["--views", "3"], "--views 2 (now 3)"),
        (["--model", "gpt-5.2"], "proposer model heuristic (now gpt-5.2)"),
        (["--target", "teacup", "--related", "bowl"], "--target None"),
        (["--prompts", str(tmp_path)], "--prompts None"),
    ):
        assert main(base + extra) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0] and "another --out" in err[0]
    assert (tmp_path / "s" / "steps.jsonl").read_text() == steps  # nothing was lost or added
    assert main(base) == 0


def test_run_resumes_a_session_the_viewer_stopped(kitchen_path, tmp_path):
    import json
    from types import SimpleNamespace

    from vlmpose_core.cli.scene_args import scene_args_of
    from vlmpose_core.scene.io import load_scene
    from vlmpose_core.agents.registry import Engine
    from vlmpose_core.engine.records import LoopConfig

    out = tmp_path / "s"
    args = SimpleNamespace(scene=str(kitchen_path))
    engine = Engine.create(
        load_scene(kitchen_path),
        "Put the teacup behind the bowl",
        model="heuristic",
        config=LoopConfig(views=2, size=64, max_iterations=2),
        session_dir=out,
        scene_args=scene_args_of(args),
    )
    engine.step()
    engine.stop("stopped by the user")  # what the viewer's Stop (or closing it) leaves behind
    engine.close()
    assert (
        main(
            run_argv(
                kitchen_path,
                "Put the teacup behind the bowl",
                out,
                "--size",
                "64",
                "--views",
                "2",
                "--max-iterations",
                "2",
            )
        )
        == 0
    )
    result = json.loads((out / "result.json").read_text())
    assert result["status"] in ("faithful", "max_iterations") and result["target"] == "teacup"


def test_run_with_a_missing_key_writes_nothing(kitchen_path, tmp_path, capsys, monkeypatch):
    """A model whose key variable is unset is refused in one line before a session folder is made."""
    monkeypatch.delenv("VLMPOSE_TEST_UNSET_API_KEY", raising=False)
    out = tmp_path / "run"
    code = main(
        run_argv(
            kitchen_path,
            "Put the mug left of the plate",
            out,
            "--model",
            "openai/local",
            "--api-base",
            "http://127.0.0.1:9/v1",
            "--api-key-env",
            "VLMPOSE_TEST_UNSET_API_KEY",
        )
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1 and "VLMPOSE_TEST_UNSET_API_KEY" in err[0], err
    assert not out.exists()


def test_the_core_names_fields_and_the_command_line_names_their_flags(kitchen_path, tmp_path, capsys):
    from vlmpose_core.engine.records import LoopConfig
    from vlmpose_core.errors import VlmposeError
    from vlmpose_core.scene.io import load_scene_from_args

    with pytest.raises(VlmposeError) as size:
        LoopConfig(size=8)
    with pytest.raises(VlmposeError) as scene:
        load_scene_from_args({})
    for exc in (size, scene):  # the Python API's names, no flag of a command line
        assert "--" not in str(exc.value)
    assert str(size.value) == "`size` must be between 32 and 4096 pixels, got 8"
    assert "pass `scene` (a path" in str(scene.value) and "`rgbd` (a folder)" in str(scene.value)

    assert main(["run", "--instruction", "x", "--out", str(tmp_path / "a")]) == 1
    no_scene = capsys.readouterr().err.strip().splitlines()
    assert main(run_argv(kitchen_path, "x", tmp_path / "b", "--related", "bowl")) == 1
    related = capsys.readouterr().err.strip().splitlines()
    with pytest.raises(SystemExit):
        main(run_argv(kitchen_path, "x", tmp_path / "c", "--size", "8"))
    bound = capsys.readouterr().err.strip().splitlines()[-1]
    assert len(no_scene) == 1 and "pass --scene (a path" in no_scene[0] and "or --rgbd (a folder)" in no_scene[0]
    assert related == ["vlmpose run: error: --related needs --target too (or give neither and let the model select)"]
    assert bound.endswith("argument --size: --size must be between 32 and 4096 pixels, got 8")
    assert "`" not in " ".join(no_scene + related + [bound])
    assert not any((tmp_path / name).exists() for name in "abc")  # nothing written


@pytest.mark.parametrize(
    "command, needed",
    [
        (["run"], ["--out", "x"]),
        (["bench"], []),
        (["render"], ["--out", "x"]),
        (["doctor"], ["--model", "m"]),
        ("viewer", []),
    ],
)
def test_every_loop_flag_takes_its_default_and_bounds_from_the_loop_settings(command, needed):
    """`--views`, `--size`, `--max-iterations` ... of every command (and the viewer) are LoopConfig's fields:
    the same default, the bounds it checks stated in the help, the value read back as the field's."""
    import dataclasses
    import re

    import argparse
    import importlib

    from vlmpose_core.engine.config import LOOP_BOUNDS, LoopConfig

    if command == "viewer":
        from vlmpose_viewer.main import build_parser as viewer_parser

        parser = viewer_parser()
    else:  # the command's own parser, as `vlmpose COMMAND` has it
        parser = argparse.ArgumentParser(prog=f"vlmpose {command[0]}")
        importlib.import_module(f"vlmpose_core.cli.commands.{command[0]}").add_arguments(parser)
    text = parser.format_help()
    args = vars(parser.parse_args(needed))
    defaults = dataclasses.asdict(LoopConfig())
    from vlmpose_core.cli.fields import flag_of

    given = {
        name: value
        for name, value in args.items()  # render's --axes NAME is no loop setting
        if name in defaults and re.search(rf"{flag_of(name)}\b", text)
    }
    assert given and given == {name: defaults[name] for name in given}
    text = " ".join(text.split())
    from vlmpose_core.cli.commands.loop_options import AGENT_FLAGS
    from vlmpose_core.cli.fields import fields_with_flags

    assert all(fields_with_flags()[opt] == flag for flag, _dest, opt, *_ in AGENT_FLAGS if opt in fields_with_flags())
    for name, (low, high) in LOOP_BOUNDS.items():
        flag = "--" + name.replace("_", "-")
        if name in given:
            assert re.search(rf"{flag} \S+ [^(]*\({low}-{high}, default {defaults[name]}\)", text), (flag, text)


def test_bench_ablation_flags_and_ablations_run_each_configuration(tmp_path, capsys):
    """`vlmpose bench --no-memory --ablations euler,full` runs the configurations its flags name, each with its own
    switches (an ablation flag or `--ablations` used to end the command with a traceback)."""
    import json

    out = tmp_path / "bench"
    code = main(
        [
            "bench",
            "--tasks",
            "1",
            "--model",
            "heuristic",
            "--views",
            "2",
            "--size",
            "64",
            "--max-iterations",
            "1",
            "--concurrency",
            "1",
            "--no-memory",
            "--ablations",
            "euler,full",
            "--out",
            str(out),
        ]
    )
    err = capsys.readouterr().err
    assert code == 0 and "Traceback" not in err, err
    configs = {c["name"]: c["loop"] for c in json.loads((out / "bench.json").read_text())["configs"]}
    assert {name: (loop["memory"], loop["euler"]) for name, loop in configs.items()} == {
        "no-memory": (False, False),
        "euler+no-memory": (False, True),
        "full": (True, False),
    }
    rows = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    assert sorted(r["config"] for r in rows) == sorted(configs)  # one task, each configuration
