"""Which object of the toy world a view shows: a small CNN on 64 px grey renders, trained on
sketches the priors never saw (other mesh-path seeds than theirs) and scored on a third set of
seeds, so its accuracy says how well a view can be told apart at all (trained by
:func:`bench.train_toy.train_recognizer`).

Beside it, :func:`nearest_mesh` needs no learning: the symmetric chamfer distance from a sketch
(centred and scaled to the unit frame) to each object's mesh in the same frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn


class Recognizer(nn.Module):
    """64 px grey (B, 64, 64) in [0, 1] → logits over the objects (B, C)."""

    def __init__(self, classes: int) -> None:
        super().__init__()
        self.classes = classes
        layers, width = [], 1
        for out in (16, 32, 64, 64):
            layers += [nn.Conv2d(width, out, 3, padding=1), nn.GroupNorm(8, out), nn.SiLU(), nn.MaxPool2d(2)]
            width = out
        self.features = nn.Sequential(*layers)
        self.head = nn.Linear(64 * 4 * 4, classes)

    def forward(self, grey: torch.Tensor) -> torch.Tensor:
        x = 1.0 - grey.unsqueeze(1)  # ink as signal
        return self.head(self.features(x).flatten(1))

    @torch.no_grad()
    def logits(self, grey: torch.Tensor) -> torch.Tensor:
        """(B, C) scores, in eval mode and without gradients."""
        self.eval()
        return self(grey)

    def predict(self, grey: torch.Tensor) -> torch.Tensor:
        return self.logits(grey).argmax(1)

    def save(self, path: Path) -> None:
        save_file(
            {k: v.contiguous() for k, v in self.state_dict().items()},
            str(path),
            metadata={"classes": str(self.classes)},
        )

    @classmethod
    def load(cls, path: Path) -> Recognizer:
        from safetensors import safe_open

        with safe_open(str(path), "pt") as handle:
            classes = int(handle.metadata()["classes"])
        model = cls(classes)
        model.load_state_dict(load_file(str(path)))
        return model.eval()


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric mean closest-point distance between point sets (P, 3) and (Q, 3)."""
    d = torch.cdist(torch.as_tensor(a, dtype=torch.float32), torch.as_tensor(b, dtype=torch.float32))
    return 0.5 * float(d.amin(1).mean() + d.amin(0).mean())


def unit_points(points: np.ndarray) -> np.ndarray:
    """Points (P, 3) centred on their bounding box and scaled to a bounding sphere of 0.35, as
    :class:`core.geometry.unit_frame.MeshFrame` frames a mesh."""
    points = np.asarray(points, dtype=np.float64)
    centre = (points.min(0) + points.max(0)) / 2
    radius = np.linalg.norm(points - centre, axis=1).max()
    return (points - centre) / max(radius, 1e-9) * 0.35


def nearest_mesh(curve_points: np.ndarray, surfaces: dict[str, np.ndarray]) -> tuple[str, dict[str, float]]:
    """The object whose surface samples (in the unit frame) are nearest by chamfer to the sketch's
    curve points (centred and scaled the same way), and every object's distance."""
    sketch = unit_points(curve_points)
    distances = {name: chamfer(sketch, unit_points(samples)) for name, samples in surfaces.items()}
    return min(distances, key=distances.get), distances
