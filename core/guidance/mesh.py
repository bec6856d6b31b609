"""Weight-free Stage I guidance from a mesh: abstract it into N 3D strokes (3Doodle's task).

The targets are what a few strokes can follow: per view, the mesh's outer silhouette (the edges
between a face turned to the camera and one turned away that lie on the outline of the mesh's
projection), and the strongest feature lines (chains of edges whose faces meet at more than a
crease angle, ranked by length × angle). They are drawn as straight strokes with the same
cameras and rasterizer as the sketch; those images are the targets of an
:class:`ImageTargetGuidance`. The strokes start on those lines (:meth:`MeshGuidance.initial_strokes`).
No model and no download are involved.

The mesh is sketched in a unit frame (centred, bounding sphere of radius ``fit_radius``), where
the cameras and the init of Stage I are made; :class:`MeshFrame` maps the sketch back onto the
mesh in its own coordinates.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import numpy as np
import torch

from ..config.requests import stage1_settings
from ..config.settings import MeshSettings
from ..errors import Doodle4DError
from ..geometry.cameras import VIEW_NAMES, CameraSettings, canonical_cameras
from ..geometry.unit_frame import MeshFrame
from ..mesh import cache
from ..mesh.lines import (
    chains,
    cover_with_strokes,
    feature_lines,
    join_polylines,
    near_any,
    outline_pairs,
    polyline_length,
    segments_as_strokes,
)
from ..render.raster import RasterSettings, render
from .targets import ImageTargetGuidance

# The mesh settings that decide the lines (the rest of the key is the cameras, raster and frame).
LINE_SETTINGS = ("crease_deg", "feature_lines", "min_line", "join_gap", "shared_lines")
SIDE_VIEWS = ("front", "left", "back", "right")


class MeshGuidance(ImageTargetGuidance):
    """Targets: the mesh's outer silhouettes and strongest feature lines seen from every canonical
    view (the top view included, since Stage I may ask for it), rendered with the sketch's own
    cameras and rasterizer, in the mesh's unit frame (``frame``). With ``shared_lines`` every view
    draws the same 3D lines (``lines``: the feature lines and the silhouettes of the side views),
    so the views agree on one 3D sketch; without, each view draws its own silhouette, and the
    views disagree wherever one view's silhouette crosses what another sees as interior."""

    def __init__(
        self,
        mesh,
        camera: CameraSettings,
        raster: RasterSettings,
        settings: MeshSettings | None = None,
        *,
        fit_radius: float = 0.35,
        views: Sequence[str] = VIEW_NAMES,
        levels: int = 5,
    ) -> None:
        self.settings = settings or MeshSettings()
        self.frame = MeshFrame.fit(mesh.vertices, fit_radius)
        self.mesh = self.frame.unit_mesh(mesh)
        key = cache.cache_key(mesh, self._decided_by(self.settings, camera, raster, fit_radius, views))
        entry = cache.lookup(key)
        self.cache_hit = entry is not None
        if entry is None:
            entry = self._extract(camera, raster, views)
            cache.store(key, entry)
        self.features, self.outlines, self.lines = entry.features, entry.outlines, entry.lines
        super().__init__(dict(entry.targets), levels=levels, blur=self.settings.blur)

    @staticmethod
    def _decided_by(settings: MeshSettings, camera, raster, fit_radius, views) -> dict:
        """What decides the lines and the targets: the key of :mod:`core.mesh.cache`."""
        lines = {name: getattr(settings, name) for name in LINE_SETTINGS}
        return {
            "lines": lines,
            "camera": camera,
            "raster": raster,
            "radius": fit_radius,
            "views": list(views),
        }

    @classmethod
    def is_cached(cls, mesh, request) -> bool:
        """Whether a run of ``request`` on ``mesh`` would find its lines and targets cached."""
        camera = stage1_settings(request, has_mesh=True).camera
        decided = cls._decided_by(request.mesh_sketch, camera, request.stage1.raster, 0.35, VIEW_NAMES)
        return cache.contains(cache.cache_key(mesh, decided))

    def _extract(
        self, camera: CameraSettings, raster: RasterSettings, views: Sequence[str]
    ) -> cache.MeshLines:
        """Feature lines, outer silhouettes, shared lines and the target views, from the mesh."""
        s = self.settings
        self.features = feature_lines(self.mesh, s.crease_deg, s.feature_lines, s.min_line)
        cameras = canonical_cameras(views, camera)
        # Shared lines take the side views' silhouettes only (``_lines``): the top one is not found.
        seen = [v for v in cameras.names if not s.shared_lines or v in SIDE_VIEWS]
        outlines = outline_pairs(self.mesh, canonical_cameras(seen, camera)) if seen else []
        self.outlines = dict(zip(seen, outlines, strict=True))
        feature_pairs = [np.stack([c[:-1], c[1:]], 1) for c in self.features]
        self.lines = self._lines(feature_pairs)
        shared = [np.stack([p[:-1], p[1:]], 1) for p in self.lines]
        shared = np.concatenate(shared) if shared else np.zeros((0, 2, 3))
        targets = {}
        for name in cameras.names:
            if s.shared_lines:
                segments = shared
            else:
                pairs = np.concatenate([*feature_pairs, self.outlines[name]]).reshape(-1, 2)
                segments = self.mesh.vertices[pairs]
            if len(segments) == 0:
                raise Doodle4DError("The mesh has no silhouette or feature edges to draw.")
            strokes = segments_as_strokes(segments)
            cams = canonical_cameras([name], camera)
            image = render(torch.tensor(strokes, dtype=torch.float32), cams, raster).image[0]
            targets[name] = image.detach()
        return cache.MeshLines(self.features, self.outlines, self.lines, targets)

    def _lines(self, feature_pairs: list[np.ndarray]) -> list[np.ndarray]:
        """``lines``: the 3D lines the strokes start on, as unit-frame polylines: the feature
        lines, the front and left silhouettes, and the back and right ones where they do not
        repeat those (farther than ⅓ ``join_gap`` of the diagonal from them); chains of edges
        joined where their ends are within ``join_gap`` of the diagonal, none shorter than
        ``min_line`` of it."""
        diagonal = float(np.linalg.norm(self.mesh.bounds[1] - self.mesh.bounds[0]))
        pairs = feature_pairs + [self.outlines[v] for v in ("front", "left") if v in self.outlines]
        base = np.concatenate(pairs).reshape(-1, 2) if pairs else np.zeros((0, 2), np.int64)
        # The back and right silhouettes where they are not the front and left ones again (under
        # perspective a thin part's far rim outlines it from the other side).
        extra = [self.outlines[v] for v in ("back", "right") if v in self.outlines]
        extra = np.concatenate(extra).reshape(-1, 2) if extra else np.zeros((0, 2), np.int64)
        if len(extra) and len(base):
            t = torch.linspace(0, 1, 5, dtype=torch.float64)[:, None, None]
            ends = torch.as_tensor(self.mesh.vertices[base], dtype=torch.float64)  # (E, 2, 3)
            known = (ends[:, 0] * (1 - t) + ends[:, 1] * t).reshape(-1, 3)
            middle = self.mesh.vertices[extra].mean(1)
            extra = extra[~near_any(middle, known.numpy(), self.settings.join_gap * diagonal / 3)]
        lines = [self.mesh.vertices[chain] for chain in chains(np.concatenate([base, extra]))]
        lines = join_polylines(lines, self.settings.join_gap * diagonal)
        return [line for line in lines if polyline_length(line) >= self.settings.min_line * diagonal]

    @functools.cached_property
    def reseed_pieces(self) -> np.ndarray:
        """Where re-seeding (:mod:`core.optim.reseed`) may put a stroke: ``lines`` cut into
        ``MeshSettings.reseed_pieces`` strokes."""
        return cover_with_strokes(self.lines, self.settings.reseed_pieces)

    def initial_strokes(self, n: int) -> np.ndarray:
        """(n, 4, 3) unit-frame strokes laid along ``lines``."""
        return cover_with_strokes(self.lines, n)


# --- Fidelity: how well a sketch draws a mesh (bench/mesh_speed.py and the tests) -------------------
