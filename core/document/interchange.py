"""The motion for other tools: USD curves with time samples and animated glTF tubes.

* USD (``usd-core``'s ``pxr``): one ``BasisCurves`` prim, ``type = cubic``, ``basis = bezier``, one
  4-point curve per stroke (a cubic Bézier stroke is exactly one such segment), constant
  ``widths`` (the stroke's width in scene units), black ``displayColor``; the static strokes are
  the points' default value and, when the sketch moves, frame k is the time sample at time code k
  with ``timeCodesPerSecond`` = the document's fps. Blender's axes: Z up, metres.
* glTF (``pygltflib``): every stroke a tube (rings of ``sides`` vertices around ``samples``
  points of the curve), one mesh; the static strokes, or frame 0, are the mesh and every further
  frame k a morph target, played by one animation whose one sampler keys the weights at
  t = k / fps (frame k: weight 1 on target k, 0 on the rest; linear between), so any glTF viewer
  and Blender's own importer (shape keys and their action) play it. glTF is Y up: Blender's
  (x, y, z) is written as (x, z, −y).

numpy only (no torch): the geometry is a few hundred small arrays.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..config.recorded import stroke_radius
from ..errors import Doodle4DError
from ..files import atomic_path, write_atomic
from .sketch import SketchDocument

TUBE_SAMPLES, TUBE_SIDES = 24, 6
# Blender's axes to glTF's, as a map of column vectors: (x, y, z) → (x, z, −y).
Z_UP_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def bezier_samples(points: np.ndarray, samples: int) -> np.ndarray:
    """Points along every cubic stroke: (..., N, 4, 3) control points → (..., N, samples, 3)."""
    t = np.linspace(0.0, 1.0, samples)[:, None]
    u = 1.0 - t
    basis = np.concatenate([u**3, 3 * u * u * t, 3 * u * t * t, t**3], axis=1)  # (S, 4)
    return np.einsum("sk,...nkd->...nsd", basis, np.asarray(points, dtype=np.float64))


def tube_rings(centres: np.ndarray, radius: float, sides: int = TUBE_SIDES) -> np.ndarray:
    """Rings of ``sides`` points of ``radius`` around each polyline of (..., N, S, 3), in frames
    carried along it (no sudden twists): (..., N, S, sides, 3). A stroke with no length gets a
    ring of zero size, so every frame of an animation has the same vertices."""
    tangents = np.gradient(centres, axis=-2)
    length = np.linalg.norm(tangents, axis=-1, keepdims=True)
    tangents = np.where(length > 1e-12, tangents / np.maximum(length, 1e-12), [0.0, 0.0, 1.0])
    first = tangents[..., 0, :]
    helper = np.where(np.abs(first[..., 2:3]) < 0.9, [0.0, 0.0, 1.0], [1.0, 0.0, 0.0])
    normal = _unit(np.cross(first, helper))
    angles = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    rings = []
    for s in range(centres.shape[-2]):
        tangent = tangents[..., s, :]
        normal = _unit(normal - tangent * np.sum(normal * tangent, axis=-1, keepdims=True))
        binormal = np.cross(tangent, normal)
        offsets = (
            np.cos(angles)[:, None] * normal[..., None, :] + np.sin(angles)[:, None] * binormal[..., None, :]
        )
        rings.append(centres[..., s, None, :] + radius * offsets)
    return np.stack(rings, axis=-3)


def tube_faces(strokes: int, samples: int = TUBE_SAMPLES, sides: int = TUBE_SIDES) -> np.ndarray:
    """Triangles stitching the rings of :func:`tube_rings`, flattened stroke by stroke: (F, 3)."""
    ring = np.arange(sides)
    a = (np.arange(samples - 1)[:, None] * sides + ring).ravel()
    b = (np.arange(samples - 1)[:, None] * sides + (ring + 1) % sides).ravel()
    one = np.concatenate([np.stack([a, b, b + sides], 1), np.stack([a, b + sides, a + sides], 1)])
    offsets = np.arange(strokes)[:, None, None] * samples * sides
    return (one[None] + offsets).reshape(-1, 3)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


# ------------------------------------------------------------------------------------------ USD


def write_usd(document: SketchDocument, path: str | Path) -> Path:
    """The sketch as a USD ``BasisCurves`` prim ``/Sketch/Strokes`` (``.usda`` text, ``.usd`` or
    ``.usdc`` binary), its frames as time samples of the points."""
    try:
        from pxr import Usd, UsdGeom, Vt
    except ImportError as exc:
        raise Doodle4DError("USD export needs the usd-core package: pip install usd-core.") from exc
    path = Path(path)
    if path.suffix.lower() not in (".usd", ".usda", ".usdc"):
        raise Doodle4DError(f"A USD file ends in .usd, .usda or .usdc, not {path.suffix!r}.")
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    root = UsdGeom.Xform.Define(stage, "/Sketch")
    stage.SetDefaultPrim(root.GetPrim())
    curves = UsdGeom.BasisCurves.Define(stage, "/Sketch/Strokes")
    curves.CreateTypeAttr(UsdGeom.Tokens.cubic)
    curves.CreateBasisAttr(UsdGeom.Tokens.bezier)
    curves.CreateWrapAttr(UsdGeom.Tokens.nonperiodic)
    curves.CreateCurveVertexCountsAttr(Vt.IntArray([4] * document.num_strokes))
    curves.CreateWidthsAttr(Vt.FloatArray([2 * stroke_radius(document.settings)]))
    curves.SetWidthsInterpolation(UsdGeom.Tokens.constant)
    curves.CreateDisplayColorAttr([(0.0, 0.0, 0.0)])
    points = curves.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(_flat(document.control_points)))
    prompt = document.prompt or "4-Doodle sketch"
    root.GetPrim().SetCustomDataByKey("doodle4d:prompt", prompt)
    if document.frames is not None:
        k = document.num_frames
        stage.SetTimeCodesPerSecond(document.fps)
        stage.SetFramesPerSecond(document.fps)
        stage.SetStartTimeCode(0)
        stage.SetEndTimeCode(k - 1)
        for index, frame in enumerate(document.frames):
            points.Set(Vt.Vec3fArray.FromNumpy(_flat(frame)), Usd.TimeCode(index))
    _author_extent(curves, document.num_frames)
    with atomic_path(path) as tmp:
        layer = stage.GetRootLayer()
        args = {"format": "usda"} if path.suffix.lower() == ".usda" else {"format": "usdc"}
        if not layer.Export(str(tmp), args=args):
            raise Doodle4DError(f"USD could not write {path}.")
    return path


def _author_extent(curves, frames: int) -> None:
    """The extent USD itself computes (the control points' box grown by half the widths), at the
    default time and at every frame's time code, so a renderer's culling box holds the strokes
    whichever time it reads."""
    from pxr import Usd, UsdGeom

    extent = curves.CreateExtentAttr()
    for time in [Usd.TimeCode.Default(), *(Usd.TimeCode(k) for k in range(frames))]:
        extent.Set(UsdGeom.Boundable.ComputeExtentFromPlugins(curves, time), time)


def _flat(points: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(points, dtype=np.float32).reshape(-1, 3))


# ----------------------------------------------------------------------------------------- glTF


# The largest GLB written: building one takes about six times its size in memory (the tubes in
# float64, their float32 copy, the blob and the file's bytes; 850 MB took 5.3 GB), and glTF's length
# field holds 4 GiB. The largest run (1024 strokes × 240 frames) makes 408 MiB; a bigger document
# (one imported, within the document's bounds) is refused before anything is built.
MAX_GLB_BYTES = 512 << 20


def glb_bytes(strokes: int, frames: int) -> int:
    """The size of the binary buffer :func:`write_glb` makes for ``strokes`` × ``frames``, known
    before anything is built: the tube's positions once and one morph target per further frame
    (12 bytes a vertex each), its triangles' indices, the animation's times and weights."""
    vertices = strokes * TUBE_SAMPLES * TUBE_SIDES
    indices = strokes * tube_faces(1).size * 4
    animation = (frames * 4 + frames * (frames - 1) * 4) if frames > 1 else 0
    return 12 * vertices * frames + indices + animation


def write_glb(document: SketchDocument, path: str | Path, radius: float | None = None) -> Path:
    """The sketch as tube meshes in a binary glTF, animated by morph targets when it moves.
    ``radius`` (metres) defaults to half the document's stroke width at its Stage I camera's
    target, so the tubes are as thick as the strokes the guidance saw."""
    try:
        import pygltflib as g
    except ImportError as exc:
        raise Doodle4DError("glTF export needs the pygltflib package: pip install pygltflib.") from exc
    if radius is None:
        radius = stroke_radius(document.settings)
    frames = document.frames if document.frames is not None else document.control_points[None]
    size = glb_bytes(document.num_strokes, len(frames))
    if size > MAX_GLB_BYTES:
        raise Doodle4DError(
            f"The animated GLB of {document.num_strokes:,} strokes × {len(frames)} frames would be "
            f"{size / 2**20:,.0f} MiB; 4-Doodle writes at most {MAX_GLB_BYTES / 2**20:,.0f} MiB: write USD "
            "instead, or fewer strokes or frames."
        )
    rings = tube_rings(bezier_samples(frames, TUBE_SAMPLES), radius)  # (K, N, S, sides, 3)
    vertices = rings.reshape(len(frames), -1, 3) @ Z_UP_TO_Y_UP.T
    vertices = vertices.astype(np.float32)  # (K, V, 3) in glTF's Y-up axes
    faces = tube_faces(document.num_strokes).astype(np.uint32)

    blob = bytearray()
    views: list = []
    accessors: list = []

    def add(array: np.ndarray, kind: str, component: int, target: int | None, bounds: bool) -> int:
        data = np.ascontiguousarray(array).tobytes()
        views.append(g.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(data), target=target))
        blob.extend(data + b"\0" * (-len(data) % 4))
        count = len(array) if array.ndim > 1 or kind == "SCALAR" else 1
        accessor = g.Accessor(bufferView=len(views) - 1, componentType=component, count=count, type=kind)
        if bounds:
            flat = array.reshape(count, -1)
            accessor.min, accessor.max = flat.min(0).tolist(), flat.max(0).tolist()
        accessors.append(accessor)
        return len(accessors) - 1

    indices = add(faces.ravel(), "SCALAR", g.UNSIGNED_INT, g.ELEMENT_ARRAY_BUFFER, False)
    position = add(vertices[0], "VEC3", g.FLOAT, g.ARRAY_BUFFER, True)
    targets = [
        {"POSITION": add(frame - vertices[0], "VEC3", g.FLOAT, g.ARRAY_BUFFER, True)}
        for frame in vertices[1:]
    ]
    material = g.Material(
        name="4-Doodle Ink",
        pbrMetallicRoughness=g.PbrMetallicRoughness(baseColorFactor=[0, 0, 0, 1], metallicFactor=0.0),
    )
    primitive = g.Primitive(attributes=g.Attributes(POSITION=position), indices=indices, material=0)
    mesh = g.Mesh(name="Strokes", primitives=[primitive])
    animations = []
    if targets:
        primitive.targets = targets
        mesh.weights = [0.0] * len(targets)
        mesh.extras = {"targetNames": [f"frame {k}" for k in range(1, len(vertices))]}
        k = len(vertices)
        times = (np.arange(k) / document.fps).astype(np.float32)
        weights = np.zeros((k, k - 1), dtype=np.float32)
        weights[np.arange(1, k), np.arange(k - 1)] = 1.0  # frame k: target k alone; frame 0: the mesh
        sampler = g.AnimationSampler(
            input=add(times, "SCALAR", g.FLOAT, None, True),
            output=add(weights.ravel(), "SCALAR", g.FLOAT, None, False),
            interpolation="LINEAR",
        )
        channel = g.AnimationChannel(sampler=0, target=g.AnimationChannelTarget(node=0, path="weights"))
        animations.append(
            g.Animation(name=document.motion_prompt or "motion", samplers=[sampler], channels=[channel])
        )
    gltf = g.GLTF2(
        asset=g.Asset(generator="4-Doodle", version="2.0"),
        scene=0,
        scenes=[g.Scene(nodes=[0])],
        nodes=[g.Node(name=document.prompt or "4-Doodle sketch", mesh=0)],
        meshes=[mesh],
        materials=[material],
        accessors=accessors,
        bufferViews=views,
        buffers=[g.Buffer(byteLength=len(blob))],
        animations=animations,
    )
    gltf.set_binary_blob(bytes(blob))
    return write_atomic(path, b"".join(gltf.save_to_bytes()))


MOTION_SUFFIXES = (".glb", ".usd", ".usda", ".usdc")


def write_motion(document: SketchDocument, path: str | Path) -> Path:
    """The document as the file ``path`` names: ``.glb`` (:func:`write_glb`) or USD (:func:`write_usd`)."""
    suffix = Path(path).suffix.lower()
    if suffix == ".glb":
        return write_glb(document, path)
    if suffix in (".usd", ".usda", ".usdc"):
        return write_usd(document, path)
    raise Doodle4DError(
        f"4-Doodle exports motion as {', '.join(MOTION_SUFFIXES)}, not {suffix or 'no suffix'}."
    )


def glb_frames(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read back what :func:`write_glb` wrote: the tube vertices of every frame (K, V, 3), in
    Blender's axes, and the animation's key times (K,) (empty for a static sketch)."""
    import pygltflib as g

    gltf = g.GLTF2.load(str(path))
    blob = gltf.binary_blob()

    def read(index: int) -> np.ndarray:
        accessor = gltf.accessors[index]
        view = gltf.bufferViews[accessor.bufferView]
        width = {"SCALAR": 1, "VEC3": 3}[accessor.type]
        data = blob[view.byteOffset + (accessor.byteOffset or 0) :][: accessor.count * width * 4]
        return np.frombuffer(data, dtype=np.float32).reshape(accessor.count, width)

    primitive = gltf.meshes[0].primitives[0]
    base = read(primitive.attributes.POSITION)
    frames = [base] + [base + read(t["POSITION"]) for t in primitive.targets or []]
    times = read(gltf.animations[0].samplers[0].input).ravel() if gltf.animations else np.zeros(0)
    return np.stack(frames) @ Z_UP_TO_Y_UP, times  # the inverse of a rotation is its transpose
