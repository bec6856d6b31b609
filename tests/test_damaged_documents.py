"""A damaged document in Blender (stored on an object, or a file to import), in Blender 5.0 and 4.5:
every operator that reads it answers in one sentence that names the object and what to do, and
nothing is lost (tests/blender_scripts/damaged_documents.py checks each case with a message)."""

from __future__ import annotations

import os

import pytest

from tests.helpers import ROOT, run_blender_script

SCRIPT = ROOT / "tests" / "blender_scripts" / "damaged_documents.py"

pytestmark = pytest.mark.blender


def test_damaged_documents_are_one_sentence_and_lose_nothing(tmp_path, blender_python, extension_zip):
    """Export, Animate and Bake of 7 kinds of damaged stored document, a property that is not
    text, and Import of 6 hostile files: one line each; the strokes, the stored text and the
    scene are unchanged and no file is written. An animated sketch of more strokes than a Curve's
    motion is keyed for imports without its motion, and Bake says why."""
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"))
    result = run_blender_script(blender_python, SCRIPT, extension_zip, tmp_path, env=env, timeout=300)
    assert "CASES 31" in result.stdout, result.stdout[-2000:]
