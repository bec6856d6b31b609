"""Differentiable stroke rasterizer, eq. 1 of the paper, in pure torch (no diffvg).

The ink at pixel p is the integral along every projected cubic Bézier c_i of a compact kernel of
the distance to the curve point,

    I(p) = Σ_i ∫ w(‖p − c_i(s)‖) ds,      w(d) = max(0, 1 − d²/σ²)²,

taken in arc length s (pixels), so a stroke's ink does not depend on how its control points are
spaced. We evaluate it as Σ_i Σ_k w(‖p − c_i(t_k)‖) ‖c_i'(t_k)‖ Δt with midpoint samples t_k whose
count per stroke comes from the projected control polygon: ‖c'(t)‖ ≤ 3·max_j ‖P_{j+1} − P_j‖, so
``n = ceil(3·max_seg / spacing)`` samples keep consecutive samples at most ``spacing`` apart in
arc length and a stroke never falls apart into dots.

For a long straight stroke at distance h the integral is (16/15)·σ·(1 − h²/σ²)^{5/2}; the ink is
divided by its centre value 16σ/15, so a stroke's centre line has ink 1. The image is black ink on
white, ``1 − clamp(ink, 0, 1)``.

The fast path splats each sample onto the few pixels inside its kernel support (w is zero beyond σ)
with one ``index_add``; :func:`rasterize_dense` compares every pixel with every sample and is the
oracle in tests and the baseline in ``bench/raster.py``. Both share :func:`sample_curves`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch.utils.checkpoint import checkpoint

from ..config.settings import RasterSettings
from ..geometry.cameras import Cameras


@dataclass
class CurveSamples:
    """Points along the projected curves. ``image``: (S,) index of the image each sample ink goes to;
    ``position``: (S, 2) pixels; ``weight``: (S,) arc-length element ‖c'(t)‖Δt in pixels, zero for
    samples at or behind the camera; ``depth``: (S,) or None."""

    image: torch.Tensor
    position: torch.Tensor
    weight: torch.Tensor
    depth: torch.Tensor | None


@dataclass
class RasterOutput:
    """``ink``: (B, H, W) normalised ink; ``image``: (B, H, W) black on white in [0, 1];
    ``depth``: (B, H, W) ink-weighted mean depth where there is ink, 0 elsewhere, or None."""

    ink: torch.Tensor
    image: torch.Tensor
    depth: torch.Tensor | None

    def rgb(self) -> torch.Tensor:
        """(B, 3, H, W) grey image, what an image prior takes."""
        return self.image.unsqueeze(1).expand(-1, 3, -1, -1)


def bezier_basis(t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Cubic Bernstein weights (…, 4) at t, and those of the derivative c'(t)."""
    s = 1 - t
    basis = torch.stack([s**3, 3 * t * s**2, 3 * t**2 * s, t**3], dim=-1)
    deriv = torch.stack([-3 * s**2, 3 * s**2 - 6 * t * s, 6 * t * s - 3 * t**2, 3 * t**2], dim=-1)
    return basis, deriv


def sample_curves(
    points: torch.Tensor,
    sigma: float,
    settings: RasterSettings,
    depth: torch.Tensor | None = None,
    near: float | None = None,
) -> CurveSamples:
    """Midpoint samples along every stroke of every image.

    ``points``: (B, N, 4, 2) projected control points in pixels; ``depth``: (B, N, 4) per control
    point, interpolated along the curve like the points; with ``near``, samples whose depth is not
    beyond it get no ink. No Python loop: strokes have different sample counts, laid out ragged.
    """
    b, n = points.shape[:2]
    flat = points.reshape(b * n, 4, 2)
    with torch.no_grad():
        longest = (flat[:, 1:] - flat[:, :-1]).norm(dim=-1).amax(dim=-1)  # (B·N,)
        longest = torch.nan_to_num(longest, nan=0.0, posinf=0.0)
        counts = (3 * longest / (settings.spacing * sigma)).ceil()
        counts = counts.clamp(1, settings.max_samples_per_stroke).long()
        total = int(counts.sum())
        stroke = torch.repeat_interleave(torch.arange(b * n, device=points.device), counts, output_size=total)
        first = torch.cumsum(counts, 0) - counts
        local = torch.arange(total, device=points.device) - first[stroke]
        count = counts[stroke].to(points.dtype)
        t = (local.to(points.dtype) + 0.5) / count  # (S,)
        basis, deriv = bezier_basis(t)  # (S, 4) each
    # index_select, not flat[stroke]: advanced indexing's backward on the CPU adds the repeated
    # indices with parallel atomics in a varying order, so a seeded run would not repeat bit for bit.
    control = flat.index_select(0, stroke)  # (S, 4, 2)
    position = torch.einsum("sk,skc->sc", basis, control)
    velocity = torch.einsum("sk,skc->sc", deriv, control)
    # sqrt(|v|² + ε) keeps the gradient finite for a degenerate stroke (all points equal).
    weight = torch.sqrt((velocity**2).sum(-1) + 1e-12) / count
    sample_depth = None
    if depth is not None:
        sample_depth = (basis * depth.reshape(b * n, 4).index_select(0, stroke)).sum(-1)
        if near is not None:
            weight = weight * (sample_depth > near).to(weight.dtype)
    return CurveSamples(stroke // n, position, weight, sample_depth)


def _kernel(d2: torch.Tensor, sigma: float) -> torch.Tensor:
    """w(d) = max(0, 1 − d²/σ²)², taking d² (saves a square root)."""
    return torch.clamp(1 - d2 / sigma**2, min=0) ** 2


def _finish(
    ink: torch.Tensor, depth_sum: torch.Tensor | None, sigma: float, saturate: bool = True
) -> RasterOutput:
    ink = ink / (16 * sigma / 15)
    depth = None
    if depth_sum is not None:
        depth_sum = depth_sum / (16 * sigma / 15)
        depth = torch.where(ink > 1e-6, depth_sum / ink.clamp_min(1e-6), torch.zeros_like(ink))
    return RasterOutput(ink=ink, image=1 - (ink.clamp(0, 1) if saturate else ink), depth=depth)


def rasterize(
    points: torch.Tensor,
    height: int,
    width: int,
    settings: RasterSettings | None = None,
    depth: torch.Tensor | None = None,
    near: float | None = None,
    with_depth: bool = False,
) -> RasterOutput:
    """Render B images of N projected strokes each: ``points`` (B, N, 4, 2) pixels.

    Each sample's kernel covers the pixels whose centres lie within σ of it: offsets
    −(M−1)…(M−1) from ⌊sample⌋ with M = ⌈σ + ½⌉. Samples whose support misses the image are
    culled first, then all contributions land in the images with a single ``index_add``.
    """
    settings = settings or RasterSettings()
    sigma = settings.sigma(height)
    b = points.shape[0]
    samples = sample_curves(points, sigma, settings, depth, near)
    pos, weight = samples.position, samples.weight
    with torch.no_grad():
        keep = (
            (pos[:, 0] > -sigma)
            & (pos[:, 0] < width + sigma)
            & (pos[:, 1] > -sigma)
            & (pos[:, 1] < height + sigma)
            & (weight > 0)
        )
    pos, weight, image = pos[keep], weight[keep], samples.image[keep]
    reach = math.ceil(sigma + 0.5) - 1
    offsets = torch.arange(-reach, reach + 1, device=pos.device)  # (K,)
    with torch.no_grad():
        base = pos.detach().floor().long()  # (S, 2)
        cols = base[:, 0:1] + offsets  # (S, K)
        rows = base[:, 1:2] + offsets  # (S, K)
        col_ok = (cols >= 0) & (cols < width)
        row_ok = (rows >= 0) & (rows < height)
        flat_index = (image[:, None, None] * height + rows[:, :, None]) * width + cols[:, None, :]
        ok = row_ok[:, :, None] & col_ok[:, None, :]  # (S, K, K): rows × cols
        flat_index = torch.where(ok, flat_index, b * height * width).reshape(-1)
    dx2 = (cols.to(pos.dtype) + 0.5 - pos[:, 0:1]) ** 2  # (S, K)
    dy2 = (rows.to(pos.dtype) + 0.5 - pos[:, 1:2]) ** 2  # (S, K)
    contribution = _kernel(dy2[:, :, None] + dx2[:, None, :], sigma) * weight[:, None, None]
    canvas = points.new_zeros(b * height * width + 1)  # the last slot swallows off-image pixels
    ink = canvas.index_add(0, flat_index, contribution.reshape(-1))[:-1].view(b, height, width)
    depth_sum = None
    if with_depth and samples.depth is not None:
        weighted = contribution * samples.depth[keep][:, None, None]
        depth_sum = canvas.index_add(0, flat_index, weighted.reshape(-1))[:-1].view(b, height, width)
    return _finish(ink, depth_sum, sigma, settings.saturate)


def rasterize_dense(
    points: torch.Tensor,
    height: int,
    width: int,
    settings: RasterSettings | None = None,
    depth: torch.Tensor | None = None,
    near: float | None = None,
    with_depth: bool = False,
    chunk: int = 2048,
) -> RasterOutput:
    """The straightforward reference: every pixel against every curve sample, in pixel chunks.

    Each chunk is recomputed in the backward pass (activation checkpointing), so memory stays
    at one chunk × all samples.
    """
    settings = settings or RasterSettings()
    sigma = settings.sigma(height)
    b = points.shape[0]
    samples = sample_curves(points, sigma, settings, depth, near)
    one_hot = torch.nn.functional.one_hot(samples.image, b).to(points.dtype)  # (S, B)
    per_image = samples.weight[:, None] * one_hot  # (S, B)
    columns = [per_image]
    if with_depth and samples.depth is not None:
        columns.append(per_image * samples.depth[:, None])
    weights = torch.cat(columns, dim=1)  # (S, B) or (S, 2B)
    ys, xs = torch.meshgrid(
        torch.arange(height, device=points.device, dtype=points.dtype) + 0.5,
        torch.arange(width, device=points.device, dtype=points.dtype) + 0.5,
        indexing="ij",
    )
    pixels = torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=-1)  # (H·W, 2)

    def chunk_ink(pix: torch.Tensor, pos: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        d2 = ((pix[:, None, :] - pos[None, :, :]) ** 2).sum(-1)  # (P, S)
        return _kernel(d2, sigma) @ w  # (P, B)

    parts = [
        checkpoint(chunk_ink, pixels[i : i + chunk], samples.position, weights, use_reentrant=False)
        for i in range(0, pixels.shape[0], chunk)
    ]
    total = torch.cat(parts, dim=0).T.reshape(-1, height, width)  # (B or 2B, H, W)
    depth_sum = total[b:] if total.shape[0] > b else None
    return _finish(total[:b], depth_sum, sigma, settings.saturate)


def render(
    control_points: torch.Tensor,
    cameras: Cameras,
    settings: RasterSettings | None = None,
    with_depth: bool = False,
    dense: bool = False,
) -> RasterOutput:
    """Render 3D strokes from every camera in one call.

    ``control_points``: (*batch, N, 4, 3) world coordinates, e.g. (N, 4, 3) for one sketch or
    (K, N, 4, 3) for K frames. Returns images of shape (V, *batch, H, W) flattened to
    (V·prod(batch), H, W), view-major.
    """
    s = cameras.settings
    pixels, depth = cameras.project(control_points)  # (V, *batch, N, 4, 2), (V, *batch, N, 4)
    n = control_points.shape[-3]
    pixels = pixels.reshape(-1, n, 4, 2)
    depth = depth.reshape(-1, n, 4)
    near = None if s.orthographic else s.near
    raster = rasterize_dense if dense else rasterize
    return raster(pixels, s.height, s.width, settings, depth=depth, near=near, with_depth=with_depth)


def depth_cue_rgb(
    output: RasterOutput,
    near_colour: tuple[float, float, float] = (0.05, 0.1, 0.45),
    far_colour: tuple[float, float, float] = (0.95, 0.55, 0.2),
    depth_range: tuple[float, float] | None = None,
) -> torch.Tensor:
    """(B, 3, H, W) image with strokes coloured by depth (near → far), composited on white.

    ``depth_range`` defaults to the inked depths of each image, so the ramp uses its full span.
    """
    if output.depth is None:
        raise ValueError("depth_cue_rgb needs a RasterOutput rendered with with_depth=True")
    coverage = output.ink.clamp(0, 1)  # (B, H, W)
    depth = output.depth
    inked = coverage > 1e-3
    if depth_range is None:
        big = torch.finfo(depth.dtype).max
        lo = torch.where(inked, depth, big).flatten(1).amin(1).view(-1, 1, 1)
        hi = torch.where(inked, depth, -big).flatten(1).amax(1).view(-1, 1, 1)
    else:
        lo = torch.full_like(depth[:, :1, :1], depth_range[0])
        hi = torch.full_like(depth[:, :1, :1], depth_range[1])
    frac = ((depth - lo) / (hi - lo).clamp_min(1e-9)).clamp(0, 1)[:, None]  # (B, 1, H, W)
    near_c = torch.tensor(near_colour, dtype=depth.dtype, device=depth.device).view(1, 3, 1, 1)
    far_c = torch.tensor(far_colour, dtype=depth.dtype, device=depth.device).view(1, 3, 1, 1)
    stroke = near_c + (far_c - near_c) * frac
    return 1 - coverage[:, None] * (1 - stroke)
