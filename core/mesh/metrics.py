"""How closely a sketch follows a mesh: precision (how near the strokes lie to the surface, as a
fraction of the bounding-box diagonal) and recall (how much of the mesh's lines some stroke
passes), on points sampled along the cubic Béziers.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from ..geometry.cameras import CameraSettings, canonical_cameras
from ..geometry.unit_frame import MeshFrame
from ..render.raster import bezier_basis
from .lines import outline, projection_mask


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
