"""Video score distillation (video SDS) on ModelScope text-to-video, the Stage II prior of 4-Doodle.

Stage II renders the animated sketch as two videos, its front and side projections, each K frames
(paper §3.2–3.3). Every frame I_v^(k) is encoded on its own by the image VAE (or, with
``encoder="tiny"``, by TAESD, whose latents are the same SD latents already scaled: s = 1),

    z_v^(k) = s * E(2 I_v^(k) - 1),              z_v = [z_v^(1) … z_v^(K)]   (4, K, h, w),

the video latents are noised with one timestep per view,

    z_t^v = sqrt(ᾱ_t) z_v + sqrt(1 - ᾱ_t) ε,     ε ~ N(0, I),  t ~ U[t_min, t_max(step)],

and the frozen UNet3D, conditioned on the motion prompt y_motion, predicts the noise with
classifier-free guidance ε̂_cfg = ε̂(z_t; ∅, t) + s (ε̂(z_t; y_motion, t) - ε̂(z_t; ∅, t)).
The paper's eq. (12),

    L_video^view = E_{t,ε} [ w(t) ‖ε_ψ(z_t^view; y_motion, t) - ε‖² ],

is optimised as SDS does (DreamFusion): its gradient on the latents is taken to be

    ∇_z L = w(t) (ε̂_cfg - ε),                   w(t) = 1 - ᾱ_t,

the UNet Jacobian dropped, and applied through a detached-target MSE so autograd carries it back
through the encoder (J_Eᵀ g, the VAE's or TAESD's) to the frames and on to the motion field. The
UNet is never differentiated.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from diffusers import AutoencoderKL, AutoencoderTiny, DDPMScheduler, UNet3DConditionModel
from transformers import CLIPTextModel, CLIPTokenizer

from ..config.requests import VideoSDSettings
from ..config.settings import DEFAULT_VIDEO_MODEL
from ..errors import Doodle4DError
from ..models import toy
from ..models.cache import ModelCache, load_with
from ..models.devices import resolve_device, resolve_dtype
from ..models.loading import freeze, load_model, locate, pickled_only, use_safetensors
from ..render.augment import augment
from .base import RNG, GuidanceOutput, Views
from .sd import FrozenPrior, check_sds_settings, detached_target_loss
from .sd_loading import MODEL_PARTS, load_common_parts

WHAT = "text-to-video"
VIDEO_UNET_CLASS = "UNet3DConditionModel"
_COMPONENT_FOLDERS = ("unet", "vae", "text_encoder")


@dataclass
class VideoSDComponents:
    """The frozen parts of a text-to-video model that video SDS needs."""

    unet: UNet3DConditionModel
    vae: AutoencoderKL
    text_encoder: CLIPTextModel
    tokenizer: CLIPTokenizer
    scheduler: DDPMScheduler
    tiny_encoder: AutoencoderTiny | None = None  # loaded by the guidance when its encoder is "tiny"


def check_video_model(ref: str, allow_pickle: bool = False) -> None:
    """Raise what :func:`load_video_components` would raise for ``ref``'s form, folder parts and
    UNet class, reading no weights (the UNet config only: a few KB, from the hub cache offline).

    A pipeline calls this before Stage I and loads the video model only after Stage I's models are
    gone, so the two never share memory and a wrong video model still fails in seconds.
    """
    load_video_components(ref, torch.device("cpu"), torch.float32, allow_pickle, weights=False)


def load_video_components(
    ref: str, device: torch.device, dtype: torch.dtype, allow_pickle: bool = False, weights: bool = True
) -> VideoSDComponents | None:
    """Load a text-to-video model from a hub id or a diffusers folder, frozen, on ``device``.

    The components are loaded one by one (``TextToVideoSDPipeline`` is deprecated in diffusers):
    UNet3DConditionModel, AutoencoderKL, CLIPTextModel, CLIPTokenizer, and a ``DDPMScheduler``
    built from the model's scheduler config, so ``prediction_type`` and ``alphas_cumprod`` are the
    model's own. References, the pickle policy and the error sentences are :mod:`core.models`'.
    With ``weights=False`` only the checks run and None is returned.
    """
    download = f"`hf download {DEFAULT_VIDEO_MODEL} --local-dir <folder>`"
    ref = toy.resolve(ref, "video")
    source = locate(
        ref,
        WHAT,
        DEFAULT_VIDEO_MODEL,
        parts=MODEL_PARTS,
        folder_hint=f"point the model to a folder made with {download}.",
    )
    if source.kind == "folder" and not allow_pickle:
        pickled = pickled_only(source.path, _COMPONENT_FOLDERS)
        if pickled:
            raise Doodle4DError(
                f"The model folder '{source.path}' has only pickle (.bin) weights for {', '.join(pickled)}, "
                "which can run code when loaded: turn on allow_pickle if you trust where it came from, "
                "or convert them to .safetensors."
            )
    components = load_model(
        source,
        WHAT,
        lambda s: _from_pretrained(s.ref, dtype, allow_pickle, weights),
        allow_pickle=allow_pickle,
        folder_hint=f"download it again with {download}.",
    )
    if components is not None:
        freeze(components.unet, components.vae, components.text_encoder, device=device)
    return components


def _from_pretrained(
    source: str, dtype: torch.dtype, allow_pickle: bool, weights: bool = True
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
        source, subfolder="unet", torch_dtype=dtype, use_safetensors=use_safetensors(allow_pickle)
    )
    return VideoSDComponents(unet, vae, text_encoder, tokenizer, scheduler)


class VideoSDSGuidance(FrozenPrior):
    """Video SDS on a frozen text-to-video model (implements ``Guidance`` for (V, K, 3, H, W)).

    All V views share the motion prompt y_motion; one timestep is drawn *per view*. With
    ``batch_views`` every view and both CFG branches go through ONE UNet3D call of batch 2V
    (conditional first, then negative); without it, one call of batch 2 per view.

    The returned loss is

        L = 0.5 * Σ (z - sg(z - g))²,           g = w(t) (ε̂_cfg - ε),

    summed over every latent element of every frame and over the views (eq. 11: L_video^front +
    L_video^side), so ∂L/∂z_v = g_v exactly (as in Stage I's image SDS); λ_s weighs against that.
    ``terms["video_sds"]`` is L and ``terms["t"]`` the mean drawn t as a fraction of
    ``num_train_timesteps``.
    """

    layout = "video"

    def __init__(
        self,
        settings: VideoSDSettings,
        motion_prompt: str,
        *,
        components: VideoSDComponents | None = None,
        models: ModelCache | None = None,
    ) -> None:
        """``components``: the model's parts, already loaded; else they are loaded from
        ``settings.model``, through ``models`` when the job keeps its models between jobs."""
        motion_prompt = motion_prompt.strip()
        if not motion_prompt:
            raise Doodle4DError(
                "The motion prompt is empty: describe how the sketch moves, for example 'a horse galloping'."
            )
        _check_settings(settings)
        if components is None:
            device = resolve_device(settings.device)
            components = load_with(
                models,
                load_video_components,
                settings.model,
                device,
                resolve_dtype(settings.dtype, device),
                settings.allow_pickle,
            )
        self.settings = settings
        self.motion_prompt = motion_prompt
        hint = "use 256, ModelScope's own"
        self.adopt(components, settings, "video SDS", "a text-to-video model", hint, models)
        self.motion_embedding = self.encode_text(motion_prompt)  # (1, L, D)
        self.negative_embedding = self.encode_text(settings.negative_prompt)  # (1, L, D)
        # Perp-Neg: an empty prompt's branch beside the negative one (guided_epsilon_perp_neg).
        perp_neg = settings.perp_neg > 0 and bool(settings.negative_prompt.strip())
        self.empty_embedding = self.encode_text("") if perp_neg else None
        self.branches = [self.motion_embedding, self.negative_embedding]  # the UNet batch's, in order
        if perp_neg:
            self.branches.insert(1, self.empty_embedding)
        self.guidance_branches = len(self.branches)
        self.release_text_encoder()

    def encode_frames(self, images: torch.Tensor) -> torch.Tensor:
        """z = s · E(2x − 1) frame by frame, with gradients: (V, 4, K, h, w) float32.

        ``images`` (V, K, 3, H, W) in [0, 1]. The V·K frames are one encoder batch (or one frame at
        a time with ``enable_vae_slicing``), by the VAE or TAESD (:meth:`FrozenPrior.encode_pixels`);
        the result is laid out as the UNet3D wants, (B, C, F, H, W).
        """
        n_views, n_frames = images.shape[:2]
        x = images.to(self.device, torch.float32).flatten(0, 1)  # (V·K, 3, H, W)
        x = self.to_model_size(x, self.settings.resolution, "use a video size that is")
        latents = self.encode_pixels(x)  # (V·K, 4, h, w)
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
        n, branches = x_t.shape[0], len(self.branches)
        text = torch.cat([embedding.expand(n, -1, -1) for embedding in self.branches])
        x_tb, t_b = torch.cat([x_t] * branches), torch.cat([t] * branches)  # (2n or 3n, ...)
        prediction = self.unet(x_tb.to(self.dtype), t_b, encoder_hidden_states=text).sample.float()
        if self.empty_embedding is not None:
            return self.guided_epsilon_perp_neg(prediction, x_tb, t_b)
        return self.guided_epsilon(prediction, x_tb, t_b)

    def guided_epsilon_perp_neg(
        self, prediction: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor
    ) -> torch.Tensor:
        """Perp-Neg (Armandpour et al. 2023) from one UNet output of batch 3B (prompt, empty,
        negative): ε̂ = ε̂_∅ + s (d − w m⊥), d = ε̂_y − ε̂_∅, m = ε̂_neg − ε̂_∅ and m⊥ its part
        perpendicular to d (per clip, over all its latents), w = ``perp_neg``. What the negative
        shares with the prompt (with *a teapot turning right* for *a teapot turning left*: the
        teapot, a turn) is not pushed away from; what sets it apart (the direction) is."""
        eps_cond, eps_uncond, eps_negative = self.epsilon(prediction, x_t, t).chunk(3)
        d, m = eps_cond - eps_uncond, eps_negative - eps_uncond
        dims = tuple(range(1, d.ndim))
        along = (m * d).sum(dims, keepdim=True) / (d * d).sum(dims, keepdim=True).clamp_min(1e-12)
        perpendicular = m - along * d
        return eps_uncond + self.settings.guidance_scale * (d - self.settings.perp_neg * perpendicular)

    def sds_grad(
        self, latents: torch.Tensor, t: torch.Tensor, noise: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(g, ε̂_cfg) for latents (V, 4, K, h, w); see :meth:`FrozenPrior.distill`."""
        return self.distill(latents, t, noise, self.predict_noise)

    def sds_loss(self, latents: torch.Tensor, t: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """L = 0.5 Σ (z - sg(z - g))², whose gradient w.r.t. ``latents`` is exactly g."""
        return detached_target_loss(latents, self.sds_grad(latents.detach(), t, noise)[0])

    @torch.no_grad()
    def rank(
        self,
        clips: torch.Tensor,
        draws: int,
        generator: RNG,
        t_range: tuple[float, float],
        against: str = "negative",
        batch: int = 8,
    ) -> torch.Tensor:
        """How much the motion prompt helps the model denoise each of C candidate clips
        (C, V, K, 3, H, W) in [0, 1]: (C,), lower is better, the prior's own judgement with no
        optimisation (a diffusion model as a zero-shot classifier, Li et al. 2023).

        For each of ``draws`` (t, ε), shared by every candidate (common random numbers, so the
        candidates are compared on the same noise), t ~ U[t_range] as fractions of the
        schedule, the ε-prediction error e of each branch of the UNet batch, averaged over the
        views, frames and draws. The score is e_prompt − e_other: ``against="negative"`` the
        negative prompt's branch (with *a teapot turning right* against *a teapot turning left*:
        what both share, the teapot and a turn, does not count; what sets them apart does),
        ``against="empty"`` the empty prompt's (how much the prompt helps at all), where the batch
        has both (Perp-Neg); otherwise the one other branch. ``batch`` candidates go through one
        UNet call."""
        n, views = clips.shape[:2]
        latents = torch.cat(  # (C·V, 4, K, h, w), candidate-major
            [self.encode_frames(clips[i : i + batch].flatten(0, 1)) for i in range(0, n, batch)]
        )
        last = self.num_train_timesteps - 1
        low = min(int(t_range[0] * self.num_train_timesteps), last)
        high = min(max(int(t_range[1] * self.num_train_timesteps), low), last)
        if against not in ("negative", "empty"):
            raise ValueError(f"against must be 'negative' or 'empty', not {against!r}")
        other = 1 if self.empty_embedding is None or against == "empty" else 2  # prompt, empty, negative
        embeddings = [self.branches[0], self.branches[other]]  # only the two branches it compares
        rng_device = generator.device if generator is not None else torch.device("cpu")
        branches = len(embeddings)
        totals = torch.zeros(n, branches)
        for _ in range(draws):
            t = torch.randint(low, high + 1, (1,), generator=generator, device=rng_device)
            noise = torch.randn((views, *latents.shape[1:]), generator=generator, device=rng_device)
            noise = noise.to(self.device).repeat(n, 1, 1, 1, 1)  # the same ε for every candidate
            alpha_bar = self.alphas_cumprod[t.to(self.device)].view(1, 1, 1, 1, 1)
            noisy = alpha_bar.sqrt() * latents + (1 - alpha_bar).sqrt() * noise
            chunk = batch * views
            for i in range(0, n * views, chunk):
                x_t = noisy[i : i + chunk]
                m = x_t.shape[0]
                text = torch.cat([embedding.expand(m, -1, -1) for embedding in embeddings])
                steps = t.to(self.device).expand(m * branches)
                prediction = self.unet(
                    torch.cat([x_t] * branches).to(self.dtype), steps, encoder_hidden_states=text
                ).sample.float()
                eps = self.epsilon(prediction, torch.cat([x_t] * branches), steps)
                error = ((eps - torch.cat([noise[i : i + chunk]] * branches)) ** 2).flatten(1).mean(1)
                error = error.view(branches, m // views, views).mean(2)  # (branches, candidates)
                totals[i // views : i // views + m // views] += error.T.cpu() / draws
        return totals[:, 0] - totals[:, 1]

    def score(
        self, images: torch.Tensor, views: Views, step: int, total: int, generator: RNG
    ) -> GuidanceOutput:
        """Video SDS loss of V videos (V, K, 3, H, W) in [0, 1]; see the class docstring for its scale.

        ``step`` / ``total`` place the run on the ``t_max`` schedule. With ``settings.augment`` on
        (the default), each view's clip is first warped by one random homography for all its
        frames (:mod:`core.render.augment`, LiveSketch's), drawn from ``generator`` before t and ε.
        """
        if images.shape[1] < 2:
            raise Doodle4DError(
                f"{images.shape[1]} frame(s) cannot show motion: use at least 2 (the paper uses 24)."
            )
        images = augment(images, self.settings.augment, generator)  # (V, K, 3, H, W)
        latents = self.encode_frames(images)  # (V, 4, K, h, w)
        t, noise = self.draw(latents.shape, step, total, generator)
        loss = self.sds_loss(latents, t, noise)
        mean_t = t.float().mean().item() / self.num_train_timesteps
        return GuidanceOutput(loss=loss, terms={"video_sds": loss.item(), "t": mean_t})


def _check_settings(settings: VideoSDSettings) -> None:
    """Reject settings that would silently do nothing useful."""
    check_sds_settings(settings, "video SDS", "defaults 0.05, 0.95 -> 0.6", "30")
