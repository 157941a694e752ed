"""The instruction parser turns the relation/orientation vocabulary into a structured goal."""

from __future__ import annotations

import pytest

from vlmpose_core.errors import VlmposeError
from vlmpose_core.truth.instructions import Orientation, Relation, name_aliases, parse_instruction

NAMES = ["mug", "plate", "teapot", "teacup", "bowl", "bottle", "marker", "spoon", "box"]
PARTS = {
    "mug": ["up", "handle"],
    "teapot": ["up", "spout", "handle"],
    "bottle": ["up", "cap"],
    "marker": ["up", "cap"],
    "teacup": ["up", "handle"],
}


def parse(text, names=NAMES, **kw):
    return parse_instruction(text, names, scenery=["table"], parts=PARTS, **kw)


@pytest.mark.parametrize(
    "text, target, relations",
    [
        ("Place the mug to the left of the plate", "mug", [Relation("left", ("plate",))]),
        ("put the red mug on the right side of the bowl", "mug", [Relation("right", ("bowl",))]),
        ("Move the bottle in front of the box", "bottle", [Relation("front", ("box",))]),
        ("Put the spoon behind the teapot", "spoon", [Relation("back", ("teapot",))]),
        ("Put the mug on top of the box", "mug", [Relation("on", ("box",))]),
        ("set the teacup onto the plate", "teacup", [Relation("on", ("plate",))]),
        ("Place the spoon in the bowl", "spoon", [Relation("inside", ("bowl",))]),
        ("drop the marker into the mug", "marker", [Relation("inside", ("mug",))]),
        ("Place the marker between the bowl and the plate", "marker", [Relation("between", ("bowl", "plate"))]),
        ("Place the box at the center of the table", "box", [Relation("center", ("table",))]),
        ("Put the bowl in the middle of the other objects", "bowl", [Relation("center", ())]),
        (
            "Place the mug in the centre of the plate, the bowl and the box",
            "mug",
            [Relation("center", ("plate", "bowl", "box"))],
        ),
        ("Pour tea from the teapot into the teacup", "teapot", [Relation("pour", ("teacup",))]),
        # the object after the verb is the target even when the reference comes first
        ("To the left of the plate, place the mug", "mug", [Relation("left", ("plate",))]),
    ],
)
def test_relations_and_target(text, target, relations):
    goal = parse(text)
    assert goal.target == target
    assert list(goal.relations) == relations
    assert goal.orientations == ()


@pytest.mark.parametrize(
    "text, orientation",
    [
        ("Stand the bottle upright", Orientation("upright")),
        ("Turn the bottle upside down", Orientation("upside_down")),
        ("Lay the marker on its side", Orientation("lying")),
        ("place the bottle lying flat", Orientation("lying")),
        ("Rotate the mug so that its handle faces left", Orientation("facing", part="handle", direction="left")),
        ("the mug's handle pointing to the front", Orientation("facing", part="handle", direction="front")),
        ("turn the mug with its handle to the back", Orientation("facing", part="handle", direction="back")),
        ("the cap of the bottle pointing down", Orientation("facing", part="cap", direction="down")),
        ("the marker with the tip pointing up", Orientation("facing", part="cap", direction="up")),
        ("Turn the teapot so its spout points toward the cup", Orientation("facing", part="spout", toward="teacup")),
        ("rotate the teapot so the spout faces the viewer", Orientation("facing", part="spout", direction="front")),
        ("Rotate the mug so it faces right", Orientation("facing", part="handle", direction="right")),
    ],
)
def test_orientations(text, orientation):
    goal = parse(text)
    assert goal.orientations == (orientation,)
    assert goal.relations == ()


def test_open6dor_phrasing_parses_position_and_rotation():
    goal = parse(
        "Place the mug to the left of the plate on the table. We also need to specify the rotation: "
        "the handle of the mug facing right."
    )
    assert goal.target == "mug"
    assert goal.relations == (Relation("left", ("plate",)),)  # "on the table" only names the support
    assert goal.orientations == (Orientation("facing", part="handle", direction="right"),)
    assert goal.related == ("plate",)
    assert goal.describe() == "mug: left of plate; handle facing right"
    upright = parse("Place the mug behind the bowl on the table. We also need to specify the rotation: the mug upright")
    assert upright.relations == (Relation("back", ("bowl",)),) and upright.orientations == (Orientation("upright"),)


def test_upright_and_a_facing_part_are_both_kept():
    goal = parse("Place the mug upright with its handle facing right")
    assert set(goal.orientations) == {Orientation("upright"), Orientation("facing", part="handle", direction="right")}


def test_on_the_table_alone_is_a_relation_to_the_table():
    assert parse("put the mug on the table").relations == (Relation("on", ("table",)),)


def test_names_match_numbers_plurals_and_synonyms():
    names = ["mug", "mug_2", "red_box", "teacup"]
    aliases = name_aliases(names)
    assert aliases["mug"] == "mug" and aliases["mug 2"] == "mug_2" and aliases["mug_2"] == "mug_2"
    assert aliases["box"] == "red_box" and aliases["red box"] == "red_box" and aliases["cup"] == "teacup"
    goal = parse_instruction("Put mug 2 to the right of the box", names)
    assert goal.target == "mug_2" and goal.relations == (Relation("right", ("red_box",)),)
    # an ambiguous stem (two numbered mugs, no plain 'mug') names nothing
    assert "mug" not in name_aliases(["mug_1", "mug_2"])


def test_given_target_overrides_the_guess():
    goal = parse("the teapot next to the cup with the spout pointing toward the cup", target="teapot")
    assert goal.target == "teapot" and goal.orientations[0].toward == "teacup"


@pytest.mark.parametrize(
    "text, words",
    [
        ("make the kitchen look nice", "names none of the scene's objects"),
        ("Put the giraffe left of the zebra", "names none of the scene's objects"),
        ("Put the mug somewhere", "found no relation"),
        ("", "it is empty"),
        ("Turn the spoon so its blade faces left", "has no 'blade' part"),
    ],
)
def test_uninterpretable_instructions_say_why(text, words):
    with pytest.raises(VlmposeError) as info:
        parse(text)
    message = str(info.value)
    assert message.startswith("cannot interpret the instruction") and words in message
    assert "\n" not in message
