"""Weight-free guidance: a multi-scale image loss toward given target views.

No model, no download: the targets are images (rendered from known strokes, from a mesh's edges
by :mod:`core.mesh`, or given), one per view name. Coarser levels of an average-pooling pyramid
give a stroke far from its target a gradient to follow; the full-resolution level places it.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..config.settings import Schedule
from ..errors import Doodle4DError
from .base import RNG, GuidanceBase, GuidanceOutput, Views


class ImageTargetGuidance(GuidanceBase):
    """L = Σ_v Σ_l gain^l · mean_pixels((pool_l(I_v) − pool_l(T_v))²): summed over the views v
    (as eq. 3 sums the views' losses) and the pyramid levels l, averaged over each image's pixels.

    ``targets``: view name → (H, W) or (3, H, W) image in [0, 1] (black strokes on white).
    ``levels``: pyramid depth; level l pools by 2^l and weighs ``level_gain``^l, so the coarse
    levels, whose pooled differences are small, still pull. ``weight`` scales the whole loss.
    ``blur``: coarse to fine, both images are first blurred by a Gaussian whose standard
    deviation (as a fraction of the image height) follows this schedule over step / total
    (default: linear from 0.2 to 0), so strokes first find where the ink is and then settle on it.
    ``coarse_sigma``: a blur of σ pixels is taken at the pyramid level where it is still this many
    of that level's pixels, and the finer levels are counted at that level's value
    (``coarse_sigma`` = inf takes every blur at full resolution).
    """

    def __init__(
        self,
        targets: dict[str, torch.Tensor],
        levels: int = 5,
        weight: float = 1.0,
        blur: Schedule | None = None,
        level_gain: float = 2.0,
        coarse_sigma: float = 2.0,
    ) -> None:
        if not targets:
            raise Doodle4DError("An image target guidance needs at least one target view.")
        self.targets = {name: _as_grey(image) for name, image in targets.items()}
        self.levels = levels
        self.weight = weight
        self.blur = blur or Schedule(0.2, 0.0)
        self.level_gain = level_gain
        self.coarse_sigma = coarse_sigma

    def score(
        self, images: torch.Tensor, views: Views, step: int, total: int, generator: RNG
    ) -> GuidanceOutput:
        missing = [v for v in views if v not in self.targets]
        if missing:
            raise Doodle4DError(f"The image targets have no {missing[0]!r} view.")
        rendered = images.mean(dim=1, keepdim=True)  # (V, 1, H, W)
        target = torch.stack([self.targets[v] for v in views]).to(rendered)  # (V, 1, H, W)
        if target.shape[-2:] != rendered.shape[-2:]:
            target = F.interpolate(target, size=rendered.shape[-2:], mode="area")
        sigma = self.blur(step / max(total, 1)) * rendered.shape[-2]  # pixels of the full image
        # The blur is linear, so mean((G∗a − G∗b)²) = mean((G∗(a − b))²): one blur, of the
        # difference of the inks a = 1 − rendered and b = 1 − target.
        diff = target - rendered
        # A wide blur leaves no detail for the fine levels: start the pyramid at the coarsest level
        # where σ is still ≥ ``coarse_sigma`` of that level's pixels, blur there (σ/2^k, less the
        # box filter's own variance of the pooling), and count that level's mean for each finer
        # level too (the mean square of a smooth image hardly changes with pooling). One FFT of a
        # 32² image instead of a 512² one for most of the run.
        start = 0
        while (
            start + 1 < self.levels
            and sigma / 2 ** (start + 1) >= self.coarse_sigma
            and min(diff.shape[-2:]) >= 8
        ):
            diff = F.avg_pool2d(diff, 2)
            start += 1
        box = (1 - 4.0**-start) / 12  # variance (in level pixels) of the 2^k box average
        diff = gaussian_blur(diff, max(sigma**2 / 4**start - box, 0.0) ** 0.5)
        loss = rendered.new_zeros(())
        gain = sum(self.level_gain**level for level in range(start + 1))
        for level in range(start, self.levels):
            loss = loss + gain * diff.square().mean((1, 2, 3)).sum()
            if min(diff.shape[-2:]) < 4:
                break
            diff = F.avg_pool2d(diff, 2)
            gain = self.level_gain ** (level + 1)
        loss = self.weight * loss
        return GuidanceOutput(loss=loss, terms={"image": float(loss.detach())})


def gaussian_blur(images: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur of (B, 1, H, W) images, zero padded; identity for sigma < 0.3 px.

    The kernel is the normalised Gaussian truncated at 3σ, applied as a product of spectra on
    images zero padded by the kernel radius: the same linear convolution as a direct one (not a
    circular one), at a cost that does not grow with σ. On a CPU a direct single-channel
    convolution was the most expensive part of a Stage I iteration, 3-4× the rasterizer.
    """
    if sigma < 0.3:
        return images
    radius = max(1, int(3 * sigma))
    x = torch.arange(-radius, radius + 1, dtype=images.dtype, device=images.device)
    kernel = torch.exp(-0.5 * (x / sigma) ** 2)
    kernel = kernel / kernel.sum()
    h, w = images.shape[-2:]
    size = (h + 2 * radius, w + 2 * radius)  # no wrap-around reaches the h × w result
    spectrum = torch.fft.rfft2(images, s=size)
    # The kernel centred on index 0 (its negative taps wrapped to the end), as the FFT wants it.
    ky = torch.fft.fft(torch.roll(F.pad(kernel, (0, size[0] - kernel.numel())), -radius))
    kx = torch.fft.rfft(torch.roll(F.pad(kernel, (0, size[1] - kernel.numel())), -radius))
    out = torch.fft.irfft2(spectrum * (ky[:, None] * kx[None, :]), s=size)
    return out[..., :h, :w]


def _as_grey(image: torch.Tensor) -> torch.Tensor:
    image = torch.as_tensor(image, dtype=torch.float32)
    if image.ndim == 2:
        return image[None]
    if image.ndim == 3 and image.shape[0] in (1, 3):
        return image.mean(dim=0, keepdim=True)
    raise Doodle4DError(f"A target image must be (H, W) or (3, H, W), not {tuple(image.shape)}.")
