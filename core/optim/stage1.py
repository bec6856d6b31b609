"""Stage I (Algorithm 1): a static 3D sketch from multi-view guidance.

Every iteration renders the strokes from the front, left, right and back views (plus the top view
with probability 0.1), asks the guidance for a loss on those images, adds λ_g·L_geometric, and takes
one Adam step on the control points. The loop never knows which guidance it holds: Stable Diffusion
SDS, an image target or a mesh's edges.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..config.settings import Stage1Settings
from ..config.stages import Stage
from ..document.sketch import SketchDocument
from ..geometry.cameras import canonical_cameras
from ..geometry.initialization import starting_strokes
from ..guidance.base import Guidance
from ..render.raster import render
from .loop import CancelToken, Hook, Outcome, ProgressCallback, Run, StepOutput, optimise
from .reseed import reseed_strokes

STAGE = Stage.STAGE1


@dataclass
class Stage1Result(Outcome):
    """The loop's :class:`Outcome` and what the stage made."""

    control_points: np.ndarray = field(kw_only=True)  # (N, 4, 3)

    def document(self, prompt: str, seed: int, settings: dict[str, Any]) -> SketchDocument:
        return SketchDocument(
            control_points=self.control_points,
            prompt=prompt,
            seed=seed,
            settings=settings,
            history={STAGE: self.history},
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


def run_stage1(
    guidance: Guidance,
    settings: Stage1Settings | None = None,
    *,
    seed: int = 0,
    init_points: np.ndarray | torch.Tensor | None = None,
    locked: Sequence[int] = (),
    add_strokes: int = 0,
    device: torch.device | str = "cpu",
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
    checkpoint: str | Path | None = None,
    hook: Hook | None = None,
) -> Stage1Result:
    """Optimise N strokes under ``guidance``.

    ``init_points`` (N, 4, 3) refines given strokes instead of the random init; ``locked``
    (indices into them) stay exactly as given — no gradient reaches them, re-seeding never moves
    them — and then ``add_strokes`` new random strokes are appended after the given ones
    (:func:`core.geometry.initialization.starting_strokes`). With
    ``checkpoint``, state is saved every ``checkpoint_every`` iterations and on cancel, and a run
    that finds a checkpoint there resumes from it (:func:`core.optim.loop.optimise`). All randomness
    (the top-view coin, the guidance's timesteps and noise) comes from one generator seeded with
    ``seed``.
    """
    settings = settings or Stage1Settings()
    settings.validate()
    device = torch.device(device)
    start, keep = starting_strokes(settings.init, seed, init_points, locked, add_strokes)
    points = start.to(device).requires_grad_()  # (N, 4, 3)
    if keep:
        # Zero gradient for the locked strokes: Adam's moments stay zero, so its step for them is
        # exactly zero and they come out bit-identical.
        free = torch.ones(points.shape[0], 1, 1, device=device)
        free[keep] = 0
        points.register_hook(lambda grad: grad * free)
    optimizer = torch.optim.Adam([points], lr=settings.lr)
    generator = torch.Generator().manual_seed(int(seed))
    views = list(settings.views)
    cameras = canonical_cameras(views, settings.camera).to(device)
    cameras_top = canonical_cameras([*views, "top"], settings.camera).to(device)
    total = settings.iterations
    used = {"cameras": cameras}

    def step(iteration: int, hook: Hook | None) -> StepOutput:
        with_top = bool(torch.rand((), generator=generator) < settings.top_view_probability)
        cams = used["cameras"] = cameras_top if with_top else cameras
        images = render(points, cams, settings.raster).rgb()  # (V, 3, H, W)
        if hook is not None:
            hook("render", images)
        guided = guidance(images, cams.names, step=iteration, total=total, generator=generator)
        if hook is not None:
            hook("guidance", guided.loss)
        geometric = geometric_loss(points)
        return StepOutput(
            loss=guided.loss + settings.lambda_geometric * geometric,
            terms={**guided.terms, "geometric": float(geometric.detach()), "top": float(with_top)},
            preview=lambda: points.detach().cpu().numpy(),
        )

    def after_step(iteration: int) -> None:
        if settings.reseed.due(iteration, total):
            reseed_strokes(
                points, optimizer, guidance, used["cameras"], settings, total, generator, keep=keep
            )

    def load(state: dict) -> None:
        with torch.no_grad():
            points.copy_(state["points"])

    run = Run(
        stage=STAGE,
        total=total,
        step=step,
        optimizer=optimizer,
        generator=generator,
        fingerprint=(*points.shape, *keep),
        state=lambda: {"points": points.detach().cpu()},
        load=load,
        after_step=after_step,
        stop=lambda done, history: (
            settings.plateau.due(done, total) and settings.plateau.reached(history["loss"])
        ),
        preview_every=settings.preview_every,
        diverged="lower the setting generate.image.guidance_scale (--guidance-scale) or generate.stage1.lr",
        checkpoint_every=settings.checkpoint_every,
    )
    outcome = optimise(run, progress=progress, cancel=cancel, checkpoint=checkpoint, hook=hook)
    return Stage1Result(**vars(outcome), control_points=points.detach().cpu().numpy())
