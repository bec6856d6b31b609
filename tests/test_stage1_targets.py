"""Stage I with weight-free guidance: image targets and mesh edges.

The two slow tests are the Stage I issue's "must show" results: 16 known 3D strokes recovered in
3D from their four views, starting from the paper's random init, and a cube abstracted into
strokes along its edges.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from doodle4d.core.config.settings import MeshSettings, ReseedSettings, Schedule, Stage1Settings
from doodle4d.core.errors import Doodle4DError
from doodle4d.core.geometry.cameras import CameraSettings, canonical_cameras
from doodle4d.core.geometry.initialization import InitSettings
from doodle4d.core.guidance.mesh import MeshGuidance
from doodle4d.core.guidance.targets import ImageTargetGuidance
from doodle4d.core.mesh.lines import feature_edges
from doodle4d.core.mesh.loading import load_mesh, mesh_from_arrays
from doodle4d.core.optim.stage1 import run_stage1
from doodle4d.core.render.raster import RasterSettings, render

VIEWS5 = ["front", "left", "right", "back", "top"]


def bezier_samples(points: np.ndarray, k: int = 64) -> np.ndarray:
    """(N, k, 3) points along each cubic Bézier of (N, 4, 3) control points."""
    t = np.linspace(0, 1, k)[:, None]
    basis = np.concatenate([(1 - t) ** 3, 3 * t * (1 - t) ** 2, 3 * t**2 * (1 - t), t**3], axis=1)
    return np.einsum("kj,njc->nkc", basis, np.asarray(points, dtype=np.float64))


def curve_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) symmetric mean closest-point distance between curves sampled as (N, k, 3), (M, k, 3);
    it does not depend on how the control points are spaced along a curve."""
    d = np.linalg.norm(a[:, None, :, None] - b[None, :, None, :], axis=-1)  # (N, M, k, k)
    return 0.5 * (d.min(-1).mean(-1) + d.min(-2).mean(-1))


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)
    return 0.5 * float(d.min(1).mean() + d.min(0).mean())


def sphere_arcs(n: int = 16, radius: float = 0.35, length: float = 0.15) -> torch.Tensor:
    """(n, 4, 3) arcs of a sphere through Fibonacci points, in random tangent directions."""
    i = torch.arange(n, dtype=torch.float64) + 0.5
    phi, theta = torch.acos(1 - 2 * i / n), math.pi * (1 + 5**0.5) * i
    mid = torch.stack([theta.cos() * phi.sin(), theta.sin() * phi.sin(), phi.cos()], -1)
    a = torch.randn(n, 3, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    tangent = a - (a * mid).sum(-1, keepdim=True) * mid
    tangent = tangent / tangent.norm(dim=-1, keepdim=True)
    angle = torch.tensor([-1.5, -0.5, 0.5, 1.5], dtype=torch.float64) * length / 3 / radius
    arcs = angle.cos()[None, :, None] * mid[:, None] + angle.sin()[None, :, None] * tangent[:, None]
    return (radius * arcs).float()


# --- ImageTargetGuidance --------------------------------------------------------------------------


def _targets(size: int = 32) -> tuple[dict[str, torch.Tensor], list[str]]:
    cams = canonical_cameras(VIEWS5[:4], CameraSettings(width=size, height=size))
    images = render(sphere_arcs(), cams, RasterSettings.from_sigma(10, 512)).image
    return {v: images[i] for i, v in enumerate(cams.names)}, cams.names


def test_image_target_identical_images_give_zero_loss():
    targets, views = _targets()
    guidance = ImageTargetGuidance(targets)
    images = torch.stack([targets[v] for v in views])[:, None].expand(-1, 3, -1, -1)
    for step in (0, 50, 99):
        out = guidance(images, views, step=step, total=100)
        assert float(out.loss) == pytest.approx(0.0, abs=1e-10)
        assert out.terms["image"] == pytest.approx(0.0, abs=1e-10)


def test_image_target_missing_view_raises():
    targets, _ = _targets()
    guidance = ImageTargetGuidance({"front": targets["front"]})
    with pytest.raises(Doodle4DError, match="top"):
        guidance(torch.ones(2, 3, 32, 32), ["front", "top"], step=0, total=10)
    with pytest.raises(Doodle4DError):
        ImageTargetGuidance({})


def test_image_target_gradient_reaches_images_and_strokes():
    targets, views = _targets()
    guidance = ImageTargetGuidance(targets)
    blank = torch.ones(len(views), 3, 32, 32, requires_grad=True)
    guidance(blank, views, step=0, total=10).loss.backward()
    assert blank.grad is not None and torch.isfinite(blank.grad).all()
    assert blank.grad.abs().sum() > 0
    # Through the rasterizer to the control points, too.
    points = (sphere_arcs() * 0.9).requires_grad_()
    cams = canonical_cameras(views, CameraSettings(width=32, height=32))
    images = render(points, cams, RasterSettings.from_sigma(10, 512)).rgb()
    guidance(images, views, step=5, total=10).loss.backward()
    assert torch.isfinite(points.grad).all() and points.grad.abs().sum() > 0


# --- Mesh loading ---------------------------------------------------------------------------------


def test_load_mesh_errors(tmp_path):
    with pytest.raises(Doodle4DError, match="no mesh file"):
        load_mesh(tmp_path / "missing.obj")
    text = tmp_path / "notes.txt"
    text.write_text("not a mesh")
    with pytest.raises(Doodle4DError, match="not a mesh file"):
        load_mesh(text)
    with pytest.raises(Doodle4DError, match="no faces"):
        mesh_from_arrays(np.zeros((3, 3)), np.zeros((0, 3), dtype=np.int64))


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".stl"])
def test_load_mesh_reads_written_files(tmp_path, suffix):
    import trimesh

    path = tmp_path / f"box{suffix}"
    trimesh.creation.box().export(path)
    mesh = load_mesh(path)
    assert len(mesh.faces) == 12
    assert np.allclose(mesh.bounds, [[-0.5] * 3, [0.5] * 3])


# --- The two results ----------------------------------------------------------------------


@pytest.mark.slow
def test_stage1_recovers_known_strokes_in_3d():
    """16 arcs on a sphere, seen from the four side views, recovered from the random init."""
    camera = CameraSettings(width=96, height=96)
    raster = RasterSettings.from_sigma(10, 512)
    known = sphere_arcs()
    cams = canonical_cameras(VIEWS5, camera)
    images = render(known, cams, raster).image
    guidance = ImageTargetGuidance({v: images[i] for i, v in enumerate(VIEWS5)}, blur=Schedule(0.2, 0.0))
    settings = abstraction_settings(camera, raster, 16)
    result = run_stage1(guidance, settings, seed=1)
    from scipy.optimize import linear_sum_assignment

    d = curve_distances(bezier_samples(result.control_points), bezier_samples(known.numpy()))
    rows, cols = linear_sum_assignment(d)
    flat = known.reshape(-1, 3).numpy()
    size = float(np.linalg.norm(flat.max(0) - flat.min(0)))
    assert d[rows, cols].mean() / size < 0.02


def abstraction_settings(
    camera: CameraSettings, raster: RasterSettings, strokes: int, iterations: int = 2000
) -> Stage1Settings:
    """``iterations`` of the paper's random init, no geometric term, reseeding every 100."""
    return Stage1Settings(
        iterations=iterations,
        lr=5e-3,
        lambda_geometric=0.0,
        camera=camera,
        raster=raster,
        init=InitSettings(num_strokes=strokes),
        reseed=ReseedSettings(every=100),
    )


def octahedron():
    import trimesh

    corners = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    return trimesh.convex.convex_hull(corners)


@pytest.mark.parametrize("primitive", ["cube", "octahedron"])
@pytest.mark.slow
def test_stage1_abstracts_a_mesh_into_its_edges(primitive):
    """12 strokes for the 12 edges of a cube, and of an octahedron, from the paper's random init
    (not the mesh path's line init), so with a coarse-to-fine blur from 20 % of the height."""
    import trimesh

    mesh = trimesh.creation.box() if primitive == "cube" else octahedron()
    assert len(feature_edges(mesh)) == 12
    camera = CameraSettings(width=96, height=96)
    raster = RasterSettings.from_sigma(10, 512)
    guidance = MeshGuidance(mesh, camera, raster, MeshSettings(blur=Schedule(0.2, 0.0)))
    # 1000 iterations: chamfer / diagonal 0.011 (cube) and 0.009 (octahedron), 0.008 and 0.011 at 2000
    settings = abstraction_settings(camera, raster, 12, iterations=1000)
    result = run_stage1(guidance, settings, seed=1)
    mesh = guidance.mesh
    edges = feature_edges(mesh)
    t = np.linspace(0, 1, 50)[:, None]
    edge_points = (edges[:, 0][:, None] * (1 - t) + edges[:, 1][:, None] * t).reshape(-1, 3)
    stroke_points = bezier_samples(result.control_points, 50).reshape(-1, 3)
    diagonal = float(np.linalg.norm(mesh.bounds[1] - mesh.bounds[0]))
    assert chamfer(stroke_points, edge_points) / diagonal < 0.03
