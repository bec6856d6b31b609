"""Guidance by name: what a request asks for becomes a guidance through this registry, so the stage
runners never hold an if-chain of priors, and a new prior is one registered factory.

Each factory takes the request, the resolved device and the run's inputs that are not settings
(``mesh``: geometry sent from Blender instead of a file; ``models``: the
:class:`~core.models.cache.ModelCache` a job keeps its models in, or None) and returns
``(guidance, weight)``, or
None when the request does not ask for it (no prompt, no mesh). Stage I's factories that apply are
summed (:class:`CombinedGuidance`), in the order they were registered. Factories import their
models lazily, so looking up the registry loads no model library.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import torch

from ..config.requests import AnimateRequest, GenerateRequest, stage1_settings
from ..config.stages import Stage
from ..errors import Doodle4DError
from ..models.cache import ModelCache
from .base import Guidance

Factory = Callable[[Any, torch.device, dict[str, Any]], "tuple[Guidance, float] | None"]
GUIDANCES: dict[str, tuple[str, Factory]] = {}


def register(name: str, stage: str) -> Callable[[Factory], Factory]:
    """``@register("sd", "stage1")`` adds a factory for a stage's requests under ``name``; a name
    already registered is refused (two factories would otherwise silently become one)."""

    def add(factory: Factory) -> Factory:
        if name in GUIDANCES:
            known = GUIDANCES[name][1].__qualname__
            raise ValueError(f"A guidance named {name!r} is registered already ({known}).")
        GUIDANCES[name] = (stage, factory)
        return factory

    return add


def build_guidance(
    request: GenerateRequest | AnimateRequest,
    device: torch.device,
    *,
    mesh: Any = None,
    models: ModelCache | None = None,
) -> Guidance:
    """The guidance ``request`` asks for: every registered factory of its stage that applies.
    ``mesh``: a loaded mesh (trimesh) to sketch instead of ``request.mesh``'s file; ``models``:
    where the model guidances load their models through, kept between jobs (None: loaded afresh)."""
    from .combined import CombinedGuidance

    stage = Stage.STAGE1 if isinstance(request, GenerateRequest) else Stage.STAGE2
    parts = [
        part
        for kind, factory in GUIDANCES.values()
        if kind == stage and (part := factory(request, device, {"mesh": mesh, "models": models})) is not None
    ]
    if not parts:
        raise Doodle4DError(
            "Nothing to draw: give a prompt, a mesh, or both."
            if stage == Stage.STAGE1
            else "The motion prompt is empty: describe the motion, e.g. 'a horse galloping'."
        )
    return parts[0][0] if len(parts) == 1 else CombinedGuidance(parts)


@register("sd", Stage.STAGE1)
def _image_sds(request: GenerateRequest, device: torch.device, inputs: dict) -> tuple[Guidance, float] | None:
    if not request.prompt.strip():
        return None
    from .sd import StableDiffusionGuidance

    settings = dataclasses.replace(request.image, **prior_knobs(request, device))
    return StableDiffusionGuidance(settings, request.prompt, models=inputs.get("models")), 1.0


@register("mesh", Stage.STAGE1)
def _mesh(request: GenerateRequest, device: torch.device, inputs: dict) -> tuple[Guidance, float] | None:
    mesh = inputs.get("mesh")
    if mesh is None and not request.mesh:
        return None
    from ..mesh.loading import load_mesh
    from .mesh import MeshGuidance

    settings = request.mesh_sketch
    settings.validate()
    if mesh is None:
        mesh = load_mesh(request.mesh, settings.up)
    camera = stage1_settings(request, has_mesh=True).camera  # a mesh alone renders smaller
    return MeshGuidance(mesh, camera, request.stage1.raster, settings), settings.weight


@register("video_sd", Stage.STAGE2)
def _video_sds(request: AnimateRequest, device: torch.device, inputs: dict) -> tuple[Guidance, float] | None:
    if not request.motion_prompt.strip():
        return None
    from .video import VideoSDSGuidance

    settings = dataclasses.replace(request.video, **prior_knobs(request, device))
    if request.low_memory:
        settings.batch_views = False
    return VideoSDSGuidance(settings, request.motion_prompt, models=inputs.get("models")), 1.0


def prior_knobs(request: GenerateRequest | AnimateRequest, device: torch.device) -> dict[str, Any]:
    """The prior settings a request's ``device``, ``precision`` and ``low_memory`` stand for: low
    memory forces VAE slicing and checkpointing on; otherwise the prior's own values stay (None:
    auto, on for the CPU)."""
    knobs: dict[str, Any] = {"device": str(device), "dtype": request.precision}
    if request.low_memory:
        knobs.update(enable_vae_slicing=True, gradient_checkpointing=True)
    return knobs
