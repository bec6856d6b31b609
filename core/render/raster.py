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
with ``index_add`` in a fixed order, in one fused autograd Function whose backward gathers the
image gradient over the same footprints; :func:`rasterize_dense` compares every pixel with every
sample and is the oracle in tests. Both share :func:`sample_curves`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import sys
import threading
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
        coefficients = torch.stack([basis, deriv], 1)  # (S, 2, 4)
    if depth is not None:  # depth rides along as a third coordinate: one gather, one product
        flat = torch.cat([flat, depth.reshape(b * n, 4, 1)], -1)  # (B·N, 4, 3)
    # index_select, not flat[stroke]: advanced indexing's backward on the CPU adds the repeated
    # indices with parallel atomics in a varying order, so a seeded run would not repeat bit for bit.
    control = flat.index_select(0, stroke)  # (S, 4, 2 or 3)
    curve = torch.bmm(coefficients, control)  # (S, 2, 2 or 3): c(t) and c'(t)
    position, velocity = curve[:, 0, :2], curve[:, 1, :2]
    # sqrt(|v|² + ε) keeps the gradient finite for a degenerate stroke (all points equal).
    weight = torch.sqrt((velocity**2).sum(-1) + 1e-12) / count
    sample_depth = None
    if depth is not None:
        sample_depth = curve[:, 0, 2]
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


@dataclass(frozen=True)
class _Footprint:
    """The pixels a sample's kernel can reach, the same for every sample: the ``size`` × ``size``
    offsets ``low … low + size − 1`` (rows and columns) from ``base = ⌊position − shift⌋``, every
    pixel whose centre base + o + ½ can lie within σ of a position in that cell. ``shift`` (0 or ½)
    is the grid origin that needs the fewer offsets: 14 × 14 instead of 15 × 15 at σ ≈ 6.8. A
    square, not the disk inside it: one dense block per sample costs fewer tensor operations, and
    its corners add exact zeros."""

    sigma: float
    shift: float
    low: int
    size: int
    pad: int  # canvas margin, so that every footprint of a kept sample lies inside the canvas

    @staticmethod
    @functools.lru_cache(maxsize=32)
    def build(sigma: float) -> _Footprint:
        options = []
        for shift in (0.0, 0.5):
            # the least |centre − position| along one axis over the cell, below σ
            offsets = [
                o
                for o in range(math.floor(shift - 0.5 - sigma), math.ceil(sigma + 0.5 + shift) + 1)
                if max(0.0, o - 0.5 - shift, shift - 0.5 - o) < sigma
            ]
            options.append(_Footprint(sigma, shift, offsets[0], len(offsets), math.ceil(2 * sigma) + 3))
        return min(options, key=lambda f: f.size)


@functools.lru_cache(maxsize=64)
def _canvas_offsets(foot: _Footprint, width: int, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """(K, K) flat offsets of a footprint's pixels on a canvas ``width`` pixels wide."""
    offsets = torch.arange(foot.low, foot.low + foot.size)
    return (offsets[:, None] * width + offsets).to(device, dtype)


class _CanvasPool:
    """Padded canvases kept from call to call. A fresh canvas of a few megabytes is new memory
    that the system hands out page by page on first touch, and zeroing it cost more than the whole
    splat at 16 strokes (4 × 512²: about 4 ms of 12). A kept canvas is handed out again, zeroed,
    once nothing but the pool holds it (the autograd graph of the call that used it is gone); at
    most ``per_shape`` canvases a shape, for the ``shapes`` shapes used last."""

    def __init__(self, per_shape: int = 2, shapes: int = 4) -> None:
        self.per_shape, self.shapes = per_shape, shapes
        self.kept: dict[tuple, list[torch.Tensor]] = {}
        self.lock = threading.Lock()  # two threads rendering never take the same free canvas

    def zeros(self, shape: tuple[int, ...], like: torch.Tensor) -> torch.Tensor:
        with self.lock:
            return self._take(shape, like)

    def _take(self, shape: tuple[int, ...], like: torch.Tensor) -> torch.Tensor:
        key = (shape, like.dtype, like.device)
        kept = self.kept.pop(key, [])
        self.kept[key] = kept  # the most recently used shape last
        for canvas in kept:
            if sys.getrefcount(canvas) <= 3:  # the list, this loop's name and getrefcount's argument
                return canvas.zero_()
        canvas = like.new_zeros(shape)
        if len(kept) < self.per_shape:
            kept.append(canvas)
        while len(self.kept) > self.shapes:
            del self.kept[next(iter(self.kept))]
        return canvas


_CANVASES = _CanvasPool()


class _Splat(torch.autograd.Function):
    """Eq. 1 on the canvas, fused: every sample's kernel over its footprint, added into the images.

    With r = √(ℓ·15/(16σ)) for arc-length element ℓ and u = 1 − d²/σ² = u_y + u_x split by axis,
    a sample adds C = max(0, r·u)² = ℓ·w(d)/(16σ/15) to each footprint pixel, so the canvas is the
    normalised ink. The gradient needs, per sample, only the sums over the footprint's rows and
    columns of H = (∂L/∂ink)·max(0, r·u):

        ∂L/∂p_x = 4r/σ² · Σ_x T_x d_x,     ∂L/∂ℓ = Σ H·r·u / ℓ = (Σ_y T_y r·u_y + Σ_x T_x r·u_x) / ℓ,

    d_x the pixel centre minus the sample, T_y and T_x the row and column sums of H. The kernel
    max(0, r·u) is kept for the backward, which reads ∂L/∂ink in whole footprint rows (a gather of
    rows, not of pixels). The adds into the canvas run in one fixed order (``index_add`` on the CPU
    is a serial loop), so the image and the gradient repeat bit for bit.
    """

    @staticmethod
    def forward(ctx, position, weight, depth, image, foot: _Footprint, shape, saturate):
        ctx.set_materialize_grads(False)
        b, height, width = shape
        pad = foot.pad
        rows, cols = height + 2 * pad, width + 2 * pad
        index_type = torch.int32 if b * rows * cols < 2**31 else torch.int64
        base = (position - foot.shift).floor()  # (S, 2)
        origin = (image * rows + base[:, 1].long() + pad) * cols + base[:, 0].long() + pad  # (S,)
        offsets = torch.arange(foot.low, foot.low + foot.size, device=position.device).to(position.dtype)
        lead = base + 0.5 - position  # (S, 2): the centre of the pixel at offset 0 minus the sample
        dx, dy = lead[:, 0:1] + offsets, lead[:, 1:2] + offsets  # (S, K) each
        r = (weight * (15 / (16 * foot.sigma))).sqrt()[:, None]  # (S, 1)
        q = r / foot.sigma**2
        ux, uy = -q * dx**2, r - q * dy**2  # (S, K) each: r·u = u_y + u_x
        kernel = (uy[:, :, None] + ux[:, None, :]).clamp_(min=0)  # (S, K, K): max(0, r·u)
        contribution = kernel.square().view(-1)
        grid = _canvas_offsets(foot, cols, position.device, index_type)
        index = (origin.to(index_type)[:, None, None] + grid).view(-1)  # (S·K·K,)
        canvas = _CANVASES.zeros((b, rows, cols), position)
        canvas.view(-1).index_add_(0, index, contribution)
        inside = (slice(None), slice(pad, pad + height), slice(pad, pad + width))
        ink = canvas[inside].contiguous()
        picture = torch.rsub(ink, 1)
        if saturate:
            picture.clamp_(min=0)  # ink ≥ 0, so 1 − clamp(ink, 0, 1) = max(0, 1 − ink)
        outputs = (ink, picture)
        depth_canvas = None
        if depth is not None:
            depth_canvas = _CANVASES.zeros((b, rows, cols), position)
            depth_canvas.view(-1).index_add_(
                0, index, contribution.view_as(kernel).mul_(depth[:, None, None]).view(-1)
            )
            outputs += (depth_canvas[inside].contiguous(),)
        ctx.foot, ctx.saturate, ctx.padded = foot, saturate, (rows, cols)
        ctx.canvases = (canvas, depth_canvas)  # reused for ∂L/∂ink: no fresh pages to fault in
        ctx.save_for_backward(origin, dx, dy, ux, uy, q, weight, depth, kernel, ink)
        return outputs

    @staticmethod
    def backward(ctx, grad_ink, grad_image, grad_depth=None):
        origin, dx, dy, ux, uy, q, weight, depth, kernel, ink = ctx.saved_tensors
        sign, grad = _canvas_gradient(ctx, ctx.canvases[0], ink, grad_ink, grad_image)
        h = _gather_rows(ctx, origin, grad)  # (S, K, K) ∂L/∂ink over every footprint
        depth_grad = None
        if grad_depth is not None and depth is not None:
            h_depth = _gather_rows(
                ctx, origin, _canvas_gradient(ctx, ctx.canvases[1], ink, grad_depth, None)[1]
            )
            depth_grad = (h_depth * kernel.square()).sum((1, 2))
            h.mul_(sign).add_(h_depth.mul_(depth[:, None, None]))
            sign = 1.0
        h.mul_(kernel)
        row_sums, col_sums = h.sum(2), h.sum(1)  # (S, K) each
        grad_x = (col_sums * dx).sum(1) * q[:, 0]
        grad_y = (row_sums * dy).sum(1) * q[:, 0]
        grad_position = torch.stack([grad_x, grad_y], 1).mul_(4 * sign)
        grad_weight = ((row_sums * uy).sum(1) + (col_sums * ux).sum(1)).div_(weight).mul_(sign)
        return grad_position, grad_weight, depth_grad, None, None, None, None


def _canvas_gradient(ctx, grad, ink, grad_ink, grad_image) -> tuple[float, torch.Tensor]:
    """∂L/∂ink written over the padded canvas ``grad`` (zero in the margin; its old contents are
    not read, so a retained graph can run backward again), up to the returned sign: the image is
    1 − clamp(ink, 0, 1), whose gradient passes where ink ≤ 1 (the ink is never below 0)."""
    pad, (rows, cols) = ctx.foot.pad, ctx.padded
    grad[:, :pad].zero_()
    grad[:, rows - pad :].zero_()
    grad[:, pad : rows - pad, :pad].zero_()
    grad[:, pad : rows - pad, cols - pad :].zero_()
    inside = grad[:, pad : rows - pad, pad : cols - pad]
    if grad_image is None:
        if grad_ink is None:
            inside.zero_()
        else:
            inside.copy_(grad_ink)
        return 1.0, grad
    if ctx.saturate:  # a 0/1 mask as floats in place, cheaper than a boolean one and where()
        torch.le(ink, 1, out=inside).mul_(grad_image)
    else:
        inside.copy_(grad_image)
    if grad_ink is not None:
        inside.sub_(grad_ink)
    return -1.0, grad


def _gather_rows(ctx, origin: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
    """(S, K, K): the padded canvas ``grad`` over every sample's footprint, read as whole rows."""
    size, flat = ctx.foot.size, grad.view(-1)
    canvas_rows = flat.as_strided((flat.numel() - size + 1, size), (1, 1))  # overlapping rows
    firsts = _canvas_offsets(ctx.foot, ctx.padded[1], origin.device, origin.dtype)[:, 0]  # (K,)
    return canvas_rows.index_select(0, (origin[:, None] + firsts).view(-1)).view(-1, size, size)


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

    Each sample's kernel covers a fixed square footprint of pixels around ⌊sample⌋ (every pixel
    whose centre can lie within σ of it). Samples whose support misses the image are culled
    first, then :class:`_Splat` adds all contributions into the images and gives their gradient.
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
    image_index, sample_depth = samples.image, samples.depth if with_depth else None
    if not bool(keep.all()):  # most sketches lie in every view: nothing to gather then
        kept = keep.nonzero().squeeze(1)  # (S',)
        pos, weight, image_index = (t.index_select(0, kept) for t in (pos, weight, image_index))
        sample_depth = None if sample_depth is None else sample_depth.index_select(0, kept)
    outputs = _Splat.apply(
        pos, weight, sample_depth, image_index, _Footprint.build(sigma), (b, height, width), settings.saturate
    )
    ink, image = outputs[0], outputs[1]
    depth_map = None
    if sample_depth is not None:
        depth_map = torch.where(ink > 1e-6, outputs[2] / ink.clamp_min(1e-6), torch.zeros_like(ink))
    return RasterOutput(ink=ink, image=image, depth=depth_map)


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


# Strokes coloured by depth for a video prior are drawn this many times as wide as the sketch's own,
# so that their colour survives the prior's 64 px and its autoencoder (the toy video prior was trained
# on such clips: at twice the width its autoencoder lost 79 % of the strokes' colour, at four 47 %).
DEPTH_COLOUR_WIDTH = 4.0


def render_depth_colour(
    control_points: torch.Tensor,
    cameras: Cameras,
    rest: torch.Tensor,
    settings: RasterSettings | None = None,
) -> torch.Tensor:
    """(V·prod(batch), 3, H, W): the strokes of ``control_points`` (*batch, N, 4, 3) painted by
    their depth at rest: each control point keeps, wherever it moves, the colour of its depth in
    ``rest`` (N, 4, 3) from each camera, the nearest dark blue and the farthest orange
    (:func:`depth_cue_rgb`'s ramp), and the strokes are :data:`DEPTH_COLOUR_WIDTH` times as wide.

    What Stage II hands a video prior with ``depth_colour`` (``rest`` is the static sketch), and
    what the toy video prior's training clips are. A sketch turning left carries its near (blue)
    strokes one way and its far (orange) ones the other; turning right, the other way round, where
    in uniform ink a turn and its depth-mirrored twin's opposite turn draw the same frames. The
    colours carry no gradient: only the strokes' positions do. Orthographic cameras only (a
    perspective camera's near-plane test needs the moving depth)."""
    s = cameras.settings
    if not s.orthographic:
        raise ValueError("render_depth_colour needs orthographic cameras")
    settings = settings or RasterSettings()
    wide = dataclasses.replace(settings, line_width=settings.line_width * DEPTH_COLOUR_WIDTH)
    n = control_points.shape[-3]
    pixels, _ = cameras.project(control_points)  # (V, *batch, N, 4, 2)
    _, depth = cameras.project(rest.to(control_points))  # (V, N, 4)
    depth = depth.detach()
    lo = depth.flatten(1).amin(1).view(-1, 1, 1)
    hi = depth.flatten(1).amax(1).view(-1, 1, 1)
    paint = (depth - lo) / (hi - lo).clamp_min(1e-9)  # (V, N, 4): 0 nearest, 1 farthest
    batch = pixels.shape[1:-3]
    paint = paint.view(len(paint), *(1,) * len(batch), n, 4).expand(*pixels.shape[:-1])
    output = rasterize(
        pixels.reshape(-1, n, 4, 2), s.height, s.width, wide, depth=paint.reshape(-1, n, 4), with_depth=True
    )
    return depth_cue_rgb(output, depth_range=(0.0, 1.0))
