"""The mesh path's memory grows with the work, not with the square of a mesh's
parts (its line ends are joined through a grid of near pairs, never a dense distance array;
measured with tracemalloc, which sees numpy's allocations), and a sketch file whose bulk is a loss
history is refused in one sentence instead of being read and written out again whole."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
import trimesh

from doodle4d.core.config.limits import MAX_ITERATIONS
from doodle4d.core.config.requests import build_requests
from doodle4d.core.document.sketch import MAX_HISTORY_STAGES, MAX_HISTORY_TERMS, SketchDocument
from doodle4d.core.errors import Doodle4DError
from doodle4d.core.mesh.lines import chains, close_pairs, join_polylines, near_any
from doodle4d.core.mesh.loading import load_mesh


def boxes(parts: int, spacing: float = 1.0) -> trimesh.Trimesh:
    """``parts`` separate boxes on a square grid: a CAD assembly's or a voxel model's many parts."""
    side = int(np.ceil(np.sqrt(parts)))
    made = []
    for k in range(parts):
        box = trimesh.creation.box(extents=(0.5, 0.5, 0.5))
        box.apply_translation((spacing * (k % side), 0.0, spacing * (k // side)))
        made.append(box)
    return trimesh.util.concatenate(made)


def box_edges_as_lines(mesh: trimesh.Trimesh) -> list[np.ndarray]:
    sharp = mesh.face_adjacency_edges[mesh.face_adjacency_angles > np.radians(40)]
    return [mesh.vertices[chain] for chain in chains(sharp)]


def peak_bytes(fn) -> tuple[object, int]:
    tracemalloc.start()
    try:
        result = fn()
        return result, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


# ------------------------------------------------------------------------- 12. memory of many parts


@pytest.mark.parametrize("parts", [100, 300])
def test_joining_the_lines_of_many_parts_needs_no_dense_distance_array(parts):
    lines = box_edges_as_lines(boxes(parts))
    ends = 2 * len(lines)
    joined, peak = peak_bytes(lambda: join_polylines(lines, gap=0.3))
    assert len(joined) < len(lines)  # the edges of each box are joined at its corners
    assert peak < 8 * ends * ends / 4, (peak, ends)  # the old (2L, 2L) float64 array: 8·ends² bytes
    assert peak < 40 << 20


def test_joined_lines_keep_every_point_of_the_pieces():
    lines = box_edges_as_lines(boxes(20))
    joined = join_polylines(lines, gap=0.3)
    assert sum(len(p) for p in joined) == sum(len(p) for p in lines)


@pytest.mark.parametrize("radius", [0.0, 0.05, 0.3, 2.0])
def test_near_pairs_are_exactly_those_a_dense_comparison_finds(radius):
    rng = np.random.default_rng(3)
    a, b = np.round(rng.random((150, 3)) * 8) / 8, rng.random((90, 3))
    dense = np.linalg.norm(a[:, None] - b[None], axis=-1) <= radius
    i, j, distance = close_pairs(a, b, radius)
    assert set(zip(i.tolist(), j.tolist(), strict=True)) == set(zip(*np.nonzero(dense), strict=True))
    assert np.allclose(distance, np.linalg.norm(a[i] - b[j], axis=1))
    assert (near_any(a, b, radius) == dense.any(1)).all()


@pytest.mark.slow
def test_the_mesh_lines_of_a_many_part_glb_stay_small(tmp_path):
    from doodle4d.core.config.requests import stage1_settings
    from doodle4d.core.guidance.mesh import MeshGuidance

    path = tmp_path / "assembly.glb"
    boxes(300).export(path)
    request, _ = build_requests({}, mesh=str(path))
    settings = stage1_settings(request)
    mesh = load_mesh(path)
    guidance, peak = peak_bytes(
        lambda: MeshGuidance(mesh, settings.camera, settings.raster, request.mesh_sketch)
    )
    assert guidance.lines and peak < 150 << 20, peak  # 300 boxes: 7,200 line ends; was ~1.6 GB


@pytest.mark.parametrize(
    ("history", "needle"),
    [
        ({"stage1": {"loss": [0.5] * (MAX_ITERATIONS + 1)}}, "100,000"),
        ({"stage1": {f"term{k}": [0.5] for k in range(MAX_HISTORY_TERMS + 1)}}, "terms"),
        ({f"stage{k}": {"loss": [0.5]} for k in range(MAX_HISTORY_STAGES + 1)}, "stages"),
    ],
)
def test_a_sketch_whose_history_outgrows_any_run_is_refused_in_one_sentence(history, needle):
    data = SketchDocument(np.zeros((2, 4, 3)) + 0.1).to_dict()
    data["history"] = history
    with pytest.raises(Doodle4DError) as caught:
        SketchDocument.from_dict(data)
    text = str(caught.value)
    assert "'history'" in text and needle in text and "\n" not in text, text


def test_a_history_as_long_as_the_longest_run_is_kept():
    data = SketchDocument(np.zeros((2, 4, 3)) + 0.1).to_dict()
    data["history"] = {"stage1": {"loss": [0.5] * MAX_ITERATIONS}}
    assert len(SketchDocument.from_dict(data).history["stage1"]["loss"]) == MAX_ITERATIONS
