"""A mesh inside the input bound (every vertex within 10⁶) whose sketch could
leave a document's bound is refused before work, in one sentence naming the mesh (its file) and the
size to scale it to; every sketch of a mesh that is read stays within the bound (a stroke that a run
would take far beyond every view is brought back to the mesh frame's reach)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from doodle4d.core.config.limits import MAX_COORDINATE
from doodle4d.core.config.requests import build_requests
from doodle4d.core.document.sketch import SketchDocument
from doodle4d.core.errors import Doodle4DError
from doodle4d.core.geometry.unit_frame import SKETCH_REACH, MeshFrame
from doodle4d.core.mesh.loading import load_mesh, mesh_from_arrays

# --------------------------------------------------- 13. a mesh whose sketch would leave the bound


def sphere(radius: float, centre=(0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    mesh = trimesh.creation.icosphere(subdivisions=1, radius=radius)
    mesh.apply_translation(centre)
    return mesh


@pytest.mark.parametrize(
    ("radius", "centre"),
    [
        (4e5, (0.0, 0.0, 0.0)),  # the issue's: every vertex within 1e6, its sketch reached 1.44e6
        (2e5, (0.0, 0.0, 0.0)),
        (3e4, (9.5e5, 0.0, 0.0)),  # small, but near the bound
        (1e5, (0.0, -7e5, 0.0)),
    ],
)
def test_a_mesh_whose_sketch_could_leave_the_bound_is_refused_before_work_naming_it(radius, centre, tmp_path):
    mesh = sphere(radius, centre)
    assert np.abs(mesh.vertices).max() <= MAX_COORDINATE  # inside the input bound
    with pytest.raises(Doodle4DError) as caught:
        mesh_from_arrays(mesh.vertices, mesh.faces)
    text = str(caught.value)
    assert text.startswith("The mesh ") and "scale it down" in text and "\n" not in text, text
    path = tmp_path / "big.obj"
    mesh.export(path)
    with pytest.raises(Doodle4DError) as caught:
        load_mesh(path, up="z")
    assert "The mesh big.obj" in str(caught.value)


def test_a_large_mesh_within_the_sketch_bound_is_read():
    mesh = sphere(1e5)
    assert len(mesh_from_arrays(mesh.vertices, mesh.faces).faces) == len(mesh.faces)


def test_no_sketch_in_an_accepted_mesh_frame_can_leave_the_bound():
    mesh = mesh_from_arrays(*(lambda m: (m.vertices, m.faces))(sphere(1.1e5)))
    frame = MeshFrame.fit(mesh.vertices)
    runaway = np.random.default_rng(0).normal(size=(8, 4, 3)) * 1e3  # strokes that flew off
    points = frame.from_unit(runaway)
    assert np.abs(points).max() <= MAX_COORDINATE
    assert np.allclose(np.linalg.norm(frame.to_unit(points), axis=-1), SKETCH_REACH)
    SketchDocument(points.astype(np.float32))  # the document takes it
    near = np.full((1, 4, 3), 0.2)
    assert np.allclose(frame.to_unit(frame.from_unit(near)), near)  # what a view sees is untouched


@pytest.mark.slow
def test_a_large_mesh_that_is_read_ends_in_a_sketch_the_document_takes(tmp_path):
    from doodle4d.core.optim.pipeline import generate

    path = tmp_path / "large.obj"
    sphere(1e5).export(path)
    request, _ = build_requests({"mesh_iterations": 3, "mesh_strokes": 4, "device": "cpu"}, mesh=str(path))
    document, cancelled = generate(request)
    assert not cancelled and np.abs(document.control_points).max() <= MAX_COORDINATE
