"""Stage II (Algorithm 2): 3D motion of a static sketch from front and side projections.

Frame k of the animation is ``p^(k) = p^(0) + Δp^(k)``. The displacement has two parts
(structure-aware, after LiveSketch's global and local paths, lifted to 3D):

- a shape-preserving global part per frame: a 3D rotation about the sketch's centre, a uniform
  scale and a translation, predicted from the frame time, so the whole sketch can turn or flip
  (which a 2D method cannot do);
- a local deformation predicted per view: ONE shared MLP takes the flattened plane coordinates of
  a view's projected control points (front plane (x, z), side plane (y, z)), the frame time and
  the view, and returns that view's 2D displacements; the two are recombined into 3D as in eq. 6-9
  (x from the front, y from the side, the shared vertical z averaged).

The magnitude is modulated over the optimisation by α(s) = 1 − exp(−β s), s the fraction of the
run done, so motion starts small and grows. L_motion = L_video^front + L_video^side + λ_s L_smooth
(eq. 11-13).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..config.requests import Stage2Settings
from ..config.stages import Stage
from ..document.sketch import SketchDocument
from ..errors import Doodle4DError
from ..geometry.cameras import MOTION_VIEWS, PLANE_AXES, SHARED_AXIS, motion_cameras
from ..guidance.base import Guidance
from ..guidance.combined import guidance_parts
from ..render.raster import render, render_depth_colour
from .loop import CancelToken, Hook, Outcome, ProgressCallback, Run, StepOutput, optimise
from .motion_search import STILL, candidate_motions, search_motion

STAGE = Stage.STAGE2


def recombine(front: torch.Tensor, side: torch.Tensor) -> torch.Tensor:
    """Eq. 6-9 in Blender axes: 2D displacements of the front plane (x, z) and the side plane
    (y, z), each (..., 2), become one 3D displacement (..., 3) with x from the front, y from the
    side and the shared vertical z the mean of both views' z."""
    out = front.new_zeros(*front.shape[:-1], 3)
    front_axes, side_axes = PLANE_AXES[MOTION_VIEWS[0]], PLANE_AXES[MOTION_VIEWS[1]]
    out[..., front_axes[0]] = front[..., 0]
    out[..., side_axes[0]] = side[..., 0]
    out[..., SHARED_AXIS] = (front[..., 1] + side[..., 1]) / 2
    return out


def plane_coordinates(points: torch.Tensor, view: str) -> torch.Tensor:
    """The view's plane coordinates of 3D points (..., 3) → (..., 2), e.g. (x, z) for the front."""
    a, b = PLANE_AXES[view]
    return torch.stack([points[..., a], points[..., b]], dim=-1)


def axis_angle_matrix(rotvec: torch.Tensor) -> torch.Tensor:
    """Rodrigues: (K, 3) rotation vectors → (K, 3, 3) matrices; smooth through zero angle."""
    angle = torch.sqrt((rotvec**2).sum(-1, keepdim=True) + 1e-12)  # (K, 1)
    axis = rotvec / angle
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    cross = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).view(-1, 3, 3)
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device).expand_as(cross)
    sin, cos = torch.sin(angle)[..., None], torch.cos(angle)[..., None]
    return eye + sin * cross + (1 - cos) * (cross @ cross)


def rigid_displacement(static: torch.Tensor, params: torch.Tensor, settings: Stage2Settings) -> torch.Tensor:
    """The displacement (K, N, 4, 3) of the sketch ``static`` (N, 4, 3) by K similarity
    transforms about its centre, ``params`` (K, 7): rotation vector (radians), log scale and
    translation (metres), the scale kept within ``max_scale_change`` and the translation within
    ``max_translation`` sketch radii per axis (smooth clamps, where they are set)."""
    k = params.shape[0]
    log_scale, translation = params[:, 3], params[:, 4:]
    if settings.max_scale_change > 0:  # a smooth clamp of the scale to [1 / (1 + b), 1 + b]
        limit = math.log1p(settings.max_scale_change)
        log_scale = limit * torch.tanh(log_scale / limit)
    relative = static - static.reshape(-1, 3).mean(0)  # about the centre
    if settings.max_translation > 0:  # a smooth clamp of each axis to ± that many radii
        radius = float(relative.reshape(-1, 3).norm(dim=-1).max().clamp_min(1e-6))
        limit = settings.max_translation * radius
        translation = limit * torch.tanh(translation / limit)
    rotation = axis_angle_matrix(params[:, :3])  # (K, 3, 3)
    scale = torch.exp(log_scale).view(k, 1, 1, 1)
    turned = torch.einsum("kij,npj->knpi", rotation, relative) * scale  # exactly `relative` at rest
    return (turned - relative) + translation.view(k, 1, 1, 3)


class MotionField(nn.Module):
    """Displacements Δp^(k) of a fixed static sketch for K frames.

    ``local``: the shared MLP of both views, input [plane coordinates (8N), time features (2F),
    view one-hot (2)] → that view's 2D displacements (8N). ``global_``: time features → rotation
    vector (3), log scale (1), translation (3). Both output layers start at zero, so the first
    frames equal the static sketch (Algorithm 2 initialises Δp = 0). ``anchored``: both parts are
    read against their own output at frame 0, so Δp^(0) = 0 at every step
    (``Stage2Settings.anchor_first``).
    """

    def __init__(self, static: torch.Tensor, settings: Stage2Settings, anchored: bool = False) -> None:
        super().__init__()
        self.register_buffer("static", static.detach().clone())  # (N, 4, 3)
        self.settings = settings
        self.anchored = anchored
        self.base: torch.Tensor | None = None  # (K, 7) a searched global motion (motion_search)
        n_points = static.shape[0] * 4
        n_time = 2 * settings.time_frequencies
        self.local = nn.Sequential(
            nn.Linear(2 * n_points + n_time + 2, settings.hidden),
            nn.SiLU(),
            nn.Linear(settings.hidden, settings.hidden),
            nn.SiLU(),
            nn.Linear(settings.hidden, 2 * n_points),
        )
        self.global_ = nn.Sequential(
            nn.Linear(n_time, settings.hidden),
            nn.SiLU(),
            nn.Linear(settings.hidden, 7),
        )
        for head in (self.local[-1], self.global_[-1]):
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)

    def time_features(self, k: int) -> torch.Tensor:
        """(K, 2F) Fourier features of the frame time; periodic over K frames when looping."""
        frames = torch.arange(k, dtype=self.static.dtype, device=self.static.device)
        phase = 2 * math.pi * frames / k if self.settings.loop else math.pi * frames / (k - 1)
        freqs = torch.arange(1, self.settings.time_frequencies + 1, dtype=phase.dtype, device=phase.device)
        angles = phase[:, None] * freqs[None]  # (K, F)
        return torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)

    def displacement(self, k: int, alpha: float = 1.0, local: float = 1.0) -> torch.Tensor:
        """Δp for K frames: (K, N, 4, 3); ``local`` weighs the local part (0 leaves it out).

        α scales the displacement (the paper's), or with ``rigid_alpha`` or a searched global
        motion (:attr:`base`) the global part's own rotation, log scale and translation on top of
        that base (which α leaves whole), so that every frame of the growing motion is a rigid
        copy of the sketch."""
        static = self.static
        n = static.shape[0]
        time = self.time_features(k)  # (K, 2F)
        on_parameters = self.settings.rigid_alpha or self.base is not None
        total = static.new_zeros(k, n, 4, 3)
        if self.settings.global_motion:
            total = total + self.rigid(self.global_(time), alpha if on_parameters else 1.0)
        if self.settings.local_motion and local > 0:
            planes = []
            for index, view in enumerate(MOTION_VIEWS):
                coords = plane_coordinates(static, view).reshape(1, -1).expand(k, -1)  # (K, 8N)
                onehot = static.new_zeros(k, 2)
                onehot[:, index] = 1
                out = self.local(torch.cat([coords, time, onehot], dim=-1))  # (K, 8N)
                if self.anchored:
                    out = out - out[:1]
                planes.append(out.view(k, n, 4, 2))
            deformation = local * self.settings.local_weight * recombine(planes[0], planes[1])
            total = total + (alpha * deformation if on_parameters else deformation)
        return total if on_parameters else alpha * total

    def rigid(self, params: torch.Tensor, alpha: float = 1.0) -> torch.Tensor:
        """The global part's displacement (K, N, 4, 3) from the MLP's (K, 7) output: rotation
        vector, log scale and translation, each times its gain (``rotation_gain``,
        ``translation_gain``) and ``alpha``, added to the searched :attr:`base` if there is one."""
        if self.anchored:  # identity rotation, unit scale, no translation at frame 0
            params = params - params[:1]
        settings = self.settings
        params = alpha * params
        if settings.rotation_gain != 1 or settings.translation_gain != 1:
            gains = params.new_tensor([settings.rotation_gain] * 3 + [1.0] + [settings.translation_gain] * 3)
            params = params * gains
        if self.base is not None:
            params = self.base + params
        return rigid_displacement(self.static, params, settings)

    def frames(self, k: int, alpha: float = 1.0, local: float = 1.0) -> torch.Tensor:
        """Absolute control points of every frame, p^(0) + Δp^(k): (K, N, 4, 3)."""
        return self.static + self.displacement(k, alpha, local)


def smoothness_loss(displacement: torch.Tensor, loop: bool = False) -> torch.Tensor:
    """Eq. 13: Σ_{i,j,k} ‖Δp^(k+1) − Δp^(k)‖², plus the wrap-around pair when looping."""
    steps = displacement[1:] - displacement[:-1]
    loss = (steps**2).sum()
    if loop:
        loss = loss + ((displacement[0] - displacement[-1]) ** 2).sum()
    return loss


@dataclass
class Stage2Result(Outcome):
    """The loop's :class:`Outcome` and what the stage made."""

    frames: np.ndarray = field(kw_only=True)  # (K, N, 4, 3)
    search: dict | None = None  # what the motion search chose (motion_search), for the document

    def document(
        self,
        static: SketchDocument,
        motion_prompt: str,
        settings: dict,
        fps: float,
        pinned: list[int] | None = None,
    ) -> SketchDocument:
        return SketchDocument(
            control_points=static.control_points,
            frames=self.frames,
            fps=fps,
            prompt=static.prompt,
            motion_prompt=motion_prompt,
            seed=static.seed,
            settings={**static.settings, "motion": settings},
            history={**static.history, STAGE: self.history},
            pinned=list(pinned or []),
        )


def run_stage2(
    guidance: Guidance,
    control_points: np.ndarray | torch.Tensor,
    settings: Stage2Settings | None = None,
    *,
    seed: int = 0,
    device: torch.device | str = "cpu",
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
    checkpoint: str | Path | None = None,
    hook: Hook | None = None,
    initial: np.ndarray | None = None,
    pins: dict[int, np.ndarray] | None = None,
) -> Stage2Result:
    """Animate the static strokes ``control_points`` (N, 4, 3) under a video ``guidance``.

    Each iteration renders the K frames from the front and side views, asks the guidance for a
    loss on the two (2, K, 3, H, W) videos, adds λ_s·L_smooth and steps Adam on the motion field.
    The magnitude α and the local part's weight follow ``settings.alpha`` and
    ``settings.local_ramp`` over s = (iteration + 1) / iterations. Checkpoints, cancel and seeds
    behave as in Stage I (:func:`core.optim.loop.optimise`).

    The views are :func:`core.geometry.cameras.motion_cameras`: by default orthographic plane projections
    (front (x, z), side (y, z)) with one frame fitted to the static sketch for the whole run.

    Re-animation around an animator's keys: ``initial`` (K, N, 4, 3), the current animation, is
    what the field is fitted to first (``settings.warm_start_iterations``), and ``pins``
    {frame: (N, 4, 3)} are frames kept as the animator set them: rendered, smoothed and returned as
    they are, while L_pin = ``settings.pin_weight`` · Σ_k ‖p_field^(k) − pin_k‖² holds the field's
    own frames there, so the frames between follow. With either, α and the local ramp are 1.
    """
    settings = settings or Stage2Settings()
    settings.validate()
    device = torch.device(device)
    static = torch.as_tensor(np.asarray(control_points, dtype=np.float32), device=device)
    if static.ndim != 3 or static.shape[1:] != (4, 3) or not torch.isfinite(static).all():
        raise Doodle4DError("Stage II animates a sketch of shape (N, 4, 3) with finite control points.")
    with torch.random.fork_rng(devices=[]):  # the MLP's initial weights, without touching global state
        torch.manual_seed(seed)
        field_ = MotionField(static, settings, anchored=settings.anchor_first and initial is None).to(device)
    k, s, total = settings.num_frames, settings.camera, settings.iterations
    pinned, pin_values = _pins(pins, k, static)
    if initial is not None:
        _warm_start(field_, _as_frames(initial, k, static, "initial"), settings)
    generator = torch.Generator().manual_seed(int(seed))
    cameras = motion_cameras(static.cpu(), settings).to(device)  # framed once, on the static sketch
    existing = initial is not None or bool(pinned.any())
    search = None
    ranker = _ranker(guidance)
    if settings.motion_search and not existing and ranker is not None:
        field_.base, search = _search(field_, static, cameras, settings, ranker, seed)
    groups = [{"params": list(field_.local.parameters())}, {"params": list(field_.global_.parameters())}]
    if settings.global_lr > 0 and field_.base is not None:  # refining the motion the search found
        groups[1]["lr"] = settings.global_lr
    optimizer = torch.optim.Adam(groups, lr=settings.lr)

    def schedules(iteration: int) -> tuple[float, float]:
        if existing:  # the motion is there already: no ramp from rest
            return 1.0, 1.0
        done = (iteration + 1) / total
        return settings.alpha(done), settings.local_ramp(done)

    def step(iteration: int, hook: Hook | None) -> StepOutput:
        alpha, local = schedules(iteration)
        own = static + field_.displacement(k, alpha, local)  # (K, N, 4, 3)
        frames = torch.where(pinned.view(k, 1, 1, 1), pin_values, own)
        displacement = frames - static
        images = _videos(frames, cameras, static, settings).flatten(0, 1)  # (2·K, 3, H, W), view-major
        if hook is not None:
            hook("render", images)
        videos = images.view(len(MOTION_VIEWS), k, 3, s.height, s.width)
        guided = guidance(videos, list(MOTION_VIEWS), step=iteration, total=total, generator=generator)
        if hook is not None:
            hook("guidance", guided.loss)
        smooth = smoothness_loss(displacement, settings.loop)
        pin = ((own - pin_values)[pinned] ** 2).sum()
        terms = {**guided.terms, "smooth": float(smooth.detach()), "alpha": alpha, "local": local}
        if pinned.any():
            terms["pin"] = float(pin.detach())
        return StepOutput(
            loss=guided.loss + settings.lambda_smooth * smooth + settings.pin_weight * pin,
            terms=terms,
            preview=lambda: frames.detach().cpu().numpy(),
        )

    run = Run(
        stage=STAGE,
        total=total,
        step=step,
        optimizer=optimizer,
        generator=generator,
        fingerprint=tuple(static.shape),
        state=lambda: {"field": field_.state_dict(), "base": field_.base},
        load=lambda state: _load(field_, state),
        preview_every=settings.preview_every,
        checkpoint_every=settings.checkpoint_every,
        diverged="lower the setting animate.video.guidance_scale (--motion-guidance-scale), "
        "animate.video.perp_neg or animate.stage2.lr",
    )
    outcome = optimise(run, progress=progress, cancel=cancel, checkpoint=checkpoint, hook=hook)
    with torch.no_grad():  # the frames as the last step taken left them, the pins as they were set
        final = field_.frames(k, *schedules(outcome.iterations_done - 1))
        final = torch.where(pinned.view(k, 1, 1, 1), pin_values, final)
    return Stage2Result(**vars(outcome), frames=final.cpu().numpy(), search=search)


def _videos(frames: torch.Tensor, cameras, static: torch.Tensor, settings: Stage2Settings) -> torch.Tensor:
    """The front and side videos of frames (K, N, 4, 3) as the prior takes them: (2, K, 3, H, W)."""
    if settings.depth_colour:  # the clips a prior trained on depth-coloured strokes knows
        images = render_depth_colour(frames, cameras, static, settings.raster)
    else:
        images = render(frames, cameras, settings.raster).rgb()  # (2·K, 3, H, W), view-major
    return images.view(len(MOTION_VIEWS), len(frames), *images.shape[1:])


def _ranker(guidance: Guidance):
    """The part of ``guidance`` that can rank candidate clips (a video prior's ``rank``), or None."""
    return next((part for part in guidance_parts(guidance) if hasattr(part, "rank")), None)


def _search(field_: MotionField, static, cameras, settings: Stage2Settings, ranker, seed: int):
    """The global base motion the prior ranks best (:mod:`core.optim.motion_search`) and the record."""
    k = settings.num_frames
    radius = float((static.reshape(-1, 3) - static.reshape(-1, 3).mean(0)).norm(dim=-1).max())
    candidates = candidate_motions(k, radius, settings.loop)
    generator = torch.Generator().manual_seed(int(seed))
    t_range = (settings.search_t_min, settings.search_t_max)

    def clips(params: torch.Tensor) -> torch.Tensor:
        frames = static + rigid_displacement(static, params.to(static), settings)
        return _videos(frames, cameras, static, settings)

    def rank(batch: torch.Tensor, draws: int, against: str) -> torch.Tensor:
        return ranker.rank(batch, draws, generator, t_range, against)

    chosen, record = search_motion(candidates, clips, rank, settings.search_draws)
    record |= {"draws": settings.search_draws, "t": list(t_range)}
    if chosen.name == STILL:  # the prior prefers no motion to every one offered: start from rest
        return None, record
    return chosen.params.to(static), record


def _load(field_: MotionField, state: dict) -> None:
    field_.load_state_dict(state["field"])
    field_.base = state.get("base")


def _as_frames(frames: np.ndarray, k: int, static: torch.Tensor, what: str) -> torch.Tensor:
    tensor = torch.as_tensor(np.asarray(frames, dtype=np.float32), device=static.device)
    if tuple(tensor.shape) != (k, *static.shape) or not torch.isfinite(tensor).all():
        raise Doodle4DError(
            f"The {what} motion has shape {tuple(tensor.shape)}, not {(k, *static.shape)}: re-animating "
            f"around keys needs the same {k} frames of the same strokes (set Frames to {len(tensor)})."
        )
    return tensor


def _pins(
    pins: dict[int, np.ndarray] | None, k: int, static: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(K,) mask of the pinned frames and (K, N, 4, 3) their control points (the static strokes elsewhere)."""
    mask = torch.zeros(k, dtype=torch.bool, device=static.device)
    values = static.expand(k, *static.shape).clone()
    for frame, points in (pins or {}).items():
        if not 0 <= frame < k:
            raise Doodle4DError(
                f"Frame {frame} is pinned, but the animation has {k} frames (numbered from 0)."
            )
        values[frame] = _as_frames(np.asarray(points)[None], 1, static, "pinned")[0]
        mask[frame] = True
    return mask, values


def _warm_start(field_: MotionField, frames: torch.Tensor, settings: Stage2Settings) -> None:
    """Fit the field to an existing animation (MSE, Adam), so re-animation starts from it."""
    optimizer = torch.optim.Adam(field_.parameters(), lr=1e-3)
    for _ in range(settings.warm_start_iterations):
        optimizer.zero_grad()
        loss = ((field_.frames(len(frames)) - frames) ** 2).mean()
        loss.backward()
        optimizer.step()
