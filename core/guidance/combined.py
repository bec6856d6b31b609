"""Several guidances at once, e.g. a mesh's edges plus text SDS: L = Σ_k λ_k L_k."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ..errors import Doodle4DError
from .base import RNG, Guidance, GuidanceBase, GuidanceOutput, Views


def guidance_parts(guidance: Guidance) -> list[Guidance]:
    """``guidance`` itself, followed by its parts when it is a :class:`CombinedGuidance`: where
    callers look for a kind of guidance (a mesh's, a model's dtype) inside whatever they hold."""
    return [guidance, *(part for part, _ in getattr(guidance, "parts", []))]


class CombinedGuidance(GuidanceBase):
    """Weighted sum of guidances; each term's own terms are kept, prefixed by its index."""

    layout = None  # each part checks its own input

    def __init__(self, parts: Sequence[tuple[Guidance, float]]) -> None:
        if not parts:
            raise Doodle4DError("A combined guidance needs at least one guidance.")
        self.parts = list(parts)

    def score(
        self, images: torch.Tensor, views: Views, step: int, total: int, generator: RNG
    ) -> GuidanceOutput:
        loss = images.new_zeros(())
        terms: dict[str, float] = {}
        for index, (guidance, weight) in enumerate(self.parts):
            out = guidance(images, views, step=step, total=total, generator=generator)
            loss = loss + weight * out.loss
            terms.update({f"{index}.{name}": value for name, value in out.terms.items()})
        return GuidanceOutput(loss=loss, terms=terms)
