"""Image score distillation (SDS) on Stable Diffusion, the Stage I prior of 4-Doodle.

Each rendered view I_v is encoded to latents z_v = s * E(2 I_v - 1), by the model's VAE encoder
(its posterior mean, s = its scaling_factor 0.18215) or by TAESD's tiny encoder (``encoder="tiny"``,
s = its scaling_factor 1.0: TAESD was trained to output the VAE's latents already scaled), noised to

    z_t = sqrt(ᾱ_t) z + sqrt(1 - ᾱ_t) ε,        ε ~ N(0, I),  t ~ U[t_min, t_max(step)],

and the frozen UNet, conditioned on the view prompt y_v = "A {view} view of {prompt}", predicts
the noise with classifier-free guidance

    ε̂_cfg = ε̂(z_t; ∅, t) + s (ε̂(z_t; y_v, t) - ε̂(z_t; ∅, t)).

The SDS gradient on the latents (DreamFusion, Poole et al. 2022) is

    ∇_z L_SDS = w(t) (ε̂_cfg - ε),               w(t) = 1 - ᾱ_t,

applied through a detached-target MSE so autograd carries it back through the encoder to the
images and on to the sketch's control points: ∂L/∂I_v = J_E(I_v)ᵀ g_v. The UNet is never
differentiated, and the target g lives in the UNet's latent space whichever encoder is used; only
the encoder's Jacobian J_E differs between the two.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F
from diffusers import (
    AutoencoderTiny,
)
from torch.utils.checkpoint import checkpoint
from transformers import CLIPTextModel, CLIPTokenizer

from ..config.requests import SDSettings
from ..config.settings import DEFAULT_TINY_ENCODER, ENCODERS
from ..errors import Doodle4DError
from ..geometry.cameras import VIEW_NAMES
from ..models.cache import ModelCache, load_with
from ..models.devices import auto_on_cpu, resolve_device, resolve_dtype, to_channels_last
from ..render.augment import augment
from .base import RNG, GuidanceBase, GuidanceOutput, Views
from .sd_loading import PREDICTION_TYPES, SDComponents, load_sd_components, load_tiny_encoder

logger = logging.getLogger(__name__)


def epsilon_from_prediction(
    prediction: torch.Tensor, x_t: torch.Tensor, alpha_bar: torch.Tensor, prediction_type: str
) -> torch.Tensor:
    """The UNet's output as a noise estimate ε̂.

    ``epsilon``: ε̂ is the output. ``v_prediction`` (v = sqrt(ᾱ) ε - sqrt(1-ᾱ) z_0):
    ε̂ = sqrt(ᾱ) v + sqrt(1-ᾱ) z_t. ``alpha_bar`` broadcasts against the latents, e.g. (V, 1, 1, 1).
    """
    if prediction_type == "epsilon":
        return prediction
    if prediction_type == "v_prediction":
        return alpha_bar.sqrt() * prediction + (1 - alpha_bar).sqrt() * x_t
    raise ValueError(f"unsupported prediction_type {prediction_type!r}")


@torch.no_grad()
def encode_prompt(
    tokenizer: CLIPTokenizer, text_encoder: CLIPTextModel, text: str, device: torch.device
) -> torch.Tensor:
    """CLIP hidden states of one prompt, padded to the tokenizer's length: (1, L, D)."""
    tokens = tokenizer(
        text,
        padding="max_length",
        max_length=tokenizer.model_max_length,
        truncation=True,
        return_tensors="pt",
    )
    mask = None
    if getattr(text_encoder.config, "use_attention_mask", False):
        mask = tokens.attention_mask.to(device)
    return text_encoder(tokens.input_ids.to(device), attention_mask=mask)[0]


class FrozenPrior(GuidanceBase):
    """What image and video SDS share: a frozen UNet, encoder (the VAE's or TAESD's) and text
    encoder, the model's own noise schedule (ᾱ_t), and the encoder's memory knobs."""

    def adopt(
        self,
        components,
        settings,
        what: str,
        kind: str,
        resolution_hint: str,
        models: ModelCache | None = None,
    ) -> None:
        """Take ``components`` after checking what SDS needs of them; ``what``/``kind``/
        ``resolution_hint`` word the errors ("SDS", "a Stable Diffusion model", "use 512 ...").

        With ``settings.encoder == "tiny"`` the views are encoded by ``components.tiny_encoder``
        (loaded from ``settings.tiny_encoder_model`` on the UNet's device and dtype when the
        components have none, through ``models`` when the job keeps its models) and the VAE is
        let go; the slicing and checkpointing knobs then apply to the tiny encoder."""
        prediction_type = components.scheduler.config.prediction_type
        if prediction_type not in PREDICTION_TYPES:
            raise Doodle4DError(
                f"The model predicts '{prediction_type}', which {what} here does not support: use "
                f"{kind} with epsilon or v_prediction."
            )
        vae_scale = 2 ** (len(components.vae.config.block_out_channels) - 1)
        if settings.resolution is not None and settings.resolution % vae_scale:
            raise Doodle4DError(
                f"The {what} resolution {settings.resolution} is not a multiple of {vae_scale}: "
                f"{resolution_hint}."
            )
        self.unet = components.unet
        self.vae = components.vae
        self.text_encoder = components.text_encoder
        self.tokenizer = components.tokenizer
        self.prediction_type = prediction_type
        self.vae_scale = vae_scale
        self.device = self.unet.device
        self.dtype = self.unet.dtype
        self.num_train_timesteps = components.scheduler.config.num_train_timesteps
        self.alphas_cumprod = components.scheduler.alphas_cumprod.to(self.device, torch.float32)  # (T,)
        self.tiny_encoder: AutoencoderTiny | None = None
        slicing = auto_on_cpu(settings.enable_vae_slicing, self.device)
        checkpointing = auto_on_cpu(settings.gradient_checkpointing, self.device)
        if settings.encoder == "tiny":
            self.tiny_encoder = self._tiny_encoder(components, settings, models)
            self.tiny_slicing, self.tiny_checkpointing = slicing, checkpointing
            self.vae = None  # SDS never decodes, and TAESD encodes: the VAE's 84 M parameters go
        else:
            if slicing:
                self.vae.enable_slicing()
            if checkpointing:
                self.vae.enable_gradient_checkpointing()
        if auto_on_cpu(settings.channels_last, self.device):
            to_channels_last(self.unet, self.vae if self.tiny_encoder is None else self.tiny_encoder)

    def work(self, images: float, size: int) -> float:
        """Roughly the UNet's multiply-adds per iteration, what the thread policy weighs
        (:mod:`core.models.threads`): its parameters × latent positions × batch, for ``images``
        images of ``size`` pixels a side, each in every guidance branch."""
        if not hasattr(self, "_unet_parameters"):
            self._unet_parameters = sum(p.numel() for p in self.unet.parameters())
        side = (self.settings.resolution or size) // self.vae_scale
        return float(self._unet_parameters * side * side * images * self.guidance_branches)

    def _tiny_encoder(self, components, settings, models: ModelCache | None) -> AutoencoderTiny:
        """The components' tiny encoder, or the one ``settings.tiny_encoder_model`` names, once its
        latents are shown to be the UNet's: as many channels, the same downscaling as the VAE."""
        tiny = getattr(components, "tiny_encoder", None)
        if tiny is None:
            tiny = load_with(
                models,
                load_tiny_encoder,
                settings.tiny_encoder_model,
                self.device,
                self.dtype,
                settings.allow_pickle,
            )
        channels, unet_channels = tiny.config.latent_channels, self.unet.config.in_channels
        scale = 2 ** (len(tiny.config.encoder_block_out_channels) - 1)
        if channels != unet_channels or scale != self.vae_scale:
            raise Doodle4DError(
                f"The tiny encoder '{settings.tiny_encoder_model}' makes {channels}-channel latents "
                f"1/{scale} of the image size, but the model's UNet takes {unet_channels} channels at "
                f"1/{self.vae_scale}: use {DEFAULT_TINY_ENCODER} (SD 1.x/2.x and ModelScope) or set "
                "the encoder to vae."
            )
        return tiny

    def encode_pixels(self, x: torch.Tensor) -> torch.Tensor:
        """z = s · E(2x − 1) for images ``x`` (B, 3, H, W) in [0, 1] at the model's size, with
        gradients: (B, 4, H/8, W/8) float32.

        The VAE: E is its encoder's posterior mean (not a sample: SDS's own ε already supplies the
        randomness, and the mean keeps the image → latent map deterministic), s its
        ``scaling_factor`` (0.18215 for SD and ModelScope). TAESD: E is the tiny encoder, which was
        distilled to output the VAE's latents *already scaled*, so s is its own ``scaling_factor``,
        1.0 (diffusers' pipelines multiply by it the same way). Both take [-1, 1]: diffusers'
        ``EncoderTiny`` shifts it to TAESD's own [0, 1] itself.
        """
        x = (2 * x - 1).to(self.dtype)
        if self.tiny_encoder is None:
            latents = self.vae.encode(x).latent_dist.mean
            return latents.float() * self.vae.config.scaling_factor
        return self._encode_tiny(x).float() * self.tiny_encoder.config.scaling_factor

    def _encode_tiny(self, x: torch.Tensor) -> torch.Tensor:
        """TAESD latents of ``x`` (B, 3, H, W) in [-1, 1]: one image at a time with slicing, each
        recomputed in the backward with checkpointing (then only its input is kept)."""
        # diffusers' own EncoderTiny checkpointing skips its [-1, 1] -> [0, 1] shift (diffusers
        # 0.43), so it stays off and the whole encode of each slice is checkpointed here instead.
        chunks = x.split(1) if self.tiny_slicing else (x,)
        if self.tiny_checkpointing and torch.is_grad_enabled() and x.requires_grad:
            return torch.cat([checkpoint(self._tiny_latents, chunk, use_reentrant=False) for chunk in chunks])
        return torch.cat([self._tiny_latents(chunk) for chunk in chunks])

    def _tiny_latents(self, x: torch.Tensor) -> torch.Tensor:
        return self.tiny_encoder.encode(x).latents

    def to_model_size(self, x: torch.Tensor, size: int | None, hint: str) -> torch.Tensor:
        """Images (B, 3, H, W) resized (bilinear) to ``size``², or kept as they are for None (then
        their size must suit the VAE)."""
        if size is None:
            if x.shape[-2] % self.vae_scale or x.shape[-1] % self.vae_scale:
                raise Doodle4DError(
                    f"The frames are {x.shape[-1]}×{x.shape[-2]} pixels: {hint} a multiple of "
                    f"{self.vae_scale}."
                )
            return x
        if x.shape[-2:] != (size, size):
            x = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False)
        return x

    def encode_text(self, text: str) -> torch.Tensor:
        """CLIP hidden states of one prompt: (1, L, D)."""
        if self.text_encoder is None:
            raise RuntimeError("the text encoder was released once the prompts were encoded")
        return encode_prompt(self.tokenizer, self.text_encoder, text, self.device)

    def release_text_encoder(self) -> None:
        """Drop the text encoder once every prompt a run needs is encoded (SDS never calls it again)."""
        self.text_encoder = None

    def epsilon(self, prediction: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """The UNet's output at ``x_t`` and ``t`` as ε (v-predictions turned into ε)."""
        alpha_bar = self.alphas_cumprod[t].view(-1, *([1] * (x_t.ndim - 1)))
        return epsilon_from_prediction(prediction, x_t, alpha_bar, self.prediction_type)

    def guided_epsilon(self, prediction: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """ε̂_cfg = ε̂_∅ + s (ε̂_y − ε̂_∅) from one UNet output of batch 2B (conditional first) at the
        doubled ``x_t`` and ``t``; v-predictions are turned into ε first. Returns (B, ...)."""
        eps_cond, eps_uncond = self.epsilon(prediction, x_t, t).chunk(2)
        return eps_uncond + self.settings.guidance_scale * (eps_cond - eps_uncond)

    def t_max(self, step: int, total: int) -> float:
        """t_max(step): the ``t_max`` schedule at step / (total − 1), i.e. its start at step 0 and
        its end at the last step."""
        return self.settings.t_max(min(max(step / max(total - 1, 1), 0.0), 1.0))

    def draw(
        self,
        latent_shape: torch.Size,
        step: int,
        total: int,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Timesteps t ~ U{⌊t_min T⌋ .. ⌊t_max(step) T⌋}, one per view, then noise ε ~ N(0, I).

        Both come from ``generator`` in that order, on the generator's device, so a seed gives
        the same draw on any accelerator. Returns t (V,) long and ε of ``latent_shape`` (V, 4, h, w)
        for images, (V, 4, K, h, w) for videos, float32.
        """
        rng_device = generator.device if generator is not None else torch.device("cpu")
        last = self.num_train_timesteps - 1
        low = min(int(self.settings.t_min * self.num_train_timesteps), last)
        high = min(max(int(self.t_max(step, total) * self.num_train_timesteps), low), last)
        t = torch.randint(low, high + 1, (latent_shape[0],), generator=generator, device=rng_device)  # (V,)
        noise = torch.randn(latent_shape, generator=generator, device=rng_device)
        return t, noise

    @torch.no_grad()
    def distill(
        self,
        latents: torch.Tensor,
        t: torch.Tensor,
        noise: torch.Tensor,
        predict: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """g = w(t) (ε̂_cfg(z_t) - ε) with z_t = sqrt(ᾱ_t) z + sqrt(1-ᾱ_t) ε and w(t) = 1 - ᾱ_t.

        ``latents`` (B, ...), ``t`` (B,) long, ``noise`` like latents, ``predict(x_t, t)`` gives
        ε̂_cfg. Returns (g, ε̂_cfg), both float32; non-finite entries of g (fp16 overflow) are zeroed
        rather than propagated.
        """
        latents = latents.float()
        noise = noise.to(latents)
        t = t.to(self.device)
        alpha_bar = self.alphas_cumprod[t].view(-1, *([1] * (latents.ndim - 1)))  # (B, 1, ...)
        x_t = alpha_bar.sqrt() * latents + (1 - alpha_bar).sqrt() * noise
        eps_hat = predict(x_t, t)
        grad = torch.nan_to_num((1 - alpha_bar) * (eps_hat - noise), nan=0.0, posinf=0.0, neginf=0.0)
        return grad, eps_hat


def detached_target_loss(latents: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
    """L = 0.5 Σ (z - sg(z - g))², summed over the B views (eq. 3 and 11 sum the views' losses),
    whose gradient w.r.t. ``latents`` (B, ...) is exactly g."""
    target = (latents - grad).detach()
    return 0.5 * F.mse_loss(latents, target, reduction="sum")


class StableDiffusionGuidance(FrozenPrior):
    """Multi-view image SDS on a frozen Stable Diffusion model (implements ``Guidance``).

    One timestep is drawn *per view* (not one for the batch): the V views of a step then cover
    V points of the schedule, as the paper's per-view z_t^v suggests. All views and both CFG
    branches go through ONE batched UNet call of batch 2V (conditional first, then negative).

    The returned loss is

        L = 0.5 * Σ (z - sg(z - g))²,           g = w(t) (ε̂_cfg - ε),

    summed over every latent element and over the views, as eq. 3 sums L_SDS over v, so
    ∂L/∂z_v = g_v exactly: a view's gradient does not grow with the latent size, and the views'
    sum is what reaches the shared control points (λ_g of eq. 10 weighs against that sum).
    ``terms["sds"]`` is L (it tracks |g|², not a likelihood) and
    ``terms["t"]`` the mean drawn t as a fraction of ``num_train_timesteps``.
    """

    def __init__(
        self,
        settings: SDSettings,
        prompt: str,
        *,
        components: SDComponents | None = None,
        models: ModelCache | None = None,
    ) -> None:
        """``components``: the model's parts, already loaded; else they are loaded from
        ``settings.model``, through ``models`` when the job keeps its models between jobs."""
        prompt = prompt.strip()
        if not prompt:
            raise Doodle4DError("The prompt is empty: describe what to draw, for example 'a horse'.")
        _check_settings(settings)
        if components is None:
            device = resolve_device(settings.device)
            components = load_with(
                models,
                load_sd_components,
                settings.model,
                device,
                resolve_dtype(settings.dtype, device),
                settings.allow_pickle,
                config=settings.single_file_config or None,
            )
        self.settings = settings
        self.prompt = prompt
        self.guidance_branches = 2  # the view prompts and the negative prompt
        hint = "use 512 for SD 2.1-base or 768 for SD 2.1"
        self.adopt(components, settings, "SDS", "a Stable Diffusion model", hint, models)
        # Every view a camera can have is encoded now, so the text encoder (340 M parameters for
        # SD 2.x, 1.3 GB in fp32) is released before the first step instead of idling in memory.
        self._view_embeddings = {view: self.encode_text(self.view_prompt(view)) for view in VIEW_NAMES}
        self.negative_embedding = self.encode_text(settings.negative_prompt)  # (1, L, D)
        self.release_text_encoder()

    def view_prompt(self, view: str) -> str:
        """y_v, e.g. "A front view of a horse"."""
        return self.settings.view_prompt.format(view=view, prompt=self.prompt)

    def view_embeddings(self, views: Sequence[str]) -> torch.Tensor:
        """Embeddings of the view prompts, all encoded at construction: (V, L, D)."""
        unknown = [view for view in views if view not in self._view_embeddings]
        if unknown:
            raise Doodle4DError(f"Unknown view {unknown[0]!r}; the views are {', '.join(VIEW_NAMES)}.")
        return torch.cat([self._view_embeddings[view] for view in views])

    def encode_images(self, images: torch.Tensor) -> torch.Tensor:
        """z = s · E(2x − 1) for images (V, 3, H, W) in [0, 1], resized to the model's resolution,
        with gradients: (V, 4, h, w) float32 (:meth:`FrozenPrior.encode_pixels`: the VAE or TAESD)."""
        x = self.to_model_size(images.to(self.device, torch.float32), self.settings.resolution, "use")
        return self.encode_pixels(x)  # x: (V, 3, size, size)

    @torch.no_grad()
    def predict_noise(self, x_t: torch.Tensor, t: torch.Tensor, views: Sequence[str]) -> torch.Tensor:
        """ε̂_cfg = ε̂_∅ + s (ε̂_y - ε̂_∅) from one UNet call of batch 2V: (V, 4, h, w) float32."""
        n = x_t.shape[0]
        text = torch.cat([self.view_embeddings(views), self.negative_embedding.expand(n, -1, -1)])
        model_in = torch.cat([x_t, x_t]).to(self.dtype)  # (2V, 4, h, w)
        prediction = self.unet(model_in, torch.cat([t, t]), encoder_hidden_states=text).sample.float()
        return self.guided_epsilon(prediction, torch.cat([x_t, x_t]), torch.cat([t, t]))

    def sds_grad(
        self, latents: torch.Tensor, t: torch.Tensor, noise: torch.Tensor, views: Sequence[str]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(g, ε̂_cfg) for latents (V, 4, h, w); see :meth:`FrozenPrior.distill`."""
        return self.distill(latents, t, noise, lambda x_t, tt: self.predict_noise(x_t, tt, views))

    def sds_loss(
        self, latents: torch.Tensor, t: torch.Tensor, noise: torch.Tensor, views: Sequence[str]
    ) -> torch.Tensor:
        """L = 0.5 Σ (z - sg(z - g))², whose gradient w.r.t. ``latents`` is exactly g."""
        return detached_target_loss(latents, self.sds_grad(latents.detach(), t, noise, views)[0])

    def score(
        self, images: torch.Tensor, views: Views, step: int, total: int, generator: RNG
    ) -> GuidanceOutput:
        """SDS loss of the (V, 3, H, W) views in [0, 1]; see the class docstring for its scale.

        With ``settings.augment`` on, each view is first warped by its own random homography
        (:mod:`core.render.augment`), drawn from ``generator`` before t and ε.
        """
        images = augment(images, self.settings.augment, generator)  # (V, 3, H, W)
        latents = self.encode_images(images)  # (V, 4, h, w)
        t, noise = self.draw(latents.shape, step, total, generator)
        loss = self.sds_loss(latents, t, noise, views)
        mean_t = t.float().mean().item() / self.num_train_timesteps
        return GuidanceOutput(loss=loss, terms={"sds": loss.item(), "t": mean_t})


def check_sds_settings(settings, what: str, paper: str, scale: str) -> None:
    """What image and video SDS settings share: a non-empty timestep range under the t_max
    schedule, a guidance scale ≥ 0 and valid augmentation. ``what`` names the prior ("SDS",
    "video SDS"), ``paper`` its default range and ``scale`` its default guidance scale, for the
    error sentences."""
    settings.t_max.validate(f"{what} t_max")
    settings.augment.validate()
    if settings.encoder not in ENCODERS:
        raise Doodle4DError(
            f"The {what} encoder must be one of {', '.join(ENCODERS)}, not {settings.encoder!r}."
        )
    t_max_low, t_max_high = sorted((settings.t_max.start, settings.t_max.end))
    if not (0.0 <= settings.t_min < t_max_low and t_max_high <= 1.0):
        raise Doodle4DError(
            f"The {what} timestep range is empty: need 0 <= t_min < t_max_end, t_max_start <= 1 ({paper})."
        )
    if settings.guidance_scale < 0:
        raise Doodle4DError(
            f"The {what} guidance scale is negative: use {scale} (the paper's) or another value >= 0."
        )


def _check_settings(settings: SDSettings) -> None:
    """Reject settings that would silently do nothing useful."""
    check_sds_settings(settings, "SDS", "the paper uses 0.02, 0.8 -> 0.6", "7.5")
    try:
        settings.view_prompt.format(view="front", prompt="a horse")
    except (KeyError, IndexError, ValueError) as err:
        raise Doodle4DError(
            f"The view prompt '{settings.view_prompt}' is not a valid template: use {{view}} and "
            "{prompt}, e.g. 'A {view} view of {prompt}'."
        ) from err
    if "{prompt}" not in settings.view_prompt:
        raise Doodle4DError(
            f"The view prompt '{settings.view_prompt}' leaves out the prompt: include {{prompt}}."
        )
