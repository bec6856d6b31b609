"""Video SDS on a text-to-video model, checked by hand on a tiny random ModelScope-style model."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch

from doodle4d.core.config.fields import from_dict, to_dict
from doodle4d.core.config.settings import AugmentSettings, Schedule
from doodle4d.core.errors import Doodle4DError
from doodle4d.core.guidance.video import (
    VideoSDComponents,
    VideoSDSettings,
    VideoSDSGuidance,
    load_video_components,
)
from doodle4d.core.models.devices import default_dtype
from doodle4d.core.render.augment import augment
from tests.helpers import encoded_texts
from tests.tiny_models import (
    IMAGE_SIZE,
    assert_loaded_for_guidance,
    hand_embedding,
    losses_on_one_draw,
    scaled_linear_alphas_cumprod,
)

CPU = torch.device("cpu")
VIEWS = ["front", "right"]
FRAMES = 4
PROMPT = "a horse galloping"


# eps_components, v_components and components (both) are conftest.py's, loaded by these:
TINY_MODELS = {"epsilon": "tiny_t2v_eps", "v_prediction": "tiny_t2v_v"}


def load_tiny(folder: Path) -> VideoSDComponents:
    return load_video_components(str(folder), CPU, torch.float32)


def tiny_settings(**overrides) -> VideoSDSettings:
    return VideoSDSettings(**{"resolution": IMAGE_SIZE, "device": "cpu", **overrides})


def random_videos(n: int = len(VIEWS), frames: int = FRAMES, size: int = 48, seed: int = 0) -> torch.Tensor:
    """(n, frames, 3, size, size) in [0, 1]; 48 px so the resize to the 64 px resolution is exercised."""
    return torch.rand(n, frames, 3, size, size, generator=torch.Generator().manual_seed(seed))


def random_latents(seed: int, n: int = len(VIEWS), frames: int = FRAMES) -> torch.Tensor:
    return torch.randn(n, 4, frames, 8, 8, generator=torch.Generator().manual_seed(seed))  # (V, 4, K, h, w)


def hand_eps(c: VideoSDComponents, x_t: torch.Tensor, t: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
    """One UNet3D branch for one view at a time, converted to ε by hand."""
    outs = []
    for i in range(x_t.shape[0]):
        with torch.no_grad():
            outs.append(c.unet(x_t[i : i + 1], t[i : i + 1], encoder_hidden_states=text).sample)
    out = torch.cat(outs)
    if c.scheduler.config.prediction_type == "epsilon":
        return out
    alpha_bar = scaled_linear_alphas_cumprod()[t].view(-1, 1, 1, 1, 1)
    return alpha_bar.sqrt() * out + (1 - alpha_bar).sqrt() * x_t  # ε = sqrt(ᾱ) v + sqrt(1-ᾱ) x_t


def hand_sds(c: VideoSDComponents, latents, t, noise, scale: float) -> tuple[torch.Tensor, ...]:
    """w(t) (ε̂_cfg - ε) and both branches, each step written out."""
    alpha_bar = scaled_linear_alphas_cumprod()[t].view(-1, 1, 1, 1, 1)  # (V, 1, 1, 1, 1)
    x_t = alpha_bar.sqrt() * latents + (1 - alpha_bar).sqrt() * noise
    eps_cond = hand_eps(c, x_t, t, hand_embedding(c, PROMPT))
    eps_uncond = hand_eps(c, x_t, t, hand_embedding(c, ""))
    eps_cfg = eps_uncond + scale * (eps_cond - eps_uncond)
    return (1 - alpha_bar) * (eps_cfg - noise), eps_cond, eps_uncond


# --- the video SDS gradient ------------------------------------------------------------------------


@pytest.mark.models
def test_latent_gradient_is_w_times_cfg_residual(components: VideoSDComponents):
    guidance = VideoSDSGuidance(tiny_settings(), PROMPT, components=components)
    latents = guidance.encode_frames(random_videos()).detach().requires_grad_()  # (2, 4, 4, 8, 8)
    t = torch.tensor([60, 900])
    noise = random_latents(1)

    loss = guidance.sds_loss(latents, t, noise)
    loss.backward()

    expected, eps_cond, eps_uncond = hand_sds(components, latents.detach(), t, noise, scale=30.0)
    assert (eps_cond - eps_uncond).abs().max() > 1e-3, "the prompt must matter, or CFG is untested"
    assert expected.abs().max() > 1e-2
    # ∂L/∂z_v = g_v: the views' losses are summed (eq. 11), the documented scale.
    torch.testing.assert_close(latents.grad, expected, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(loss, 0.5 * expected.pow(2).sum(), atol=1e-4, rtol=1e-5)

    grad, eps_hat = guidance.sds_grad(latents.detach(), t, noise)
    torch.testing.assert_close(grad, expected, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(eps_hat, eps_uncond + 30.0 * (eps_cond - eps_uncond), atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("scale", [1.0, 0.0])
@pytest.mark.models
def test_cfg_scale_one_is_conditional_and_zero_unconditional(eps_components: VideoSDComponents, scale: float):
    guidance = VideoSDSGuidance(tiny_settings(guidance_scale=scale), PROMPT, components=eps_components)
    latents, noise, t = random_latents(2), random_latents(3), torch.tensor([100, 600])
    _, eps_hat = guidance.sds_grad(latents, t, noise)
    _, eps_cond, eps_uncond = hand_sds(eps_components, latents, t, noise, scale=scale)
    torch.testing.assert_close(eps_hat, eps_cond if scale == 1.0 else eps_uncond, atol=1e-5, rtol=1e-4)


@pytest.mark.models
@pytest.mark.parametrize("batch_views", [True, False])
def test_perp_neg_pushes_away_from_the_negatives_part_across_the_prompt(components, batch_views: bool):
    """Perp-Neg, written out by hand for each view: ε̂ = ε̂_∅ + s (d − w m⊥), d = ε̂_y − ε̂_∅,
    m = ε̂_neg − ε̂_∅, m⊥ = m − (⟨m, d⟩ / ⟨d, d⟩) d over the view's latents; w = 0 is diffusers'
    negative prompt in the unconditional branch's place (the negative alone, no empty branch)."""
    negative, scale, weight = "a horse standing still", 10.0, 1.5
    latents, noise, t = random_latents(4), random_latents(5), torch.tensor([150, 700])
    alpha_bar = scaled_linear_alphas_cumprod()[t].view(-1, 1, 1, 1, 1)
    x_t = alpha_bar.sqrt() * latents + (1 - alpha_bar).sqrt() * noise
    eps = {
        text: hand_eps(components, x_t, t, hand_embedding(components, text))
        for text in (PROMPT, "", negative)
    }
    d, m = eps[PROMPT] - eps[""], eps[negative] - eps[""]
    along = (m * d).sum((1, 2, 3, 4), keepdim=True) / (d * d).sum((1, 2, 3, 4), keepdim=True)
    expected = eps[""] + scale * (d - weight * (m - along * d))
    settings = tiny_settings(guidance_scale=scale, negative_prompt=negative, batch_views=batch_views)
    guidance = VideoSDSGuidance(dataclasses.replace(settings, perp_neg=weight), PROMPT, components=components)
    grad, eps_hat = guidance.sds_grad(latents, t, noise)
    torch.testing.assert_close(eps_hat, expected, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(grad, (1 - alpha_bar) * (expected - noise), atol=1e-4, rtol=1e-4)
    assert (along * d).abs().max() > 1e-4 and (m - along * d).abs().max() > 1e-4  # both parts matter
    # Weight 0: the negative prompt replaces the unconditional branch.
    plain = VideoSDSGuidance(settings, PROMPT, components=components)
    assert plain.empty_embedding is None
    _, eps_hat = plain.sds_grad(latents, t, noise)
    torch.testing.assert_close(
        eps_hat, eps[negative] + scale * (eps[PROMPT] - eps[negative]), atol=1e-4, rtol=1e-4
    )


@pytest.mark.models
def test_frames_are_encoded_one_by_one_into_the_unet3d_layout(eps_components: VideoSDComponents):
    guidance = VideoSDSGuidance(tiny_settings(), PROMPT, components=eps_components)
    videos = random_videos(size=IMAGE_SIZE)
    latents = guidance.encode_frames(videos)
    assert latents.shape == (2, 4, FRAMES, 8, 8) and latents.dtype == torch.float32
    scaling = eps_components.vae.config.scaling_factor
    with torch.no_grad():
        for view, frame in [(0, 0), (1, 2), (1, 3)]:
            alone = eps_components.vae.encode(2 * videos[view, frame : frame + 1] - 1).latent_dist.mean
            torch.testing.assert_close(latents[view, :, frame], alone[0] * scaling, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("augmented", [False, True], ids=["plain", "augmented"])
@pytest.mark.models
def test_frame_gradient_is_the_vae_pullback_of_the_sds_gradient(
    components: VideoSDComponents, augmented: bool
):
    settings = tiny_settings(augment=AugmentSettings(enabled=augmented))
    guidance = VideoSDSGuidance(settings, PROMPT, components=components)
    videos = random_videos().requires_grad_()
    # The last step: t ≤ t_max(9, 10) = 0.6, so the step reaches the draw and |g| stays at the
    # scale the tolerances were set for.
    out = guidance(videos, VIEWS, step=9, total=10, generator=torch.Generator().manual_seed(7))
    out.loss.backward()

    assert out.loss.dtype == torch.float32 and out.loss.ndim == 0
    assert torch.isfinite(videos.grad).all()
    per_frame = videos.grad.abs().sum(dim=(2, 3, 4))  # (V, K)
    assert (per_frame > 0).all(), "every frame of every view must receive a gradient"

    # Redo it by hand with the same draws from the same seed: the clips' warps (if on), t, then ε.
    again = random_videos().requires_grad_()
    gen = torch.Generator().manual_seed(7)
    latents = guidance.encode_frames(augment(again, settings.augment, gen))
    t, noise = guidance.draw(latents.shape, 9, 10, gen)
    assert t.max() <= 600
    grad, *_ = hand_sds(components, latents.detach(), t, noise, scale=30.0)
    (expected,) = torch.autograd.grad(latents, again, grad_outputs=grad)  # ∂L/∂z_v = g_v
    # 1e-6 per view, as when the loss was the views' mean: it is their sum now (eq. 11).
    torch.testing.assert_close(videos.grad, expected, atol=1e-6 * len(VIEWS), rtol=1e-4)
    assert out.terms["t"] == pytest.approx(t.float().mean().item() / 1000)
    assert out.terms["video_sds"] == pytest.approx(out.loss.item())


@pytest.mark.models
def test_views_one_at_a_time_and_memory_knobs_give_the_same_gradients(tiny_t2v_eps: Path):
    def run(**knobs) -> tuple[torch.Tensor, torch.Tensor]:
        # Fresh components: slicing and checkpointing are switched on the shared VAE.
        c = load_video_components(str(tiny_t2v_eps), CPU, torch.float32)
        guidance = VideoSDSGuidance(tiny_settings(**knobs), PROMPT, components=c)
        assert c.vae.use_slicing == knobs.get("enable_vae_slicing", True)  # auto: on for the CPU
        assert c.vae.encoder.gradient_checkpointing == knobs.get("gradient_checkpointing", True)
        videos = random_videos().requires_grad_()
        out = guidance(videos, VIEWS, step=0, total=1, generator=torch.Generator().manual_seed(8))
        out.loss.backward()
        return out.loss.detach(), videos.grad

    loss, grad = run(channels_last=False, enable_vae_slicing=False, gradient_checkpointing=False)
    variants = ({"batch_views": False}, {"enable_vae_slicing": True, "gradient_checkpointing": False}, {})
    for knobs in variants:  # {}: slicing, checkpointing and channels-last all auto, on for the CPU
        other_loss, other_grad = run(**knobs)  # the default augmentation on: the same seeded warps
        torch.testing.assert_close(other_loss, loss, atol=1e-5, rtol=1e-5)
        # The same gradient up to float32 summation order, which the thread count changes too
        # (one thread a worker under pytest-xdist: 5e-6 of a largest entry of 0.74, 7e-6 of its norm).
        scale = float(grad.abs().max())
        torch.testing.assert_close(other_grad, grad, atol=2e-5 * scale, rtol=1e-4)
        assert float((other_grad - grad).norm() / grad.norm()) < 1e-4


# --- schedule, determinism, interface --------------------------------------------------------------


@pytest.mark.models
def test_timesteps_follow_the_decaying_schedule_like_stage_one(eps_components: VideoSDComponents):
    guidance = VideoSDSGuidance(tiny_settings(), PROMPT, components=eps_components)
    assert guidance.t_max(0, 100) == pytest.approx(0.95)
    assert guidance.t_max(99, 100) == pytest.approx(0.6)
    assert guidance.t_max(33, 67) == pytest.approx(0.775)
    gen = torch.Generator().manual_seed(10)
    first, noise = guidance.draw(torch.Size([4000, 4, 1, 1, 1]), 0, 100, gen)
    last, _ = guidance.draw(torch.Size([4000, 4, 1, 1, 1]), 99, 100, gen)
    assert first.shape == (4000,) and noise.shape == (4000, 4, 1, 1, 1)
    assert first.min() == 50 and first.max() == 950
    assert last.min() == 50 and last.max() == 600


@pytest.mark.models
def test_prompts_are_encoded_once_at_construction(eps_components: VideoSDComponents):
    with encoded_texts(eps_components) as texts:
        guidance = VideoSDSGuidance(
            tiny_settings(negative_prompt="static"), PROMPT, components=eps_components
        )
        guidance(random_videos(frames=2), VIEWS, step=0, total=2)
        guidance(random_videos(frames=2), VIEWS, step=1, total=2)
    assert texts == [PROMPT, "static"]
    assert guidance.text_encoder is None


def test_settings_are_json_with_the_modelscope_defaults():
    settings = VideoSDSettings()
    assert from_dict(VideoSDSettings, json.loads(json.dumps(to_dict(settings)))) == settings
    assert (settings.model, settings.guidance_scale, settings.resolution) == (
        "ali-vilab/text-to-video-ms-1.7b",
        30.0,
        None,  # the frames' own size: Stage II's camera, not a copy of it
    )
    assert (settings.t_min, settings.t_max, settings.batch_views) == (0.05, Schedule(0.95, 0.6), True)
    # LiveSketch's clip augmentation, on by default for video SDS.
    livesketch = dict(perspective=0.5, perspective_probability=1.0, crop_scale=(0.4, 1.0), crop_ratio=(1, 1))
    assert settings.augment == AugmentSettings(enabled=True, fill=1.0, **livesketch)


@pytest.mark.models
@pytest.mark.parametrize(
    "fixture, prediction_type", [("tiny_t2v_eps", "epsilon"), ("tiny_t2v_v", "v_prediction")]
)
def test_loading_a_local_diffusers_folder(request, fixture: str, prediction_type: str):
    folder: Path = request.getfixturevalue(fixture)
    assert json.loads((folder / "model_index.json").read_text())["_class_name"] == "TextToVideoSDPipeline"
    c = load_video_components(str(folder), CPU, torch.float32)
    assert_loaded_for_guidance(c, prediction_type)


@pytest.mark.models
def test_settings_route_loads_the_folder_like_a_hub_id(tiny_t2v_eps: Path, eps_components: VideoSDComponents):
    loaded = VideoSDSGuidance(tiny_settings(model=str(tiny_t2v_eps), dtype="fp32"), PROMPT)
    given = VideoSDSGuidance(tiny_settings(), PROMPT, components=eps_components)
    assert loaded.device == CPU and loaded.dtype == torch.float32
    assert VideoSDSGuidance(tiny_settings(model=str(tiny_t2v_eps)), PROMPT).dtype == default_dtype(CPU)
    loaded_loss, given_loss = losses_on_one_draw((loaded, given), random_videos(), VIEWS)
    assert loaded_loss == given_loss


@pytest.mark.models
def test_a_folder_of_bin_weights_loads_only_when_pickles_are_allowed(tmp_path: Path):
    from tests.tiny_video_model import save_tiny_t2v

    folder = save_tiny_t2v(tmp_path / "bin", safetensors=False)
    assert not list(folder.glob("unet/*.safetensors")) and list(folder.glob("unet/*.bin"))
    with pytest.raises(Doodle4DError, match=r"only pickle \(.bin\) weights for unet, vae.*allow_pickle"):
        load_video_components(str(folder), CPU, torch.float32)
    c = load_video_components(str(folder), CPU, torch.float32, allow_pickle=True)
    assert c.scheduler.config.prediction_type == "epsilon"


def test_unknown_hub_id_offline_says_how_to_get_it(offline):
    with pytest.raises(
        Doodle4DError, match=r"could not be fetched.*hf download nobody/no-such-video-model.*local"
    ):
        load_video_components("nobody/no-such-video-model", CPU, torch.float32)


@pytest.mark.models
def test_user_errors_say_what_to_do(tmp_path: Path, tiny_sd_eps: Path, eps_components: VideoSDComponents):
    with pytest.raises(Doodle4DError, match="No text-to-video model"):
        load_video_components("  ", CPU, torch.float32)
    with pytest.raises(Doodle4DError, match="does not exist"):
        load_video_components("./models/missing", CPU, torch.float32)
    with pytest.raises(Doodle4DError, match="does not exist"):
        load_video_components(str(tmp_path / "missing" / "t2v"), CPU, torch.float32)

    (tmp_path / "notes.txt").write_text("not a model")
    with pytest.raises(Doodle4DError, match="not a diffusers text-to-video folder.*unet/config.json"):
        load_video_components(str(tmp_path), CPU, torch.float32)
    single = tmp_path / "text-to-video.safetensors"
    single.write_bytes(b"\x00" * 64)
    with pytest.raises(Doodle4DError, match="single file.*diffusers folders.*hf download"):
        load_video_components(str(single), CPU, torch.float32)
    with pytest.raises(Doodle4DError, match="not a text-to-video model.*UNet2DConditionModel"):
        load_video_components(str(tiny_sd_eps), CPU, torch.float32)

    with pytest.raises(Doodle4DError, match="motion prompt is empty"):
        VideoSDSGuidance(tiny_settings(), "  ", components=eps_components)
    with pytest.raises(Doodle4DError, match="timestep range"):
        VideoSDSGuidance(tiny_settings(t_min=0.95), PROMPT, components=eps_components)
    with pytest.raises(Doodle4DError, match="timestep range"):
        VideoSDSGuidance(tiny_settings(t_max=Schedule(1.5, 0.6)), PROMPT, components=eps_components)
    bad = AugmentSettings(crop_ratio=(2.0, 1.0))
    with pytest.raises(Doodle4DError, match="aspect ratios"):
        VideoSDSGuidance(tiny_settings(augment=bad), PROMPT, components=eps_components)
    with pytest.raises(Doodle4DError, match="guidance scale is negative"):
        VideoSDSGuidance(tiny_settings(guidance_scale=-1.0), PROMPT, components=eps_components)
    one_frame = VideoSDSGuidance(tiny_settings(), PROMPT, components=eps_components)
    with pytest.raises(Doodle4DError, match="cannot show motion"):
        one_frame(random_videos(frames=1), VIEWS, step=0, total=1)
    with pytest.raises(Doodle4DError, match="multiple of 8"):
        VideoSDSGuidance(tiny_settings(resolution=60), PROMPT, components=eps_components)
