"""The tiny SDS encoder (``encoder="tiny"``): TAESD's ``AutoencoderTiny`` in place of the VAE encoder.

Every model here is a real diffusers class with random (or, for the exact checks, hand-set)
weights, saved in diffusers' folder layout and loaded back through ``load_tiny_encoder``, the path
``madebyollin/taesd`` takes. What is checked: the loader and its refusals, that the gradient
reaches the control points (Stage I) and the motion field (Stage II) through TAESD, the encoder's
exact place in the SDS chain (∂L/∂I = J_Eᵀ g with g computed on E(I), for either encoder), TAESD's
input range and latent scale against a linear TAESD whose latents are known in closed form, and
that slicing and checkpointing of the tiny path change nothing.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from diffusers import AutoencoderTiny

from doodle4d.core.config.requests import GenerateRequest, SDSettings, VideoSDSettings
from doodle4d.core.config.settings import ENCODERS
from doodle4d.core.errors import Doodle4DError

CPU = torch.device("cpu")
VIEWS = ["front", "left", "back"]
SIZE = 64  # the tiny SD and text-to-video models see 64 px: (4, 8, 8) latents


def save_tiny_taesd(folder: Path, seed: int = 0, width: int = 8) -> Path:
    """A random TAESD-architecture ``AutoencoderTiny`` (4 levels: 1/8 of the size, 4 latent
    channels, as ``madebyollin/taesd``) at toy width, saved as ``save_pretrained`` writes it."""
    torch.manual_seed(seed)
    AutoencoderTiny(
        encoder_block_out_channels=(width,) * 4,
        decoder_block_out_channels=(width,) * 4,
        num_encoder_blocks=(1, 1, 1, 1),
        num_decoder_blocks=(1, 1, 1, 1),
    ).save_pretrained(folder)
    return folder


def save_linear_taesd(folder: Path, mix: torch.Tensor, bias: torch.Tensor) -> Path:
    """An ``AutoencoderTiny`` whose encoder is the affine map z = mix · pool₈(u) + bias of TAESD's
    own input u ∈ [0, 1] (the 8×8 mean of each colour, mixed into 4 channels): the first
    convolution copies the colours, every residual block adds zero (so its ReLU sees u ≥ 0 and
    passes it), each strided convolution takes the mean of 2×2 pixels, the last one mixes."""
    tiny = AutoencoderTiny(
        encoder_block_out_channels=(3,) * 4,
        decoder_block_out_channels=(4,) * 4,
        num_encoder_blocks=(1, 1, 1, 1),
        num_decoder_blocks=(1, 1, 1, 1),
    )
    layers = list(tiny.encoder.layers)
    with torch.no_grad():
        for p in tiny.encoder.parameters():
            p.zero_()
        first, last = layers[0], layers[-1]
        for c in range(3):
            first.weight[c, c, 1, 1] = 1.0
        for layer in layers[1:-1]:
            if isinstance(layer, torch.nn.Conv2d):  # stride 2, padding 1: taps 1, 2 are pixels 2i, 2i+1
                for c in range(3):
                    layer.weight[c, c, 1:, 1:] = 0.25
        last.weight[:, :, 1, 1] = mix  # (4, 3)
        last.bias.copy_(bias)
    tiny.save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def taesd(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_tiny_taesd(tmp_path_factory.mktemp("taesd") / "taesd")


def sd_guidance(folder: Path, **settings):
    from doodle4d.core.guidance.sd import StableDiffusionGuidance

    knobs = {"model": str(folder), "device": "cpu", "dtype": "fp32", "resolution": SIZE, **settings}
    return StableDiffusionGuidance(SDSettings(**knobs), "a horse")


def video_guidance(folder: Path, **settings):
    from doodle4d.core.guidance.video import VideoSDSGuidance

    knobs = {"model": str(folder), "device": "cpu", "dtype": "fp32", **settings}
    knobs["augment"] = knobs.get("augment") or VideoSDSettings().augment
    return VideoSDSGuidance(VideoSDSettings(**knobs), "a horse galloping")


def images(n: int = len(VIEWS), size: int = SIZE, seed: int = 0) -> torch.Tensor:
    return torch.rand(n, 3, size, size, generator=torch.Generator().manual_seed(seed))


# ------------------------------------------------------------------------------- settings


def test_the_encoder_is_a_setting_of_both_priors_off_by_default():
    assert ENCODERS == ("vae", "tiny")
    assert SDSettings().encoder == VideoSDSettings().encoder == "vae"
    assert SDSettings().tiny_encoder_model == VideoSDSettings().tiny_encoder_model == "madebyollin/taesd"
    request = GenerateRequest(prompt="a horse")
    request.image.encoder = "taesd"
    with pytest.raises(Doodle4DError, match=r"generate\.image\.encoder .* must be one of vae, tiny"):
        request.validate()


# --------------------------------------------------------------------------------- loader


@pytest.mark.models
def test_the_tiny_encoder_loads_from_a_diffusers_folder_frozen(taesd: Path):
    from doodle4d.core.guidance.sd_loading import load_tiny_encoder

    tiny = load_tiny_encoder(str(taesd), CPU, torch.bfloat16)
    assert isinstance(tiny, AutoencoderTiny) and tiny.dtype == torch.bfloat16
    assert not tiny.training and not any(p.requires_grad for p in tiny.parameters())
    assert tiny.config.scaling_factor == 1.0  # TAESD's latents are the VAE's, already scaled


@pytest.mark.models
def test_a_wrong_tiny_encoder_reference_is_one_sentence(tmp_path: Path, tiny_sd_eps: Path):
    from doodle4d.core.guidance.sd_loading import load_tiny_encoder

    with pytest.raises(Doodle4DError, match="No tiny encoder .TAESD. model is set: enter a hub id such as"):
        load_tiny_encoder("", CPU, torch.float32)
    with pytest.raises(Doodle4DError, match="does not exist"):
        load_tiny_encoder(str(tmp_path / "nowhere"), CPU, torch.float32)
    with pytest.raises(Doodle4DError, match="is not a tiny encoder .it holds a AutoencoderKL"):
        load_tiny_encoder(str(tiny_sd_eps / "vae"), CPU, torch.float32)
    (tmp_path / "empty").mkdir()
    with pytest.raises(Doodle4DError, match="missing config.json"):
        load_tiny_encoder(str(tmp_path / "empty"), CPU, torch.float32)
    pickled = save_tiny_taesd(tmp_path / "pickled")
    for weights in pickled.glob("*.safetensors"):
        torch.save(
            AutoencoderTiny.from_pretrained(pickled).state_dict(), pickled / "diffusion_pytorch_model.bin"
        )
        weights.unlink()
    with pytest.raises(Doodle4DError, match="could not be loaded"):
        load_tiny_encoder(str(pickled), CPU, torch.float32)
    assert isinstance(load_tiny_encoder(str(pickled), CPU, torch.float32, allow_pickle=True), AutoencoderTiny)


@pytest.mark.models
def test_a_tiny_encoder_with_other_latents_is_refused(tmp_path: Path, tiny_sd_eps: Path):
    torch.manual_seed(0)
    blocks = {"num_encoder_blocks": (1,) * 4, "num_decoder_blocks": (1,) * 4}
    widths = {"encoder_block_out_channels": (8,) * 4, "decoder_block_out_channels": (8,) * 4}
    AutoencoderTiny(latent_channels=16, **blocks, **widths).save_pretrained(tmp_path / "t16")
    with pytest.raises(Doodle4DError, match="makes 16-channel latents .* UNet takes 4 channels"):
        sd_guidance(tiny_sd_eps, encoder="tiny", tiny_encoder_model=str(tmp_path / "t16"))


# ------------------------------------------------------------------------------ gradients


@pytest.mark.models
def test_the_gradient_reaches_the_control_points_through_taesd(tiny_sd_eps: Path, taesd: Path):
    from doodle4d.core.config.settings import CameraSettings, InitSettings, RasterSettings, Stage1Settings
    from doodle4d.core.geometry.cameras import canonical_cameras
    from doodle4d.core.geometry.initialization import random_strokes
    from doodle4d.core.optim.stage1 import run_stage1
    from doodle4d.core.render.raster import render

    guidance = sd_guidance(tiny_sd_eps, encoder="tiny", tiny_encoder_model=str(taesd))
    assert guidance.vae is None and isinstance(guidance.tiny_encoder, AutoencoderTiny)
    points = (random_strokes(InitSettings(), 0) * 2.5).requires_grad_()  # (16, 4, 3)
    camera = CameraSettings(width=SIZE, height=SIZE)
    rendered = render(points, canonical_cameras(VIEWS, camera), RasterSettings()).rgb()  # (3, 3, 64, 64)
    out = guidance(rendered, VIEWS, step=0, total=10, generator=torch.Generator().manual_seed(1))
    out.loss.backward()
    assert torch.isfinite(out.loss) and torch.isfinite(points.grad).all() and points.grad.abs().sum() > 0
    settings = Stage1Settings(iterations=2, camera=camera)
    result = run_stage1(guidance, settings, seed=0)
    assert torch.isfinite(torch.as_tensor(result.control_points)).all()


@pytest.mark.models
def test_the_gradient_reaches_the_motion_through_taesd(tiny_t2v_eps: Path, taesd: Path):
    from doodle4d.core.config.requests import Stage2Settings
    from doodle4d.core.config.settings import CameraSettings, InitSettings
    from doodle4d.core.geometry.initialization import random_strokes
    from doodle4d.core.optim.stage2 import run_stage2

    guidance = video_guidance(tiny_t2v_eps, encoder="tiny", tiny_encoder_model=str(taesd))
    assert guidance.vae is None
    grads: list[torch.Tensor] = []

    def hook(phase: str, tensor: torch.Tensor | None) -> None:
        if phase == "render":
            tensor.register_hook(grads.append)

    static = (random_strokes(InitSettings(num_strokes=4), 0) * 2.5).numpy()
    settings = Stage2Settings(
        iterations=2, num_frames=3, camera=CameraSettings(SIZE, SIZE, orthographic=True)
    )
    result = run_stage2(guidance, static, settings, seed=0, hook=hook)
    assert len(grads) == 2 and all(torch.isfinite(g).all() and g.abs().sum() > 0 for g in grads)
    assert result.frames.shape == (3, 4, 4, 3) and torch.isfinite(torch.as_tensor(result.frames)).all()


def _chain_rule_check(guidance, x: torch.Tensor, views, seed: int = 3) -> None:
    """∂L/∂x from the guidance's own loss equals J_E(x)ᵀ g, g = w(t)(ε̂_cfg − ε) on z = E(x) with
    the same t and ε: the encoder's Jacobian is the only thing between the latent target and x."""
    x = x.clone().requires_grad_()
    guidance(x, views, step=2, total=10, generator=torch.Generator().manual_seed(seed)).loss.backward()
    encode = guidance.encode_frames if x.ndim == 5 else guidance.encode_images
    with torch.no_grad():
        z = encode(x.detach())
    t, noise = guidance.draw(z.shape, 2, 10, torch.Generator().manual_seed(seed))
    g = guidance.sds_grad(z, t, noise)[0] if x.ndim == 5 else guidance.sds_grad(z, t, noise, views)[0]
    _, expected = torch.autograd.functional.vjp(encode, x.detach(), g)
    # float32 sums in another order (slicing, checkpointing): close to 1e-5 of the largest entry
    torch.testing.assert_close(x.grad, expected, rtol=1e-4, atol=1e-5 * float(expected.abs().max()))


@pytest.mark.parametrize("encoder", ENCODERS)
@pytest.mark.models
def test_the_image_gradient_is_the_encoders_jacobian_times_the_sds_target(tiny_sd_eps, taesd, encoder):
    guidance = sd_guidance(tiny_sd_eps, encoder=encoder, tiny_encoder_model=str(taesd))
    _chain_rule_check(guidance, images(), VIEWS)


@pytest.mark.parametrize("encoder", ENCODERS)
@pytest.mark.models
def test_the_frames_gradient_is_the_encoders_jacobian_times_the_sds_target(tiny_t2v_eps, taesd, encoder):
    from doodle4d.core.config.settings import AugmentSettings

    guidance = video_guidance(
        tiny_t2v_eps, encoder=encoder, tiny_encoder_model=str(taesd), augment=AugmentSettings(enabled=False)
    )
    videos = torch.rand(2, 3, 3, SIZE, SIZE, generator=torch.Generator().manual_seed(4))
    _chain_rule_check(guidance, videos, ["front", "right"])


@pytest.mark.models
def test_a_linear_taesd_gives_the_closed_form_latents_and_gradient(tmp_path: Path, tiny_sd_eps: Path):
    """z = mix · pool₈(x) + bias exactly: TAESD gets the view in [0, 1] (the guidance hands diffusers
    2x − 1 and EncoderTiny shifts it back) and its latents reach the UNet unscaled
    (scaling_factor 1.0). Then ∂L/∂x[c] = Σ_k mix[k, c] g[k] / 64, spread over each 8×8 cell."""
    gen = torch.Generator().manual_seed(5)
    mix, bias = torch.randn(4, 3, generator=gen), torch.randn(4, generator=gen)
    folder = save_linear_taesd(tmp_path / "linear", mix, bias)
    guidance = sd_guidance(tiny_sd_eps, encoder="tiny", tiny_encoder_model=str(folder))
    x = images().requires_grad_()
    pooled = torch.nn.functional.avg_pool2d(x.detach(), 8)  # (V, 3, 8, 8)
    expected = torch.einsum("kc,vchw->vkhw", mix, pooled) + bias.view(1, 4, 1, 1)
    torch.testing.assert_close(guidance.encode_images(x.detach()), expected, rtol=1e-5, atol=1e-6)

    guidance(x, VIEWS, step=0, total=10, generator=torch.Generator().manual_seed(6)).loss.backward()
    t, noise = guidance.draw(expected.shape, 0, 10, torch.Generator().manual_seed(6))
    g = guidance.sds_grad(expected, t, noise, VIEWS)[0]  # (V, 4, 8, 8)
    by_hand = torch.einsum("kc,vkhw->vchw", mix, g).repeat_interleave(8, -2).repeat_interleave(8, -1) / 64
    torch.testing.assert_close(x.grad, by_hand, rtol=1e-4, atol=1e-5 * float(by_hand.abs().max()))


@pytest.mark.models
def test_slicing_and_checkpointing_of_the_tiny_path_change_nothing(tiny_sd_eps: Path, taesd: Path):
    def run(**knobs) -> tuple[torch.Tensor, torch.Tensor]:
        guidance = sd_guidance(tiny_sd_eps, encoder="tiny", tiny_encoder_model=str(taesd), **knobs)
        x = images().requires_grad_()
        loss = guidance(x, VIEWS, step=0, total=1, generator=torch.Generator().manual_seed(7)).loss
        loss.backward()
        return loss.detach(), x.grad

    plain = run(enable_vae_slicing=False, gradient_checkpointing=False, channels_last=False)
    for knobs in (
        {"enable_vae_slicing": True, "gradient_checkpointing": True},
        {},
    ):  # {}: auto, on for the CPU
        loss, grad = run(**knobs)
        torch.testing.assert_close(loss, plain[0])
        torch.testing.assert_close(grad, plain[1])


@pytest.mark.models
def test_the_tiny_path_gives_the_same_loss_for_the_same_seed(tiny_sd_eps: Path, taesd: Path):
    guidance = sd_guidance(tiny_sd_eps, encoder="tiny", tiny_encoder_model=str(taesd))
    x = images()
    losses = [
        guidance(x, VIEWS, step=3, total=10, generator=torch.Generator().manual_seed(seed)).loss.item()
        for seed in (11, 11, 12)
    ]
    assert losses[0] == losses[1] != losses[2]
