"""The lenient answer parser accepts what models really write and names what is wrong."""

import pytest

from vlmpose_core.engine.answers import AnswerLimits, parse_answer, response_schema
from vlmpose_core.errors import AnswerError


def test_code_fence_key_variants_and_unknown_keys():
    text = 'Sure!\n```json\n{"target_object": "mug", "TRANSLATION": [1, 0, -0.5],\n "dominant-rotation-axis": "Y", "angle": -30, "confidence": 0.9}\n```'
    p = parse_answer("proposer", text)
    assert p.translation == (1.0, 0.0, -0.5)
    assert p.dominant_rotation_axis == "y" and p.angle == -30.0 and p.target_object == "mug"


def test_evaluator_yes_no_variants_and_round_trip():
    e = parse_answer(
        "evaluator", '{"faithfulness": "yes.", "image_number": 3, "reasoning": "ok"}', AnswerLimits(n_images=10)
    )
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


@pytest.mark.parametrize(
    "kind,text,field",
    [
        ("view_choice", '{"Image number": true}', '"Image number"'),
        ("evaluator", '{"Faithfulness": "Yes", "Image number": false}', '"Image number"'),
        ("target_selection", '{"Target label": true}', '"Target label"'),
        ("target_selection", '{"Target label": 1, "Related labels": [2, true]}', '"Related labels"'),
        ("proposer", '{"Translation": [true, 0, 0], "Dominant rotation axis": "x", "Angle": 0}', '"Translation"'),
        ("proposer", '{"Translation": [1, 0, 0], "Dominant rotation axis": "x", "Angle": true}', '"Angle"'),
        ("proposer_euler", '{"Translation": [0, 0, 0], "Rotation": [0, false, 0]}', '"Rotation"'),
    ],
)
def test_booleans_are_not_numbers(kind, text, field):
    with pytest.raises(AnswerError, match=rf"{field}: .*not (true|false)"):
        parse_answer(kind, text, AnswerLimits(n_images=4, n_labels=4))


def test_faithfulness_may_still_be_a_boolean():
    assert parse_answer("evaluator", '{"Faithfulness": true, "Image number": 1}').faithful


@pytest.mark.parametrize(
    "text",
    [
        '{"Image number": 1} {"Image number": 2}',
        'First {"Image number": 1}, then on reflection {"Image number": 2, "Reasoning": "better"}',
        '```json\n{"Image number": 1}\n```\n```json\n{"Image number": 2}\n```',
    ],
)
def test_two_different_objects_are_ambiguous(text):
    with pytest.raises(AnswerError, match="2 different JSON objects, so it is ambiguous"):
        parse_answer("view_choice", text, AnswerLimits(n_images=4))


@pytest.mark.parametrize(
    "text,number",
    [
        ('{"Image number": 3} and again: {"Image number": 3}', 3),  # the same object twice
        ('The format is {"Image number": 1}.\n```json\n{"Image number": 2}\n```', 2),  # the fenced one is the answer
        ('{"Image number": 4, "Reasoning": "a nested {\\"x\\": 1} is text", "extra": {"y": 2}}', 4),
    ],
)
def test_one_answer_with_other_braces_is_not_ambiguous(text, number):
    assert parse_answer("view_choice", text, AnswerLimits(n_images=4)).image_number == number


def test_lone_surrogate_escape_becomes_a_replacement_character():
    e = parse_answer("evaluator", r'{"Faithfulness": "No", "Image number": 1, "Reasoning": "half \ud83d emoji"}')
    assert e.reasoning == "half \ufffd emoji"
    e.reasoning.encode("utf-8")
    whole = parse_answer("evaluator", r'{"Faithfulness": "No", "Image number": 1, "Reasoning": "\ud83d\ude00"}')
    assert whole.reasoning == "\U0001f600"  # a complete pair stays the emoji


def test_answer_text_is_valid_unicode_and_capped():
    from vlmpose_core.engine.answers import MAX_ANSWER_CHARS, answer_text

    assert MAX_ANSWER_CHARS == 65_536
    assert answer_text("ok \ud83d \U0001f600") == "ok \ufffd \U0001f600"
    assert answer_text(None) == "" and answer_text("short") == "short"
    big = "x" * (5 * 1024 * 1024)
    cut = answer_text(big)
    assert cut == "x" * 65_536 + "… [cut: 5,242,880 characters, kept the first 65,536]"


def test_deeply_nested_answer_is_an_answer_error():
    with pytest.raises(AnswerError, match="not a JSON object"):
        parse_answer("view_choice", '{"a": [' * 3000)  # deeper than Python's recursion limit


def test_a_huge_value_is_not_quoted_back_whole():
    with pytest.raises(AnswerError) as info:
        parse_answer("evaluator", '{"Faithfulness": "' + "maybe " * 10000 + '", "Image number": 1}')
    assert len(str(info.value)) < 600
