"""The stages as the worker and the batch run them: a request in, a sketch document out.

A request (:mod:`core.config.settings`) names its guidance by data (a prompt and an image model, a mesh,
or both; a motion prompt and a video model); :func:`~core.guidance.registry.build_guidance` makes
it, the stage runs, and the document records every setting used and what ``auto`` resolved to.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..config.fields import to_dict
from ..config.limits import locked_strokes
from ..config.requests import AnimateRequest, GenerateRequest, Stage2Settings, stage1_settings
from ..config.settings import Stage1Settings
from ..document.sketch import SketchDocument
from ..errors import Doodle4DError
from ..geometry.initialization import strokes_from_array
from ..geometry.unit_frame import MeshFrame
from ..guidance.base import Guidance
from ..guidance.combined import guidance_parts
from ..guidance.mesh import MeshGuidance
from ..guidance.registry import build_guidance
from ..models.cache import ModelCache
from ..models.devices import release_memory, resolve_device
from ..models.threads import ThreadPolicy, work_of
from .loop import CancelToken, ProgressCallback, ProgressReport
from .stage1 import STAGE, run_stage1
from .stage2 import run_stage2


def generate(
    request: GenerateRequest,
    *,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
    checkpoint: str | Path | None = None,
    init_points: np.ndarray | None = None,
    locked: Sequence[int] = (),
    guidance: Guidance | None = None,
    mesh: Any = None,
    models: ModelCache | None = None,
) -> tuple[SketchDocument, bool]:
    """Run Stage I for ``request`` (with ``guidance`` if already built from it; ``mesh``: geometry
    to sketch instead of ``request.mesh``'s file; ``models``: the cache its model is loaded
    through, kept between jobs, or None). Returns the document and whether it was cancelled.

    With a mesh, Stage I runs in the mesh's unit frame (:class:`core.geometry.unit_frame.MeshFrame`): the
    strokes start on its lines, and the document's control points, ``init_points`` and the
    live preview's points are in the mesh's own coordinates (the document records the frame as
    ``settings["mesh_frame"]``).

    ``init_points`` (an artist's strokes, in their own place and size) are refined in a unit
    frame fitted to them the same way, so a sketch drawn at any scale is seen by the cameras as
    a generated one is; ``locked`` of them stay exactly as given and ``request.new_strokes`` are
    added (*Complete*, :func:`core.geometry.initialization.starting_strokes`). The document records
    ``settings["start"]``: how many strokes were given, which were locked, how many added."""
    device = resolve_device(request.device)
    guidance = guidance or build_guidance(request, device, mesh=mesh, models=models)
    meshes = [part for part in guidance_parts(guidance) if isinstance(part, MeshGuidance)]
    frame = meshes[0].frame if meshes else None
    settings = stage1_settings(request, has_mesh=bool(meshes))
    given, keep, exact, from_lines = None, [], None, False
    if init_points is not None:
        given = strokes_from_array(init_points).numpy()
        exact = _as_given(init_points)
        keep = locked_strokes(locked, len(given))
        if frame is None:
            if not np.ptp(given.reshape(-1, 3), axis=0).any():
                raise Doodle4DError("The given strokes have no extent: all their points coincide.")
            frame = MeshFrame.fit(given.reshape(-1, 3), STROKE_FRAME_RADIUS)
        init_points = frame.to_unit(given)
    elif locked:
        raise Doodle4DError("Strokes can be locked only when the run starts from given strokes.")
    elif frame is not None and request.mesh_sketch.init_from_lines:
        init_points = meshes[0].initial_strokes(settings.init.num_strokes)
        from_lines = True
    if frame is not None:
        progress = _in_frame(progress, frame)
    threads = ThreadPolicy(request.threads, device.type, stage1_work(guidance, settings))
    threads.start()
    if from_lines and progress is not None:  # the strokes on the mesh's lines, shown before iteration 1
        start = np.asarray(init_points)
        progress(
            ProgressReport(
                STAGE, 0, settings.iterations, 0.0, control_points=start, lines_cached=meshes[0].cache_hit
            )
        )
    result = run_stage1(
        guidance,
        settings,
        seed=request.seed,
        init_points=init_points,
        locked=keep,
        add_strokes=request.new_strokes if keep else 0,
        device=device,
        progress=threads.watching(progress),
        cancel=cancel,
        checkpoint=checkpoint,
    )
    recorded = settings_record(request, device, guidance, threads)
    recorded["stage1"] = to_dict(settings)
    if frame is not None:
        result.control_points = frame.from_unit(result.control_points).astype(np.float32)
        recorded["mesh_frame"] = frame.to_dict()
    if given is not None:
        # Exactly as the artist drew them, at the precision given (a float64 file's locked strokes
        # stay float64), not as the optimisation's float32 or the frame's round trip leaves them.
        result.control_points = result.control_points.astype(np.result_type(result.control_points, exact))
        result.control_points[keep] = exact[keep]
        added = len(result.control_points) - len(given)
        recorded["start"] = {"given": len(given), "locked": keep, "added": added}
    document = result.document(request.prompt, request.seed, recorded)
    return document, result.cancelled


def _as_given(points: Any) -> np.ndarray:
    """The starting strokes as numbers at the precision they came in (float32 or float64; other
    kinds, e.g. ints or lists, as float64), for the locked ones to come back bit for bit."""
    array = points.detach().cpu().numpy() if isinstance(points, torch.Tensor) else np.asarray(points)
    return array if array.dtype in (np.float32, np.float64) else array.astype(np.float64)


# The bounding-sphere radius an artist's strokes are fitted to: a generated sketch's size (its
# strokes start in a ball of 0.2 and spread to about 0.35 under the default cameras), as a mesh's.
STROKE_FRAME_RADIUS = 0.35


def _in_frame(progress: ProgressCallback | None, frame) -> ProgressCallback | None:
    """``progress`` with the preview's unit-frame points mapped into ``frame``'s coordinates."""
    if progress is None:
        return None

    def report(event: ProgressReport) -> None:
        if event.control_points is not None:
            event = dataclasses.replace(event, control_points=frame.from_unit(event.control_points))
        progress(event)

    return report


def animate(
    document: SketchDocument,
    request: AnimateRequest,
    *,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
    checkpoint: str | Path | None = None,
    guidance: Guidance | None = None,
    models: ModelCache | None = None,
) -> tuple[SketchDocument, bool]:
    """Run Stage II on ``document``'s strokes (its video model loaded through ``models`` as for
    :func:`generate`); returns the animated document and whether it was
    cancelled (then the frames are those reached so far). A sketch of a mesh moves in the
    mesh's unit frame (its motion is learnt at the scale the defaults are made for) and its
    frames come back in the mesh's coordinates. A document with ``pinned`` frames is animated
    again around them: its frames are the starting motion and the pinned ones stay as they are
    (:func:`core.optim.stage2.run_stage2` ``initial`` and ``pins``)."""
    device = resolve_device(request.device)
    guidance = guidance or build_guidance(request, device, models=models)
    frame = MeshFrame.recorded(document.settings)
    points = document.control_points if frame is None else frame.to_unit(document.control_points)
    initial = pins = None
    if document.pinned:
        initial = document.frames if frame is None else frame.to_unit(document.frames)
        pins = {k: initial[k] for k in document.pinned}
    if frame is not None:
        progress = _in_frame(progress, frame)
    threads = ThreadPolicy(request.threads, device.type, stage2_work(guidance, request.stage2))
    threads.start()
    result = run_stage2(
        guidance,
        points,
        request.stage2,
        seed=request.seed,
        device=device,
        progress=threads.watching(progress),
        cancel=cancel,
        checkpoint=checkpoint,
        initial=initial,
        pins=pins,
    )
    if frame is not None:
        result.frames = frame.from_unit(result.frames).astype(np.float32)
    if pins:  # exactly as the animator set them, at their precision, not as float32 leaves them
        result.frames = result.frames.astype(np.result_type(result.frames, document.frames))
        result.frames[document.pinned] = document.frames[document.pinned]
    settings = settings_record(request, device, guidance, threads)
    if result.search is not None:  # what the prior chose to start from (Stage2Settings.motion_search)
        settings["motion_search_result"] = result.search
    fps = request.stage2.fps
    return result.document(document, request.motion_prompt, settings, fps, document.pinned), result.cancelled


def stage1_work(guidance: Guidance, settings: Stage1Settings) -> float:
    """Stage I's multiply-adds per iteration, for the thread policy: the views it renders on
    average (the top view with its probability) through the prior, and their pixels."""
    views = len(settings.views) + settings.top_view_probability
    camera = settings.camera
    pixels = round(views * camera.width * camera.height)
    return work_of(prior_work(guidance, views, max(camera.width, camera.height)), pixels)


def stage2_work(guidance: Guidance, settings: Stage2Settings) -> float:
    """Stage II's: the front and side videos' frames through the prior, and their pixels."""
    frames = 2 * settings.num_frames
    camera = settings.camera
    return work_of(
        prior_work(guidance, frames, max(camera.width, camera.height)), frames * camera.width * camera.height
    )


def prior_work(guidance: Guidance, images: float, size: int) -> float:
    """What the model guidances among ``guidance``'s parts cost for ``images`` of ``size`` px
    (``FrozenPrior.work``); a weight-free guidance costs no more than its renders."""
    return sum(part.work(images, size) for part in guidance_parts(guidance) if hasattr(part, "work"))


def settings_record(
    request: GenerateRequest | AnimateRequest,
    device: torch.device,
    guidance: Guidance,
    threads: ThreadPolicy | None = None,
) -> dict:
    """What a document records of its run: the request, the device it ran on, the CPU threads it
    used and why (``"threads_used"``, :meth:`core.models.threads.ThreadPolicy.record`) and, for a model
    guidance, what ``precision="auto"`` became (``"model_dtype": "bfloat16"``)."""
    settings = {**to_dict(request), "device": str(device)}
    if threads is not None:
        settings["threads_used"] = threads.record()
    for part in guidance_parts(guidance):
        dtype = getattr(part, "dtype", None)
        if isinstance(dtype, torch.dtype):
            settings["model_dtype"] = str(dtype).removeprefix("torch.")
            break
    return settings


def pipeline(
    generate_request: GenerateRequest,
    animate_request: AnimateRequest | None = None,
    *,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
    mesh: Any = None,
    init_points: np.ndarray | None = None,
    locked: Sequence[int] = (),
    models: ModelCache | None = None,
) -> tuple[SketchDocument, bool]:
    """Stage I, then (with ``animate_request``) Stage II. Returns the document and whether it was
    cancelled. ``mesh``, ``init_points``, ``locked`` and ``models`` as for :func:`generate`.

    The image model is loaded and the video model checked (reference, folder, UNet class; no
    weights) first, so a wrong model fails in seconds rather than after Stage I; the video model is
    loaded only once Stage I's models are released, so a run needs the larger stage's memory, not
    the sum (docs/performance.md, "What a run needs")."""
    device = resolve_device(generate_request.device)
    guidance = build_guidance(generate_request, device, mesh=mesh, models=models)
    if animate_request is not None:
        from ..guidance.video import check_video_model  # diffusers: only a run that animates

        check_video_model(animate_request.video.model, animate_request.video.allow_pickle)
    document, cancelled = generate(
        generate_request,
        guidance=guidance,
        progress=progress,
        cancel=cancel,
        mesh=mesh,
        init_points=init_points,
        locked=locked,
    )
    del guidance
    release_memory(device)
    if animate_request is not None and not cancelled:
        document, cancelled = animate(
            document, animate_request, progress=progress, cancel=cancel, models=models
        )
    return document, cancelled
