"""A new preset's name is refused in one sentence when it is empty, holds a line break or another
control character, is too long or is a built-in's; in Blender (5.0 and 4.5, the installed
extension: tests/blender_scripts/install_extension.py) such a name writes nothing, and a greyed-out
Bake or Export answers with the product's sentence, not Blender's "context is incorrect"."""

from __future__ import annotations

import os

import pytest

from tests.helpers import ROOT, run_blender_script

pytestmark = pytest.mark.blender  # operators.presets imports bpy


@pytest.mark.parametrize(
    ("name", "words"),
    [("", "Give the preset a name."), ("   ", "Give the preset a name."),
     ("two\nlines", "line break"), ("tab\there", "control character"), ("x" * 65, "at most 64 characters"),
     ("Draft", "'Draft' is a built-in preset"), (" paper ", "'paper' is a built-in preset")],
)  # fmt: skip
def test_a_bad_preset_name_is_one_sentence(name, words):
    from doodle4d.operators.presets import preset_name_problem

    problem = preset_name_problem(name)
    assert problem and words in problem and problem.count(". ") == 0 and "\n" not in problem


def test_a_good_preset_name_passes():
    from doodle4d.operators.presets import preset_name_problem

    assert preset_name_problem("My Look") is None and preset_name_problem("Draft 2") is None


def test_the_panel_refuses_what_the_batch_refuses_and_an_export_needs_a_file_name(
    tmp_path, blender_python, extension_zip
):
    """Every bounded option past either bound (operator keyword and panel value), text past its
    limit, an unknown enum item, six presets, Bake's and Import's Frame Step and Key Tolerance:
    refused in one sentence, nothing clamped, cut or applied; an export to an empty path or a folder
    writes nothing, and "//" is beside the .blend (tests/blender_scripts/refused_not_clamped.py)."""
    script = ROOT / "tests" / "blender_scripts" / "refused_not_clamped.py"
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"))
    work = tmp_path / "work"
    work.mkdir()
    result = run_blender_script(blender_python, script, extension_zip, work, env=env, timeout=300)
    assert "CASES 78" in result.stdout, result.stdout[-3000:]
