"""World frame: direction words follow the scene's up/front axes (docs/contracts.md)."""

import numpy as np
import pytest

from vlmpose_core.errors import VlmposeError
from vlmpose_core.geometry.frame import WorldFrame


def test_y_up_words_match_gltf_convention():
    f = WorldFrame.y_up()
    assert f.axis_words("x") == ("right", "left")
    assert f.axis_words("y") == ("up", "down")
    assert f.axis_words("z") == ("front", "back")
    np.testing.assert_allclose(f.direction("behind"), [0, 0, -1])
    np.testing.assert_allclose(f.direction("top"), [0, 1, 0])


def test_z_up_words_match_robotics_convention():
    f = WorldFrame.z_up()
    assert f.axis_words("x") == ("front", "back")
    assert f.axis_words("y") == ("right", "left")
    assert f.axis_words("z") == ("up", "down")
    np.testing.assert_allclose(f.right_vec, [0, 1, 0])


def test_from_spec_defaults_and_round_trip():
    assert WorldFrame.from_spec("+z") == WorldFrame.z_up()
    assert WorldFrame.from_spec() == WorldFrame.y_up()
    f = WorldFrame.from_spec("-y", "+x")
    assert WorldFrame.from_json(f.to_json()) == f
    np.testing.assert_allclose(f.right_vec, np.cross([0, -1, 0], [1, 0, 0]))


def test_describe_axes_names_colours_and_words():
    text = WorldFrame.z_up().describe_axes()
    assert "+x (red) points to the front" in text
    assert "+y (green) points right" in text
    assert "+z (blue) points up" in text


@pytest.mark.parametrize("up,front", [("+q", None), ("+y", "-y"), ("+y", "+y")])
def test_bad_frames_are_clear_errors(up, front):
    with pytest.raises(VlmposeError):
        WorldFrame.from_spec(up, front)


def test_unknown_direction_word():
    with pytest.raises(VlmposeError, match="not a direction word"):
        WorldFrame.y_up().direction("sideways")
