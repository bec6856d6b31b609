"""Shared pytest fixtures, and the guards of the test tiers.

Markers (registered in pyproject.toml) say what a test needs and, apart from that, what it costs:
``blender`` needs the bpy module or a Blender subprocess, ``models`` builds or loads
diffusers/transformers models (even tiny ones), ``ray`` a local Ray cluster, ``network`` a
package index or another server; ``slow`` takes over ~2 s, whatever it needs. The inner loop is
``pytest -m "not blender and not models and not slow"``.
A test that asks for a tiny model or a Blender Python without its marker fails at setup, and a
test outside the ``blender`` tier cannot import bpy, so the fast tier stays fast and Blender-free.
Helpers that are not fixtures are in ``tests/helpers.py``."""

from __future__ import annotations

import importlib.abc
import os
import sys
from pathlib import Path

import pytest

from tests.helpers import BLENDER_PYTHONS

# Under pytest-xdist (the README's command runs the suite in a worker per core) each worker keeps
# torch to one thread, as the subprocesses do (tests.helpers.ENV): two workers on two cores, not four
# threads fighting for them. Set before any test module imports torch.
if "PYTEST_XDIST_WORKER" in os.environ:
    os.environ.setdefault("OMP_NUM_THREADS", "1")

# --- Tier guards ------------------------------------------------------------------------------------
# Fixtures that build a model or hand out a Blender Python, and the marker each one needs.
FIXTURE_TIERS = {
    "tiny_sd_eps": "models",
    "tiny_sd_v": "models",
    "tiny_t2v_eps": "models",
    "tiny_t2v_v": "models",
    "tiny_clip": "models",
    "tiny_xclip": "models",
    "eps_components": "models",
    "v_components": "models",
    "components": "models",
    "blender_python": "blender",
    "extension_repository": "blender",  # Blender's own server-generate writes its listing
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


# --- A test module's tiny models, loaded --------------------------------------------------------
# For a module that names its tiny model fixtures by prediction type (``TINY_MODELS``) and how it
# loads one (``load_tiny(folder)``): the image and the video guidance tests.
def _loaded(request: pytest.FixtureRequest, prediction_type: str):
    folder = request.getfixturevalue(request.module.TINY_MODELS[prediction_type])
    return request.module.load_tiny(folder)


@pytest.fixture(scope="module")
def eps_components(request: pytest.FixtureRequest):
    """The module's epsilon-prediction tiny model, loaded once per module."""
    return _loaded(request, "epsilon")


@pytest.fixture(scope="module")
def v_components(request: pytest.FixtureRequest):
    """The module's v-prediction tiny model, loaded once per module."""
    return _loaded(request, "v_prediction")


@pytest.fixture(params=["epsilon", "v_prediction"])
def components(request: pytest.FixtureRequest):
    """Each of the module's two tiny models in turn."""
    return request.getfixturevalue("eps_components" if request.param == "epsilon" else "v_components")


# --- Tiny CLIP and X-CLIP for bench/evaluation.py (tests/tiny_eval_models.py) ----------------------
@pytest.fixture(scope="session")
def tiny_clip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny random CLIP folder (save_pretrained layout)."""
    from tests.tiny_eval_models import quietly, save_tiny_clip

    return quietly(save_tiny_clip, tmp_path_factory.mktemp("tiny-clip"))


@pytest.fixture(scope="session")
def tiny_xclip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny random X-CLIP folder of 4 frame positions."""
    from tests.tiny_eval_models import quietly, save_tiny_xclip

    return quietly(save_tiny_xclip, tmp_path_factory.mktemp("tiny-xclip"))


# --- Blender Pythons, the extension zip, a mesh ---------------------------------------------------
@pytest.fixture(params=BLENDER_PYTHONS)
def blender_python(request: pytest.FixtureRequest) -> Path:
    """A Python whose ``bpy`` is Blender 5.0 or 4.5; the extension tests run in both."""
    return request.param


@pytest.fixture(scope="session")
def extension_repository(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The self-hosted repository build.py writes (the zip, index.json, index.html), built once per
    session; a test that publishes into it works on a copy."""
    import build

    folder = tmp_path_factory.mktemp("dist") / "repo"
    build.repository(folder)
    return folder


@pytest.fixture(scope="session")
def extension_zip(extension_repository: Path) -> Path:
    """The installable extension, the repository's zip (tests install it, read-only, into their own
    BLENDER_USER_RESOURCES)."""
    return next(extension_repository.glob("*.zip"))


@pytest.fixture(scope="session")
def listing_zip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The listing build for extensions.blender.org (build.py --listing), built once per session."""
    import build

    return build.build(tmp_path_factory.mktemp("listing"), listing=True)


@pytest.fixture
def offline(monkeypatch: pytest.MonkeyPatch) -> None:
    """No hub: huggingface_hub as with ``HF_HUB_OFFLINE=1`` (it reads the variable once, at
    import, into its constants module)."""
    import huggingface_hub

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)


@pytest.fixture
def cube(tmp_path: Path) -> Path:
    """A unit cube as an OBJ file: the batch's mesh input."""
    import trimesh

    mesh = tmp_path / "cube.obj"
    trimesh.creation.box().export(mesh)
    return mesh
