"""A new preset's name is refused in one sentence when it is empty, holds a line break or another
control character, is too long or is a built-in's; in Blender (5.0 and 4.5, the installed
extension: tests/blender_scripts/install_extension.py) such a name writes nothing, and a greyed-out
Bake or Export answers with the product's sentence, not Blender's "context is incorrect"."""

from __future__ import annotations

import pytest

pytestmark = pytest.mark.blender  # ui.presets imports bpy


@pytest.mark.parametrize(
    ("name", "words"),
    [("", "Give the preset a name."), ("   ", "Give the preset a name."),
     ("two\nlines", "line break"), ("tab\there", "control character"), ("x" * 65, "at most 64 characters"),
     ("Draft", "'Draft' is a built-in preset"), (" paper ", "'paper' is a built-in preset")],
)  # fmt: skip
def test_a_bad_preset_name_is_one_sentence(name, words):
    from doodle4d.ui.presets import preset_name_problem

    problem = preset_name_problem(name)
    assert problem and words in problem and problem.count(". ") == 0 and "\n" not in problem


def test_a_good_preset_name_passes():
    from doodle4d.ui.presets import preset_name_problem

    assert preset_name_problem("My Look") is None and preset_name_problem("Draft 2") is None
