"""The stages as the worker and the batch run them: a request in, a sketch document out.

A request (:mod:`core.settings`) names its guidance by data (a prompt and an image model, a mesh,
or both; a motion prompt and a video model); :func:`~core.guidance.registry.build_guidance` makes
it, the stage runs, and the document records every setting used and what ``auto`` resolved to.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from .config import to_dict
from .devices import release_memory, resolve_device
from .guidance.base import Guidance
from .guidance.registry import build_guidance
from .loop import CancelToken, ProgressCallback
from .settings import AnimateRequest, GenerateRequest
from .sketch import SketchDocument
from .stage1 import run_stage1
from .stage2 import run_stage2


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
    settings = recorded_settings(request, device, guidance)
    document = result.document(request.prompt, request.seed, settings)
    return document, result.cancelled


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
    guidance = guidance or build_guidance(request, device)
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
    settings = recorded_settings(request, device, guidance)
    return result.document(document, request.motion_prompt, settings, request.stage2.fps), result.cancelled


def recorded_settings(
    request: GenerateRequest | AnimateRequest, device: torch.device, guidance: Guidance
) -> dict:
    """What a document records of its run: the request, the device it ran on and, for a model
    guidance, what ``precision="auto"`` became (``"model_dtype": "bfloat16"``)."""
    settings = {**to_dict(request), "device": str(device)}
    for part in [guidance, *(g for g, _ in getattr(guidance, "parts", []))]:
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
) -> tuple[SketchDocument, bool]:
    """Stage I, then (with ``animate_request``) Stage II. Returns the document and whether it was
    cancelled.

    The image model is loaded and the video model checked (reference, folder, UNet class; no
    weights) first, so a wrong model fails in seconds rather than after Stage I; the video model is
    loaded only once Stage I's models are released, so a run needs the larger stage's memory, not
    the sum (README "Speed and memory")."""
    from .guidance.video import check_video_model

    device = resolve_device(generate_request.device)
    guidance = build_guidance(generate_request, device)
    if animate_request is not None:
        check_video_model(animate_request.video.model, animate_request.video.allow_pickle)
    document, cancelled = generate(generate_request, guidance=guidance, progress=progress, cancel=cancel)
    del guidance
    release_memory(device)
    if animate_request is not None and not cancelled:
        document, cancelled = animate(document, animate_request, progress=progress, cancel=cancel)
    return document, cancelled
