"""A mesh file read in Blender's axes, checked (faces, finite and bounded vertices, a size worth
sketching), and a copy in the unit frame it is sketched in (:class:`core.geometry.unit_frame.MeshFrame`);
the triangle count is read from the file before it is loaded (:mod:`.declared`).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..config.limits import MAX_COORDINATE
from ..config.settings import DEFAULT_UP, MESH_UP_AXES
from ..errors import Doodle4DError
from ..geometry.unit_frame import SKETCH_REACH, UNIT_RADIUS, MeshFrame
from .declared import declared_triangles

MESH_SUFFIXES = (".obj", ".ply", ".stl", ".glb", ".gltf", ".off")
# The largest mesh read (a 2M-triangle scan takes about a minute to read and line up; more is a
# film asset to decimate first) and the coordinates a sketch document holds (core.document.sketch).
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
    declared = declared_triangles(path, MAX_MESH_FACES)
    if declared is not None and declared > MAX_MESH_FACES:
        raise Doodle4DError(
            f"The mesh {path.name} has more than {MAX_MESH_FACES:,} triangles; at most {MAX_MESH_FACES:,} "
            "are read: decimate it first (Blender's Decimate modifier)."
        )
    loaded = _load(path, process=True)
    if declared is not None and len(getattr(loaded, "faces", ())) < declared:
        # trimesh's processing drops the faces of NaN or infinite vertices without a word: look at
        # the file's own numbers before they are cleaned away
        raw = _load(path, process=False)
        if hasattr(raw, "faces") and len(raw.faces):
            _check_vertices(raw.vertices[np.unique(raw.faces)], f"The mesh {path.name}")
    loaded = _checked(loaded, f"The mesh {path.name}")
    loaded.vertices = to_blender_axes(
        loaded.vertices, DEFAULT_UP[path.suffix.lower()] if up == "auto" else up
    )
    return loaded


def _load(path: Path, process: bool):
    import trimesh

    try:
        return trimesh.load(path, force="mesh", process=process)
    except Exception as exc:  # trimesh raises many kinds for a broken file
        raise Doodle4DError(f"The mesh {path.name} cannot be read ({exc}).") from exc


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
    _check_sketch_reach(vertices, name)


def _check_sketch_reach(vertices: np.ndarray, name: str) -> None:
    """Refuse a mesh whose sketch could leave the bound of a document: its frame's ball of
    :data:`SKETCH_REACH` beyond MAX_COORDINATE (a sphere of radius 4e5 is inside the bound, its
    sketch's ball of 3.4e6 is not)."""
    frame = MeshFrame.fit(vertices, UNIT_RADIUS)
    sketch_reach = float(np.abs(frame.center).max()) + frame.scale * SKETCH_REACH
    if sketch_reach > MAX_COORDINATE:
        fits = 2 * UNIT_RADIUS * frame.scale * MAX_COORDINATE / sketch_reach
        raise Doodle4DError(
            f"{name} is {2 * UNIT_RADIUS * frame.scale:.3g} units across and a sketch of it may reach "
            f"{sketch_reach:.3g} from the origin, beyond the {MAX_COORDINATE:g} a sketch holds: scale it "
            f"down to at most {fits:.3g} units across or move it nearer the origin."
        )


def normalized(mesh, radius: float = 0.35):
    """A copy in its unit frame (:class:`MeshFrame`): centred on its bounding box centre and
    scaled so its bounding sphere has ``radius``."""
    return MeshFrame.fit(mesh.vertices, radius).unit_mesh(mesh)
