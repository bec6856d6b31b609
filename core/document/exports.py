"""Files made from a sketch document: SVG per view, views.png (the four side views,
depth-coloured) and the motion GIFs; and ``write_outputs``, all of them into a batch folder, with
the GLB and USD files of :mod:`core.document.interchange`.

SVG: each stroke's control points are projected with the view's camera, which gives a 2D cubic
Bézier (the paper's approximation), written as one ``<path d="M … C …">`` per stroke; an animated
sketch gets SMIL ``<animate>`` of each path over its frames.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np
import torch
from PIL import GifImagePlugin, Image

from ..config.recorded import recorded_settings
from ..config.requests import Stage2Settings
from ..config.stages import Stage, stage_label
from ..errors import Doodle4DError
from ..files import atomic_path, write_atomic
from ..geometry.cameras import (
    MOTION_VIEWS,
    PLANE_AXES,
    CameraSettings,
    canonical_cameras,
    motion_cameras,
)
from ..geometry.unit_frame import MeshFrame
from ..render.raster import RasterSettings, bezier_basis, depth_cue_rgb, render
from .interchange import write_glb, write_usd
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
    camera = document_camera(document, size)
    width = document_raster(document).line_width * size  # an SVG stroke's width is its FWHM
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


def write_motion_gifs(document: SketchDocument, folder: str | Path, size: int = 256) -> list[Path]:
    """``motion_front.gif`` and ``motion_side.gif``: the frames seen from the front and the right,
    strokes depth-coloured, one GIF frame per animation frame at the document's fps.

    They are framed on the moving sketch (:func:`motion_framing`): the views of Stage II (front and
    right, orthographic) with one centre and extent for every frame and both views, so that the
    strokes of all frames fill most of each picture and none leaves it, at ``size``² pixels, with
    the document's recorded stroke width (a fraction of the image height, so the same at any size).
    A perspective Stage II camera is kept as the run had it."""
    if document.frames is None:
        raise Doodle4DError("This sketch has no motion to write as GIFs; animate it first.")
    stage2 = document_stage2_settings(document)
    camera = replace(stage2.camera, width=size, height=size)
    frames = torch.tensor(document.frames, dtype=torch.float32)  # (K, N, 4, 3)
    if camera.orthographic:  # each view framed on what it shows of the motion
        rgb = torch.stack(
            [
                depth_cue_rgb(render(frames, cameras, stage2.raster, with_depth=True))
                for cameras in (
                    canonical_cameras([view], motion_framing(document.frames, camera, PLANE_AXES[view]))
                    for view in MOTION_VIEWS
                )
            ]
        )  # (2, K, 3, H, W)
    else:
        cameras = motion_cameras(document.control_points, replace(stage2, camera=camera))
        out = render(frames, cameras, stage2.raster, with_depth=True)
        rgb = depth_cue_rgb(out).view(len(MOTION_VIEWS), len(frames), 3, size, size)
    written = []
    for view, name in zip(rgb, ("motion_front.gif", "motion_side.gif"), strict=True):
        pictures = [
            Image.fromarray((f.permute(1, 2, 0).clamp(0, 1).numpy() * 255).round().astype(np.uint8))
            for f in view
        ]
        path = Path(folder) / name
        with atomic_path(path) as tmp:
            Path(tmp).write_bytes(gif_bytes(pictures, round(1000 / document.fps)))
        written.append(path)
    return written


def motion_framing(
    frames: np.ndarray, camera: CameraSettings, axes: tuple[int, int], margin: float = 0.08
) -> CameraSettings:
    """An orthographic ``camera`` aimed at the moving sketch for a view whose picture shows the
    world ``axes`` (:data:`core.geometry.cameras.PLANE_AXES`): frames (K, N, 4, 3) sampled along
    every stroke, their bounding box over all frames; the target its centre and the half-extent
    the larger of its half-sides along ``axes``, times 1 + ``margin``. Every stroke of every frame
    is then in the view (up to the stroke's own width), and the motion's larger extent fills the
    picture but for the margin."""
    points = torch.as_tensor(np.asarray(frames, dtype=np.float32))
    basis, _ = bezier_basis(torch.linspace(0.0, 1.0, 16))
    samples = torch.einsum("sj,knjc->knsc", basis, points).reshape(-1, 3)  # (K·N·16, 3)
    finite = samples[torch.isfinite(samples).all(-1)]
    if finite.shape[0] == 0:
        raise Doodle4DError("The motion has no finite control points to frame.")
    low, high = finite.amin(0), finite.amax(0)
    centre, half = (low + high) / 2, (high - low) / 2
    extent = float(half[list(axes)].max()) * (1.0 + margin)
    if extent <= 0:  # every stroke at one point: the camera's own extent
        extent = camera.visible_height() / 2
    return replace(
        camera,
        orthographic=True,
        target=tuple(float(c) for c in centre),
        ortho_half_extent=extent,
        distance=max(camera.distance, 2.0 * extent + float((high - low).norm())),
    )


def gif_bytes(pictures: list[Image.Image], duration_ms: int) -> bytes:
    """An endlessly looping GIF with one frame per picture, ``duration_ms`` each, on one palette
    made from all of them. Written frame by frame with Pillow's GIF encoder
    (``GifImagePlugin.getheader``/``getdata``): its ``save_all`` merges a frame equal to the one
    before into it, so a motion that stands still for a while came out with fewer frames than the
    animation has (a sketch that does not move: one)."""
    strip = Image.new("RGB", (pictures[0].width, pictures[0].height * len(pictures)))
    for index, picture in enumerate(pictures):
        strip.paste(picture.convert("RGB"), (0, index * picture.height))
    palette = strip.quantize(256, dither=Image.Dither.NONE)
    frames = [p.convert("RGB").quantize(palette=palette, dither=Image.Dither.NONE) for p in pictures]
    header, _ = GifImagePlugin.getheader(frames[0], info={"loop": 0, "duration": duration_ms})
    data = [b"".join(GifImagePlugin.getdata(frame, duration=duration_ms)) for frame in frames]
    return b"".join(header) + b"".join(data) + b";"


def document_stage2_settings(document: SketchDocument) -> Stage2Settings:
    """The document's Stage II settings (its framing and stroke width), or the defaults."""
    return recorded_settings(document.settings, Stage2Settings, "motion", "stage2")


def write_views_png(document: SketchDocument, path: str | Path, size: int = 256) -> Path:
    """The four side views side by side, strokes coloured by depth (near blue, far orange)."""
    camera = document_camera(document, size)
    cameras = canonical_cameras(PREVIEW_VIEWS, camera)
    points = torch.tensor(document.control_points, dtype=torch.float32)
    rgb = depth_cue_rgb(render(points, cameras, document_raster(document), with_depth=True))  # (4, 3, H, W)
    strip = torch.cat(list(rgb), dim=2).permute(1, 2, 0)  # (H, 4W, 3)
    path = Path(path)
    with atomic_path(path) as tmp:
        Image.fromarray((strip.clamp(0, 1).numpy() * 255).round().astype(np.uint8)).save(tmp, format="PNG")
    return path


def document_camera(document: SketchDocument, size: int) -> CameraSettings:
    """The document's Stage I camera (distance, field of view, projection) at ``size``² pixels.
    A sketch of a mesh was drawn in the mesh's unit frame: the camera is moved and scaled with
    that frame (``settings["mesh_frame"]``), so it frames the sketch in the mesh's coordinates as
    Stage I saw it."""
    camera = recorded_settings(document.settings, CameraSettings, "stage1", "camera")
    camera = replace(camera, width=size, height=size)
    frame = MeshFrame.recorded(document.settings) or _frame_if_out_of_view(document, camera)
    if frame is None:
        return camera
    half = None if camera.ortho_half_extent is None else camera.ortho_half_extent * frame.scale
    return replace(
        camera,
        target=tuple(float(c) for c in frame.from_unit(camera.target)),
        distance=camera.distance * frame.scale,
        near=camera.near * frame.scale,
        ortho_half_extent=half,
    )


# A sketch whose bounding sphere leaves this ball around the camera's target (a generated one stays
# well inside: its init ball is 0.2) is framed as an artist's strokes are (a document exported from
# Blender after its object was moved far away, with no recorded mesh frame).
VIEW_BALL_RADIUS = 1.0


def _frame_if_out_of_view(document: SketchDocument, camera: CameraSettings) -> MeshFrame | None:
    points = document.control_points.reshape(-1, 3)
    if document.frames is not None:
        points = np.concatenate([points, document.frames.reshape(-1, 3)])
    lo, hi = points.min(0), points.max(0)
    centre = (lo + hi) / 2
    radius = float(np.linalg.norm(points - centre, axis=1).max())
    if np.linalg.norm(centre - np.asarray(camera.target)) + radius <= VIEW_BALL_RADIUS or not radius > 0:
        return None
    return MeshFrame.fit(points)


def document_raster(document: SketchDocument, stage: str = "stage1") -> RasterSettings:
    """The stroke width (and sampling) the document's ``stage`` (``"stage1"``, ``"stage2"``)
    drew with."""
    path = ("stage1",) if stage == "stage1" else ("motion", "stage2")
    return recorded_settings(document.settings, RasterSettings, *path, "raster")


# What the convergence plot leaves out: the schedules' own values and Stage I's top-view flag,
# not losses.
_NOT_PLOTTED = {"t", "alpha", "local", "top"}


def write_loss_plot(document: SketchDocument, path: str | Path) -> Path:
    """``loss.png``: the loss and each of its terms over the iterations, one panel per stage (the
    supplement's convergence curves), from the document's ``history``; each term on its own
    y-axis scale (symmetric log, as SDS losses are noisy and span decades)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    from matplotlib.figure import Figure

    stages = [(stage, terms) for stage, terms in document.history.items() if terms]
    if not stages:
        raise Doodle4DError("This sketch has no loss history to plot; it was made before 4-Doodle kept one.")
    figure = Figure(figsize=(6.4 * len(stages), 3.6), dpi=100, layout="constrained")
    for index, (stage, terms) in enumerate(stages):
        axes = figure.add_subplot(1, len(stages), index + 1)
        for name, values in terms.items():
            if name in _NOT_PLOTTED:
                continue
            series = np.array([np.nan if v is None else v for v in values], dtype=float)
            axes.plot(np.arange(1, len(series) + 1), series, label=name, linewidth=1.0)
        made = {Stage.STAGE1: "sketch", Stage.STAGE2: "motion"}.get(stage)
        axes.set_title(f"{stage_label(stage)} ({made})" if made else stage)
        axes.set_xlabel("iteration")
        axes.set_ylabel("loss")
        axes.set_yscale("symlog", linthresh=1e-3)
        axes.grid(True, alpha=0.3)
        axes.legend(fontsize="small")
    path = Path(path)
    with atomic_path(path) as tmp:
        figure.savefig(tmp, format="png")
    return path


def write_outputs(document: SketchDocument, folder: str | Path) -> list[Path]:
    """Everything the batch writes but the .blend: sketch.json, views.png, loss.png (when the
    document has a loss history), the motion GIFs (when animated), view_<name>.svg for the four
    side views, sketch.glb and sketch.usda (both animated when the sketch moves)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = [document.save(folder / "sketch.json"), write_views_png(document, folder / "views.png")]
    if any(document.history.values()):
        written.append(write_loss_plot(document, folder / "loss.png"))
    if document.frames is not None:
        written += write_motion_gifs(document, folder)
    written += [write_svg(document, folder / f"view_{view}.svg", view) for view in PREVIEW_VIEWS]
    written.append(write_glb(document, folder / "sketch.glb"))
    written.append(write_usd(document, folder / "sketch.usda"))
    return written
