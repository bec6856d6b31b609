"""Shared pytest fixtures."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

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
