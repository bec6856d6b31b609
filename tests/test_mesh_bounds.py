"""A mesh file is measured before it is loaded: every format the product reads is refused in one
sentence when it declares more triangles than are sketched (binary STL's count, PLY's and OFF's
headers, glTF's accessors, OBJ and ASCII STL by their face lines), before trimesh builds anything;
and a vertex that is NaN or infinite is refused, not quietly dropped with its faces."""

from __future__ import annotations

import json
import struct

import pytest
import trimesh

from doodle4d.core.errors import Doodle4DError
from doodle4d.core.mesh import loading
from doodle4d.core.mesh.declared import declared_triangles
from doodle4d.core.mesh.loading import load_mesh

LIMIT = 100  # the bound these tests set (the product's is 2,000,000)


@pytest.fixture
def small_bound(monkeypatch):
    monkeypatch.setattr(loading, "MAX_MESH_FACES", LIMIT)
    # trimesh must never be reached for a file that declares too much
    monkeypatch.setattr(trimesh, "load", lambda *a, **k: pytest.fail("trimesh.load ran"))


def big_mesh() -> trimesh.Trimesh:
    mesh = trimesh.creation.icosphere(subdivisions=3)  # 1280 triangles
    assert len(mesh.faces) > LIMIT
    return mesh


@pytest.mark.parametrize("suffix", [".stl", ".ply", ".off", ".obj", ".glb", ".gltf"])
def test_every_format_declares_its_triangles_before_it_is_loaded(tmp_path, suffix):
    mesh = big_mesh()
    path = tmp_path / f"ball{suffix}"
    mesh.export(path)
    assert declared_triangles(path, 10**9) == len(mesh.faces)


@pytest.mark.parametrize("suffix", [".stl", ".ply", ".off", ".obj", ".glb", ".gltf"])
def test_too_many_triangles_are_refused_before_trimesh_runs(tmp_path, suffix, small_bound):
    path = tmp_path / f"ball{suffix}"
    big_mesh().export(path)
    with pytest.raises(Doodle4DError, match=rf"^The mesh ball{suffix} has more than 100 triangles; at most"):
        load_mesh(path)


def test_an_ascii_stl_and_polygon_obj_are_counted_by_their_faces(tmp_path):
    stl = tmp_path / "ball.stl"
    stl.write_bytes(trimesh.exchange.stl.export_stl_ascii(big_mesh()).encode())
    assert declared_triangles(stl, 10**9) == 1280
    obj = tmp_path / "quads.obj"
    obj.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\nf 1 2 3 4\nf 1 2 5\n")
    assert declared_triangles(obj, 10**9) == 3  # a quad is two triangles
    assert declared_triangles(obj, 1) == 2  # stops counting once over the bound


def test_a_binary_stl_header_of_millions_is_refused_in_moments(tmp_path, monkeypatch):
    """The issue's case: 2.5 million triangles, refused from the 84-byte header (the file is sparse)."""
    path = tmp_path / "scan.stl"
    count = 2_500_000
    with open(path, "wb") as handle:
        handle.write(b"\0" * 80 + struct.pack("<I", count))
        handle.truncate(84 + 50 * count)
    monkeypatch.setattr(trimesh, "load", lambda *a, **k: pytest.fail("trimesh.load ran"))
    with pytest.raises(Doodle4DError, match="has more than 2,000,000 triangles"):
        load_mesh(path)


def test_a_gltf_that_only_claims_its_size_is_refused_from_its_accessors(tmp_path, small_bound):
    document = {
        "asset": {"version": "2.0"},
        "accessors": [{"count": 3 * (LIMIT + 1), "componentType": 5125, "type": "SCALAR"}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 0}]}],
        "nodes": [{"mesh": 0}],
    }
    path = tmp_path / "claim.gltf"
    path.write_text(json.dumps(document))
    with pytest.raises(Doodle4DError, match="more than 100 triangles"):
        load_mesh(path)
    document["nodes"] = [{"mesh": 0}] * 2  # instanced twice: each instance is sketched
    document["accessors"][0]["count"] = 3 * 60
    path.write_text(json.dumps(document))
    assert declared_triangles(path, 10**9) == 120


def box_text(suffix: str, bad: str) -> str:
    """A unit box in ``suffix``'s text form with its first vertex's x spelled ``bad``."""
    box = trimesh.creation.box()
    rows = [" ".join(f"{c:g}" for c in v) for v in box.vertices]
    rows[0] = " ".join([bad, *rows[0].split()[1:]])
    if suffix == ".obj":
        faces = "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in box.faces)
        return "".join(f"v {r}\n" for r in rows) + faces
    faces = [f"3 {a} {b} {c}" for a, b, c in box.faces]
    if suffix == ".off":
        return "\n".join(["OFF", f"{len(rows)} {len(faces)} 0", *rows, *faces]) + "\n"
    header = [
        "ply", "format ascii 1.0", f"element vertex {len(rows)}", *(f"property float {a}" for a in "xyz"),
        f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header",
    ]  # fmt: skip
    return "\n".join([*header, *rows, *faces]) + "\n"


@pytest.mark.parametrize("bad", ["nan", "inf", "-inf"])
@pytest.mark.parametrize("suffix", [".obj", ".ply", ".off"])
def test_a_nan_or_infinite_vertex_is_refused_not_dropped(tmp_path, bad, suffix):
    path = tmp_path / f"box{suffix}"
    path.write_text(box_text(suffix, "0.5"))
    assert len(load_mesh(path).faces) == 12  # the file as written loads whole
    path.write_text(box_text(suffix, bad))
    with pytest.raises(Doodle4DError, match=r"^The mesh box\.\w+ has NaN or infinite vertex coordinates\.$"):
        load_mesh(path)
