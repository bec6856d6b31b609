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
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from .cameras import VIEW_NAMES, CameraSettings, canonical_cameras
from .config import frame_scale
from .errors import Doodle4DError
from .guidance.targets import ImageTargetGuidance
from .raster import RasterSettings, bezier_basis, render
from .settings import DEFAULT_UP, MESH_UP_AXES, MeshSettings
from .sketch import MAX_COORDINATE

MESH_SUFFIXES = (".obj", ".ply", ".stl", ".glb", ".gltf", ".off")
# The largest mesh read (a 2M-triangle scan takes about a minute to read and line up; more is a
# film asset to decimate first) and the coordinates a sketch document holds (core.sketch).
MAX_MESH_FACES = 2_000_000
MAX_MESH_FILE_BYTES = 1 << 30
MIN_MESH_EXTENT = 1e-6


def to_blender_axes(vertices: np.ndarray, up: str = "y") -> np.ndarray:
    """A file's vertices in Blender's axes: Y-up (x, y, z) → (x, −z, y), as Blender's OBJ importer
    reads by default and its glTF importer always; Z-up unchanged."""
    if up not in MESH_UP_AXES or up == "auto":
        raise Doodle4DError(f"The mesh's up axis must be one of {', '.join(MESH_UP_AXES)}, not {up!r}.")
    vertices = np.asarray(vertices, dtype=np.float64)
    if up == "z":
        return vertices.copy()
    return np.stack([vertices[:, 0], -vertices[:, 2], vertices[:, 1]], axis=1)


def load_mesh(path: str | os.PathLike[str], up: str = "auto"):
    """Load a triangle mesh with trimesh (scenes are flattened into one mesh, their node
    transforms applied), in Blender's axes (:func:`to_blender_axes` with the file's ``up``;
    ``auto``: as Blender's importer of the format reads it by default, :data:`DEFAULT_UP`)."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise Doodle4DError(f"There is no mesh file at {path}.")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise Doodle4DError(
            f"{path.name} is not a mesh file 4-Doodle reads; use one of {', '.join(MESH_SUFFIXES)}."
        )
    if path.stat().st_size > MAX_MESH_FILE_BYTES:
        raise Doodle4DError(
            f"The mesh {path.name} is {path.stat().st_size:,} bytes; at most {MAX_MESH_FILE_BYTES:,} are "
            "read: decimate it first (Blender's Decimate modifier)."
        )
    try:
        loaded = trimesh.load(path, force="mesh", process=True)
    except Exception as exc:  # trimesh raises many kinds for a broken file
        raise Doodle4DError(f"The mesh {path.name} cannot be read ({exc}).") from exc
    loaded = _checked(loaded, path.name)
    loaded.vertices = to_blender_axes(
        loaded.vertices, DEFAULT_UP[path.suffix.lower()] if up == "auto" else up
    )
    return loaded


def mesh_from_arrays(vertices: np.ndarray, faces: np.ndarray):
    """A mesh from vertices (V, 3) and triangle faces (F, 3), e.g. taken from a Blender object."""
    import trimesh

    try:
        vertices = np.asarray(vertices, dtype=np.float64)
        faces = np.asarray(faces)
    except (TypeError, ValueError, OverflowError) as exc:
        raise Doodle4DError(f"The mesh is not lists of vertex coordinates and triangles ({exc}).") from exc
    if vertices.ndim != 2 or vertices.shape[-1] != 3:
        raise Doodle4DError(f"Mesh vertices must have shape (V, 3), not {vertices.shape}.")
    if faces.size == 0:
        raise Doodle4DError("The mesh has no faces; mesh guidance needs a surface.")
    if faces.dtype.kind not in "iu":
        raise Doodle4DError("Mesh faces must be whole-number vertex indices.")
    if faces.ndim != 2 or faces.shape[-1] != 3 or faces.min() < 0 or faces.max() >= len(vertices):
        raise Doodle4DError("Mesh faces must be (F, 3) triangles indexing the vertices.")
    if len(faces) > MAX_MESH_FACES:
        raise Doodle4DError(
            f"The mesh has {len(faces):,} triangles; at most {MAX_MESH_FACES:,} are read: decimate it first."
        )
    faces = faces.astype(np.int64)
    _check_vertices(vertices[np.unique(faces)], "The mesh")  # before trimesh's merge overflows
    return _checked(trimesh.Trimesh(vertices=vertices, faces=faces, process=True), "The mesh")


def _checked(mesh, name: str):
    if not hasattr(mesh, "faces") or len(mesh.faces) == 0:
        raise Doodle4DError(f"{name} has no faces; mesh guidance needs a surface, not points or lines.")
    if len(mesh.faces) > MAX_MESH_FACES:
        raise Doodle4DError(
            f"{name} has {len(mesh.faces):,} triangles; at most {MAX_MESH_FACES:,} are read: decimate it "
            "first (Blender's Decimate modifier)."
        )
    _check_vertices(mesh.vertices[np.unique(mesh.faces)], name)
    return mesh


def _check_vertices(vertices: np.ndarray, name: str) -> None:
    if not np.isfinite(vertices).all():
        raise Doodle4DError(f"{name} has NaN or infinite vertex coordinates.")
    reach = float(np.abs(vertices).max())
    if reach > MAX_COORDINATE:
        raise Doodle4DError(
            f"{name} reaches {reach:.3g} from the origin; 4-Doodle reads meshes within {MAX_COORDINATE:g} "
            "units: scale it down or move it nearer the origin."
        )
    extent = float(np.linalg.norm(vertices.max(0) - vertices.min(0)))
    if extent < MIN_MESH_EXTENT * max(1.0, reach):
        raise Doodle4DError(
            f"{name} is {extent:.3g} units across, too small to sketch (its vertices all but coincide): "
            "scale it up."
        )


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
        return np.asarray(points, dtype=np.float64) * self.scale + np.asarray(self.center)

    def to_dict(self) -> dict:
        return {"center": list(self.center), "scale": self.scale}

    @classmethod
    def from_dict(cls, data: dict) -> MeshFrame:
        return cls(tuple(float(c) for c in data["center"]), float(data["scale"]))

    @classmethod
    def recorded(cls, settings: Any) -> MeshFrame | None:
        """The frame a document's settings record (``settings["mesh_frame"]``), or None for a
        sketch that is not of a mesh; the scale read as :func:`core.config.frame_scale` reads it."""
        data = settings.get("mesh_frame") if isinstance(settings, dict) else None
        if not isinstance(data, dict):
            return None
        return cls(tuple(float(c) for c in data.get("center", (0.0, 0.0, 0.0))), frame_scale(settings))

    def unit_mesh(self, mesh):
        """A copy of ``mesh`` in this frame's unit coordinates."""
        mesh = mesh.copy()
        mesh.vertices = self.to_unit(mesh.vertices)
        return mesh


def normalized(mesh, radius: float = 0.35):
    """A copy in its unit frame (:class:`MeshFrame`): centred on its bounding box centre and
    scaled so its bounding sphere has ``radius``."""
    return MeshFrame.fit(mesh.vertices, radius).unit_mesh(mesh)


def feature_edges(mesh, crease_deg: float = 30.0) -> np.ndarray:
    """(E, 2, 3) segments: edges whose faces meet at more than ``crease_deg``, and open boundaries."""
    sharp = mesh.face_adjacency_edges[mesh.face_adjacency_angles > np.radians(crease_deg)]
    counts = np.bincount(mesh.edges_unique_inverse, minlength=len(mesh.edges_unique))
    boundary = mesh.edges_unique[counts == 1]
    edges = np.concatenate([sharp, boundary]).reshape(-1, 2)
    return mesh.vertices[edges]


def _sorted_pairs(pairs: np.ndarray) -> np.ndarray:
    pairs = np.sort(np.asarray(pairs, dtype=np.int64).reshape(-1, 2), axis=1)
    return np.unique(pairs, axis=0) if len(pairs) else pairs


def chains(pairs: np.ndarray) -> list[np.ndarray]:
    """Edges (E, 2) of vertex ids joined into chains of vertex ids: a chain runs through vertices
    that two of the edges share and ends where one edge or three or more meet; closed loops too."""
    pairs = _sorted_pairs(pairs)
    neighbours: dict[int, list[int]] = {}
    for a, b in pairs.tolist():
        neighbours.setdefault(a, []).append(b)
        neighbours.setdefault(b, []).append(a)
    used: set[tuple[int, int]] = set()
    out: list[np.ndarray] = []

    def walk(start: int, nxt: int) -> list[int]:
        path, prev, here = [start], start, nxt
        used.add((min(start, nxt), max(start, nxt)))
        while True:
            path.append(here)
            if len(neighbours[here]) != 2 or here == start:
                return path
            first, second = neighbours[here]
            step = second if first == prev else first
            key = (min(here, step), max(here, step))
            if key in used:
                return path
            used.add(key)
            prev, here = here, step

    ends = [v for v, n in neighbours.items() if len(n) != 2]
    for v in ends:
        for n in neighbours[v]:
            if (min(v, n), max(v, n)) not in used:
                out.append(np.array(walk(v, n)))
    for v in neighbours:  # what is left are closed loops
        for n in neighbours[v]:
            if (min(v, n), max(v, n)) not in used:
                out.append(np.array(walk(v, n)))
    return out


def join_polylines(polylines: Sequence[np.ndarray], gap: float) -> list[np.ndarray]:
    """Polylines whose ends lie within ``gap`` of each other joined into one (nearest ends
    first, reversing as needed): a mesh's silhouette comes in pieces where its contour zigzags."""
    lines = [np.asarray(p, dtype=np.float64) for p in polylines if len(p) >= 2]
    while len(lines) > 1:
        ends = np.stack([np.stack([p[0], p[-1]]) for p in lines])  # (L, 2, 3)
        flat = ends.reshape(-1, 3)
        d = np.linalg.norm(flat[:, None] - flat[None], axis=-1)
        owner = np.repeat(np.arange(len(lines)), 2)
        d[owner[:, None] == owner[None]] = np.inf
        k = int(d.argmin())
        i, j = divmod(k, len(flat))
        if d[i, j] > gap:
            break
        a, b = lines[owner[i]], lines[owner[j]]
        a = a if i % 2 == 1 else a[::-1]  # a ends where it meets b
        b = b if j % 2 == 0 else b[::-1]  # b starts there
        joined = np.concatenate([a, b])
        lines = [p for n, p in enumerate(lines) if n not in (owner[i], owner[j])] + [joined]
    return lines


def polyline_length(points: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


def feature_lines(mesh, crease_deg: float = 40.0, count: int = 24, min_length: float = 0.05):
    """The ``count`` strongest feature lines as vertex-id chains: chains of edges whose faces meet
    at more than ``crease_deg`` (plus open boundaries, scored as right angles), at least
    ``min_length`` × the bounding-box diagonal long, ranked by Σ edge length × crease angle."""
    angles = mesh.face_adjacency_angles
    sharp = angles > np.radians(crease_deg)
    pairs = [mesh.face_adjacency_edges[sharp]]
    sharp_edges = np.sort(mesh.face_adjacency_edges[sharp], 1).tolist()
    weights = {tuple(e): a for e, a in zip(sharp_edges, angles[sharp], strict=True)}
    counts = np.bincount(mesh.edges_unique_inverse, minlength=len(mesh.edges_unique))
    boundary = mesh.edges_unique[counts == 1]
    pairs.append(boundary)
    weights.update({tuple(e): np.pi / 2 for e in np.sort(boundary, 1).tolist()})
    diagonal = float(np.linalg.norm(mesh.bounds[1] - mesh.bounds[0]))
    scored = []
    for chain in chains(np.concatenate(pairs)):
        points = mesh.vertices[chain]
        length = polyline_length(points)
        if length < min_length * diagonal:
            continue
        steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
        keys = [tuple(sorted(e)) for e in zip(chain[:-1].tolist(), chain[1:].tolist(), strict=True)]
        scored.append((float(sum(s * weights.get(k, 0.0) for s, k in zip(steps, keys, strict=True))), chain))
    scored.sort(key=lambda item: -item[0])
    return [chain for _, chain in scored[:count]]


def contour_pairs(mesh, eye: np.ndarray) -> np.ndarray:
    """(E, 2) vertex ids of the edges between a face that faces ``eye`` and one that faces away."""
    centres = mesh.triangles_center
    facing = np.einsum("fi,fi->f", mesh.face_normals, centres - eye[None]) < 0  # (F,)
    pairs = mesh.face_adjacency
    flips = facing[pairs[:, 0]] != facing[pairs[:, 1]]
    return mesh.face_adjacency_edges[flips]


def projection_mask(mesh, cameras) -> np.ndarray:
    """(V, H, W) bool: the pixels each view's projection of the mesh covers (Pillow fills the
    projected triangles)."""
    from PIL import Image, ImageDraw

    height, width = cameras.settings.height, cameras.settings.width
    pixels, depth = cameras.project(torch.as_tensor(mesh.vertices, dtype=torch.float64))
    masks = []
    for view in range(len(cameras)):
        image = Image.new("1", (width, height), 0)
        draw = ImageDraw.Draw(image)
        uv = pixels[view].numpy()
        in_front = (depth[view].numpy() > cameras.settings.near)[mesh.faces].all(1)
        for triangle in uv[mesh.faces[in_front]]:
            draw.polygon([tuple(p) for p in triangle], fill=1, outline=1)
        masks.append(np.asarray(image, dtype=bool))
    return np.stack(masks)


def outline(mask: np.ndarray) -> np.ndarray:
    """The boundary pixels of (V, H, W) masks: covered pixels with an uncovered 4-neighbour (or at
    the image border)."""
    padded = np.pad(mask, ((0, 0), (1, 1), (1, 1)), constant_values=False)
    inner = padded[:, :-2, 1:-1] & padded[:, 2:, 1:-1] & padded[:, 1:-1, :-2] & padded[:, 1:-1, 2:]
    return mask & ~inner


def _near(image: np.ndarray, uv: np.ndarray, radius: int) -> np.ndarray:
    """Whether each pixel position (P, 2) lies within ``radius`` px (square) of a True pixel."""
    grown = F.max_pool2d(torch.from_numpy(image[None].astype(np.float32)), 2 * radius + 1, 1, radius)[0]
    h, w = image.shape
    u = np.clip(np.floor(uv[:, 0]).astype(np.int64), 0, w - 1)
    v = np.clip(np.floor(uv[:, 1]).astype(np.int64), 0, h - 1)
    return grown.numpy()[v, u] > 0


def outline_pairs(mesh, cameras, masks: np.ndarray | None = None, radius: int = 2) -> list[np.ndarray]:
    """Per view, (E, 2) vertex ids of the silhouette edges on the outer outline: contour edges
    whose ends and middle project within ``radius`` px of the outline of the mesh's projection.
    Interior contours (hidden behind the mesh, or in front of it) are left out."""
    masks = projection_mask(mesh, cameras) if masks is None else masks
    edges = outline(masks)
    out = []
    for view, eye in enumerate(cameras.eye.double().numpy()):
        pairs = contour_pairs(mesh, eye)
        if len(pairs) == 0:
            out.append(pairs.reshape(0, 2))
            continue
        a, b = mesh.vertices[pairs[:, 0]], mesh.vertices[pairs[:, 1]]
        keep = np.ones(len(pairs), dtype=bool)
        for point in (a, b, (a + b) / 2):
            uv, _ = cameras.project(torch.as_tensor(point, dtype=torch.float64))
            keep &= _near(edges[view], uv[view].numpy(), radius)
        out.append(pairs[keep])
    return out


def segments_as_strokes(segments: np.ndarray) -> np.ndarray:
    """Straight cubic Béziers along segments: control points at 0, ⅓, ⅔, 1. (E, 4, 3)."""
    a, b = segments[:, 0], segments[:, 1]
    return np.stack([a, a + (b - a) / 3, a + 2 * (b - a) / 3, b], axis=1)


def interpolating_cubic(q: np.ndarray) -> np.ndarray:
    """(..., 4, 3) Bézier control points of the cubic through q0..q3 (..., 4, 3) at t = 0, ⅓, ⅔, 1."""
    q0, q1, q2, q3 = q[..., 0, :], q[..., 1, :], q[..., 2, :], q[..., 3, :]
    a = 27 * q1 - 8 * q0 - q3  # 12 P1 + 6 P2
    b = 27 * q2 - q0 - 8 * q3  # 6 P1 + 12 P2
    p1, p2 = (12 * a - 6 * b) / 108, (12 * b - 6 * a) / 108
    return np.stack([q0, p1, p2, q3], axis=-2)


def _at_arc(points: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Points at arc lengths ``s`` along a polyline."""
    cumulative = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    return np.stack([np.interp(s, cumulative, points[:, k]) for k in range(3)], axis=-1)


def cover_with_strokes(polylines: Sequence[np.ndarray], n: int) -> np.ndarray:
    """(n, 4, 3) cubic strokes along ``polylines``: each polyline gets a share of the n strokes
    in proportion to its length (largest remainders), and is cut into that many pieces of equal
    arc length, each drawn by the cubic through its points at 0, ⅓, ⅔ and 1 of the piece. Left
    over strokes (more strokes than lines to share) split the longest pieces again."""
    lines = [np.asarray(p, dtype=np.float64) for p in polylines if len(p) >= 2]
    lengths = np.array([polyline_length(p) for p in lines])
    if not len(lines) or lengths.sum() <= 0:
        raise Doodle4DError("The mesh has no silhouette or feature lines to start strokes on.")
    share = n * lengths / lengths.sum()
    counts = np.floor(share).astype(int)
    for i in np.argsort(-(share - counts))[: n - counts.sum()]:
        counts[i] += 1
    pieces = []
    for line, length, k in zip(lines, lengths, counts, strict=True):
        for j in range(k):
            s = length * (j + np.array([0.0, 1 / 3, 2 / 3, 1.0])) / k
            pieces.append(_at_arc(line, s))
    return interpolating_cubic(np.stack(pieces)).astype(np.float32)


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
        s = self.settings
        self.features = feature_lines(self.mesh, s.crease_deg, s.feature_lines, s.min_line)
        cameras = canonical_cameras(views, camera)
        self.outlines = dict(zip(cameras.names, outline_pairs(self.mesh, cameras), strict=True))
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
        super().__init__(targets, levels=levels, blur=s.blur)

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
            middle = torch.as_tensor(self.mesh.vertices[extra].mean(1))
            far = torch.cdist(middle, known).amin(1) > self.settings.join_gap * diagonal / 3
            extra = extra[far.numpy()]
        lines = [self.mesh.vertices[chain] for chain in chains(np.concatenate([base, extra]))]
        lines = join_polylines(lines, self.settings.join_gap * diagonal)
        return [line for line in lines if polyline_length(line) >= self.settings.min_line * diagonal]

    @functools.cached_property
    def reseed_pieces(self) -> np.ndarray:
        """Where re-seeding (:mod:`core.reseed`) may put a stroke: ``lines`` cut into
        ``MeshSettings.reseed_pieces`` strokes."""
        return cover_with_strokes(self.lines, self.settings.reseed_pieces)

    def initial_strokes(self, n: int) -> np.ndarray:
        """(n, 4, 3) unit-frame strokes laid along ``lines``."""
        return cover_with_strokes(self.lines, n)


# --- Fidelity: how well a sketch draws a mesh (bench/mesh_speed.py and the tests) -------------------


def bezier_points(control_points: np.ndarray, samples: int = 64) -> np.ndarray:
    """(N·samples, 3) points along each cubic Bézier of (N, 4, 3) control points."""
    basis, _ = bezier_basis(torch.linspace(0.0, 1.0, samples, dtype=torch.float64))
    return np.einsum("kj,njc->nkc", basis.numpy(), np.asarray(control_points, dtype=np.float64)).reshape(
        -1, 3
    )


def surface_distance(points: np.ndarray, mesh, candidates: int = 16, chunk: int = 2048) -> np.ndarray:
    """(P,) distance of each point to the mesh surface: exact point-triangle distances
    (trimesh) to the triangles under the ``candidates`` nearest of 200k even surface samples."""
    import trimesh

    samples, faces = trimesh.sample.sample_surface(mesh, 200_000, seed=0)
    samples = torch.as_tensor(samples, dtype=torch.float64)
    points = np.asarray(points, dtype=np.float64)
    out = np.empty(len(points))
    for lo in range(0, len(points), chunk):
        block = points[lo : lo + chunk]
        nearest = torch.cdist(torch.as_tensor(block), samples).topk(candidates, largest=False).indices
        tri = np.asarray(faces)[nearest.numpy()]  # (B, C) face ids
        flat = np.repeat(block, candidates, axis=0)
        closest = trimesh.triangles.closest_point(mesh.triangles[tri.reshape(-1)], flat)
        out[lo : lo + chunk] = np.linalg.norm(closest - flat, axis=1).reshape(-1, candidates).min(1)
    return out


def sketch_precision(control_points: np.ndarray, mesh) -> float:
    """Mean distance of the sketch's curve points to the mesh surface, as a share of the mesh's
    bounding-box diagonal (both in the mesh's coordinates)."""
    diagonal = float(np.linalg.norm(mesh.bounds[1] - mesh.bounds[0]))
    return float(surface_distance(bezier_points(control_points), mesh).mean() / diagonal)


def sketch_recall(
    control_points: np.ndarray,
    mesh,
    camera: CameraSettings | None = None,
    views: Sequence[str] = ("front", "left", "right", "back"),
    tolerance: float = 0.02,
) -> dict[str, float]:
    """Per view, the share of the mesh's silhouette outline (boundary pixels of its projection)
    within ``tolerance`` × the image height of some stroke, seen by Stage I's cameras around the
    mesh's unit frame (as the guidance sees it)."""
    camera = camera or CameraSettings()
    frame = MeshFrame.fit(mesh.vertices)
    unit = frame.unit_mesh(mesh)
    cameras = canonical_cameras(views, camera)
    boundary = outline(projection_mask(unit, cameras))
    curve = torch.as_tensor(frame.to_unit(bezier_points(control_points, 256)))
    uv, depth = cameras.project(curve)
    out = {}
    for view, name in enumerate(cameras.names):
        v, u = np.nonzero(boundary[view])
        pixels = torch.as_tensor(np.stack([u + 0.5, v + 0.5], 1), dtype=torch.float64)
        strokes = uv[view][depth[view] > camera.near]
        if len(pixels) == 0 or len(strokes) == 0:
            out[name] = 0.0
            continue
        near = torch.cat([torch.cdist(p, strokes).amin(1) for p in pixels.split(4096)])
        out[name] = float((near <= tolerance * camera.height).double().mean())
    return out
