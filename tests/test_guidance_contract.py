"""The contract of ``core.guidance.base.Guidance``, checked once for every implementation.

Stage I and Stage II hold "a guidance" and nothing more (threestudio's plug-in guidance), so every
implementation keeps the same promises: a finite scalar loss whose gradient reaches every rendered
image, terms that are plain named floats, the same loss for the same seed and no state between
calls, a clear error for images of the wrong layout or a view count that does not match, and a
loop that runs on it. What is particular to one guidance (SDS maths, loaders, knobs) is tested
beside it, in test_sd_guidance.py, test_video_guidance.py and test_stage1_targets.py.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from doodle4d.core.guidance.base import Guidance, GuidanceOutput

# --- How each guidance is built: the one place to adapt when a constructor changes ---------------
# A factory takes the pytest request (for the tiny model fixtures of conftest.py) and returns
# (guidance, images, views): images in the layout the guidance takes, (V, 3, H, W) or
# (V, K, 3, H, W), random in [0, 1], without gradients. Imports stay inside the factories, so the
# fast tier never imports diffusers and a class moving to another module is fixed here alone.

Built = tuple[Guidance, torch.Tensor, list[str]]

IMAGE_VIEWS = ["front", "left", "back"]
VIDEO_VIEWS = ["front", "right"]
FRAMES = 3  # no default names this frame count: a video guidance takes any K
MODEL_SIZE = 48  # the tiny models see 64 px: the resize to the resolution is exercised
TARGET_SIZE = 32


def _random(*shape: int, seed: int = 0) -> torch.Tensor:
    return torch.rand(*shape, generator=torch.Generator().manual_seed(seed))


def _target_images(views: list[str], size: int = TARGET_SIZE) -> dict[str, torch.Tensor]:
    """view → (size, size) ink of strokes that sit in front of every camera."""
    from doodle4d.core.geometry.cameras import CameraSettings, canonical_cameras
    from doodle4d.core.render.raster import RasterSettings, render

    strokes = 0.3 * (2 * _random(6, 4, 3, seed=1) - 1)  # (6, 4, 3)
    cameras = canonical_cameras(views, CameraSettings(width=size, height=size))
    images = render(strokes, cameras, RasterSettings.from_sigma(12, 512)).image.detach()  # (V, H, W)
    return dict(zip(cameras.names, images, strict=True))


def stable_diffusion(fixture: str) -> Callable[[pytest.FixtureRequest], Built]:
    def build(request: pytest.FixtureRequest) -> Built:
        from doodle4d.core.config.requests import SDSettings
        from doodle4d.core.guidance.sd import StableDiffusionGuidance

        folder = request.getfixturevalue(fixture)
        settings = SDSettings(model=str(folder), device="cpu", dtype="fp32", resolution=64)
        guidance = StableDiffusionGuidance(settings, "a horse")
        return guidance, _random(len(IMAGE_VIEWS), 3, MODEL_SIZE, MODEL_SIZE), IMAGE_VIEWS

    return build


def video_sds(fixture: str) -> Callable[[pytest.FixtureRequest], Built]:
    def build(request: pytest.FixtureRequest) -> Built:
        from doodle4d.core.guidance.video import VideoSDSettings, VideoSDSGuidance

        folder = request.getfixturevalue(fixture)
        settings = VideoSDSettings(model=str(folder), device="cpu", dtype="fp32", resolution=64)
        guidance = VideoSDSGuidance(settings, "a horse galloping")
        videos = _random(len(VIDEO_VIEWS), FRAMES, 3, MODEL_SIZE, MODEL_SIZE)
        return guidance, videos, VIDEO_VIEWS

    return build


def image_target(request: pytest.FixtureRequest) -> Built:
    from doodle4d.core.geometry.cameras import VIEW_NAMES
    from doodle4d.core.guidance.targets import ImageTargetGuidance

    guidance = ImageTargetGuidance(_target_images(list(VIEW_NAMES)))
    return guidance, _random(len(IMAGE_VIEWS), 3, TARGET_SIZE, TARGET_SIZE), IMAGE_VIEWS


def video_target(request: pytest.FixtureRequest) -> Built:
    from doodle4d.core.guidance.video_targets import VideoTargetGuidance

    frames = [_target_images(VIDEO_VIEWS) for _ in range(FRAMES)]
    targets = {view: torch.stack([f[view] for f in frames]) for view in VIDEO_VIEWS}  # (K, H, W)
    guidance = VideoTargetGuidance(targets)
    return guidance, _random(len(VIDEO_VIEWS), FRAMES, 3, TARGET_SIZE, TARGET_SIZE), VIDEO_VIEWS


def mesh(request: pytest.FixtureRequest) -> Built:
    import trimesh

    from doodle4d.core.geometry.cameras import CameraSettings
    from doodle4d.core.guidance.mesh import MeshGuidance
    from doodle4d.core.render.raster import RasterSettings

    camera = CameraSettings(width=TARGET_SIZE, height=TARGET_SIZE)
    guidance = MeshGuidance(trimesh.creation.box(), camera=camera, raster=RasterSettings.from_sigma(12, 512))
    return guidance, _random(len(IMAGE_VIEWS), 3, TARGET_SIZE, TARGET_SIZE), IMAGE_VIEWS


def combined_targets(request: pytest.FixtureRequest) -> Built:
    from doodle4d.core.guidance.combined import CombinedGuidance

    target, images, views = image_target(request)
    edges, _, _ = mesh(request)
    return CombinedGuidance([(target, 1.0), (edges, 0.5)]), images, views


def combined_sd_and_mesh(request: pytest.FixtureRequest) -> Built:
    """A mesh's edges plus text SDS, the combination the product offers."""
    from doodle4d.core.guidance.combined import CombinedGuidance

    sds, images, views = stable_diffusion("tiny_sd_eps")(request)
    edges, _, _ = mesh(request)
    return CombinedGuidance([(sds, 1.0), (edges, 2.0)]), images, views


FACTORIES: dict[str, Callable[[pytest.FixtureRequest], Built]] = {
    "sd-epsilon": stable_diffusion("tiny_sd_eps"),
    "sd-v-prediction": stable_diffusion("tiny_sd_v"),
    "video-sds-epsilon": video_sds("tiny_t2v_eps"),
    "video-sds-v-prediction": video_sds("tiny_t2v_v"),
    "image-target": image_target,
    "video-target": video_target,
    "mesh": mesh,
    "combined-targets": combined_targets,
    "combined-sd-mesh": combined_sd_and_mesh,
}
# Those that load a (tiny) diffusion model: the `models` tier.
WITH_MODELS = {
    "sd-epsilon",
    "sd-v-prediction",
    "video-sds-epsilon",
    "video-sds-v-prediction",
    "combined-sd-mesh",
}
# Those that draw timesteps and noise from the generator; the others must ignore it.
STOCHASTIC = WITH_MODELS
# Contract checks an implementation does not keep yet: (check, guidance) → why. Each is a strict
# xfail, so the suite turns red the day the implementation is fixed and the entry must go.
KNOWN_GAPS: dict[tuple[str, str], str] = {}  # (check, case) → why it is expected to fail, for now none
# --- end of the factory table ---------------------------------------------------------------------


@dataclass
class Case:
    name: str
    guidance: Guidance
    images: torch.Tensor  # a fresh copy per test: (V, 3, H, W) or (V, K, 3, H, W)
    views: list[str]

    @property
    def is_video(self) -> bool:
        return self.images.ndim == 5

    def __call__(
        self, images: torch.Tensor | None = None, views: list[str] | None = None, seed: int | None = 0
    ) -> GuidanceOutput:
        """The guidance at step 1 of 4, on this case's images and views unless others are given."""
        generator = None if seed is None else torch.Generator().manual_seed(seed)
        images = self.images if images is None else images
        views = self.views if views is None else views
        return self.guidance(images, views, step=1, total=4, generator=generator)


def _param(name: str):
    return pytest.param(name, marks=[pytest.mark.models] if name in WITH_MODELS else [], id=name)


@pytest.fixture(scope="module", params=[_param(name) for name in FACTORIES])
def built(request: pytest.FixtureRequest) -> tuple[str, Built]:
    """Each guidance built once per module; tests share it, as a stage loop does."""
    return request.param, FACTORIES[request.param](request)


@pytest.fixture
def case(built: tuple[str, Built]) -> Case:
    name, (guidance, images, views) = built
    return Case(name, guidance, images.clone(), list(views))


def expect_gap(request: pytest.FixtureRequest, check: str, case: Case) -> None:
    reason = KNOWN_GAPS.get((check, case.name))
    if reason is not None:
        request.applymarker(pytest.mark.xfail(reason=reason, strict=True))


# --- the contract ---------------------------------------------------------------------------------


def test_implements_the_guidance_interface(case: Case):
    assert isinstance(case.guidance, Guidance)


def test_loss_is_a_finite_float32_scalar_whose_gradient_reaches_every_image(case: Case):
    images = case.images.requires_grad_()
    out = case(images)
    assert isinstance(out, GuidanceOutput)
    assert isinstance(out.loss, torch.Tensor) and out.loss.ndim == 0 and out.loss.dtype == torch.float32
    assert torch.isfinite(out.loss)
    out.loss.backward()
    assert images.grad is not None and torch.isfinite(images.grad).all()
    per_image = images.grad.abs().flatten(start_dim=images.ndim - 3).sum(-1)  # (V,) or (V, K)
    assert (per_image > 0).all(), "every view (and every frame of it) must receive a gradient"


def test_terms_are_named_finite_floats(case: Case):
    terms = case().terms
    assert isinstance(terms, dict) and terms, "a guidance logs at least one term"
    for name, value in terms.items():
        assert isinstance(name, str) and name
        assert type(value) is float and np.isfinite(value), (name, value)


def test_same_seed_same_loss_with_no_state_carried_between_calls(case: Case):
    first = case(seed=11)
    case(seed=12)
    again = case(seed=11)
    assert again.loss.item() == first.loss.item()
    assert again.terms == first.terms


def test_another_seed_another_loss_exactly_when_the_guidance_draws_noise(case: Case):
    losses = [case(seed=seed).loss.item() for seed in (11, 12)]
    if case.name in STOCHASTIC:
        assert losses[0] != losses[1]
    else:
        assert losses[0] == losses[1], "a weight-free guidance must not depend on the generator"


def test_runs_without_a_generator(case: Case):
    assert torch.isfinite(case(seed=None).loss)


WRONG_LAYOUTS: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    # An image batch's first view (3, H, W); a video batch's first frames (V, 3, H, W).
    "one axis fewer": lambda images: images[:, 0] if images.ndim == 5 else images[0],
    "one axis more": lambda images: images.unsqueeze(1),
    "one channel": lambda images: images[..., :1, :, :],
}


@pytest.mark.parametrize("layout", list(WRONG_LAYOUTS))
def test_images_of_the_wrong_layout_are_refused_naming_the_layout(case: Case, layout: str, request):
    expect_gap(request, "wrong layout", case)
    expected = "(V, K, 3, H, W)" if case.is_video else "(V, 3, H, W)"
    with pytest.raises(ValueError, match=re.escape(expected)):
        case(WRONG_LAYOUTS[layout](case.images))


@pytest.mark.parametrize("change", ["one view fewer", "one view more"])
def test_a_view_count_other_than_the_image_count_is_refused(case: Case, change: str, request):
    expect_gap(request, "view count", case)
    views = case.views[:-1] if change == "one view fewer" else [*case.views, case.views[0]]
    with pytest.raises(ValueError, match="view names"):
        case(views=views)


def test_drives_its_stage_loop_for_two_iterations(case: Case):
    """Stage I for (V, 3, H, W) guidances, Stage II for video ones; the guidance's own terms reach
    every progress event."""
    from doodle4d.core.geometry.cameras import CameraSettings

    events = []
    size = case.images.shape[-1]
    camera = CameraSettings(width=size, height=size)
    if case.is_video:
        from doodle4d.core.optim.stage2 import Stage2Settings, run_stage2

        static = 0.3 * (2 * _random(4, 4, 3, seed=2) - 1)  # (N, 4, 3)
        settings = Stage2Settings(iterations=2, num_frames=case.images.shape[1], camera=camera)
        result = run_stage2(case.guidance, static, settings, seed=0, progress=events.append)
        points = result.frames
        assert points.shape == (case.images.shape[1], 4, 4, 3)
    else:
        from doodle4d.core.optim.stage1 import Stage1Settings, run_stage1

        settings = Stage1Settings(iterations=2, views=tuple(case.views), camera=camera)
        result = run_stage1(case.guidance, settings, seed=0, progress=events.append)
        points = result.control_points
    assert result.iterations_done == 2 and not result.cancelled
    assert np.isfinite(points).all() and np.isfinite(result.last_loss)
    assert [e.iteration for e in events] == [1, 2]
    names = set(case().terms)
    assert all(names <= set(e.terms) for e in events), (names, events[0].terms)


def test_the_registry_refuses_a_second_guidance_of_one_name():
    from doodle4d.core.guidance import registry

    before = dict(registry.GUIDANCES)
    with pytest.raises(ValueError, match="'sd' is registered already"):
        registry.register("sd", "stage1")(lambda request, device, parts: None)
    assert registry.GUIDANCES == before
