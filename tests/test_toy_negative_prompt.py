"""The toy video prior's automatic negative prompt never opposes its prompt. A
motion prompt that names one turn plainly gets the opposite turn; one that names both ways, a
negated turn, a spin or a back-and-forth gets none (the swapped prompt would ask against some of
what the prompt asks for)."""

from __future__ import annotations

import pytest

from doodle4d.core.config import toy_settings
from doodle4d.core.config.requests import build_requests

AMBIGUOUS = [
    "a teapot turning left and right",  # the issue's own: it got "a teapot turning right and right"
    "a teapot turning right and left",
    "a teapot turning left, then right",
    "a teapot turning left or right",
    "a cat turning left and turning right",
    "a cube turning left, then turning right",
    "a teapot turning left-right",
    "a teapot not turning left",
    "a teapot that stops turning right",
    "a horse never turning left",
    "a teapot turning left and back",
    "a teapot turning right then back again",
    "a teapot turning left back and forth",
    "a teapot turning left to and fro",
    "a teapot turning left clockwise",
    "a teapot turning right, spinning",
    "a teapot turning left around its spout",
    "a teapot rotating and turning left",
    "a teapot turning left, both ways",
    "a teapot alternately turning left",
    "a teapot turning left rather than right",
]
PLAIN = [
    ("a teapot turning left", "a teapot turning right"),
    ("a suzanne turning right", "a suzanne turning left"),
    ("A Horse TURNING LEFT slowly", "A Horse turning right slowly"),
    ("a teapot turning left twice", "a teapot turning right twice"),
]


@pytest.mark.parametrize("motion", AMBIGUOUS)
def test_a_motion_prompt_that_names_its_turn_ambiguously_gets_no_negative_prompt(motion):
    assert toy_settings.opposite_motion(motion) == ""


@pytest.mark.parametrize(("motion", "negative"), PLAIN)
def test_a_plain_turn_still_gets_the_opposite_turn(motion, negative):
    assert toy_settings.opposite_motion(motion) == negative


@pytest.mark.parametrize("motion", ["a teapot turning left and right", "a cube not turning right"])
def test_the_toy_request_leaves_the_negative_prompt_empty_for_an_ambiguous_turn(motion):
    _, animate = build_requests({"video_model": "toy"}, prompt="a teapot", motion_prompt=motion)
    assert animate.video.negative_prompt == ""
    assert not any(entry.startswith("motion_negative_prompt=") for entry in animate.toy_defaults)
    _, plain = build_requests({"video_model": "toy"}, prompt="a teapot", motion_prompt="a pot turning left")
    assert plain.video.negative_prompt == "a pot turning right"
