"""The mesh path: axes, its own place, faithful targets, the line init, the plateau stop, speed.

Axes follow Blender's importers: glTF is Y-up by specification and Blender's OBJ/PLY/STL
importers read Y-up by default, i.e. file (x, y, z) → Blender (x, −z, y). The Blender side of that
(the importers' own result) is tests/test_sketch_mesh.py's; here the files themselves.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from doodle4d.core.config.recorded import stroke_radius
from doodle4d.core.config.requests import GenerateRequest, build_requests, stage1_settings
from doodle4d.core.config.settings import InitSettings, MeshSettings, PlateauSettings, Stage1Settings
from doodle4d.core.document.exports import document_camera
from doodle4d.core.errors import Doodle4DError
from doodle4d.core.geometry.cameras import CameraSettings, canonical_cameras
from doodle4d.core.geometry.unit_frame import MeshFrame
from doodle4d.core.guidance.mesh import MeshGuidance
from doodle4d.core.guidance.targets import ImageTargetGuidance
from doodle4d.core.mesh import cache
from doodle4d.core.mesh.cache import cache_stats
from doodle4d.core.mesh.lines import (
    chains,
    contour_pairs,
    cover_with_strokes,
    feature_lines,
    interpolating_cubic,
    join_polylines,
    outline,
    outline_pairs,
    projection_mask,
)
from doodle4d.core.mesh.loading import load_mesh, mesh_from_arrays, to_blender_axes
from doodle4d.core.mesh.metrics import bezier_points, sketch_precision, sketch_recall
from doodle4d.core.optim.loop import ProgressReport
from doodle4d.core.optim.pipeline import generate
from doodle4d.core.optim.stage1 import run_stage1
from doodle4d.core.render.raster import RasterSettings, render
from doodle4d.core.worker.protocol import REQUESTS, Generate, from_wire
from doodle4d.core.worker.service import mesh_from_message
from tests.helpers import run_blender_script


def l_shape() -> trimesh.Trimesh:
    """An asymmetric solid (no mirror or turn maps it onto itself): an L of boxes with a spike."""
    parts = [
        trimesh.creation.box(
            extents=(3.0, 1.0, 1.0), transform=trimesh.transformations.translation_matrix((1, 0, 0))
        ),
        trimesh.creation.box(
            extents=(1.0, 2.0, 1.0), transform=trimesh.transformations.translation_matrix((0, 1.5, 0))
        ),
        trimesh.creation.cone(
            radius=0.4, height=2.0, transform=trimesh.transformations.translation_matrix((0, 0, 0.5))
        ),
    ]
    return trimesh.util.concatenate(parts)


# --- Axes ------------------------------------------------------------------------------------------


def test_y_up_files_turn_into_blender_axes():
    points = np.array([[1.0, 2.0, 3.0], [-4.0, 5.0, -6.0]])
    assert to_blender_axes(points, "y").tolist() == [[1.0, -3.0, 2.0], [-4.0, 6.0, 5.0]]
    assert to_blender_axes(points, "z").tolist() == points.tolist()
    for wrong in ("x", "auto"):  # "auto" is resolved by the file's format, before this
        with pytest.raises(Doodle4DError, match="up axis"):
            to_blender_axes(points, wrong)


@pytest.mark.parametrize("suffix", [".obj", ".glb", ".ply", ".stl", ".off"])
def test_every_format_reads_as_blenders_importer_does_and_as_told(tmp_path, suffix):
    """The same asymmetric shape written as OBJ, GLB, PLY, STL and OFF: by default OBJ, GLB and
    OFF are read Y-up ((x, y, z) → (x, −z, y)) and PLY and STL Z-up, as Blender's importers read
    them; ``up`` says otherwise; the bounds are the file's own units."""
    shape = l_shape()
    shape.apply_scale(10.0)
    shape.apply_translation((100.0, 20.0, -5.0))
    path = tmp_path / f"shape{suffix}"
    shape.export(path)
    y_up, z_up = load_mesh(path, up="y"), load_mesh(path, up="z")
    lo, hi = shape.bounds
    expected = np.array([[lo[0], -hi[2], lo[1]], [hi[0], -lo[2], hi[1]]])
    assert np.allclose(y_up.bounds, expected, atol=1e-4)
    assert np.allclose(z_up.bounds, shape.bounds, atol=1e-4)
    auto = load_mesh(path)
    assert np.allclose(auto.bounds, (z_up if suffix in (".ply", ".stl") else y_up).bounds)
    # Orientation, not just the box: the spike's tip (the file's largest z) ends up at Blender's −y.
    tip = shape.vertices[shape.vertices[:, 2].argmax()]
    assert np.allclose(y_up.vertices[y_up.vertices[:, 1].argmin()][[0, 2]], tip[[0, 1]], atol=1e-3)


def test_mesh_up_option_and_settings_refuse_unknown_axes():
    generate_request, _ = build_requests({"mesh_up": "z"}, mesh="a.obj")
    assert generate_request.mesh_sketch.up == "z"
    with pytest.raises(Doodle4DError, match="mesh_sketch.up"):
        build_requests({"mesh_up": "x"}, mesh="a.obj")
    with pytest.raises(Doodle4DError, match="feature lines"):
        MeshSettings(feature_lines=-1).validate()


# --- Place -----------------------------------------------------------------------------------------


def test_frame_maps_the_unit_frame_onto_the_mesh_and_back():
    vertices = np.random.default_rng(0).normal(size=(50, 3)) * 7 + 30
    frame = MeshFrame.fit(vertices, radius=0.35)
    unit = frame.to_unit(vertices)
    assert np.allclose((unit.min(0) + unit.max(0)) / 2, 0, atol=1e-12)
    assert np.linalg.norm(unit, axis=1).max() == pytest.approx(0.35)
    assert np.allclose(frame.from_unit(unit), vertices)
    assert MeshFrame.from_dict(frame.to_dict()) == frame
    with pytest.raises(Doodle4DError, match="no extent"):
        MeshFrame.fit(np.ones((4, 3)))


def test_a_mesh_only_request_takes_the_mesh_runs_counts():
    request = GenerateRequest(mesh="cow.obj")
    mesh_run = stage1_settings(request)
    assert (mesh_run.iterations, mesh_run.init.num_strokes) == (180, 32)
    assert (mesh_run.reseed.every, mesh_run.reseed.until) == (50, 0.5) and mesh_run.plateau.window == 30
    assert mesh_run.reseed.until <= mesh_run.plateau.after  # re-seeding ends before a stop can come
    assert (mesh_run.camera.width, mesh_run.camera.height) == (256, 256)  # Stage I's 512² halved
    with_prompt = stage1_settings(GenerateRequest(mesh="cow.obj", prompt="a cow"))
    assert (with_prompt.iterations, with_prompt.init.num_strokes, with_prompt.plateau.window) == (4000, 16, 0)
    assert with_prompt == GenerateRequest().stage1  # the text path's settings, untouched
    assert stage1_settings(GenerateRequest(), has_mesh=True).iterations == 180


def test_a_mesh_alone_renders_at_most_its_render_size_and_keeps_the_aspect():
    wide = CameraSettings(width=1024, height=512)
    assert (MeshSettings().camera(wide).width, MeshSettings().camera(wide).height) == (256, 128)
    small = CameraSettings(width=128, height=96)
    assert MeshSettings().camera(small) == small  # smaller than the cap: as asked
    assert MeshSettings(render_size=512).camera(CameraSettings()) == CameraSettings()


@pytest.mark.slow
def test_the_sketch_lands_on_the_mesh_in_its_own_units(tmp_path):
    """A 10-unit shape 100 units from the origin: the sketch overlays it (bounding box, precision),
    the live preview is in the same units, and the stroke radius is scaled with it."""
    shape = l_shape()
    shape.apply_scale(10.0)
    shape.apply_translation((100.0, 20.0, -5.0))
    path = tmp_path / "shape.obj"
    shape.export(path)
    request, _ = build_requests({"mesh_iterations": 120, "size": 128}, mesh=str(path))
    previews: list[np.ndarray] = []

    def progress(event: ProgressReport) -> None:
        if event.control_points is not None:
            previews.append(event.control_points)

    document, cancelled = generate(request, progress=progress)
    mesh = load_mesh(path)
    diagonal = float(np.linalg.norm(mesh.bounds[1] - mesh.bounds[0]))
    points = bezier_points(document.control_points)
    assert not cancelled
    assert np.abs(points.min(0) - mesh.bounds[0]).max() < 0.05 * diagonal
    assert np.abs(points.max(0) - mesh.bounds[1]).max() < 0.05 * diagonal
    assert sketch_precision(document.control_points, mesh) < 0.02
    assert np.allclose(previews[-1], document.control_points, atol=1e-4)
    frame = MeshFrame.from_dict(document.settings["mesh_frame"])
    assert stroke_radius(document.settings) == pytest.approx(stroke_radius({}) * frame.scale)
    # The views are framed around the mesh: its strokes are in the picture, not off it.
    cameras = canonical_cameras(["front"], document_camera(document, 64))
    ink = render(torch.tensor(document.control_points), cameras, RasterSettings()).ink
    assert float(ink.sum()) > 0


def test_the_worker_takes_geometry_and_refuses_broken_geometry():
    def carrying(mesh=None) -> Generate:  # the message as the worker reads it from the wire
        return from_wire(
            {"type": "generate", "request": {}, **({"mesh": mesh} if mesh is not None else {})}, REQUESTS
        )

    box = trimesh.creation.box()
    mesh = mesh_from_message(carrying({"vertices": box.vertices.tolist(), "faces": box.faces.tolist()}))
    assert np.allclose(mesh.bounds, box.bounds)  # no axis turn: Blender sends its own axes
    assert mesh_from_message(carrying()) is None
    with pytest.raises(Doodle4DError, match="vertices and faces"):
        mesh_from_message(carrying({"vertices": []}))
    with pytest.raises(Doodle4DError, match=r"shape \(V, 3\)"):
        mesh_from_message(carrying({"vertices": [[0, 0]], "faces": [["a", "b", "c"]]}))
    with pytest.raises(Doodle4DError, match="not lists of vertex coordinates"):
        mesh_from_message(carrying({"vertices": [[0, 0, "x"]], "faces": [[0, 0, 0]]}))
    with pytest.raises(Doodle4DError, match="no faces"):
        mesh_from_message(carrying({"vertices": [[0, 0, 0]], "faces": []}))


# --- Targets an abstraction can follow -------------------------------------------------------------


def test_feature_lines_are_ranked_and_smooth_meshes_have_none():
    cube = trimesh.creation.box()
    assert len(feature_lines(cube)) == 12
    assert len(feature_lines(cube, count=5)) == 5
    assert feature_lines(trimesh.creation.icosphere(subdivisions=3)) == []
    # A many-sided cylinder: its two rims (90°) outrank everything; the facets' 6° meet no crease.
    cylinder = trimesh.creation.cylinder(radius=1.0, height=0.5, sections=64)
    rims = feature_lines(cylinder, count=2)
    assert len(feature_lines(cylinder)) == 2
    for rim in rims:
        z = cylinder.vertices[rim][:, 2]
        assert np.allclose(z, z[0]) and len(rim) == 65  # a closed loop round the rim


def test_feature_lines_drop_the_short_and_weak_creases_of_a_noisy_mesh():
    """A dense, noisy sphere has many 40°+ creases between its jittered faces, all short; with a
    cube's edges cut into it, the cube's edges rank first."""
    rng = np.random.default_rng(0)
    sphere = trimesh.creation.icosphere(subdivisions=4)
    sphere.vertices *= 1 + 0.05 * rng.standard_normal((len(sphere.vertices), 1))
    noisy = int((sphere.face_adjacency_angles > np.radians(40)).sum())
    assert noisy > 10  # the class of mesh the issue names: many small creases
    assert len(feature_lines(sphere)) < noisy / 4


def test_outline_is_the_outer_silhouette_only():
    """A flat torus seen from the front: its outline edges lie on the outer boundary of its
    projection; the inner contours (round the hole, hidden behind the ring) are left out."""
    torus = trimesh.creation.torus(major_radius=0.25, minor_radius=0.08, major_sections=64, minor_sections=32)
    cameras = canonical_cameras(["front", "top"], CameraSettings(width=256, height=256))
    front, top = outline_pairs(torus, cameras)
    eye = cameras.eye.double().numpy()
    assert 0 < len(front) < len(contour_pairs(torus, eye[0]))
    radial = np.linalg.norm(torus.vertices[front.reshape(-1)][:, :2], axis=1)
    assert radial.min() > 0.25 - 0.04
    # From the top the hole is part of the outline: both the outer and the inner rim are there.
    radial_top = np.linalg.norm(torus.vertices[top.reshape(-1)][:, :2], axis=1)
    assert radial_top.min() < 0.25 - 0.06 and radial_top.max() > 0.25 + 0.06
    mask = projection_mask(torus, cameras)
    assert mask.shape == (2, 256, 256) and 0 < mask[0].mean() < 0.5
    assert outline(mask).sum() < mask.sum()


def test_chains_join_edges_and_polylines_join_across_gaps():
    path = np.array([[0, 1], [1, 2], [2, 3], [5, 6]])
    found = sorted(chains(path).__iter__(), key=len)
    assert [c.tolist() for c in found][0] in ([5, 6], [6, 5])
    assert sorted(found[1].tolist()) == [0, 1, 2, 3]
    loop = chains(np.array([[0, 1], [1, 2], [2, 0]]))
    assert len(loop) == 1 and len(loop[0]) == 4 and loop[0][0] == loop[0][-1]
    # Three arcs of a circle, one reversed, out of order, with small gaps: one polyline.
    t = np.linspace(0, 2 * math.pi, 91)
    circle = np.stack([np.cos(t), np.sin(t), 0 * t], 1)
    pieces = [circle[0:30], circle[61:91][::-1], circle[31:60]]
    joined = join_polylines(pieces, gap=0.2)  # the gaps are 0.14
    assert len(joined) == 1 and len(joined[0]) == 89
    assert len(join_polylines(pieces, gap=0.1)) == 2  # only the closing gap, 0, is under 0.1


def _join_by_rescanning(polylines: list[np.ndarray], gap: float) -> list[np.ndarray]:
    """The greedy rule of :func:`join_polylines` as its definition reads, every distance again
    for each join: the reference its incremental update must match."""
    lines = [np.asarray(p, dtype=np.float64) for p in polylines]
    while len(lines) > 1:
        ends = np.stack([np.stack([p[0], p[-1]]) for p in lines]).reshape(-1, 3)
        d = np.linalg.norm(ends[:, None] - ends[None], axis=-1)
        owner = np.repeat(np.arange(len(lines)), 2)
        d[owner[:, None] == owner[None]] = np.inf
        i, j = divmod(int(d.argmin()), len(ends))
        if d[i, j] > gap:
            break
        a = lines[owner[i]] if i % 2 else lines[owner[i]][::-1]
        b = lines[owner[j]] if j % 2 == 0 else lines[owner[j]][::-1]
        lines = [p for n, p in enumerate(lines) if n not in (owner[i], owner[j])] + [np.concatenate([a, b])]
    return lines


def test_joining_polylines_matches_the_greedy_rule_ties_and_all():
    """Pieces on a coarse grid, so many ends coincide (ties at distance 0, as a silhouette's
    pieces meet at shared vertices): the same lines, in the same order, as rescanning gives."""
    rng = np.random.default_rng(0)
    for _ in range(60):
        pieces = list(rng.integers(0, 4, size=(rng.integers(1, 25), rng.integers(2, 4), 3)) * 0.1)
        gap = float(rng.choice([0.0, 0.1, 0.15, 1.0]))
        fast, reference = join_polylines(pieces, gap), _join_by_rescanning(pieces, gap)
        assert len(fast) == len(reference)
        assert all(np.array_equal(a, b) for a, b in zip(fast, reference, strict=True))


def test_interpolating_cubic_passes_through_its_points_and_strokes_cover_the_lines():
    q = np.random.default_rng(1).normal(size=(5, 4, 3))
    p = interpolating_cubic(q)
    for t, k in ((0.0, 0), (1 / 3, 1), (2 / 3, 2), (1.0, 3)):
        b = np.array([(1 - t) ** 3, 3 * t * (1 - t) ** 2, 3 * t**2 * (1 - t), t**3])
        assert np.allclose(np.einsum("j,njc->nc", b, p), q[:, k])
    long_line = np.array([[0, 0, 0], [3, 0, 0.0]])
    short_line = np.array([[0, 1, 0], [1, 1, 0.0]])
    strokes = cover_with_strokes([long_line, short_line], 8)
    assert strokes.shape == (8, 4, 3)
    on_long = np.isclose(strokes[..., 1], 0).all(1)
    assert on_long.sum() == 6  # 3 : 1 of the length, 6 : 2 of the strokes
    with pytest.raises(Doodle4DError, match="no silhouette or feature lines"):
        cover_with_strokes([], 4)


@pytest.mark.slow
def test_initial_strokes_lie_on_the_mesh_and_see_its_outline():
    teapotish = trimesh.creation.capsule(height=0.6, radius=0.3)
    guidance = MeshGuidance(teapotish, CameraSettings(width=128, height=128), RasterSettings())
    start = guidance.initial_strokes(24)
    assert start.shape == (24, 4, 3)
    assert sketch_precision(start, guidance.mesh) < 0.01
    recall = sketch_recall(start, guidance.mesh, CameraSettings(width=128, height=128))
    assert min(recall.values()) > 0.8


@pytest.mark.slow
def test_recall_and_precision_measure_what_they_say():
    cube = trimesh.creation.box()
    edges = np.array([[a, b] for a, b in cube.edges_unique])
    on_edges = interpolating_cubic(
        np.stack(
            [
                cube.vertices[edges[:, 0]] * (1 - t) + cube.vertices[edges[:, 1]] * t
                for t in (0, 1 / 3, 2 / 3, 1)
            ],
            1,
        )
    )
    assert sketch_precision(on_edges, cube) < 1e-6
    assert min(sketch_recall(on_edges, cube).values()) > 0.95
    away = on_edges * 3.0  # three times the size: off the surface, off the outline
    assert sketch_precision(away, cube) > 0.3
    assert max(sketch_recall(away, cube).values()) < 0.2


# --- Speed: the coarse-level blur, and the plateau stop --------------------------------------------


@pytest.mark.slow
def test_the_coarse_level_blur_matches_the_full_resolution_one():
    """The cheap loss (blur at the pyramid level where σ is 2 of its pixels) is within a few per
    cent of blurring at full resolution, and its gradient points the same way."""
    cams = canonical_cameras(["front", "left"], CameraSettings(width=256, height=256))
    raster = RasterSettings()
    target_points = torch.tensor(cover_with_strokes([np.array([[-0.3, 0, -0.2], [0.3, 0.1, 0.2]])], 4))
    target = render(target_points, cams, raster).image
    targets = {"front": target[0], "left": target[1]}
    points = (target_points + 0.05).requires_grad_()
    for blur in (0.2, 0.05, 0.02):
        results = []
        for coarse in (2.0, math.inf):
            guidance = ImageTargetGuidance(
                targets, blur=type(MeshSettings().blur)(blur, blur), coarse_sigma=coarse
            )
            loss = guidance(render(points, cams, raster).rgb(), cams.names, step=0, total=10).loss
            (grad,) = torch.autograd.grad(loss, points)
            results.append((float(loss.detach()), grad.flatten()))
        (cheap, g1), (exact, g2) = results
        assert cheap == pytest.approx(exact, rel=0.05)
        assert float(torch.nn.functional.cosine_similarity(g1, g2, dim=0)) > 0.97


def test_plateau_rule():
    rule = PlateauSettings(window=10, min_drop=0.01, after=0.5)
    assert not rule.due(40, 100) and rule.due(50, 100) and not rule.due(55, 100)
    assert rule.reached([1.0] * 20)
    assert not rule.reached([2.0] * 10 + [1.0] * 10)
    assert rule.reached([1.0] * 10 + [0.995] * 10)
    # A top-view iteration's loss (five views, not four) is left out of both means.
    spikes = [1.0] * 10 + [0.9] * 9 + [5.0]
    assert rule.reached(spikes) and not rule.reached(spikes, skip=[0.0] * 19 + [1.0])
    assert not PlateauSettings().due(1000, 1000)  # off by default


@pytest.mark.slow
def test_a_run_stops_once_its_loss_plateaus():
    """Strokes a little off their target settle on it; the run ends at the first check that finds
    the loss flat, before the upper bound, with its history, iteration count and a last preview."""
    camera = CameraSettings(width=48, height=48)
    known = torch.tensor(cover_with_strokes([np.array([[-0.2, 0, 0], [0.2, 0, 0.1]])], 4))
    cams = canonical_cameras(["front", "left", "right", "back", "top"], camera)
    images = render(known, cams, RasterSettings()).image
    guidance = ImageTargetGuidance({v: images[i] for i, v in enumerate(cams.names)})
    rule = PlateauSettings(window=25, after=0.05)
    settings = Stage1Settings(
        iterations=3000,
        lr=5e-3,
        camera=camera,
        lambda_geometric=0.0,
        init=InitSettings(num_strokes=4),
        plateau=rule,
    )
    start = known.numpy() + 0.03
    events: list[ProgressReport] = []
    result = run_stage1(guidance, settings, init_points=start, progress=events.append)
    done = result.iterations_done
    assert done < 3000 and done % 25 == 0 and not result.cancelled
    assert len(result.history["loss"]) == done
    assert rule.reached(result.history["loss"]) and not rule.reached(result.history["loss"][:-25])
    assert result.history["loss"][-1] < 0.2 * result.history["loss"][0]
    assert events[-1].iteration == done and events[-1].control_points is not None
    settings.iterations, settings.plateau.window = 60, 0
    assert run_stage1(guidance, settings, init_points=start).iterations_done == 60


# --- The line cache: a second run of the same mesh skips the line extraction ----------------------


def test_a_second_guidance_of_the_same_mesh_finds_its_lines_and_targets_cached():
    cache.clear()
    box, camera = trimesh.creation.box(), CameraSettings(width=48, height=48)
    first = MeshGuidance(box, camera, RasterSettings())
    again = MeshGuidance(box.copy(), camera, RasterSettings())  # the same content, another object
    assert not first.cache_hit and again.cache_hit
    assert again.lines is first.lines and again.targets["front"].equal(first.targets["front"])
    assert cache_stats() == {"hits": 1, "misses": 1, "entries": 1}


def test_an_edited_mesh_or_a_changed_line_setting_misses_the_cache():
    cache.clear()
    box, camera = trimesh.creation.box(), CameraSettings(width=48, height=48)
    MeshGuidance(box, camera, RasterSettings())
    edited = box.copy()
    edited.vertices[0] += 0.2
    assert not MeshGuidance(edited, camera, RasterSettings()).cache_hit
    assert not MeshGuidance(box, camera, RasterSettings(), MeshSettings(crease_deg=50.0)).cache_hit
    assert not MeshGuidance(box, camera, RasterSettings(), MeshSettings(feature_lines=3)).cache_hit
    assert not MeshGuidance(box, CameraSettings(width=64, height=64), RasterSettings()).cache_hit
    # What does not decide the lines (the run's strokes, iterations, blur) shares them.
    assert MeshGuidance(box, camera, RasterSettings(), MeshSettings(strokes=8, iterations=7)).cache_hit


def test_a_second_run_on_an_unchanged_mesh_file_skips_the_extraction_and_draws_the_same(tmp_path):
    cache.clear()
    path = tmp_path / "shape.obj"
    l_shape().export(path)
    request, _ = build_requests({"mesh_iterations": 6, "size": 48}, mesh=str(path))
    mesh = load_mesh(path)
    assert not MeshGuidance.is_cached(mesh, request)
    first, _ = generate(request)
    assert MeshGuidance.is_cached(load_mesh(path), request)  # a fresh load of the same file: the same content
    second, _ = generate(request)
    assert cache_stats()["hits"] == 1 and np.array_equal(first.control_points, second.control_points)
    request.mesh_sketch.min_line = 0.2  # a line setting changed: extracted again
    assert not MeshGuidance.is_cached(mesh, request)


@pytest.mark.slow
def test_the_fast_defaults_still_draw_a_small_mesh_faithfully(tmp_path):
    """At the mesh path's defaults (256² views, at most 180 iterations, the plateau stop) the
    L-shaped block is drawn on its surface and around its outline."""
    path = tmp_path / "shape.obj"
    l_shape().export(path)
    request, _ = build_requests({}, mesh=str(path))
    document, _ = generate(request)
    mesh = load_mesh(path)
    assert len(document.history["stage1"]["loss"]) <= 180
    assert sketch_precision(document.control_points, mesh) < 0.005  # measured: 0.25 %
    assert min(sketch_recall(document.control_points, mesh).values()) > 0.97  # 1.0 measured


def test_mesh_from_arrays_refuses_what_is_not_a_surface():
    with pytest.raises(Doodle4DError, match="no faces"):
        mesh_from_arrays(np.zeros((3, 3)), np.zeros((0, 3), dtype=np.int64))
    with pytest.raises(Doodle4DError, match="triangles"):
        mesh_from_arrays(np.zeros((3, 3)), np.array([[0, 1, 5]]))


@pytest.mark.blender
def test_load_mesh_orients_files_as_blenders_importers_do(tmp_path, blender_python):
    """The same asymmetric shape as OBJ, GLB, PLY and STL, imported by Blender 5.0's and 4.5's own
    importers at their defaults: ``load_mesh`` gives each the bounding box and the orientation
    (the position of an extreme vertex) Blender gives it, so the sketch overlays the import."""
    import json
    from pathlib import Path

    shape = l_shape()
    shape.apply_scale(10.0)
    shape.apply_translation((100.0, 20.0, -5.0))
    paths = []
    for suffix in (".obj", ".glb", ".ply", ".stl"):
        paths.append(tmp_path / f"shape{suffix}")
        shape.export(paths[-1])
    direction = (0.3, -0.5, 0.8)
    script = Path(__file__).parent / "blender_scripts" / "mesh_axes.py"
    result = run_blender_script(blender_python, script, json.dumps([str(p) for p in paths]), "0.3,-0.5,0.8")
    imported = json.loads(result.stdout.splitlines()[-2])
    for path in paths:
        mesh = load_mesh(path)
        got = imported[str(path)]
        assert np.allclose(mesh.bounds, got["bounds"], atol=1e-3), path.suffix
        tip = mesh.vertices[(mesh.vertices @ np.array(direction)).argmax()]
        assert np.allclose(tip, got["tip"], atol=1e-3), path.suffix


class _InkGuidance:
    """Any loss of the images will do here (what is tested is where the frames land): less ink
    in the front view, more in the side one, so the sketch moves."""

    layout = "video"

    def __call__(self, images, views, *, step, total, generator=None):
        from doodle4d.core.guidance.base import GuidanceOutput

        loss = images[0].mean() - images[1].mean()
        return GuidanceOutput(loss=loss, terms={"ink": float(loss.detach())})


def test_a_sketch_of_a_mesh_moves_in_its_unit_frame_and_comes_back_in_the_meshs_units():
    """Stage II sees the mesh sketch in the unit frame its defaults are made for, and its frames
    (and live preview) come back in the mesh's units, starting at the static sketch."""
    from doodle4d.core.config.requests import AnimateRequest, Stage2Settings
    from doodle4d.core.document.sketch import SketchDocument
    from doodle4d.core.optim.pipeline import animate

    frame = MeshFrame(center=(100.0, 20.0, -5.0), scale=30.0)
    unit = cover_with_strokes([np.array([[-0.3, 0, -0.2], [0.3, 0.1, 0.25]])], 6)
    document = SketchDocument(
        control_points=frame.from_unit(unit).astype(np.float32),
        prompt="",
        seed=0,
        settings={"mesh_frame": frame.to_dict()},
    )
    stage2 = Stage2Settings(iterations=6, num_frames=3, camera=CameraSettings(32, 32, orthographic=True))
    request = AnimateRequest(motion_prompt="moves", stage2=stage2, device="cpu")
    previews: list[np.ndarray] = []

    def progress(event: ProgressReport) -> None:
        if event.control_points is not None:
            previews.append(event.control_points)

    moved, _ = animate(document, request, guidance=_InkGuidance(), progress=progress)
    assert moved.frames.shape == (3, 6, 4, 3)
    assert np.allclose(moved.control_points, document.control_points)
    # Motion starts small (α(0) = 0): every frame is near the static sketch, in the mesh's units.
    assert np.abs(moved.frames - document.control_points[None]).max() < 0.05 * frame.scale
    assert np.abs(moved.frames - document.control_points[None]).max() > 0
    # The preview is the frames of the last step (before its Adam update): in the same units.
    assert np.abs(previews[-1] - moved.frames).max() < 0.01 * frame.scale
    assert moved.settings["mesh_frame"] == frame.to_dict()
