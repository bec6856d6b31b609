"""Video score distillation (video SDS) on ModelScope text-to-video, the Stage II prior of 4-Doodle.

Stage II renders the animated sketch as two videos, its front and side projections, each K frames
(paper §3.2–3.3). Every frame I_v^(k) is encoded on its own by the image VAE,

    z_v^(k) = s_vae * E(2 I_v^(k) - 1),          z_v = [z_v^(1) … z_v^(K)]   (4, K, h, w),

the video latents are noised with one timestep per view,

    z_t^v = sqrt(ᾱ_t) z_v + sqrt(1 - ᾱ_t) ε,     ε ~ N(0, I),  t ~ U[t_min, t_max] (no decay),

and the frozen UNet3D, conditioned on the motion prompt y_motion, predicts the noise with
classifier-free guidance ε̂_cfg = ε̂(z_t; ∅, t) + s (ε̂(z_t; y_motion, t) - ε̂(z_t; ∅, t)).
The paper's eq. (12),

    L_video^view = E_{t,ε} [ w(t) ‖ε_ψ(z_t^view; y_motion, t) - ε‖² ],

is optimised as SDS does (DreamFusion): its gradient on the latents is taken to be

    ∇_z L = w(t) (ε̂_cfg - ε),                   w(t) = 1 - ᾱ_t,

the UNet Jacobian dropped, and applied through a detached-target MSE so autograd carries it back
through the VAE encoder to the frames and on to the motion field. The UNet is never differentiated.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from diffusers import AutoencoderKL, DDPMScheduler, UNet3DConditionModel
from huggingface_hub.utils import GatedRepoError
from transformers import CLIPTextModel, CLIPTokenizer

from ..devices import resolve_device, resolve_dtype
from ..errors import Doodle4DError
from .base import GuidanceOutput
from .sd import REPO_ID, FrozenPrior, detached_target_loss, first_line, load_common_parts, missing_parts

DEFAULT_VIDEO_MODEL = "ali-vilab/text-to-video-ms-1.7b"
VIDEO_UNET_CLASS = "UNet3DConditionModel"
_COMPONENT_FOLDERS = ("unet", "vae", "text_encoder")


@dataclass
class VideoSDSettings:
    """Stage II video-SDS settings, with the paper's / LiveSketch's defaults (JSON via ``asdict``).

    ``model``: a hub id or a local diffusers folder of a text-to-video model with a
    UNet3DConditionModel (ModelScope); it is not published as a single file, so files are refused.
    ``t_min``, ``t_max``: t ~ U[t_min, t_max] as fractions of ``num_train_timesteps``, no decay.
    ``num_frames``: how many frames Stage II renders per view (the guidance itself takes any K).
    ``resolution``: frames are resized (bilinear) to this square size before the VAE.
    ``batch_views``: all views and both CFG branches in ONE UNet call of batch 2V; False runs
    one view at a time (batch 2), the same result with a lower peak memory.
    ``enable_vae_slicing`` encodes the V·K frames one at a time (lower peak memory in the forward);
    ``gradient_checkpointing`` recomputes the VAE encoder in the backward instead of storing its
    activations for all V·K frames. ``allow_pickle``: accept ``.bin`` weights in the folder.
    ``channels_last``: channels-last weights for the 2D convolutions of the UNet3D and VAE. For
    slicing, checkpointing and channels-last ``None`` is auto: on for the CPU, off on CUDA/MPS.
    """

    model: str = DEFAULT_VIDEO_MODEL
    guidance_scale: float = 30.0
    t_min: float = 0.05
    t_max: float = 0.95
    num_frames: int = 24
    resolution: int = 256
    device: str = "auto"
    dtype: str = "auto"
    negative_prompt: str = ""
    batch_views: bool = True
    enable_vae_slicing: bool | None = None
    gradient_checkpointing: bool | None = None
    channels_last: bool | None = None
    allow_pickle: bool = False


@dataclass
class VideoSDComponents:
    """The frozen parts of a text-to-video model that video SDS needs."""

    unet: UNet3DConditionModel
    vae: AutoencoderKL
    text_encoder: CLIPTextModel
    tokenizer: CLIPTokenizer
    scheduler: DDPMScheduler


def check_video_model(ref: str, allow_pickle: bool = False) -> None:
    """Raise what :func:`load_video_components` would raise for ``ref``'s form, folder parts and
    UNet class, reading no weights (the UNet config only: a few KB, from the hub cache offline).

    A pipeline calls this before Stage I and loads the video model only after Stage I's models are
    gone, so the two never share memory and a wrong video model still fails in seconds.
    """
    load_video_components(ref, torch.device("cpu"), torch.float32, allow_pickle, weights=False)


def load_video_components(
    ref: str, device: torch.device, dtype: torch.dtype, allow_pickle: bool = False, weights: bool = True
) -> VideoSDComponents:
    """Load a text-to-video model from a hub id or a diffusers folder, frozen, on ``device``.

    The components are loaded one by one (``TextToVideoSDPipeline`` is deprecated in diffusers):
    UNet3DConditionModel, AutoencoderKL, CLIPTextModel, CLIPTokenizer, and a ``DDPMScheduler``
    built from the model's scheduler config, so ``prediction_type`` and ``alphas_cumprod`` are the
    model's own. Hub ids go through huggingface_hub, which honours ``HF_HUB_OFFLINE`` and
    ``HF_HOME``. Only ``.safetensors`` weights are read unless ``allow_pickle``.
    """
    ref = ref.strip()
    if not ref:
        raise Doodle4DError(
            f"No text-to-video model is set: enter a hub id such as {DEFAULT_VIDEO_MODEL} or a local "
            "diffusers folder."
        )
    path = Path(ref).expanduser()
    if path.is_file():
        raise Doodle4DError(
            f"'{path.name}' is a single file, but text-to-video models are only published as diffusers "
            f"folders: set the model to a hub id such as {DEFAULT_VIDEO_MODEL} or to a folder made with "
            f"`hf download {DEFAULT_VIDEO_MODEL} --local-dir <folder>`."
        )
    if path.is_dir():
        components = _load_folder(path, dtype, allow_pickle, weights)
    elif REPO_ID.match(ref):
        components = _load_hub(ref, dtype, allow_pickle, weights)
    else:
        raise Doodle4DError(
            f"The model folder '{ref}' does not exist: check the path, or use a hub id such as "
            f"{DEFAULT_VIDEO_MODEL}."
        )
    if components is None:  # weights=False: the checks passed
        return None
    for module in (components.unet, components.vae, components.text_encoder):
        module.requires_grad_(False).eval().to(device)
    return components


def _from_pretrained(
    source: str | Path, dtype: torch.dtype, allow_pickle: bool, weights: bool = True
) -> VideoSDComponents | None:
    """Each component through its own ``from_pretrained(..., subfolder=...)``, small files first.

    The UNet's config is read before any weights, so an image model is refused before a download.
    """
    unet_class = UNet3DConditionModel.load_config(source, subfolder="unet").get("_class_name")
    if unet_class != VIDEO_UNET_CLASS:
        raise Doodle4DError(
            f"'{source}' is not a text-to-video model (its UNet is a {unet_class}, not a "
            f"{VIDEO_UNET_CLASS}): use a ModelScope-style model such as {DEFAULT_VIDEO_MODEL}."
        )
    if not weights:
        return None
    scheduler, tokenizer, text_encoder, vae = load_common_parts(source, dtype, allow_pickle)
    unet = UNet3DConditionModel.from_pretrained(
        source, subfolder="unet", torch_dtype=dtype, use_safetensors=None if allow_pickle else True
    )
    return VideoSDComponents(unet, vae, text_encoder, tokenizer, scheduler)


def _load_hub(
    repo_id: str, dtype: torch.dtype, allow_pickle: bool, weights: bool
) -> VideoSDComponents | None:
    try:
        return _from_pretrained(repo_id, dtype, allow_pickle, weights)
    except GatedRepoError as err:
        raise Doodle4DError(
            f"Text-to-video model '{repo_id}' is gated: accept its licence on huggingface.co and log in "
            "with `hf auth login`, or set the model to a local folder."
        ) from err
    except (OSError, ValueError) as err:
        if not allow_pickle and ".safetensors" in str(err):
            raise Doodle4DError(
                f"Text-to-video model '{repo_id}' has no .safetensors weights ({first_line(err)}): turn "
                "on allow_pickle if you trust where it came from, or use a copy with .safetensors weights."
            ) from err
        raise Doodle4DError(
            f"Text-to-video model '{repo_id}' could not be fetched (offline, not cached, or not a "
            f"diffusers repo?): download it with `hf download {repo_id}` or set the model to a local "
            "diffusers folder."
        ) from err


def _load_folder(
    folder: Path, dtype: torch.dtype, allow_pickle: bool, weights: bool
) -> VideoSDComponents | None:
    missing = missing_parts(folder)
    if missing:
        raise Doodle4DError(
            f"'{folder}' is not a diffusers text-to-video folder (missing {', '.join(missing)}): point the "
            f"model to a folder made with `hf download {DEFAULT_VIDEO_MODEL} --local-dir <folder>`."
        )
    if not allow_pickle:
        pickled = [
            name
            for name in _COMPONENT_FOLDERS
            if not list((folder / name).glob("*.safetensors")) and list((folder / name).glob("*.bin"))
        ]
        if pickled:
            raise Doodle4DError(
                f"The model folder '{folder}' has only pickle (.bin) weights for {', '.join(pickled)}, "
                "which can run code when loaded: turn on allow_pickle if you trust where it came from, "
                "or convert them to .safetensors."
            )
    try:
        return _from_pretrained(folder, dtype, allow_pickle, weights)
    except (OSError, ValueError, RuntimeError, json.JSONDecodeError) as err:
        raise Doodle4DError(
            f"The model folder '{folder}' could not be loaded ({first_line(err)}): download it again "
            f"with `hf download {DEFAULT_VIDEO_MODEL} --local-dir <folder>`."
        ) from err


class VideoSDSGuidance(FrozenPrior):
    """Video SDS on a frozen text-to-video model (implements ``Guidance`` for (V, K, 3, H, W)).

    All V views share the motion prompt y_motion; one timestep is drawn *per view*. With
    ``batch_views`` every view and both CFG branches go through ONE UNet3D call of batch 2V
    (conditional first, then negative); without it, one call of batch 2 per view.

    The returned loss is

        L = 0.5 * Σ (z - sg(z - g))² / V,       g = w(t) (ε̂_cfg - ε),

    summed over every latent element of every frame and averaged over views, so ∂L/∂z_v = g_v / V
    exactly (as in Stage I's image SDS). ``terms["video_sds"]`` is L and ``terms["t"]`` the mean
    drawn t as a fraction of ``num_train_timesteps``.
    """

    def __init__(
        self, settings: VideoSDSettings, motion_prompt: str, *, components: VideoSDComponents | None = None
    ) -> None:
        motion_prompt = motion_prompt.strip()
        if not motion_prompt:
            raise Doodle4DError(
                "The motion prompt is empty: describe how the sketch moves, for example 'a horse galloping'."
            )
        _check_settings(settings)
        if components is None:
            device = resolve_device(settings.device)
            components = load_video_components(
                settings.model, device, resolve_dtype(settings.dtype, device), settings.allow_pickle
            )
        self.settings = settings
        self.motion_prompt = motion_prompt
        self.adopt(components, settings, "video SDS", "a text-to-video model", "use 256, ModelScope's own")
        self.motion_embedding = self.encode_text(motion_prompt)  # (1, L, D)
        self.negative_embedding = self.encode_text(settings.negative_prompt)  # (1, L, D)
        self.release_text_encoder()

    def draw(
        self, latent_shape: torch.Size, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Timesteps t ~ U{⌊t_min T⌋ .. ⌊t_max T⌋}, one per view, then noise ε ~ N(0, I).

        Both come from ``generator`` in that order, on the generator's device (Stage I's
        convention), so a seed gives the same draw on any accelerator. Returns t (V,) long and ε of
        ``latent_shape`` (V, 4, K, h, w), float32.
        """
        rng_device = generator.device if generator is not None else torch.device("cpu")
        last = self.num_train_timesteps - 1
        low = min(int(self.settings.t_min * self.num_train_timesteps), last)
        high = min(max(int(self.settings.t_max * self.num_train_timesteps), low), last)
        t = torch.randint(low, high + 1, (latent_shape[0],), generator=generator, device=rng_device)  # (V,)
        noise = torch.randn(latent_shape, generator=generator, device=rng_device)  # (V, 4, K, h, w)
        return t, noise

    def encode_frames(self, images: torch.Tensor) -> torch.Tensor:
        """z = s_vae * mean(E(2 x - 1)) frame by frame, with gradients: (V, 4, K, h, w) float32.

        ``images`` (V, K, 3, H, W) in [0, 1]. The V·K frames are one VAE batch (or one frame at a
        time with ``enable_vae_slicing``); the result is laid out as the UNet3D wants, (B, C, F, H, W).
        The posterior mean, not a sample, as in Stage I.
        """
        n_views, n_frames = images.shape[:2]
        size = self.settings.resolution
        x = images.to(self.device, torch.float32).flatten(0, 1)  # (V·K, 3, H, W)
        if x.shape[-2:] != (size, size):
            x = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False)
        x = (2 * x - 1).to(self.dtype)  # (V·K, 3, size, size)
        latents = self.vae.encode(x).latent_dist.mean.float()  # (V·K, 4, h, w)
        latents = latents * self.vae.config.scaling_factor
        return latents.unflatten(0, (n_views, n_frames)).permute(0, 2, 1, 3, 4)  # (V, 4, K, h, w)

    @torch.no_grad()
    def predict_noise(self, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """ε̂_cfg = ε̂_∅ + s (ε̂_y - ε̂_∅) for noisy video latents (V, 4, K, h, w): same shape, float32.

        One UNet3D call of batch 2V with ``batch_views``, else one call of batch 2 per view.
        """
        if self.settings.batch_views:
            return self._predict_noise_batch(x_t, t)
        return torch.cat([self._predict_noise_batch(x_t[i : i + 1], t[i : i + 1]) for i in range(len(t))])

    def _predict_noise_batch(self, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        n = x_t.shape[0]
        text = torch.cat([self.motion_embedding.expand(n, -1, -1), self.negative_embedding.expand(n, -1, -1)])
        x_t2 = torch.cat([x_t, x_t])  # (2n, 4, K, h, w)
        prediction = self.unet(
            x_t2.to(self.dtype), torch.cat([t, t]), encoder_hidden_states=text
        ).sample.float()
        return self.guided_epsilon(prediction, x_t2, torch.cat([t, t]))

    def sds_grad(
        self, latents: torch.Tensor, t: torch.Tensor, noise: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(g, ε̂_cfg) for latents (V, 4, K, h, w); see :meth:`FrozenPrior.distill`."""
        return self.distill(latents, t, noise, self.predict_noise)

    def sds_loss(self, latents: torch.Tensor, t: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """L = 0.5 Σ (z - sg(z - g))² / V, whose gradient w.r.t. ``latents`` is exactly g / V."""
        return detached_target_loss(latents, self.sds_grad(latents.detach(), t, noise)[0])

    def __call__(
        self,
        images: torch.Tensor,
        views: Sequence[str],
        *,
        step: int,
        total: int,
        generator: torch.Generator | None = None,
    ) -> GuidanceOutput:
        """Video SDS loss of V videos (V, K, 3, H, W) in [0, 1]; see the class docstring for its scale.

        ``step`` and ``total`` are accepted for the ``Guidance`` interface; the timestep range
        does not decay.
        """
        if images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"expected videos of shape (V, K, 3, H, W), got {tuple(images.shape)}")
        if len(views) != images.shape[0]:
            raise ValueError(f"got {images.shape[0]} videos but {len(views)} view names")
        latents = self.encode_frames(images)  # (V, 4, K, h, w)
        t, noise = self.draw(latents.shape, generator)
        loss = self.sds_loss(latents, t, noise)
        mean_t = t.float().mean().item() / self.num_train_timesteps
        return GuidanceOutput(loss=loss, terms={"video_sds": loss.item(), "t": mean_t})


def _check_settings(settings: VideoSDSettings) -> None:
    """Reject settings that would silently do nothing useful."""
    if not (0.0 <= settings.t_min < settings.t_max <= 1.0):
        raise Doodle4DError(
            "The video SDS timestep range is empty: need 0 <= t_min < t_max <= 1 (defaults 0.05, 0.95)."
        )
    if settings.guidance_scale < 0:
        raise Doodle4DError(
            "The video guidance scale is negative: use 30 (the paper's) or another value >= 0."
        )
    if settings.num_frames < 2:
        raise Doodle4DError(
            f"{settings.num_frames} frame(s) cannot show motion: use at least 2 (the paper uses 24)."
        )
