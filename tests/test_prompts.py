"""Prompt templates: shipped files, filled from the scene's frame, clear errors on bad placeholders."""

from __future__ import annotations

from importlib import resources

import pytest

from scripted_agent import NO, YES, action, scripted_engine
from vlmpose_core.engine.answers import ANSWER_TYPES
from vlmpose_core.errors import TemplateError
from vlmpose_core.geometry.frame import WorldFrame
from vlmpose_core.engine.prompts import TEMPLATE_NAMES, PromptSet, default_template, fill_template, frame_context
from command_lines import run_argv


def test_every_template_ships_in_the_prompt_package():
    files = {p.name for p in resources.files("vlmpose_prompts").iterdir()}
    for name in TEMPLATE_NAMES:
        assert f"{name}.txt" in files
        assert default_template(name).strip()


def test_missing_placeholder_names_template_and_field():
    with pytest.raises(TemplateError, match=r"template 'evaluator' uses \{colour_of_sky\}"):
        PromptSet().set_override("evaluator", "Judge {instruction} under a {colour_of_sky} sky")
    with pytest.raises(TemplateError, match=r"'memory_action' uses \{target\}"):
        fill_template("memory_action", "moved {target}", {"iteration": 1})
    # JSON braces are literal text, not placeholders
    assert (
        fill_template("x", '{"Image number": 1} for {instruction}', {"instruction": "c"}) == '{"Image number": 1} for c'
    )


@pytest.mark.parametrize(
    "kind, template",
    [
        ("evaluator", "evaluator"),
        ("proposer", "proposer"),
        ("proposer", "proposer_euler"),
        ("view_choice", "view_choice"),
        ("target_selection", "target_selection"),
    ],
)
def test_role_templates_state_the_answer_keys(kind, template):
    text = default_template(template)
    for field in ANSWER_TYPES[template].model_fields.values():
        if field.alias != "Target object" or template.startswith("proposer") or kind == "target_selection":
            assert f'"{field.alias}"' in text, (template, field.alias)


def test_prompts_carry_axes_rules_and_frame_words(kitchen_scene):
    engine, agent = scripted_engine(kitchen_scene, {"evaluator": [NO, YES], "proposer": [action((0.5, 0, 0))]})
    engine.run()
    prop = agent.of_role("proposer")[0]
    text = prop.system + prop.user
    for needle in (
        "red arrow is +x",
        "green arrow is +y",
        "blue arrow is +z",
        "exactly 1 unit long",
        "right-hand rule",
        "a positive angle about x turns +y toward +z",
        "about y turns +z toward +x",
        "about z turns +x toward +y",
        "front means +z",
        "left means -x",
        "top (above) means +y",
        '"Dominant rotation axis"',
        "mug",
        "plate",
        "put the mug to the left of the plate",
    ):
        assert needle in text, needle
    ev = agent.of_role("evaluator")[0]
    for needle in ("Presence", "Relation", "interpenetration", "Orientation", "2 rendered view(s)", "1 to 2"):
        assert needle in ev.system, needle


def test_direction_words_come_from_the_frame():
    z_up = frame_context(WorldFrame.z_up())
    assert z_up["front_axis"] == "+x" and z_up["up_axis"] == "+z" and z_up["right_axis"] == "+y"
    assert (z_up["x_plus"], z_up["z_plus"]) == ("front", "up")
    text = PromptSet().fill(
        "axes_overlay",
        {
            **z_up,
            "target": "mug",
            "instruction": "",
            "n_images": 1,
            "image_range": "1",
            "iteration": 1,
            "max_iterations": 5,
        },
    )
    assert "front means +x" in text and "top (above) means +z" in text and "+x (red) points to the front" in text


def test_override_directory_and_viewer_edit(kitchen_scene, tmp_path):
    (tmp_path / "evaluator.txt").write_text("SYSTEM for {target}\n=== USER ===\nJudge: {instruction}\n")
    prompts = PromptSet(directory=tmp_path)
    assert prompts.text("evaluator").startswith("SYSTEM for")
    assert prompts.text("proposer") == default_template("proposer")
    engine, agent = scripted_engine(kitchen_scene, {"evaluator": [NO, YES], "proposer": [action((0.5, 0, 0))]})
    engine.step()
    engine.set_template("proposer", "Move the {target} now.\n=== USER ===\n{instruction}")
    engine.run()
    prop = agent.of_role("proposer")[0]
    assert prop.system == "Move the mug now." and prop.user == "put the mug to the left of the plate"
    with pytest.raises(TemplateError):
        engine.set_template("proposer", "{nope}")


def test_a_bad_prompt_folder_is_refused_before_any_model_call(kitchen_path, tmp_path, capsys):
    from vlmpose_core.cli.main import main

    folder = tmp_path / "prompts"
    folder.mkdir()
    (folder / "evaluator.txt").write_text("Judge {instruction} in {bogus_field}")
    with pytest.raises(TemplateError, match=r"'evaluator' uses \{bogus_field\}"):
        PromptSet(directory=folder)
    out = tmp_path / "run"
    assert (
        main(
            run_argv(
                kitchen_path,
                "put the mug left of the plate",
                out,
                "--prompts",
                str(folder),
                "--size",
                "64",
                "--views",
                "2",
            )
        )
        == 1
    )
    assert "bogus_field" in capsys.readouterr().err
    assert not (out / "steps.jsonl").exists()  # nothing was asked of any model
    (folder / "evaluator.txt").unlink()
    (folder / "evalutor.txt").write_text("typo in the file name")
    with pytest.raises(TemplateError, match="'evalutor.txt', which is not a template name"):
        PromptSet(directory=folder)


def test_a_copy_of_the_shipped_prompt_folder_is_a_valid_prompt_folder(tmp_path):
    for item in resources.files("vlmpose_prompts").iterdir():
        if item.name.endswith(".txt"):
            (tmp_path / item.name).write_text(item.read_text(encoding="utf-8"))
    prompts = PromptSet(directory=tmp_path)
    assert prompts.text("evaluator") == default_template("evaluator")


@pytest.mark.parametrize("evaluator_axes", [False, True])
def test_arrow_colours_are_named_only_for_images_that_show_the_arrows(kitchen_scene, evaluator_axes):
    engine, agent = scripted_engine(
        kitchen_scene, {"evaluator": [NO, YES], "proposer": [action((0.5, 0, 0))]}, evaluator_axes=evaluator_axes
    )
    engine.run()
    ev, prop = agent.of_role("evaluator")[0], agent.of_role("proposer")[0]
    import re

    colours = ("red", "green", "blue")

    def words(text: str) -> set[str]:
        return set(re.findall(r"[a-z]+", text.lower()))

    assert set(colours) <= words(prop.system + prop.user)  # the proposer's image always has arrows
    named = [c for c in colours if c in words(ev.system + ev.user)]
    assert named == (list(colours) if evaluator_axes else [])
