"""Weight-free Stage I guidance from a mesh: abstract it into N 3D strokes (3Doodle's task).

The mesh's feature edges (crease angle above a threshold, plus open boundaries) and, per view, its
silhouette edges (between a face turned to the camera and one turned away) are drawn as straight
strokes with the same cameras and rasterizer as the sketch; those images are the targets of an
:class:`ImageTargetGuidance`. No model and no download are involved.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from .cameras import VIEW_NAMES, CameraSettings, canonical_cameras
from .errors import Doodle4DError
from .guidance.targets import ImageTargetGuidance
from .raster import RasterSettings, render
from .settings import Schedule

MESH_SUFFIXES = (".obj", ".ply", ".stl", ".glb", ".gltf", ".off")


def load_mesh(path: str | os.PathLike[str]):
    """Load a triangle mesh with trimesh (scenes are flattened into one mesh)."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise Doodle4DError(f"There is no mesh file at {path}.")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise Doodle4DError(
            f"{path.name} is not a mesh file 4-Doodle reads; use one of {', '.join(MESH_SUFFIXES)}."
        )
    try:
        loaded = trimesh.load(path, force="mesh", process=True)
    except Exception as exc:  # trimesh raises many kinds for a broken file
        raise Doodle4DError(f"The mesh {path.name} cannot be read ({exc}).") from exc
    return _checked(loaded, path.name)


def mesh_from_arrays(vertices: np.ndarray, faces: np.ndarray):
    """A mesh from vertices (V, 3) and triangle faces (F, 3), e.g. taken from a Blender object."""
    import trimesh

    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if vertices.ndim != 2 or vertices.shape[-1] != 3:
        raise Doodle4DError(f"Mesh vertices must have shape (V, 3), not {vertices.shape}.")
    if faces.size == 0:
        raise Doodle4DError("The mesh has no faces; mesh guidance needs a surface.")
    if faces.ndim != 2 or faces.shape[-1] != 3 or faces.min() < 0 or faces.max() >= len(vertices):
        raise Doodle4DError("Mesh faces must be (F, 3) triangles indexing the vertices.")
    return _checked(trimesh.Trimesh(vertices=vertices, faces=faces, process=True), "the mesh")


def _checked(mesh, name: str):
    if not hasattr(mesh, "faces") or len(mesh.faces) == 0:
        raise Doodle4DError(f"{name} has no faces; mesh guidance needs a surface, not points or lines.")
    if not np.isfinite(mesh.vertices).all():
        raise Doodle4DError(f"{name} has NaN or infinite vertex coordinates.")
    return mesh


def normalized(mesh, radius: float = 0.35):
    """A copy centred on its bounding box centre and scaled so its bounding sphere has ``radius``."""
    mesh = mesh.copy()
    lo, hi = mesh.bounds
    mesh.apply_translation(-(lo + hi) / 2)
    extent = float(np.linalg.norm(mesh.vertices, axis=1).max())
    if extent <= 0:
        raise Doodle4DError("The mesh has no extent: all its vertices coincide.")
    mesh.apply_scale(radius / extent)
    return mesh


def feature_edges(mesh, crease_deg: float = 30.0) -> np.ndarray:
    """(E, 2, 3) segments: edges whose faces meet at more than ``crease_deg``, and open boundaries."""
    sharp = mesh.face_adjacency_edges[mesh.face_adjacency_angles > np.radians(crease_deg)]
    counts = np.bincount(mesh.edges_unique_inverse, minlength=len(mesh.edges_unique))
    boundary = mesh.edges_unique[counts == 1]
    edges = np.concatenate([sharp, boundary]).reshape(-1, 2)
    return mesh.vertices[edges]


def silhouette_edges(mesh, eye: np.ndarray) -> np.ndarray:
    """(E, 2, 3) segments between a face that faces ``eye`` and one that faces away (perspective)."""
    centres = mesh.triangles_center
    facing = np.einsum("fi,fi->f", mesh.face_normals, centres - eye[None]) < 0  # (F,)
    pairs = mesh.face_adjacency
    flips = facing[pairs[:, 0]] != facing[pairs[:, 1]]
    return mesh.vertices[mesh.face_adjacency_edges[flips]]


def segments_as_strokes(segments: np.ndarray) -> np.ndarray:
    """Straight cubic Béziers along segments: control points at 0, ⅓, ⅔, 1. (E, 4, 3)."""
    a, b = segments[:, 0], segments[:, 1]
    return np.stack([a, a + (b - a) / 3, a + 2 * (b - a) / 3, b], axis=1)


def edge_strokes(mesh, views: Sequence[str], camera: CameraSettings, crease_deg: float = 30.0):
    """Per view: the strokes of the feature edges plus that view's silhouette. view → (E, 4, 3)."""
    cameras = canonical_cameras(views, camera)
    features = feature_edges(mesh, crease_deg)
    strokes = {}
    for name, eye in zip(cameras.names, cameras.eye.double().numpy(), strict=True):
        segments = np.concatenate([features, silhouette_edges(mesh, eye)])
        strokes[name] = segments_as_strokes(segments)
    return strokes


class MeshGuidance(ImageTargetGuidance):
    """Targets: the mesh's edge drawing from every canonical view (the top view included, since
    Stage I may ask for it), rendered with the sketch's own cameras and rasterizer."""

    def __init__(
        self,
        mesh,
        camera: CameraSettings,
        raster: RasterSettings,
        *,
        fit_radius: float = 0.35,
        crease_deg: float = 30.0,
        views: Sequence[str] = VIEW_NAMES,
        levels: int = 5,
        blur: Schedule | None = None,
    ) -> None:
        self.mesh = normalized(mesh, fit_radius)
        strokes = edge_strokes(self.mesh, views, camera, crease_deg)
        targets = {}
        for name, view_strokes in strokes.items():
            if len(view_strokes) == 0:
                raise Doodle4DError("The mesh has no feature or silhouette edges to draw.")
            cams = canonical_cameras([name], camera)
            image = render(torch.tensor(view_strokes, dtype=torch.float32), cams, raster).image[0]
            targets[name] = image.detach()
        super().__init__(targets, levels=levels, blur=blur)
