"""The lenient answer parser accepts what models really write and names what is wrong."""

import pytest

from vlmpose_core.answers import AnswerLimits, parse_answer, response_schema
from vlmpose_core.errors import AnswerError


def test_code_fence_key_variants_and_unknown_keys():
    text = 'Sure!\n```json\n{"target_object": "mug", "TRANSLATION": [1, 0, -0.5],\n "dominant-rotation-axis": "Y", "angle": -30, "confidence": 0.9}\n```'
    p = parse_answer("proposer", text)
    assert p.translation == (1.0, 0.0, -0.5)
    assert p.dominant_rotation_axis == "y" and p.angle == -30.0 and p.target_object == "mug"


def test_evaluator_yes_no_variants_and_round_trip():
    e = parse_answer("evaluator", '{"faithfulness": "yes.", "image_number": 3, "reasoning": "ok"}', AnswerLimits(n_images=10))
    assert e.faithful and e.image_number == 3
    assert parse_answer("evaluator", e.to_wire()) == e
    assert e.to_wire() == {"Faithfulness": "Yes", "Image number": 3, "Reasoning": "ok"}


def test_euler_answer():
    p = parse_answer("proposer_euler", '{"Translation": [0,0,0], "Rotation": [10, 0, -90]}')
    assert p.rotation == (10.0, 0.0, -90.0)


@pytest.mark.parametrize(
    "kind,text,needle",
    [
        ("evaluator", "I think it looks fine", "not a JSON object"),
        ("evaluator", '{"Faithfulness": "Yes", "Image number": 11', "not a JSON object"),
        ("evaluator", '{"Faithfulness": "Yes", "Image number": 11}', "numbered 1 to 10"),
        ("evaluator", '{"Faithfulness": "Maybe", "Image number": 1}', '"Faithfulness"'),
        ("proposer", '{"Translation": [NaN, 0, 0], "Dominant rotation axis": "x", "Angle": 0}', "finite"),
        ("proposer", '{"Translation": [1, 0, 0], "Dominant rotation axis": "w", "Angle": 0}', "Dominant rotation axis"),
        ("proposer", '{"Translation": [80, 0, 0], "Dominant rotation axis": "x", "Angle": 0}', "implausibly large"),
        ("proposer", '{"Translation": [1, 0, 0], "Dominant rotation axis": "x", "Angle": 720}', "Angle"),
        ("proposer", '{"Translation": [1, 0], "Dominant rotation axis": "x", "Angle": 0}', "three numbers"),
        ("target_selection", '{"Target label": 9, "Related labels": [1]}', "labelled 1 to 4"),
    ],
)
def test_bad_answers_name_the_problem(kind, text, needle):
    with pytest.raises(AnswerError, match=needle):
        parse_answer(kind, text, AnswerLimits(n_images=10, n_labels=4))


def test_schema_uses_wire_keys():
    schema = response_schema("proposer")
    assert set(schema["properties"]) >= {"Translation", "Dominant rotation axis", "Angle"}
