"""Weight-free video guidance: the image-target loss applied to every frame of every view.

Stage II's analogue of :class:`ImageTargetGuidance`: given target videos (a known 3D motion
rendered from the front and side views), it checks that the projection–reconstruction machinery
recovers the 3D motion, with no model involved.
"""

from __future__ import annotations

import torch

from ..errors import Doodle4DError
from .base import RNG, GuidanceBase, GuidanceOutput, Views
from .targets import ImageTargetGuidance


class VideoTargetGuidance(GuidanceBase):
    """``targets``: view name → (K, H, W) or (K, 3, H, W) video in [0, 1]. The loss is the
    image-target loss of the frames, averaged over a video's K frames and summed over the views
    (eq. 11: L^front + L^side), with the same coarse-to-fine schedule."""

    layout = "video"

    def __init__(self, targets: dict[str, torch.Tensor], **image_target_options) -> None:
        if not targets:
            raise Doodle4DError("A video target guidance needs at least one target view.")
        frames = {}
        for view, video in targets.items():
            for index, frame in enumerate(torch.as_tensor(video)):
                frames[f"{view}#{index}"] = frame
        self.num_frames = {view: len(video) for view, video in targets.items()}
        self.frames = ImageTargetGuidance(frames, **image_target_options)

    def score(
        self, images: torch.Tensor, views: Views, step: int, total: int, generator: RNG
    ) -> GuidanceOutput:
        v, k = images.shape[:2]  # (V, K, 3, H, W)
        for view in views:
            if self.num_frames.get(view) != k:
                raise Doodle4DError(f"The target video of the {view!r} view does not have {k} frames.")
        names = [f"{view}#{index}" for view in views for index in range(k)]
        out = self.frames(images.flatten(0, 1), names, step=step, total=total, generator=generator)
        loss = out.loss / k
        return GuidanceOutput(loss=loss, terms={"video": float(loss.detach())})
