"""Initial strokes, as in the paper's implementation details (§4.1).

Each stroke starts at a point drawn uniformly inside a sphere of radius 0.2; each next control
point is chained from the previous one by a displacement in a uniformly random direction whose
length is drawn uniformly from [min_distance, max_displacement] = [0.001, 0.01]. The minimum
keeps consecutive control points apart, so a stroke never starts degenerate.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import torch

from ..config.limits import MAX_RUN_STROKES, check_start
from ..config.settings import InitSettings
from ..errors import Doodle4DError


def random_strokes(settings: InitSettings, seed: int) -> torch.Tensor:
    """The paper's hierarchical random init. Returns (N, 4, 3) float32; the same for the same seed."""
    n = settings.num_strokes
    if not isinstance(n, int) or n <= 0:
        raise Doodle4DError(f"The number of strokes must be a positive integer, not {n!r}.")
    if not 0 < settings.min_distance <= settings.max_displacement:
        raise Doodle4DError(
            "The init's minimum distance must be positive and at most its maximum displacement."
        )
    if settings.radius < 0:
        raise Doodle4DError("The init sphere's radius must not be negative.")
    gen = torch.Generator().manual_seed(int(seed))
    # Uniform in the ball: direction uniform on the sphere, radius ∝ u^(1/3).
    start = _unit_vectors((n,), gen) * settings.radius * torch.rand(n, 1, generator=gen) ** (1 / 3)
    steps = _unit_vectors((n, 3), gen) * (
        settings.min_distance
        + (settings.max_displacement - settings.min_distance) * torch.rand(n, 3, 1, generator=gen)
    )  # (N, 3, 3): displacement from control point j to j+1
    points = torch.cat([start[:, None], start[:, None] + steps.cumsum(dim=1)], dim=1)  # (N, 4, 3)
    return (points + torch.tensor(settings.center)).float()


def strokes_from_array(points: np.ndarray | torch.Tensor) -> torch.Tensor:
    """Given strokes (an artist's sketch, a saved document) as the starting point. (N, 4, 3)."""
    try:
        tensor = torch.as_tensor(np.asarray(points, dtype=np.float32))
    except (TypeError, ValueError) as exc:
        raise Doodle4DError(f"Starting strokes must be lists of (x, y, z) numbers ({exc}).") from exc
    if tensor.ndim == 3 and tensor.shape[0] > MAX_RUN_STROKES:
        raise Doodle4DError(
            f"There are {tensor.shape[0]:,} starting strokes; at most {MAX_RUN_STROKES} are refined."
        )
    if tensor.ndim != 3 or tensor.shape[1:] != (4, 3) or tensor.shape[0] == 0:
        raise Doodle4DError(
            "Starting strokes must have shape (N, 4, 3), one cubic Bézier per stroke; "
            f"got {tuple(tensor.shape)}."
        )
    if not torch.isfinite(tensor).all():
        raise Doodle4DError("Starting strokes contain NaN or infinite values.")
    return tensor.clone()


def starting_strokes(
    settings: InitSettings,
    seed: int,
    given: np.ndarray | torch.Tensor | None = None,
    locked: Sequence[int] = (),
    add: int = 0,
) -> tuple[torch.Tensor, list[int]]:
    """The strokes a Stage I run starts from, and which of them stay fixed. (N, 4, 3), indices.

    No ``given`` strokes: the random init. Given strokes (an artist's sketch): *Refine* optimises
    them all; *Complete* locks some (``locked``, indices into ``given``) and, only then, appends
    ``add`` new random strokes from the init (drawn with ``seed``) for the model to place."""
    if given is None:
        if locked:
            raise Doodle4DError("Strokes can be locked only when the run starts from given strokes.")
        return random_strokes(settings, seed), []
    start = strokes_from_array(given)
    keep = check_start(start.shape[0], locked, add)
    if keep and add:
        start = torch.cat([start, random_strokes(dataclasses.replace(settings, num_strokes=add), seed)])
    return start, keep


def _unit_vectors(shape: tuple[int, ...], gen: torch.Generator) -> torch.Tensor:
    v = torch.randn(*shape, 3, generator=gen, dtype=torch.float64)
    return (v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12)).float()
