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

from .cameras import CameraSettings, canonical_cameras
from .errors import Doodle4DError
from .guidance.base import Guidance
from .initialization import InitSettings, random_strokes, strokes_from_array
from .job import CancelToken, Progress, ProgressCallback, load_checkpoint, save_checkpoint
from .raster import RasterSettings, render
from .sketch import SketchDocument

STAGE = "stage1"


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

    first = 0
    if checkpoint is not None and Path(checkpoint).exists():
        state = load_checkpoint(checkpoint, STAGE)
        if tuple(state["points"].shape) != tuple(points.shape) or state["seed"] != seed:
            raise Doodle4DError(
                f"The checkpoint {checkpoint} belongs to another run (strokes or seed differ); "
                "delete it or pick another output folder."
            )
        with torch.no_grad():
            points.copy_(state["points"])
        optimizer.load_state_dict(state["optimizer"])
        generator.set_state(state["generator"])
        first = int(state["iteration"])

    def save(iteration: int) -> None:
        if checkpoint is not None:
            save_checkpoint(
                checkpoint,
                {
                    "stage": STAGE,
                    "iteration": iteration,
                    "seed": seed,
                    "points": points.detach().cpu(),
                    "optimizer": optimizer.state_dict(),
                    "generator": generator.get_state(),
                },
            )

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
