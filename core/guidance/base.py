"""The one interface every guidance implements (threestudio's guidance modules are the model).

Stage I and Stage II only ever call ``guidance(images, views, step=..., total=...)`` and
backpropagate the returned loss; they never know whether they hold Stable Diffusion, a video model,
or a weight-free target.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import torch

Images = torch.Tensor  # (V, 3, H, W), or (V, K, 3, H, W) for video
Views = Sequence[str]
RNG = torch.Generator | None


@dataclass
class GuidanceOutput:
    """What a guidance returns.

    ``loss`` is a scalar whose gradient w.r.t. the rendered images drives the control points;
    ``terms`` are detached floats for logging (e.g. ``{"sds": ..., "t": ...}``).
    """

    loss: torch.Tensor
    terms: dict[str, float] = field(default_factory=dict)


@runtime_checkable
class Guidance(Protocol):
    """A prior or target that scores rendered views.

    ``images``: (V, 3, H, W) float in [0, 1], white background, one per view, differentiable.
    For video guidance the images are (V, K, 3, H, W): V views, K frames each.
    ``views``: the view name of each of the V images ("front", "left", "right", "back", "top").
    ``step`` / ``total``: the optimisation iteration and its count, for timestep schedules.
    ``generator``: the torch generator that draws timesteps and noise, so a run is reproducible.
    """

    def __call__(
        self,
        images: torch.Tensor,
        views: Sequence[str],
        *,
        step: int,
        total: int,
        generator: torch.Generator | None = None,
    ) -> GuidanceOutput: ...


def check_images(images: torch.Tensor, views: Sequence[str], video: bool = False) -> None:
    """What every guidance checks first: (V, 3, H, W) images, or (V, K, 3, H, W) videos, and one
    view name per image (a ``ValueError``: a caller's bug, not a user's)."""
    layout, ndim, what = ("(V, K, 3, H, W)", 5, "videos") if video else ("(V, 3, H, W)", 4, "images")
    if images.ndim != ndim or images.shape[ndim - 3] != 3:
        raise ValueError(f"expected {what} of shape {layout}, got {tuple(images.shape)}")
    if len(views) != images.shape[0]:
        raise ValueError(f"got {images.shape[0]} {what} but {len(views)} view names")


class GuidanceBase:
    """What the implementations share: ``__call__`` checks the input against ``layout``
    (``"image"``: (V, 3, H, W); ``"video"``: (V, K, 3, H, W); None: no check) and hands it to the
    implementation's ``score``."""

    layout: str | None = "image"

    def __call__(
        self,
        images: torch.Tensor,
        views: Sequence[str],
        *,
        step: int,
        total: int,
        generator: torch.Generator | None = None,
    ) -> GuidanceOutput:
        if self.layout is not None:
            check_images(images, views, video=self.layout == "video")
        return self.score(images, views, step, total, generator)

    def score(
        self, images: torch.Tensor, views: Views, step: int, total: int, generator: RNG
    ) -> GuidanceOutput:
        raise NotImplementedError
