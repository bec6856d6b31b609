"""Re-seeding of useless strokes during Stage I (opt-in: ``ReseedSettings.every`` = 0 is off).

An image loss lets a stroke with no target ink under it shrink until it has no length, and a
stroke with no length has no ink, so no gradient: it never comes back. Two strokes can also
settle on one target line, or one stroke on lines that agree in some views only, leaving other
lines undrawn. A stroke is *useless* when taking it out of the images raises the guidance loss by
less than ``min_gain`` × the median stroke's rise (a collapsed stroke raises it by nothing, one of
two twins by little). Useless strokes are put back as short init strokes (the init's chained
steps) at the 3D point whose projections get the most *ink demand* (:func:`ink_demand`) in every
view, out of ``candidates`` points drawn uniformly in a ball of ``radius`` around the init centre;
``floor`` (the demand's fraction of its peak that counts as none) keeps the per-view product
finite. Their Adam moments are reset. Both tests only ask the guidance for losses and gradients of
images, so the loop still does not know which guidance it holds.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

from ..config.settings import Stage1Settings
from ..guidance.base import Guidance
from ..guidance.combined import guidance_parts
from ..render.raster import bezier_basis, render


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
    keep: Sequence[int] = (),
) -> list[int]:
    """Move the useless strokes (see :class:`ReseedSettings`) to where the ink demand is largest:
    onto the piece of line that wants it most when the guidance draws lines (a mesh's, see
    :meth:`core.guidance.mesh.MeshGuidance.reseed_pieces`), else to the best point of the init's ball.
    Strokes in ``keep`` (locked by the artist) are never moved. Returns the moved indices."""
    reseed, raster = settings.reseed, settings.raster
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
        if i in keep:
            continue
        # Once one twin is out, the other is no longer useless: ask again without the ones taken.
        if useless and loss(removed + ink[:, i]) - loss(removed) >= bar:
            continue
        useless.append(i)
        removed = removed + ink[:, i]
    if not useless:
        return []
    demand = ink_demand(guidance, image(removed), views, total, generator)[:, None]  # (V, 1, H, W)
    demand = demand / demand.flatten(1).amax(1).clamp_min(1e-30).view(-1, 1, 1, 1)
    state = optimizer.state.get(points, {})
    pieces = _line_pieces(guidance)
    if pieces is not None:
        _reseed_on_lines(points, useless, pieces.to(points), demand, cameras, settings)
    else:
        _reseed_in_ball(points, useless, demand, cameras, settings, generator)
    for i in useless:
        for key in ("exp_avg", "exp_avg_sq"):
            if key in state:
                state[key][i] = 0
    return useless


def _line_pieces(guidance: Guidance) -> torch.Tensor | None:
    """(C, 4, 3) strokes along the lines a guidance (or a part of a combined one) draws, if it
    has such lines (a mesh's silhouettes and feature lines), else None."""
    for part in guidance_parts(guidance):
        if hasattr(part, "reseed_pieces"):
            return torch.as_tensor(part.reseed_pieces)
    return None


def _grid(pixels: torch.Tensor, height: int, width: int) -> torch.Tensor:
    return torch.stack([pixels[..., 0] / width * 2 - 1, pixels[..., 1] / height * 2 - 1], dim=-1)


def _clear(demand: torch.Tensor, pixels: torch.Tensor, radius: float) -> torch.Tensor:
    """``demand`` (V, 1, H, W) with the disks of ``radius`` px around ``pixels`` (V, P, 2) cleared."""
    height, width = demand.shape[-2:]
    ys = torch.arange(height, device=demand.device, dtype=demand.dtype).view(1, 1, -1, 1) + 0.5
    xs = torch.arange(width, device=demand.device, dtype=demand.dtype).view(1, 1, 1, -1) + 0.5
    keep = torch.ones_like(demand, dtype=torch.bool)[:, 0]
    for k in range(pixels.shape[1]):
        u, v = pixels[:, k, 0].view(-1, 1, 1, 1), pixels[:, k, 1].view(-1, 1, 1, 1)
        keep &= (((ys - v) ** 2 + (xs - u) ** 2) >= radius**2)[:, 0]
    return demand * keep[:, None].to(demand)


def _reseed_on_lines(points, useless, pieces, demand, cameras, settings: Stage1Settings) -> None:
    """Each useless stroke becomes the piece of line whose projections get the most ink demand
    (mean over its curve, product over the views); its demand is then cleared."""
    height, width = cameras.settings.height, cameras.settings.width
    basis, _ = bezier_basis(torch.linspace(0, 1, 8, dtype=points.dtype, device=points.device))  # (8, 4)
    samples = torch.einsum("kj,cjd->ckd", basis, pieces)  # (C, 8, 3)
    pixels, depth = cameras.project(samples)  # (V, C, 8, 2), (V, C, 8)
    clear = 2 * settings.raster.sigma(height)
    for i in useless:
        score = F.grid_sample(demand, _grid(pixels, height, width), align_corners=False)[:, 0]  # (V, C, 8)
        score = torch.where(depth > cameras.settings.near, score, torch.zeros_like(score)).mean(-1)
        best = int(torch.log(score + settings.reseed.floor).sum(0).argmax())
        points[i] = pieces[best]
        demand = _clear(demand, pixels[:, best], clear)


def _reseed_in_ball(points, useless, demand, cameras, settings: Stage1Settings, generator) -> None:
    """Each useless stroke becomes a short init stroke at the candidate point in the init's ball
    whose projections get the most ink demand (product over the views)."""
    reseed, init = settings.reseed, settings.init
    height, width = cameras.settings.height, cameras.settings.width
    centre = torch.tensor(init.center, dtype=points.dtype, device=points.device)
    direction = torch.randn(reseed.candidates, 3, generator=generator).to(points)
    direction = direction / direction.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    radius = reseed.radius * torch.rand(reseed.candidates, 1, generator=generator).to(points) ** (1 / 3)
    candidates = centre + direction * radius  # (C, 3)
    pixels, depth = cameras.project(candidates)  # (V, C, 2), (V, C)
    grid = _grid(pixels, height, width)
    clear = 4 * settings.raster.sigma(height)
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
        # That demand is answered now: clear it around the chosen point's projections.
        demand = _clear(demand, pixels[:, best][:, None], clear)
