"""Stage I (Algorithm 1): a static 3D sketch from multi-view guidance.

Every iteration renders the strokes from the front, left, right and back views (plus the top view
with probability 0.1), asks the guidance for a loss on those images, adds λ_g·L_geometric, and takes
one Adam step on the control points. The loop never knows which guidance it holds: Stable Diffusion
SDS, an image target or a mesh's edges.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from .cameras import CameraSettings, canonical_cameras
from .errors import Doodle4DError
from .guidance.base import Guidance
from .initialization import InitSettings, random_strokes, strokes_from_array
from .job import CancelToken, Progress, ProgressCallback, restore_run, store_run
from .raster import RasterSettings, render
from .sketch import SketchDocument

STAGE = "stage1"


@dataclass
class ReseedSettings:
    """Opt-in re-seeding of useless strokes (``every`` = 0, the default, turns it off).

    An image loss lets a stroke with no target ink under it shrink until it has no length, and a
    stroke with no length has no ink, so no gradient: it never comes back. Two strokes can also
    settle on one target line, or one stroke on lines that agree in some views only, leaving other
    lines undrawn. Every ``every`` iterations from ``start`` to ``until`` (fractions of the run),
    a stroke is *useless* when taking it out of the images raises the guidance loss by less than
    ``min_gain`` × the median stroke's rise (a collapsed stroke raises it by nothing, one of two
    twins by little). Useless strokes are put back as short init strokes (the init's chained
    steps) at the 3D point whose projections get the most *ink demand* (:func:`ink_demand`) in
    every view, out of ``candidates`` points drawn uniformly in a ball of ``radius`` around the
    init centre; ``floor`` (the demand's fraction of its peak that counts as none) keeps the
    per-view product finite. Their Adam moments are reset. Both tests only ask the guidance
    for losses and gradients of images, so the loop still does not know which guidance it holds.
    """

    every: int = 0
    start: float = 0.5
    until: float = 0.9
    min_gain: float = 0.7
    candidates: int = 4096
    radius: float = 0.5
    floor: float = 1e-3

    def validate(self) -> None:
        if not isinstance(self.every, int) or self.every < 0:
            raise Doodle4DError(f"The re-seed interval must be a non-negative integer, not {self.every!r}.")
        if not 0 <= self.start <= self.until <= 1:
            raise Doodle4DError("The re-seed window must be fractions of the run, 0 ≤ start ≤ until ≤ 1.")
        if self.candidates <= 0 or self.radius <= 0 or self.floor <= 0:
            raise Doodle4DError("Re-seeding needs positive candidates, radius and floor.")


@dataclass
class Stage1Settings:
    """The paper's defaults (§4.1). ``lambda_geometric`` is not given in the paper; 0.1 keeps
    strokes smooth without overriding the guidance."""

    iterations: int = 4000
    lr: float = 1.5e-3
    lambda_geometric: float = 0.1
    views: tuple[str, ...] = ("front", "left", "right", "back")
    top_view_probability: float = 0.1
    preview_every: int = 10
    checkpoint_every: int = 100
    init: InitSettings = field(default_factory=InitSettings)
    camera: CameraSettings = field(default_factory=CameraSettings)
    raster: RasterSettings = field(default_factory=RasterSettings)
    reseed: ReseedSettings = field(default_factory=ReseedSettings)

    def validate(self) -> None:
        if not isinstance(self.iterations, int) or self.iterations <= 0:
            raise Doodle4DError(f"Stage I needs a positive number of iterations, not {self.iterations!r}.")
        if not isinstance(self.init.num_strokes, int) or self.init.num_strokes <= 0:
            raise Doodle4DError(
                f"The number of strokes must be a positive integer, not {self.init.num_strokes!r}."
            )
        if self.lr <= 0:
            raise Doodle4DError(f"The learning rate must be positive, not {self.lr}.")
        if not 0 <= self.top_view_probability <= 1:
            raise Doodle4DError("The top view probability must be between 0 and 1.")
        if not self.views:
            raise Doodle4DError("Stage I needs at least one view.")
        self.reseed.validate()


@dataclass
class Stage1Result:
    control_points: np.ndarray  # (N, 4, 3)
    iterations_done: int
    cancelled: bool
    last_loss: float

    def document(self, prompt: str, seed: int, settings: dict[str, Any]) -> SketchDocument:
        return SketchDocument(
            control_points=self.control_points, prompt=prompt, seed=seed, settings=settings
        )


def geometric_loss(points: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Eq. 10: (1/N) Σ_i Σ_j ‖u_{i,j} − u_{i,j−1}‖², u_{i,j} = (p_{i,j+1} − p_{i,j}) / ‖·‖.

    The sum runs over the interior control points j = 1, 2 (the two direction changes a cubic's
    control polygon has). The normalisation uses √(‖d‖² + ε), so a zero-length segment gives a
    zero direction and a finite gradient instead of NaN.
    """
    segments = points[:, 1:] - points[:, :-1]  # (N, 3, 3)
    directions = segments / torch.sqrt((segments**2).sum(-1, keepdim=True) + eps)
    turns = directions[:, 1:] - directions[:, :-1]  # (N, 2, 3)
    return (turns**2).sum() / points.shape[0]


def _reseed_due(reseed: ReseedSettings, iteration: int, total: int) -> bool:
    return (
        reseed.every > 0
        and iteration % reseed.every == 0
        and reseed.start * total <= iteration < reseed.until * total
    )


def _probe(guidance: Guidance, images: torch.Tensor, views: list[str], total: int, generator):
    """The guidance's loss at the last step of its schedule, where a coarse-to-fine guidance is
    sharpest. ``images``: (V, H, W)."""
    rgb = images.unsqueeze(1).expand(-1, 3, -1, -1)
    return guidance(rgb, views, step=total - 1, total=total, generator=generator).loss


def ink_demand(
    guidance: Guidance, images: torch.Tensor, views: list[str], total: int, generator
) -> torch.Tensor:
    """(V, H, W) where the guidance wants ink: the positive part of ∂L/∂image (the loss falls as
    the image darkens there), at the sharp end of the schedule, so the demand sits on the missing
    lines rather than on a blur of them. ``images``: (V, H, W)."""
    probe = images.detach().clone().requires_grad_()
    with torch.enable_grad():
        (grad,) = torch.autograd.grad(_probe(guidance, probe, views, total, generator), probe)
    return grad.clamp_min(0)


@torch.no_grad()
def reseed_strokes(
    points: torch.Tensor,
    optimizer: torch.optim.Optimizer,
    guidance: Guidance,
    cameras,
    settings: Stage1Settings,
    total: int,
    generator: torch.Generator,
) -> list[int]:
    """Move the useless strokes (see :class:`ReseedSettings`) to the points of largest ink demand.
    Returns their indices."""
    reseed, init, raster = settings.reseed, settings.init, settings.raster
    n, views = points.shape[0], cameras.names
    height, width = cameras.settings.height, cameras.settings.width
    # Ink adds up before it saturates, so the images without some strokes are sums of the others'.
    ink = render(points[:, None], cameras, raster).ink.view(len(cameras), n, height, width)
    full = ink.sum(1)

    def image(without: torch.Tensor) -> torch.Tensor:
        rest = full - without
        return 1 - (rest.clamp(0, 1) if raster.saturate else rest)

    def loss(without: torch.Tensor) -> float:
        return float(_probe(guidance, image(without), views, total, generator))

    base = loss(torch.zeros_like(full))
    gains = torch.tensor([loss(ink[:, i]) - base for i in range(n)])
    bar = reseed.min_gain * float(gains.median())
    useless: list[int] = []
    removed = torch.zeros_like(full)
    for i in (int(k) for k in gains.argsort()):
        if gains[i] >= bar:
            break
        # Once one twin is out, the other is no longer useless: ask again without the ones taken.
        if useless and loss(removed + ink[:, i]) - loss(removed) >= bar:
            continue
        useless.append(i)
        removed = removed + ink[:, i]
    if not useless:
        return []
    demand = ink_demand(guidance, image(removed), views, total, generator)[:, None]  # (V, 1, H, W)
    demand = demand / demand.flatten(1).amax(1).clamp_min(1e-30).view(-1, 1, 1, 1)
    centre = torch.tensor(init.center, dtype=points.dtype, device=points.device)
    direction = torch.randn(reseed.candidates, 3, generator=generator).to(points)
    direction = direction / direction.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    radius = reseed.radius * torch.rand(reseed.candidates, 1, generator=generator).to(points) ** (1 / 3)
    candidates = centre + direction * radius  # (C, 3)
    pixels, depth = cameras.project(candidates)  # (V, C, 2), (V, C)
    grid = torch.stack([pixels[..., 0] / width * 2 - 1, pixels[..., 1] / height * 2 - 1], dim=-1)
    ys = torch.arange(height, device=points.device, dtype=points.dtype).view(1, -1, 1) + 0.5
    xs = torch.arange(width, device=points.device, dtype=points.dtype).view(1, 1, -1) + 0.5
    clear = (4 * raster.sigma(height)) ** 2
    state = optimizer.state.get(points, {})
    for i in useless:
        score = F.grid_sample(demand, grid[:, None], align_corners=False)[:, 0, 0]  # (V, C)
        score = torch.where(depth > cameras.settings.near, score, torch.zeros_like(score))
        # A product over the views: a 3D point must be wanted by every view, not by three views a
        # lot (the poles, which all the side views see, would win a plain sum).
        best = int(torch.log(score + reseed.floor).sum(0).argmax())
        steps = torch.randn(3, 3, generator=generator).to(points)
        steps = steps / steps.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        lengths = init.min_distance + (init.max_displacement - init.min_distance) * torch.rand(
            3, 1, generator=generator
        ).to(points)
        points[i] = torch.cat([candidates[best][None], candidates[best] + (steps * lengths).cumsum(0)])
        for key in ("exp_avg", "exp_avg_sq"):
            if key in state:
                state[key][i] = 0
        # That demand is answered now: clear it around the chosen point's projections.
        u, v = pixels[:, best, 0].view(-1, 1, 1), pixels[:, best, 1].view(-1, 1, 1)
        demand = demand * (((ys - v) ** 2 + (xs - u) ** 2) >= clear)[:, None].to(demand)
    return useless


def run_stage1(
    guidance: Guidance,
    settings: Stage1Settings | None = None,
    *,
    seed: int = 0,
    init_points: np.ndarray | torch.Tensor | None = None,
    device: torch.device | str = "cpu",
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
    checkpoint: str | Path | None = None,
) -> Stage1Result:
    """Optimise N strokes under ``guidance``.

    ``init_points`` (N, 4, 3) refines given strokes instead of the random init. With
    ``checkpoint``, state is saved every ``checkpoint_every`` iterations and on cancel, and a run
    that finds a checkpoint there resumes from it. All randomness (the top-view coin, the
    guidance's timesteps and noise) comes from one generator seeded with ``seed``.
    """
    settings = settings or Stage1Settings()
    settings.validate()
    device = torch.device(device)
    if init_points is not None:
        start = strokes_from_array(init_points)
    else:
        start = random_strokes(settings.init, seed)
    points = start.to(device).requires_grad_()  # (N, 4, 3)
    optimizer = torch.optim.Adam([points], lr=settings.lr)
    generator = torch.Generator().manual_seed(int(seed))
    views = list(settings.views)
    cameras = canonical_cameras(views, settings.camera).to(device)
    cameras_top = canonical_cameras([*views, "top"], settings.camera).to(device)

    fingerprint = tuple(points.shape)
    state = restore_run(checkpoint, STAGE, seed, fingerprint, optimizer, generator)
    first = 0
    if state is not None:
        with torch.no_grad():
            points.copy_(state["points"])
        first = int(state["iteration"])

    def save(iteration: int) -> None:
        store_run(
            checkpoint, STAGE, iteration, seed, fingerprint, optimizer, generator,
            points=points.detach().cpu(),
        )  # fmt: skip

    total = settings.iterations
    last_loss = float("nan")
    for iteration in range(first, total):
        if cancel is not None and cancel.cancelled:
            save(iteration)
            return Stage1Result(points.detach().cpu().numpy(), iteration, True, last_loss)
        with_top = bool(torch.rand((), generator=generator) < settings.top_view_probability)
        cams = cameras_top if with_top else cameras
        images = render(points, cams, settings.raster).rgb()  # (V, 3, H, W)
        guided = guidance(images, cams.names, step=iteration, total=total, generator=generator)
        geometric = geometric_loss(points)
        loss = guided.loss + settings.lambda_geometric * geometric
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if _reseed_due(settings.reseed, iteration, total):
            reseed_strokes(points, optimizer, guidance, cams, settings, total, generator)
        last_loss = float(loss.detach())
        done = iteration + 1
        if progress is not None:
            preview = done % settings.preview_every == 0 or done == total
            progress(
                Progress(
                    stage=STAGE,
                    iteration=done,
                    total=total,
                    loss=last_loss,
                    terms={**guided.terms, "geometric": float(geometric.detach())},
                    control_points=points.detach().cpu().numpy() if preview else None,
                )
            )
        if done % settings.checkpoint_every == 0 and done < total:
            save(done)
    if checkpoint is not None:
        Path(checkpoint).unlink(missing_ok=True)
    return Stage1Result(points.detach().cpu().numpy(), total, False, last_loss)
