"""The priors' settings (Stable Diffusion, the video model), Stage II's, and the two requests that
bundle a run (:class:`GenerateRequest`, :class:`AnimateRequest`); :data:`OPTIONS`, the one table of
the knobs an artist or a pipeline sets (the panel's properties and the batch's flags are made from
it, so a default, a description or a bound changes in one line). Standard library only.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from ..errors import Doodle4DError
from .limits import (
    MAX_FPS,
    MAX_GUIDANCE_SCALE,
    MAX_IMAGE_SIZE,
    MAX_ITERATIONS,
    MAX_LEARNING_RATE,
    MAX_MODEL_REF_CHARS,
    MAX_PERP_NEG,
    MAX_PROMPT_CHARS,
    MAX_RUN_FRAMES,
    MAX_RUN_STROKES,
    MAX_SEED,
    MAX_THREADS,
    MAX_VIDEO_SIZE,
    MAX_WEIGHT,
    MIN_FPS,
)
from .settings import (
    DEFAULT_IMAGE_MODEL,
    DEFAULT_TINY_ENCODER,
    DEFAULT_VIDEO_MODEL,
    DEVICES,
    ENCODERS,
    PRECISIONS,
    AugmentSettings,
    CameraSettings,
    MeshSettings,
    RasterSettings,
    Schedule,
    Stage1Settings,
    _positive_int,
    setting,
)


def encoder_setting() -> Any:
    """The ``encoder`` field of both guidance settings: what encodes the renders for SDS."""
    return setting(
        "vae",
        doc="What encodes the rendered views for SDS: vae (the model's own) or tiny (TAESD, faster)",
        choices=ENCODERS,
    )


def t_min_setting(default: float) -> Any:
    """The ``t_min`` field of both guidance settings: a fraction of the training timesteps."""
    return setting(
        default, doc="Least diffusion timestep, a fraction of the training steps", min=0.0, max=1.0
    )


def tiny_encoder_setting() -> Any:
    """The ``tiny_encoder_model`` field of both guidance settings."""
    return setting(
        DEFAULT_TINY_ENCODER,
        doc="Tiny SDS encoder (TAESD AutoencoderTiny): hub id or diffusers folder",
        max_chars=MAX_MODEL_REF_CHARS,
    )


@dataclass
class SDSettings:
    """Stage I image-SDS settings, with the paper's defaults.

    ``model``: a hub id, a local diffusers folder, or one ``.safetensors`` (or, with
    ``allow_pickle``, ``.ckpt``) file. ``single_file_config``: the diffusers folder or hub id
    whose configs describe a single file (architecture, scheduler, prediction type); empty means
    guess SD 1.5 / SD 2.1 from the checkpoint's keys.
    ``t_min`` and the ``t_max`` schedule: t ~ U[t_min, t_max(step)] as fractions of the
    scheduler's ``num_train_timesteps``; t_max decays linearly from 0.8 to 0.6 over the run.
    ``resolution``: images are resized (bilinear) to this square size before the VAE.
    ``enable_vae_slicing`` encodes the views one at a time (lower peak memory in the forward);
    ``gradient_checkpointing`` recomputes the VAE encoder in the backward instead of storing
    its activations (the UNet never needs it: it runs without gradients).
    ``channels_last``: channels-last convolution weights for the UNet and VAE. For these three,
    ``None`` is auto: on for the CPU, off on CUDA/MPS (``core.models.devices.auto_on_cpu``).
    ``augment``: LiveSketch's augmentation of each view before SDS (off by default for images).
    ``encoder``: what encodes the views for SDS: ``vae`` (the model's own VAE encoder) or ``tiny``
    (``tiny_encoder_model``, a TAESD ``AutoencoderTiny``: a few times faster forward and backward;
    its latents are already in the UNet's scaled space, so only the encoder's Jacobian changes).
    Off by default until real weights show the quality holds (docs/performance.md, "What the
    defaults are, and why").
    ``device`` and ``dtype`` are the request's ``device`` and ``precision`` in a run.
    """

    model: str = setting(
        DEFAULT_IMAGE_MODEL,
        doc="Stable Diffusion: hub id, diffusers folder or .safetensors file",
        max_chars=MAX_MODEL_REF_CHARS,
    )
    single_file_config: str = ""
    guidance_scale: float = setting(
        7.5, doc="Classifier-free guidance scale of Stage I", min=0.0, soft_max=50.0, max=MAX_GUIDANCE_SCALE
    )
    t_min: float = t_min_setting(0.02)
    t_max: Schedule = field(default_factory=lambda: Schedule(0.8, 0.6))
    resolution: int = setting(
        512, doc="Image size the Stable Diffusion model sees", min=8, max=MAX_IMAGE_SIZE
    )
    device: str = "auto"
    dtype: str = "auto"
    allow_pickle: bool = False
    view_prompt: str = "A {view} view of {prompt}"
    negative_prompt: str = setting(
        "",
        doc="What the views should not show: classifier-free guidance's negative prompt (empty: none)",
        max_chars=MAX_PROMPT_CHARS,
    )
    enable_vae_slicing: bool | None = None
    gradient_checkpointing: bool | None = None
    channels_last: bool | None = None
    augment: AugmentSettings = field(default_factory=AugmentSettings)
    encoder: str = encoder_setting()
    tiny_encoder_model: str = tiny_encoder_setting()


@dataclass
class VideoSDSettings:
    """Stage II video-SDS settings, with the paper's / LiveSketch's defaults.

    ``model``: a hub id or a local diffusers folder of a text-to-video model with a
    UNet3DConditionModel (ModelScope); it is not published as a single file, so files are refused.
    ``t_min`` and the ``t_max`` schedule: t ~ U[t_min, t_max(step)] as fractions of
    ``num_train_timesteps``; t_max decays linearly from LiveSketch's 0.95 to Stage I's final 0.6
    (the paper: Stage II "follows similar progressive strategies"), so large moves are settled
    early and detail late. ``augment``: LiveSketch's clip augmentation, on by default.
    The frames are those Stage II renders (:class:`Stage2Settings` ``num_frames`` and camera);
    ``resolution`` resizes them (bilinear) before the VAE, ``None`` keeps their own size.
    ``batch_views``: all views and both CFG branches in ONE UNet call of batch 2V; False runs
    one view at a time (batch 2), the same result with a lower peak memory.
    ``enable_vae_slicing`` encodes the V·K frames one at a time (lower peak memory in the forward);
    ``gradient_checkpointing`` recomputes the VAE encoder in the backward instead of storing its
    activations for all V·K frames. ``allow_pickle``: accept ``.bin`` weights in the folder.
    ``channels_last``: channels-last weights for the 2D convolutions of the UNet3D and VAE. For
    slicing, checkpointing and channels-last ``None`` is auto: on for the CPU, off on CUDA/MPS.
    ``encoder`` and ``tiny_encoder_model`` as for :class:`SDSettings` (TAESD encodes the frames one
    by one, as the VAE does).
    """

    model: str = setting(
        DEFAULT_VIDEO_MODEL,
        doc="Text-to-video model: hub id or diffusers folder",
        max_chars=MAX_MODEL_REF_CHARS,
    )
    guidance_scale: float = setting(
        30.0,
        doc="Classifier-free guidance scale of Stage II",
        min=0.0,
        soft_max=100.0,
        max=MAX_GUIDANCE_SCALE,
    )
    t_min: float = t_min_setting(0.05)
    t_max: Schedule = field(default_factory=lambda: Schedule(0.95, 0.6))
    resolution: int | None = setting(
        None, doc="Frame size the video model sees (empty: Stage II's own)", min=8, max=MAX_VIDEO_SIZE
    )
    device: str = "auto"
    dtype: str = "auto"
    negative_prompt: str = setting(
        "",
        doc="How it should not move: Stage II's negative prompt (empty: none; with the toy video prior, "
        "the opposite turn when the motion is a turn)",
        max_chars=MAX_PROMPT_CHARS,
    )
    perp_neg: float = setting(
        0.0,
        doc="Perp-Neg's weight (Armandpour et al. 2023): 0 puts the negative prompt in the "
        "unconditional branch's place, as diffusers does; w > 0 keeps that branch and pushes away, "
        "times w, from the negative's part perpendicular to the prompt's (a third UNet branch)",
        min=0.0,
        max=MAX_PERP_NEG,
    )
    batch_views: bool = True
    enable_vae_slicing: bool | None = None
    gradient_checkpointing: bool | None = None
    channels_last: bool | None = None
    allow_pickle: bool = False
    augment: AugmentSettings = setting(
        doc="Warp each clip (random perspective and crop) before video SDS, as LiveSketch does",
        factory=lambda: AugmentSettings(enabled=True),
    )
    encoder: str = encoder_setting()
    tiny_encoder_model: str = tiny_encoder_setting()


# -------------------------------------------------------------------------------------- Stage II


@dataclass
class Stage2Settings:
    """The paper's Stage II defaults (§4.1: Adam lr 1e-4, 1000 iterations; 24 frames as in
    LiveSketch). ``lambda_smooth``, the ``alpha`` and ``local_ramp`` schedules are not given in the
    paper: α(s) = 1 − exp(−5 s) lets motion reach full amplitude after about half the run; the
    local deformation joins after half the run (so turns are learnt as turns) and ramps up
    linearly; λ_s = 0.1 is not tuned on a real video model and worth adjusting per prompt.
    ``loop`` makes the time encoding periodic, so the last frame flows into the first.

    The front and side videos are the paper's plane projections (eq. 4-5): the ``camera`` is
    orthographic by default, so a stroke moving in depth leaves a view unchanged. With
    ``ortho_half_extent`` unset, the frame is fitted to the static sketch once per run (the same
    extent for every frame and both views; :func:`core.geometry.cameras.motion_cameras`), with
    ``frame_margin`` of room around it so the motion stays in frame. A perspective camera
    (``orthographic=False``) is still available.

    Re-animating around an animator's keys (a document's ``pinned`` frames,
    :func:`core.optim.stage2.run_stage2` ``pins``): the field is first fitted to the current animation
    for ``warm_start_iterations`` (Adam, MSE), the pinned frames are rendered as the animator set
    them, and ``pin_weight`` · Σ‖field frame − pin‖² keeps the field's own frames at the pins, so
    the frames around them follow; α and the local ramp are 1 (the motion already exists).

    ``depth_colour`` hands the video prior frames whose strokes are painted by their depth at
    rest (each control point keeps the colour of its depth in the static sketch, from dark blue
    nearest to orange farthest) and drawn four times as wide
    (:func:`core.render.raster.render_depth_colour`), for a prior trained on such clips: the toy
    video prior sets it, because in a uniform orthographic line drawing a turn to the left and
    its depth-mirrored twin turning right give the same frames. Orthographic cameras only; off
    for real video models, which were trained on photographs.

    ``anchor_first`` holds the first frame at the static sketch (Δp^(0) = 0 exactly: both parts
    of the field are read against their own output at frame 0), so a motion starts where the
    sketch stands, as every toy training clip does, and a drift that moves every frame alike
    (the sketch sinking out of the cameras) cannot lower the loss by itself. Off by default, as
    in the paper, and for the toy video prior too: held at rest, its turns grew from a few degrees
    to tens, but every motion jumped to its pose at frame 1 and *jumping* turned instead
    (docs/models.md). Re-animating an existing motion (``initial``) leaves the field unanchored,
    as that motion's first frame may have moved."""

    iterations: int = setting(1000, doc="Stage II iterations", min=1, max=MAX_ITERATIONS)
    lr: float = setting(1e-4, doc="Stage II learning rate (Adam)", above=0.0, max=MAX_LEARNING_RATE)
    num_frames: int = setting(24, doc="Animation frames", min=2, soft_max=48, max=MAX_RUN_FRAMES)
    fps: float = setting(8.0, doc="Frames per second of the motion", min=MIN_FPS, max=MAX_FPS)
    lambda_smooth: float = setting(0.1, doc="Weight of the smoothness loss (λ_s)", min=0.0, max=MAX_WEIGHT)
    alpha: Schedule = field(default_factory=lambda: Schedule(0.0, 1.0, "exp", rate=5.0))
    local_ramp: Schedule = field(default_factory=lambda: Schedule(0.0, 1.0, start_at=0.5))
    loop: bool = False
    hidden: int = setting(128, doc="Width of the motion field's MLP", min=1, max=4096)
    time_frequencies: int = setting(4, doc="Frequencies of the motion field's time encoding", min=1, max=64)
    global_motion: bool = True
    local_motion: bool = True
    local_weight: float = setting(1.0, doc="Weight of the local deformation", min=0.0, max=MAX_WEIGHT)
    preview_every: int = setting(10, doc="Iterations between previews", min=1, max=MAX_ITERATIONS)
    checkpoint_every: int = setting(100, doc="Iterations between checkpoints", min=1, max=MAX_ITERATIONS)
    frame_margin: float = setting(0.25, doc="Room around the sketch in the motion's frame", min=0.0, max=10.0)
    pin_weight: float = setting(100.0, doc="Weight that holds the pinned frames", min=0.0, max=MAX_WEIGHT)
    warm_start_iterations: int = setting(
        200, doc="Iterations fitting the field to the current motion", min=0, max=MAX_ITERATIONS
    )
    camera: CameraSettings = setting(
        doc="Stage II video size in pixels",
        factory=lambda: CameraSettings(width=256, height=256, orthographic=True),
        min=1,
        max=MAX_VIDEO_SIZE,
    )
    raster: RasterSettings = field(default_factory=RasterSettings)
    depth_colour: bool = False
    anchor_first: bool = False
    rigid_alpha: bool = False
    global_lr: float = setting(
        0.0,
        doc="Learning rate of the global part on a searched motion (0: lr)",
        min=0.0,
        max=MAX_LEARNING_RATE,
    )
    rotation_gain: float = setting(
        1.0, doc="Gain of the global rotation (its step per iteration)", above=0.0, max=1000.0
    )
    translation_gain: float = setting(
        1.0, doc="Gain of the global translation (its step per iteration)", above=0.0, max=1000.0
    )
    max_translation: float = setting(
        0.0, doc="Largest global translation per axis, in sketch radii (0: unbounded)", min=0.0, max=100.0
    )
    motion_search: bool = False
    search_draws: int = setting(
        16, doc="Noise draws the motion search ranks its candidates on", min=1, max=1024
    )
    search_t_min: float = setting(0.05, doc="The motion search's lowest t (a fraction)", min=0.0, max=1.0)
    search_t_max: float = setting(0.6, doc="The motion search's highest t (a fraction)", min=0.0, max=1.0)
    max_scale_change: float = setting(
        0.0, doc="Largest change of the global scale, a fraction (0: unbounded)", min=0.0, max=0.99
    )

    def validate(self) -> None:
        _positive_int(self.iterations, "The number of Stage II iterations")
        if isinstance(self.num_frames, bool) or not isinstance(self.num_frames, int) or self.num_frames < 2:
            raise Doodle4DError(f"An animation needs at least 2 frames, not {self.num_frames!r}.")
        if self.lr <= 0:
            raise Doodle4DError(f"The learning rate must be positive, not {self.lr}.")
        if not (self.global_motion or self.local_motion):
            raise Doodle4DError("Turn on global motion, local motion or both.")
        if max(self.camera.width, self.camera.height) > MAX_VIDEO_SIZE:
            raise Doodle4DError(
                f"The Stage II video size must be at most {MAX_VIDEO_SIZE} pixels, "
                f"not {self.camera.width}×{self.camera.height}."
            )
        self.camera.validate()
        if self.depth_colour and not self.camera.orthographic:
            raise Doodle4DError(
                "Strokes coloured by depth (the toy video prior's frames) need Stage II's orthographic "
                "cameras: turn orthographic back on, or choose another video model."
            )
        self.alpha.validate("alpha")
        self.local_ramp.validate("local ramp")
        self.raster.validate()
        if (
            self.pin_weight < 0
            or isinstance(self.warm_start_iterations, bool)
            or self.warm_start_iterations < 0
        ):
            raise Doodle4DError("The pin weight and the warm-start iterations must be 0 or more.")
        if self.frame_margin < 0:
            raise Doodle4DError(f"The frame margin must be 0 or more, not {self.frame_margin}.")


# -------------------------------------------------------------------------------------- requests


@dataclass
class GenerateRequest:
    """Stage I: ``prompt`` drives image SDS with the ``image`` prior; ``mesh`` adds (or, without a
    prompt, is) the weight-free mesh guidance, as ``mesh_sketch`` says (:class:`MeshSettings`).

    ``precision`` is the diffusion model's dtype (see ``core.models.devices.default_dtype``);
    ``low_memory`` encodes the views one at a time and recomputes the VAE encoder in the backward
    on every device (on the CPU it is so by default: it costs no time there; docs/performance.md).
    ``device`` and ``precision`` override the prior's own ``device`` and ``dtype``. ``threads``:
    torch's CPU threads for the job, 0 for the thread policy (:mod:`core.models.threads`)."""

    prompt: str = setting("", doc="What to draw, e.g. 'a horse'", max_chars=MAX_PROMPT_CHARS)
    seed: int = setting(0, doc="Random seed", min=0, max=MAX_SEED)
    device: str = setting("auto", doc="auto: CUDA, then Apple MPS, then the CPU", choices=DEVICES)
    precision: str = setting(
        "auto",
        doc="Model dtype (auto: fp16 on CUDA, bf16 on a CPU with bf16 in hardware, else fp32)",
        choices=PRECISIONS,
    )
    low_memory: bool = setting(
        False, doc="VAE slicing and checkpointing (on for the CPU anyway) and Stage II views one at a time"
    )
    threads: int = setting(
        0,
        doc="CPU threads (0: automatic: one for small work, else the cores other processes leave free)",
        min=0,
        soft_max=64,
        max=MAX_THREADS,
    )
    mesh: str = setting("", doc="A mesh (OBJ/PLY/STL/GLB/glTF/OFF) to abstract into strokes")
    new_strokes: int = setting(
        8,
        doc="Complete: new strokes added around the locked ones (only when some strokes are locked)",
        min=0,
        soft_max=64,
        max=MAX_RUN_STROKES,
    )
    stage1: Stage1Settings = field(default_factory=Stage1Settings)
    mesh_sketch: MeshSettings = field(default_factory=MeshSettings)
    image: SDSettings = field(default_factory=SDSettings)
    # "name=value" for each setting the toy image prior chose because the user had not
    # (core.config.toy_settings): recorded so a document says which values were the product's choice.
    toy_defaults: tuple[str, ...] = ()

    def validate(self) -> None:
        """Every field's type and bounds (``core.config.fields.check_fields``), then each stage's checks."""
        from . import toy_settings
        from .fields import check_fields

        check_fields(self, "generate")
        toy_settings.check_resolution(
            self.image.model, self.image.resolution, "generate.image.resolution", "--sds-resolution"
        )
        self.stage1.validate()
        self.mesh_sketch.validate()


@dataclass
class AnimateRequest:
    """Stage II for an existing sketch: ``motion_prompt`` under the ``video`` prior.

    ``device``, ``precision``, ``low_memory`` and ``threads`` as for :class:`GenerateRequest`;
    ``low_memory`` also runs the two views through the video model one at a time."""

    motion_prompt: str = setting(
        "", doc="How it moves, e.g. 'a horse galloping' (empty: the prompt)", max_chars=MAX_PROMPT_CHARS
    )
    seed: int = setting(0, doc="Random seed", min=0, max=MAX_SEED)
    device: str = "auto"
    precision: str = "auto"
    low_memory: bool = False
    threads: int = 0
    stage2: Stage2Settings = field(default_factory=Stage2Settings)
    video: VideoSDSettings = field(default_factory=VideoSDSettings)
    toy_defaults: tuple[str, ...] = ()  # as GenerateRequest's, for the toy video prior

    def validate(self) -> None:
        """Every field's type and bounds (``core.config.fields.check_fields``), then Stage II's checks."""
        from . import toy_settings
        from .fields import check_fields

        check_fields(self, "animate")
        toy_settings.check_resolution(self.video.model, self.video.resolution, "animate.video.resolution")
        self.stage2.validate()


def stage1_settings(request: GenerateRequest, has_mesh: bool | None = None) -> Stage1Settings:
    """The Stage I settings a run of ``request`` uses: Stage I's own, or for a mesh alone a copy
    with the mesh run's strokes, iterations, re-seeding, plateau stop and render size
    (:class:`MeshSettings`).
    A mesh alone: a mesh (its file, or ``has_mesh`` when the mesh comes as geometry), no prompt."""
    if not (bool(request.mesh) if has_mesh is None else has_mesh) or request.prompt.strip():
        return request.stage1
    mesh = request.mesh_sketch
    return dataclasses.replace(
        request.stage1,
        iterations=mesh.iterations,
        init=dataclasses.replace(request.stage1.init, num_strokes=mesh.strokes),
        reseed=dataclasses.replace(mesh.reseed),
        plateau=dataclasses.replace(mesh.plateau),
        camera=mesh.camera(request.stage1.camera),
    )


# ------------------------------------------------------------------------ the options users set


@dataclass(frozen=True)
class Option:
    """One knob of the panel and the batch: ``name`` (the panel property, the batch's
    ``--flag``), and the request fields it sets (``generate.``/``animate.`` dotted paths; the
    first one's default, description and bounds are the option's)."""

    name: str
    label: str
    paths: tuple[str, ...]
    flag: str = ""

    @property
    def cli(self) -> str:
        return self.flag or "--" + self.name.replace("_", "-")

    @property
    def default(self) -> Any:
        return default_of(self.paths[0])

    @property
    def meta(self) -> Mapping[str, Any]:
        return field_of(self.paths[0]).metadata

    @property
    def doc(self) -> str:
        return str(self.meta.get("doc", ""))


OPTIONS: tuple[Option, ...] = (
    Option("strokes", "Strokes", ("generate.stage1.init.num_strokes",)),
    Option("iterations", "Iterations", ("generate.stage1.iterations",), "--iters"),
    Option("motion_iterations", "Motion Iterations", ("animate.stage2.iterations",), "--motion-iters"),
    Option("frames", "Frames", ("animate.stage2.num_frames",)),
    Option("seed", "Seed", ("generate.seed", "animate.seed")),
    Option("guidance_scale", "Guidance", ("generate.image.guidance_scale",)),
    Option("motion_guidance_scale", "Motion Guidance", ("animate.video.guidance_scale",)),
    Option("negative_prompt", "Negative Prompt", ("generate.image.negative_prompt",)),
    Option("motion_negative_prompt", "Motion Negative Prompt", ("animate.video.negative_prompt",)),
    Option("image_model", "Image Model", ("generate.image.model",)),
    Option("video_model", "Video Model", ("animate.video.model",)),
    Option("size", "Render Size", ("generate.stage1.camera.width", "generate.stage1.camera.height")),
    Option("sds_resolution", "Model Resolution", ("generate.image.resolution",)),
    Option("new_strokes", "New Strokes", ("generate.new_strokes",), "--add"),
    Option("mesh_strokes", "Mesh Strokes", ("generate.mesh_sketch.strokes",)),
    Option("mesh_iterations", "Mesh Iterations", ("generate.mesh_sketch.iterations",), "--mesh-iters"),
    Option("mesh_up", "Mesh Up Axis", ("generate.mesh_sketch.up",)),
    Option(
        "stroke_width",
        "Stroke Width",
        ("generate.stage1.raster.line_width", "animate.stage2.raster.line_width"),
    ),
    Option("augment", "Augment Frames", ("animate.video.augment.enabled",)),
    Option("motion_size", "Video Size", ("animate.stage2.camera.width", "animate.stage2.camera.height")),
    Option("encoder", "SDS Encoder", ("generate.image.encoder", "animate.video.encoder")),
    Option(
        "tiny_encoder_model",
        "Tiny Encoder Model",
        ("generate.image.tiny_encoder_model", "animate.video.tiny_encoder_model"),
    ),
    Option("device", "Device", ("generate.device", "animate.device")),
    Option("precision", "Precision", ("generate.precision", "animate.precision")),
    Option("low_memory", "Low Memory", ("generate.low_memory", "animate.low_memory")),
    Option("threads", "Threads", ("generate.threads", "animate.threads")),
)
OPTION = {option.name: option for option in OPTIONS}
REQUEST_TYPES = {"generate": GenerateRequest, "animate": AnimateRequest}


def field_of(path: str) -> dataclasses.Field:
    """The dataclass field at ``generate.stage1.init.num_strokes``; a field with no metadata of its
    own (``camera.width``) takes its parent's (the camera's, "render size")."""
    root, *names = path.split(".")
    cls: Any = REQUEST_TYPES[root]
    found = parent = None
    for name in names:
        found = {f.name: f for f in dataclasses.fields(cls)}[name]
        if found.metadata:
            parent = found
        cls = typing.get_type_hints(cls)[name]
    assert found is not None
    return found if found.metadata or parent is None else parent


def default_of(path: str) -> Any:
    """The declared default at a dotted path, e.g. ``default_of("animate.stage2.num_frames")`` → 24."""
    root, *names = path.split(".")
    value: Any = REQUEST_TYPES[root]()
    for name in names:
        value = getattr(value, name)
    return value


def set_path(request: Any, path: str, value: Any) -> None:
    """Set the field at ``path`` (without its ``generate.``/``animate.`` root) on ``request``."""
    *parents, name = path.split(".")
    target = request
    for parent in parents:
        target = getattr(target, parent)
    setattr(target, name, value)


def build_requests(
    values: Mapping[str, Any],
    *,
    prompt: str = "",
    motion_prompt: str = "",
    mesh: str = "",
    given: typing.Collection[str] | None = None,
) -> tuple[GenerateRequest, AnimateRequest]:
    """Both requests from option values (``{"strokes": 8, ...}``; options not given keep their
    defaults), as the panel and the batch build them.

    With the ``toy`` image or video model, the options not in ``given`` (the options the user
    set; default: every option in ``values``) take the toy priors' defaults
    (:func:`core.config.toy_settings.apply_defaults`), listed in the requests' ``toy_defaults``."""
    from . import toy_settings

    unknown = sorted(set(values) - set(OPTION))
    if unknown:
        raise Doodle4DError(f"Unknown option {unknown[0]!r}; known: {', '.join(OPTION)}.")
    generate, animate = GenerateRequest(prompt=prompt, mesh=mesh), AnimateRequest()
    animate.motion_prompt = motion_prompt
    requests: dict[str, GenerateRequest | AnimateRequest] = {"generate": generate, "animate": animate}

    def set_option(name: str, value: Any) -> None:
        for path in OPTION[name].paths if name in OPTION else (name,):
            root, rest = path.split(".", 1)
            set_path(requests[root], rest, value)

    for name, value in values.items():
        set_option(name, value)
    models = {name: values.get(name, OPTION[name].default) for name in ("image_model", "video_model")}
    applied = toy_settings.apply_defaults(
        set_option,
        models,
        set(values) if given is None else set(given),
        motion_prompt=motion_prompt,
        motion_negative_prompt=animate.video.negative_prompt,
    )
    for name, value in applied:
        paths = OPTION[name].paths if name in OPTION else (name,)
        root = "generate" if paths[0].startswith("generate.") else "animate"
        requests[root].toy_defaults += (f"{name}={value}",)
    generate.validate()
    animate.validate()
    return generate, animate
