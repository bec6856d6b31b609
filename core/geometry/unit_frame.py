"""The unit frame a mesh (or an artist's strokes) is sketched in: centred on its bounding box, its
bounding sphere of radius 0.35, as a generated sketch; a document records it
(``settings.mesh_frame``) so a sketch made in it is mapped back onto the mesh.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..config.recorded import frame_scale
from ..errors import Doodle4DError

# How far from its frame's centre a sketch of a mesh goes, in the unit frame (the mesh's bounding
# sphere has radius 0.35 there, the cameras stand at 1.5): a mesh is read only where this ball, in
# its own units, stays within MAX_COORDINATE, and the strokes a run would take farther (out where
# a view sees them, if at all, as a speck) are brought back to it (:meth:`MeshFrame.from_unit`),
# so a mesh that is read never ends in a sketch that the document refuses.
SKETCH_REACH = 3.0
UNIT_RADIUS = 0.35


@dataclass(frozen=True)
class MeshFrame:
    """The unit frame a mesh is sketched in: mesh point = ``center`` + ``scale`` × unit point."""

    center: tuple[float, float, float]
    scale: float

    @classmethod
    def fit(cls, vertices: np.ndarray, radius: float = 0.35) -> MeshFrame:
        """Centred on the bounding box centre, scaled so the bounding sphere has ``radius``."""
        vertices = np.asarray(vertices, dtype=np.float64)
        lo, hi = vertices.min(0), vertices.max(0)
        centre = (lo + hi) / 2
        extent = float(np.linalg.norm(vertices - centre, axis=1).max())
        if not extent > 0:
            raise Doodle4DError("The mesh has no extent: all its vertices coincide.")
        return cls(tuple(float(c) for c in centre), extent / radius)

    def to_unit(self, points: np.ndarray) -> np.ndarray:
        return (np.asarray(points, dtype=np.float64) - np.asarray(self.center)) / self.scale

    def from_unit(self, points: np.ndarray) -> np.ndarray:
        """Unit-frame points in the mesh's coordinates; a point farther than
        :data:`SKETCH_REACH` from the centre is brought back to that distance."""
        points = np.asarray(points, dtype=np.float64)
        distance = np.linalg.norm(points, axis=-1, keepdims=True)
        points = points * np.minimum(1.0, SKETCH_REACH / np.maximum(distance, 1e-300))
        return points * self.scale + np.asarray(self.center)

    def to_dict(self) -> dict:
        return {"center": list(self.center), "scale": self.scale}

    @classmethod
    def from_dict(cls, data: dict) -> MeshFrame:
        return cls(tuple(float(c) for c in data["center"]), float(data["scale"]))

    @classmethod
    def recorded(cls, settings: Any) -> MeshFrame | None:
        """The frame a document's settings record (``settings["mesh_frame"]``), or None for a
        sketch that is not of a mesh; the scale read as :func:`core.config.recorded.frame_scale` reads it."""
        data = settings.get("mesh_frame") if isinstance(settings, dict) else None
        if not isinstance(data, dict):
            return None
        return cls(tuple(float(c) for c in data.get("center", (0.0, 0.0, 0.0))), frame_scale(settings))

    def unit_mesh(self, mesh):
        """A copy of ``mesh`` in this frame's unit coordinates."""
        mesh = mesh.copy()
        mesh.vertices = self.to_unit(mesh.vertices)
        return mesh
