"""Files made from a sketch document: SVG per view and GLB tube meshes views.png (the four side views,
depth-coloured) and the motion GIFs; and ``write_outputs``, all of them into a batch folder.

SVG: each stroke's control points are projected with the view's camera, which gives a 2D cubic
Bézier (the paper's approximation), written as one ``<path d="M … C …">`` per stroke; an animated
sketch gets SMIL ``<animate>`` of each path over its frames. GLB: each stroke becomes a tube mesh
(trimesh) around the sampled curve. The GLB is the static sketch: trimesh writes no glTF animation
channels, and an animated tube would need a morph target per frame.
"""

from __future__ import annotations

from dataclasses import fields, replace
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np
import torch
from PIL import Image

from .cameras import MOTION_VIEWS, CameraSettings, canonical_cameras
from .config import from_dict
from .errors import Doodle4DError
from .files import atomic_path, write_atomic
from .raster import RasterSettings, bezier_basis, depth_cue_rgb, render
from .sketch import SketchDocument

PREVIEW_VIEWS = ("front", "left", "right", "back")


def _svg_paths(points: np.ndarray, view: str, camera: CameraSettings) -> list[str]:
    """The ``d`` attribute of every stroke as seen from ``view``: (N, 4, 3) → N path strings."""
    uv, _ = canonical_cameras([view], camera).project(torch.tensor(points, dtype=torch.float32))
    paths = []
    for stroke in uv[0].numpy():  # (4, 2)
        (x0, y0), (x1, y1), (x2, y2), (x3, y3) = stroke
        paths.append(f"M {x0:.2f} {y0:.2f} C {x1:.2f} {y1:.2f} {x2:.2f} {y2:.2f} {x3:.2f} {y3:.2f}")
    return paths


def write_svg(document: SketchDocument, path: str | Path, view: str, size: int = 512) -> Path:
    """One view of the sketch as SVG: a white page, one black path per stroke (animated over the
    frames with SMIL when the document has motion)."""
    camera = CameraSettings(width=size, height=size)
    width = max(1.0, 2.0 * size / 512)
    static = _svg_paths(document.control_points, view, camera)
    frames = (
        None if document.frames is None else [_svg_paths(frame, view, camera) for frame in document.frames]
    )
    lines = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{size}" height="{size}" '
        f'viewBox="0 0 {size} {size}">',
        f"<title>{_escape(document.prompt or '4-Doodle sketch')} ({view} view)</title>",
        f'<rect width="{size}" height="{size}" fill="white"/>',
        f'<g fill="none" stroke="black" stroke-width="{width:.2f}" stroke-linecap="round">',
    ]
    for i, d in enumerate(static):
        if frames is None:
            lines.append(f'<path d="{d}"/>')
            continue
        values = ";".join(frame[i] for frame in frames)
        seconds = len(frames) / document.fps
        lines.append(
            f'<path d="{frames[0][i]}"><animate attributeName="d" dur="{seconds:.3f}s" '
            f'repeatCount="indefinite" calcMode="discrete" values={quoteattr(values)}/></path>'
        )
    lines += ["</g>", "</svg>"]
    path = Path(path)
    write_atomic(path, "\n".join(lines) + "\n")
    return path


def _escape(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


def tube_mesh(points: np.ndarray, radius: float = 0.003, samples: int = 32, sides: int = 6):
    """A trimesh tube of ``radius`` around every cubic stroke of (N, 4, 3) control points."""
    import trimesh

    basis, _ = bezier_basis(torch.linspace(0, 1, samples, dtype=torch.float64))
    meshes = []
    for stroke in np.asarray(points, dtype=np.float64):
        centre = basis.numpy() @ stroke  # (samples, 3)
        if np.linalg.norm(centre[-1] - centre[0]) + np.linalg.norm(np.diff(centre, axis=0)).sum() < 1e-9:
            continue  # a collapsed stroke has no direction to sweep along
        meshes.append(_tube(centre, radius, sides))
    if not meshes:
        return trimesh.Trimesh()
    return trimesh.util.concatenate(meshes)


def _tube(centre: np.ndarray, radius: float, sides: int):
    """Rings of ``sides`` vertices around the polyline, in frames that turn with it, stitched."""
    import trimesh

    tangents = np.gradient(centre, axis=0)
    tangents /= np.maximum(np.linalg.norm(tangents, axis=1, keepdims=True), 1e-12)
    helper = np.array([0.0, 0.0, 1.0]) if abs(tangents[0, 2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    normal = np.cross(tangents[0], helper)
    normal /= np.linalg.norm(normal)
    rings = []
    for point, tangent in zip(centre, tangents, strict=True):
        normal = normal - tangent * (normal @ tangent)  # carried along: no sudden twists
        normal /= max(np.linalg.norm(normal), 1e-12)
        binormal = np.cross(tangent, normal)
        angles = np.linspace(0, 2 * np.pi, sides, endpoint=False)
        rings.append(point + radius * (np.cos(angles)[:, None] * normal + np.sin(angles)[:, None] * binormal))
    vertices = np.concatenate(rings)
    faces = []
    for r in range(len(rings) - 1):
        for s in range(sides):
            a, b = r * sides + s, r * sides + (s + 1) % sides
            c, d = a + sides, b + sides
            faces += [[a, b, d], [a, d, c]]
    return trimesh.Trimesh(vertices=vertices, faces=np.asarray(faces), process=False)


def write_glb(document: SketchDocument, path: str | Path, radius: float = 0.003) -> Path:
    """The static sketch as tube meshes in a binary glTF, in Blender's axes turned to glTF's Y up."""
    import trimesh

    mesh = tube_mesh(document.control_points, radius)
    z_up_to_y_up = trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0])
    mesh.apply_transform(z_up_to_y_up)
    data = trimesh.Scene(mesh).export(file_type="glb")
    return write_atomic(path, data)


def write_motion_gifs(document: SketchDocument, folder: str | Path, size: int = 256) -> list[Path]:
    """``motion_front.gif`` and ``motion_side.gif``: the frames seen from the front and the right,
    strokes depth-coloured, one GIF frame per animation frame at the document's fps."""
    if document.frames is None:
        raise Doodle4DError("This sketch has no motion to write as GIFs; animate it first.")
    camera = document_camera(document, size)
    frames = torch.tensor(document.frames, dtype=torch.float32)  # (K, N, 4, 3)
    out = render(
        frames, canonical_cameras(MOTION_VIEWS, camera), RasterSettings(stroke_width=3.0), with_depth=True
    )
    rgb = depth_cue_rgb(out).view(len(MOTION_VIEWS), len(frames), 3, size, size)
    written = []
    for view, name in zip(rgb, ("motion_front.gif", "motion_side.gif"), strict=True):
        pictures = [
            Image.fromarray((f.permute(1, 2, 0).clamp(0, 1).numpy() * 255).round().astype(np.uint8))
            for f in view
        ]
        path = Path(folder) / name
        with atomic_path(path) as tmp:
            pictures[0].save(
                tmp,
                format="GIF",
                save_all=True,
                append_images=pictures[1:],
                duration=round(1000 / document.fps),
                loop=0,
            )
        written.append(path)
    return written


def write_views_png(document: SketchDocument, path: str | Path, size: int = 256) -> Path:
    """The four side views side by side, strokes coloured by depth (near blue, far orange)."""
    camera = document_camera(document, size)
    cameras = canonical_cameras(PREVIEW_VIEWS, camera)
    points = torch.tensor(document.control_points, dtype=torch.float32)
    raster = RasterSettings(stroke_width=3.0)
    rgb = depth_cue_rgb(render(points, cameras, raster, with_depth=True))  # (4, 3, H, W)
    strip = torch.cat(list(rgb), dim=2).permute(1, 2, 0)  # (H, 4W, 3)
    path = Path(path)
    with atomic_path(path) as tmp:
        Image.fromarray((strip.clamp(0, 1).numpy() * 255).round().astype(np.uint8)).save(tmp, format="PNG")
    return path


def document_camera(document: SketchDocument, size: int) -> CameraSettings:
    """The document's Stage I camera (distance, field of view, projection) at ``size``² pixels, so
    previews and metrics see the sketch as the guidance did; the default camera when none is set."""
    stage1 = document.settings.get("stage1", {}) if isinstance(document.settings, dict) else {}
    stored = dict(stage1.get("camera") or {})
    known = {f.name for f in fields(CameraSettings)}
    camera = from_dict(CameraSettings, {k: v for k, v in stored.items() if k in known})
    return replace(camera, width=size, height=size)


def write_outputs(document: SketchDocument, folder: str | Path) -> list[Path]:
    """Everything the batch writes but the .blend: sketch.json, views.png, the motion GIFs (when
    animated), view_<name>.svg for the four side views and sketch.glb."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = [document.save(folder / "sketch.json"), write_views_png(document, folder / "views.png")]
    if document.frames is not None:
        written += write_motion_gifs(document, folder)
    written += [write_svg(document, folder / f"view_{view}.svg", view) for view in PREVIEW_VIEWS]
    written.append(write_glb(document, folder / "sketch.glb"))
    return written
