"""Shared pytest fixtures, and the guards of the test tiers.

Tiers (markers, registered in pyproject.toml): ``blender`` needs the bpy module or a Blender
subprocess, ``models`` builds or loads diffusers/transformers models (even tiny ones), ``slow`` is
anything else over ~2 s. The inner loop is ``pytest -m "not blender and not models and not slow"``.
A test that asks for a tiny model or a Blender Python without its marker fails at setup, and a
test outside the ``blender`` tier cannot import bpy, so the fast tier stays fast and Blender-free.
"""

from __future__ import annotations

import importlib.abc
import os
import subprocess
import sys
from pathlib import Path

import pytest

# --- Tier guards ------------------------------------------------------------------------------------
# Fixtures that build a model or hand out a Blender Python, and the marker each one needs.
FIXTURE_TIERS = {
    "tiny_sd_eps": "models",
    "tiny_sd_v": "models",
    "tiny_t2v_eps": "models",
    "tiny_t2v_v": "models",
    "blender_python": "blender",
}
BLENDER_MODULES = {"bpy", "bpy_extras", "bmesh", "mathutils"}


@pytest.hookimpl(tryfirst=True)  # before any fixture is set up (a tiny model takes seconds)
def pytest_runtest_setup(item: pytest.Item) -> None:
    marks = {mark.name for mark in item.iter_markers()}
    missing = {tier for name, tier in FIXTURE_TIERS.items() if name in item.fixturenames} - marks
    if missing:
        pytest.fail(f"{item.nodeid} uses a fixture of the {', '.join(sorted(missing))} tier: mark it so")


class _NoBlenderImport(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in BLENDER_MODULES:
            raise ImportError(f"{name} imported by a test that is not marked 'blender'")
        return None


@pytest.fixture(autouse=True)
def _blender_only_in_the_blender_tier(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch):
    """Outside the ``blender`` tier, ``import bpy`` (and bmesh, mathutils) fails, even once an
    earlier test has imported it."""
    if request.node.get_closest_marker("blender") is not None:
        yield
        return
    for name in [n for n in sys.modules if n.partition(".")[0] in BLENDER_MODULES]:
        monkeypatch.delitem(sys.modules, name)
    finder = _NoBlenderImport()
    sys.meta_path.insert(0, finder)
    try:
        yield
    finally:
        sys.meta_path.remove(finder)


# --- Tiny Stable Diffusion models (tests/tiny_models.py) ------------------------------------------
# Built once per session, saved in diffusers' folder layout; tests load them back through
# core.guidance.sd.load_sd_components, the same path a hub id takes. diffusers is imported inside
# the fixtures so that test runs which never ask for a model do not pay for importing it.


@pytest.fixture(scope="session")
def tiny_sd_eps(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny epsilon-prediction SD folder (SD 2.1-base layout, PNDM scheduler config)."""
    from tests.tiny_models import save_tiny_sd

    return save_tiny_sd(tmp_path_factory.mktemp("tiny-sd") / "eps", "epsilon", seed=0)


@pytest.fixture(scope="session")
def tiny_sd_v(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny v-prediction SD folder (SD 2.1-768 layout, DDIM scheduler config)."""
    from tests.tiny_models import save_tiny_sd

    return save_tiny_sd(tmp_path_factory.mktemp("tiny-sd") / "v", "v_prediction", seed=1)


# --- end of tiny Stable Diffusion models -------------------------------------------------------------


@pytest.fixture(scope="session")
def tiny_t2v_eps(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny epsilon text-to-video folder (ModelScope layout, DDIM scheduler config)."""
    from tests.tiny_video_model import save_tiny_t2v

    return save_tiny_t2v(tmp_path_factory.mktemp("tiny-t2v") / "eps", seed=0)


@pytest.fixture(scope="session")
def tiny_t2v_v(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The same architecture with a v-prediction scheduler config."""
    from tests.tiny_video_model import save_tiny_t2v

    return save_tiny_t2v(tmp_path_factory.mktemp("tiny-t2v") / "v", seed=1, prediction_type="v_prediction")


# --- Blender as a Python module: 5.0 (this venv) and 4.5 LTS (.venv45, made by .ci/setup.sh) -------
ROOT = Path(__file__).resolve().parents[1]
BPY45 = Path(os.environ.get("DOODLE4D_BPY45_PYTHON", ROOT / ".venv45" / "bin" / "python"))
BPY45_HINT = (
    f"no Blender 4.5 module at {BPY45}: run `bash .ci/setup.sh` (it makes .venv45 with bpy 4.5), "
    "or set DOODLE4D_BPY45_PYTHON to a Python that has bpy 4.5"
)
BLENDER_PYTHONS = [
    pytest.param(Path(sys.executable), id="bpy-5.0"),
    pytest.param(BPY45, id="bpy-4.5", marks=pytest.mark.skipif(not BPY45.exists(), reason=BPY45_HINT)),
]


@pytest.fixture(params=BLENDER_PYTHONS)
def blender_python(request: pytest.FixtureRequest) -> Path:
    """A Python whose ``bpy`` is Blender 5.0 or 4.5; the extension tests run in both."""
    return request.param


def run_blender_script(
    python: Path | str, script: Path, *args: object, env: dict | None = None, timeout: float = 300
) -> subprocess.CompletedProcess:
    """Run a ``tests/blender_scripts`` script in a fresh process. The script asserts in-process, each
    check with a message, and prints ``OK`` as its last line once every check has passed; a failing
    check shows here as its traceback (the assertion's message) from the script's stderr."""
    result = subprocess.run(
        [str(python), str(script), *map(str, args)], env=env, capture_output=True, text=True, timeout=timeout
    )
    lines = result.stdout.splitlines()
    assert result.returncode == 0 and lines and lines[-1] == "OK", (
        f"{script.name} exited with {result.returncode}\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    )
    return result
