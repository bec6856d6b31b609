"""One generation job, as the batch CLI and the worker run it: request in, sketch document out.

The request names the guidance by data (a prompt and an image model, a mesh, or both); this module
builds the guidance, runs Stage I and returns a :class:`SketchDocument` that records the settings.
"""

from __future__ import annotations

import gc
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from .cameras import CameraSettings, canonical_cameras
from .config import to_dict
from .devices import resolve_device
from .errors import Doodle4DError
from .guidance.base import Guidance
from .job import CancelToken, ProgressCallback
from .raster import RasterSettings, depth_cue_rgb, render
from .sketch import SketchDocument
from .stage1 import Stage1Settings, run_stage1
from .stage2 import Stage2Settings, run_stage2

PREVIEW_VIEWS = ("front", "left", "right", "back")


@dataclass
class GenerateRequest:
    """``prompt`` with ``image_model`` drives text SDS; ``mesh`` adds (or, without a prompt, is)
    the weight-free mesh guidance, weighted by ``mesh_weight`` when both are given.

    ``precision`` is the diffusion model's dtype (``auto``, ``fp32``, ``fp16``, ``bf16``; see
    ``core.devices.default_dtype``); ``low_memory`` encodes the views one at a time and recomputes
    the VAE encoder in the backward on every device (on the CPU it is so by default: it costs no
    time there; README "Models")."""

    prompt: str = ""
    seed: int = 0
    device: str = "auto"
    precision: str = "auto"
    low_memory: bool = False
    image_model: str = ""
    guidance_scale: float = 7.5
    sds_resolution: int = 512
    mesh: str = ""
    mesh_weight: float = 1.0
    stage1: Stage1Settings = field(default_factory=Stage1Settings)


def model_knobs(request: GenerateRequest | AnimateRequest) -> dict:
    """The guidance settings a request's ``precision`` and ``low_memory`` stand for: low memory
    forces VAE slicing and checkpointing on; otherwise they stay ``None`` (auto, on for the CPU)."""
    forced = True if request.low_memory else None
    return {"dtype": request.precision, "enable_vae_slicing": forced, "gradient_checkpointing": forced}


def build_guidance(request: GenerateRequest, device: torch.device) -> Guidance:
    from .guidance.combined import CombinedGuidance

    parts: list[tuple[Guidance, float]] = []
    if request.prompt.strip():
        from .guidance.sd import DEFAULT_MODEL, SDSettings, StableDiffusionGuidance

        settings = SDSettings(
            model=request.image_model or DEFAULT_MODEL,
            device=str(device),
            guidance_scale=request.guidance_scale,
            resolution=request.sds_resolution,
            **model_knobs(request),
        )
        parts.append((StableDiffusionGuidance(settings, request.prompt), 1.0))
    if request.mesh:
        from .mesh import MeshGuidance, load_mesh

        mesh = MeshGuidance(load_mesh(request.mesh), request.stage1.camera, request.stage1.raster)
        parts.append((mesh, request.mesh_weight))
    if not parts:
        raise Doodle4DError("Nothing to draw: give a prompt, a mesh, or both.")
    return parts[0][0] if len(parts) == 1 else CombinedGuidance(parts)


def generate(
    request: GenerateRequest,
    *,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
    checkpoint: str | Path | None = None,
    init_points: np.ndarray | None = None,
    guidance: Guidance | None = None,
) -> tuple[SketchDocument, bool]:
    """Run Stage I for ``request`` (with ``guidance`` if already built from it). Returns the
    document and whether it was cancelled."""
    device = resolve_device(request.device)
    guidance = guidance or build_guidance(request, device)
    result = run_stage1(
        guidance,
        request.stage1,
        seed=request.seed,
        init_points=init_points,
        device=device,
        progress=progress,
        cancel=cancel,
        checkpoint=checkpoint,
    )
    settings = {**to_dict(request), "device": str(device), **resolved_dtype(guidance)}
    document = result.document(request.prompt, request.seed, settings)
    return document, result.cancelled


@dataclass
class AnimateRequest:
    """Stage II for an existing sketch: ``motion_prompt`` under the ``video_model`` prior.

    ``precision`` as for :class:`GenerateRequest`; ``low_memory`` also runs the two views through
    the video model one at a time."""

    motion_prompt: str = ""
    seed: int = 0
    device: str = "auto"
    precision: str = "auto"
    low_memory: bool = False
    video_model: str = ""
    guidance_scale: float = 30.0
    stage2: Stage2Settings = field(default_factory=Stage2Settings)


def animate(
    document: SketchDocument,
    request: AnimateRequest,
    *,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
    checkpoint: str | Path | None = None,
    guidance: Guidance | None = None,
) -> tuple[SketchDocument, bool]:
    """Run Stage II on ``document``'s strokes; returns the animated document and whether it was
    cancelled (then the frames are those reached so far)."""
    device = resolve_device(request.device)
    if guidance is None:
        guidance = build_video_guidance(request, device)
    result = run_stage2(
        guidance,
        document.control_points,
        request.stage2,
        seed=request.seed,
        device=device,
        progress=progress,
        cancel=cancel,
        checkpoint=checkpoint,
    )
    settings = {**to_dict(request), "device": str(device), **resolved_dtype(guidance)}
    return result.document(document, request.motion_prompt, settings, request.stage2.fps), result.cancelled


def resolved_dtype(guidance: Guidance) -> dict[str, str]:
    """``{"model_dtype": "bfloat16"}``: what ``precision="auto"`` became, for the sketch's record
    (empty for weight-free guidance such as a mesh)."""
    for part in [guidance, *(g for g, _ in getattr(guidance, "parts", []))]:
        dtype = getattr(part, "dtype", None)
        if isinstance(dtype, torch.dtype):
            return {"model_dtype": str(dtype).removeprefix("torch.")}
    return {}


def build_video_guidance(request: AnimateRequest, device: torch.device) -> Guidance:
    from .guidance.video import DEFAULT_VIDEO_MODEL, VideoSDSettings, VideoSDSGuidance

    settings = VideoSDSettings(
        model=request.video_model or DEFAULT_VIDEO_MODEL,
        device=str(device),
        guidance_scale=request.guidance_scale,
        num_frames=request.stage2.num_frames,
        resolution=request.stage2.camera.height,
        batch_views=not request.low_memory,
        **model_knobs(request),
    )
    return VideoSDSGuidance(settings, request.motion_prompt)


def write_motion_gifs(document: SketchDocument, folder: str | Path, size: int = 256) -> list[Path]:
    """``motion_front.gif`` and ``motion_side.gif``: the frames seen from the front and the right,
    strokes depth-coloured, one GIF frame per animation frame at the document's fps."""
    if document.frames is None:
        raise Doodle4DError("This sketch has no motion to write as GIFs; animate it first.")
    from .cameras import MOTION_VIEWS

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
        partial = path.with_name(path.name + ".partial")
        pictures[0].save(
            partial,
            format="GIF",
            save_all=True,
            append_images=pictures[1:],
            duration=round(1000 / document.fps),
            loop=0,
        )
        partial.replace(path)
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
    partial = path.with_name(path.name + ".partial")
    Image.fromarray((strip.clamp(0, 1).numpy() * 255).round().astype(np.uint8)).save(partial, format="PNG")
    partial.replace(path)
    return path


def document_camera(document: SketchDocument, size: int) -> CameraSettings:
    """The document's Stage I camera (distance, field of view, projection) at ``size``² pixels, so
    previews and metrics see the sketch as the guidance did; the default camera when none is set."""
    stage1 = document.settings.get("stage1", {}) if isinstance(document.settings, dict) else {}
    stored = dict(stage1.get("camera") or {})
    if "target" in stored:
        stored["target"] = tuple(stored["target"])
    known = {f.name for f in fields(CameraSettings)}
    kept = {k: v for k, v in stored.items() if k in known}
    return CameraSettings(**{**kept, "width": size, "height": size})



def pipeline(
    generate_request: GenerateRequest,
    animate_request: AnimateRequest | None = None,
    *,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
) -> tuple[SketchDocument, bool]:
    """Stage I, then (with ``animate_request``) Stage II. Returns the document and whether it was
    cancelled.

    The image model is loaded and the video model checked (reference, folder, UNet class; no
    weights) first, so a wrong model fails in seconds rather than after Stage I; the video model is
    loaded only once Stage I's models are released, so a run needs the larger stage's memory, not
    the sum (README "Speed and memory")."""
    from .guidance.video import DEFAULT_VIDEO_MODEL, check_video_model

    device = resolve_device(generate_request.device)
    guidance = build_guidance(generate_request, device)
    if animate_request is not None:
        check_video_model(animate_request.video_model or DEFAULT_VIDEO_MODEL)
    document, cancelled = generate(generate_request, guidance=guidance, progress=progress, cancel=cancel)
    del guidance
    release_memory(device)
    if animate_request is not None and not cancelled:
        document, cancelled = animate(document, animate_request, progress=progress, cancel=cancel)
    return document, cancelled


def release_memory(device: torch.device) -> None:
    """Return freed model memory: collect cycles, and hand cached CUDA blocks back to the driver."""
    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()


def write_outputs(document: SketchDocument, folder: str | Path) -> list[Path]:
    """Everything the batch writes but the .blend: sketch.json, views.png, the motion GIFs (when
    animated), view_<name>.svg for the four side views and sketch.glb."""
    from .exports import write_glb, write_svg

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = [document.save(folder / "sketch.json"), write_views_png(document, folder / "views.png")]
    if document.frames is not None:
        written += write_motion_gifs(document, folder)
    written += [write_svg(document, folder / f"view_{view}.svg", view) for view in PREVIEW_VIEWS]
    written.append(write_glb(document, folder / "sketch.glb"))
    return written
