"""LiveSketch's augmentation before SDS, in pure torch: one random homography per clip.

LiveSketch warps each rendered clip with torchvision's ``RandomPerspective(distortion_scale=0.5,
p=1, fill=1)`` then ``RandomResizedCrop(scale=(0.4, 1), ratio=(1, 1))``, the same draw for all of a
clip's frames, so the prior cannot be fooled by strokes that only work at one framing. Here both
are one homography per clip, drawn with torchvision's semantics from the run's generator.

Coordinates are pixels, x right, y down, pixel centres at the integers 0 … W−1 and 0 … H−1.
A homography M maps an OUTPUT pixel q = (x, y, 1) to the SOURCE point it samples,

    (x', y', w')ᵀ = M q,        out(q) = bilinear(image, x'/w', y'/w'),

with any source neighbour outside the image taking ``fill`` (white). The clip's M is

    M = P · C,

- C, the random resized crop: a crop of h × w pixels at row i, column j, resized to H × W as
  bilinear resizing does (``align_corners=False``), x' = j + (x + ½)·w/W − ½ (and alike in y);
  its area fraction hw/(HW) is drawn uniform in ``crop_scale``, its aspect w/h log-uniform in
  ``crop_ratio``, 10 tries to fit the frame, else the centre crop;
- P, the random perspective (with probability ``perspective_probability``, else the identity):
  the homography that takes the four moved corners e_k back to the frame's corners s_k,
  P e_k ∝ s_k, each corner moved inward by a random integer 0 … ⌊d·⌊W/2⌋⌋ in x and
  0 … ⌊d·⌊H/2⌋⌋ in y (d = ``perspective``): the frame shrinks into a random quadrilateral
  on white.

M is built in float64; the sampling takes x' = M₀₀x + M₀₁y + M₀₂ elementwise, so the identity
matrix gives x' = x exactly, fractional parts 0, bilinear weights exactly 1 and 0: the identity
warp returns its input bit for bit, and its gradient is the un-augmented one bit for bit. The
warp is linear in the image, hence differentiable w.r.t. it (autograd through one gather of the
four neighbours); the homography itself is not differentiated.
"""

from __future__ import annotations

import math

import torch

from ..config.settings import AugmentSettings

CROP_TRIES = 10


def _randint(low: int, high: int, generator: torch.Generator | None) -> int:
    """One integer uniform in low … high − 1, like ``torch.randint(low, high, (1,))``."""
    device = generator.device if generator is not None else torch.device("cpu")
    return int(torch.randint(low, high, (1,), generator=generator, device=device).item())


def _uniform(low: float, high: float, generator: torch.Generator | None) -> float:
    """One float uniform in [low, high), drawn in float64."""
    device = generator.device if generator is not None else torch.device("cpu")
    return low + (high - low) * float(torch.rand(1, generator=generator, device=device, dtype=torch.float64))


def perspective_matrix(endpoints: list[list[int]], startpoints: list[list[int]]) -> torch.Tensor:
    """The homography (3, 3) float64 that maps each of the four ``endpoints`` (x, y) onto its
    ``startpoints`` (x, y), i.e. output pixels to source pixels; the identity when they agree."""
    if endpoints == startpoints:
        return torch.eye(3, dtype=torch.float64)
    rows, rhs = [], []
    for (x, y), (u, v) in zip(endpoints, startpoints, strict=True):
        rows.append([x, y, 1, 0, 0, 0, -u * x, -u * y])
        rows.append([0, 0, 0, x, y, 1, -v * x, -v * y])
        rhs.extend([u, v])
    a = torch.tensor(rows, dtype=torch.float64)  # (8, 8)
    coefficients = torch.linalg.solve(a, torch.tensor(rhs, dtype=torch.float64))  # (8,)
    return torch.cat([coefficients, coefficients.new_ones(1)]).view(3, 3)


def _inward(size: int, shift: int, far: bool, generator: torch.Generator | None) -> int:
    """A corner's coordinate moved inward by a random 0 … ``shift``: up from 0, or down from size − 1."""
    return _randint(size - shift - 1, size, generator) if far else _randint(0, shift + 1, generator)


def draw_perspective(
    height: int, width: int, distortion: float, generator: torch.Generator | None
) -> torch.Tensor:
    """torchvision's ``RandomPerspective.get_params``: each corner moved inward by a random integer
    up to ⌊distortion · W//2⌋ in x and ⌊distortion · H//2⌋ in y (eight draws: top-left,
    top-right, bottom-right, bottom-left, x then y). Returns P (3, 3) float64, output → source."""
    dx, dy = int(distortion * (width // 2)), int(distortion * (height // 2))
    moved = [
        [_inward(width, dx, right, generator), _inward(height, dy, bottom, generator)]
        for right, bottom in ((False, False), (True, False), (True, True), (False, True))
    ]
    corners = [[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]]
    return perspective_matrix(moved, corners)


def crop_matrix(
    top: int, left: int, crop_height: int, crop_width: int, height: int, width: int
) -> torch.Tensor:
    """The crop of ``crop_height`` × ``crop_width`` pixels at row ``top``, column ``left``, resized
    (bilinear, ``align_corners=False``) to ``height`` × ``width``: C (3, 3) float64, output → source,
    x' = left + (x + ½)·crop_width/width − ½. The full crop is exactly the identity."""
    sx, sy = crop_width / width, crop_height / height
    return torch.tensor(
        [[sx, 0.0, left + 0.5 * sx - 0.5], [0.0, sy, top + 0.5 * sy - 0.5], [0.0, 0.0, 1.0]],
        dtype=torch.float64,
    )


def draw_crop(
    height: int,
    width: int,
    scale: tuple[float, float],
    ratio: tuple[float, float],
    generator: torch.Generator | None,
) -> torch.Tensor:
    """torchvision's ``RandomResizedCrop.get_params``: area fraction uniform in ``scale``, aspect
    w/h log-uniform in ``ratio``, up to 10 tries for a crop that fits, else the centre crop (the
    whole frame if its aspect is within ``ratio``). Returns C (3, 3) float64, output → source."""
    area = height * width
    log_ratio = (math.log(ratio[0]), math.log(ratio[1]))
    for _ in range(CROP_TRIES):
        target_area = area * _uniform(scale[0], scale[1], generator)
        aspect = math.exp(_uniform(log_ratio[0], log_ratio[1], generator))
        w, h = round(math.sqrt(target_area * aspect)), round(math.sqrt(target_area / aspect))
        if 0 < w <= width and 0 < h <= height:
            top = _randint(0, height - h + 1, generator)
            left = _randint(0, width - w + 1, generator)
            return crop_matrix(top, left, h, w, height, width)
    frame_ratio = width / height
    if frame_ratio < min(ratio):
        w, h = width, round(width / min(ratio))
    elif frame_ratio > max(ratio):
        w, h = round(height * max(ratio)), height
    else:
        w, h = width, height
    return crop_matrix((height - h) // 2, (width - w) // 2, h, w, height, width)


def draw_homography(
    height: int, width: int, settings: AugmentSettings, generator: torch.Generator | None
) -> torch.Tensor:
    """One clip's M = P · C (3, 3) float64, output pixel → source pixel. Draw order: the
    perspective's coin, its eight corners (only when the coin says so), then the crop."""
    perspective = torch.eye(3, dtype=torch.float64)
    if _uniform(0.0, 1.0, generator) < settings.perspective_probability:
        perspective = draw_perspective(height, width, settings.perspective, generator)
    crop = draw_crop(height, width, settings.crop_scale, settings.crop_ratio, generator)
    return perspective @ crop


def warp(images: torch.Tensor, homographies: torch.Tensor, fill: float = 1.0) -> torch.Tensor:
    """Images (V, C, H, W) or clips (V, K, C, H, W) warped by ``homographies`` (V, 3, 3) (output
    pixel → source pixel, see the module docstring): clip v's K frames all by matrix v. Bilinear
    in pixel space; a source neighbour outside the image counts as ``fill``. Same shape and dtype
    as ``images``, differentiable w.r.t. them."""
    if images.ndim not in (4, 5) or homographies.shape != (images.shape[0], 3, 3):
        raise ValueError(
            f"expected images (V, C, H, W) or (V, K, C, H, W) and (V, 3, 3) homographies, got "
            f"{tuple(images.shape)} and {tuple(homographies.shape)}"
        )
    n, (height, width) = images.shape[0], images.shape[-2:]
    # float64 coordinates on the images' device, or the CPU where it has no float64 (MPS).
    device = images.device if images.device.type != "mps" else torch.device("cpu")
    m = homographies.to(device, torch.float64).view(n, 9, 1)
    y, x = torch.meshgrid(
        torch.arange(height, dtype=torch.float64, device=device),
        torch.arange(width, dtype=torch.float64, device=device),
        indexing="ij",
    )
    x, y = x.reshape(1, -1), y.reshape(1, -1)  # (1, H·W)
    w = m[:, 6] * x + m[:, 7] * y + m[:, 8]  # (V, H·W)
    ok = torch.isfinite(w) & (w > 0)  # a point at or behind the horizon samples nothing

    def source(row: int, size: int) -> torch.Tensor:
        """x'/w' (row 0) or y'/w' (row 3), (V, H·W); clamped past the border so the indices stay
        small (a clamped point has no neighbour inside)."""
        s = (m[:, row] * x + m[:, row + 1] * y + m[:, row + 2]) / torch.where(ok, w, 1.0)
        return torch.where(ok, s, -2.0).nan_to_num(-2.0, -2.0, -2.0).clamp(-2, size + 1)

    sx, sy = source(0, width), source(3, height)
    x0, y0 = sx.floor(), sy.floor()
    fx, fy = sx - x0, sy - y0  # (V, H·W) in [0, 1)
    x0, y0 = x0.long(), y0.long()
    # The four neighbours (x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1): (V, 4, H·W) each.
    xs, ys = torch.stack([x0, x0 + 1, x0, x0 + 1], 1), torch.stack([y0, y0, y0 + 1, y0 + 1], 1)
    bilinear = torch.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], 1)
    inside = (xs >= 0) & (xs < width) & (ys >= 0) & (ys < height)
    weight = torch.where(inside, bilinear, 0.0)  # the image's share of each output pixel
    fill_share = (bilinear - weight).sum(1)  # (V, H·W): what falls outside the image
    index = ys.clamp(0, height - 1) * width + xs.clamp(0, width - 1)  # (V, 4, H·W)

    to_images = {"device": images.device, "dtype": images.dtype}
    flat = images.reshape(n, -1, height * width)  # (V, K·C, H·W)
    index = index.to(images.device).view(n, 1, -1).expand(-1, flat.shape[1], -1)
    neighbours = flat.gather(2, index).view(n, flat.shape[1], 4, height * width)  # (V, K·C, 4, H·W)
    out = (neighbours * weight.to(**to_images)[:, None]).sum(2) + fill * fill_share.to(**to_images)[:, None]
    return out.view(images.shape)


def augment(
    images: torch.Tensor, settings: AugmentSettings, generator: torch.Generator | None
) -> torch.Tensor:
    """LiveSketch's augmentation of images (V, C, H, W) or clips (V, K, C, H, W): one
    :func:`draw_homography` per leading entry (view), in order, then one :func:`warp`. With
    ``settings.enabled`` False the input comes back as it is and nothing is drawn."""
    if not settings.enabled:
        return images
    settings.validate()
    height, width = images.shape[-2:]
    draws = [draw_homography(height, width, settings, generator) for _ in range(images.shape[0])]
    return warp(images, torch.stack(draws), settings.fill)
