"""The panel's settings (stored in the scene, so they travel with the .blend) and the run state
(on the WindowManager: it belongs to the running Blender and is never saved, so a file saved
during a run reopens ready to run).

The knobs shared with the batch are made from ``core.config.requests.OPTIONS``: their defaults,
descriptions and bounds are the settings dataclasses' own."""

from __future__ import annotations

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, StringProperty

from ..bake.rig import DEFAULT_KEY_TOLERANCE
from ..core.config.requests import OPTIONS, Option, default_of, field_of

DEVICES = [
    ("auto", "Auto", "CUDA if present, then Apple MPS, then the CPU"),
    ("cuda", "CUDA", "An NVIDIA GPU"),
    ("mps", "MPS", "Apple silicon GPU"),
    ("cpu", "CPU", "The processor (slow with real models)"),
]
PRECISIONS = [
    ("auto", "Auto", "fp16 on CUDA, bf16 on a CPU with bf16 in hardware, otherwise fp32"),
    ("fp32", "FP32", "Full precision: most memory, slowest"),
    ("fp16", "FP16", "Half precision: the usual choice on a GPU"),
    ("bf16", "BF16", "Brain float: fast on recent CPUs and GPUs"),
]
MESH_UP_AXES = [
    (
        "auto",
        "Auto",
        "As Blender's importer of the format reads it: OBJ, glTF and OFF Y up, PLY and STL Z up",
    ),
    ("y", "Y", "Y up (glTF, and Blender's OBJ importer's default): file (x, y, z) is (x, -z, y)"),
    ("z", "Z", "Z up: the file's axes are Blender's"),
]
OUTPUTS = [
    ("CURVE", "Curve", "One Bézier spline per stroke"),
    ("GPENCIL", "Grease Pencil", "One Grease Pencil stroke per Bézier stroke"),
    ("BOTH", "Both", "A Curve and a Grease Pencil object"),
]

BAKE_MODES = [
    (
        "RIG",
        "Rig",
        "The object's location, rotation and scale carry the sketch's global motion (a similarity "
        "transform about its centre per frame), its spline points only the local deformation",
    ),
    ("POINTS", "Points", "The spline points alone carry the whole motion (the object stays put)"),
]


def key_tolerance_property():
    """How far a baked F-curve may stray from the motion at any frame: as the panel, Bake and
    Import take it (its bound, :data:`blender_data.documents.MAX_KEY_TOLERANCE`, is checked where it
    is used: Blender would clamp silently)."""
    return FloatProperty(
        name="Key Tolerance",
        description=(
            "How far a baked key curve may stray from the motion at any frame, as a fraction of the "
            "sketch's size (its bounding-box diagonal): fewer keys the larger; 0 keys every frame"
        ),
        default=DEFAULT_KEY_TOLERANCE,
        soft_min=0.0,
        soft_max=0.01,
        precision=4,
        step=0.01,
    )


def soft_bounds(meta) -> dict:
    """A setting's ``min`` and ``max`` as a property's *soft* bounds: the slider's range. Hard
    bounds would make Blender clamp a value typed, passed to an operator or set by a preset
    (``strokes=5000`` would run 1,024 without a word); without them the value reaches the
    settings' own check, which refuses it in one sentence, as the batch does."""
    bounds = {"soft_min": meta["min"]} if "min" in meta else {}
    highs = [meta[key] for key in ("max", "soft_max") if key in meta]
    return {**bounds, "soft_max": min(highs)} if highs else bounds


def option_property(option: Option):
    """The panel property of one of core.config.requests.OPTIONS: its default, description and bounds
    are the settings dataclass's, so they are declared once."""
    default, meta = option.default, option.meta
    common = {"name": option.label, "description": option.doc}
    bounds = {**soft_bounds(meta), **{key: meta[key] for key in ("precision", "step") if key in meta}}
    if "choices" in meta:
        items = ENUM_ITEMS[option.name]
        assert {item[0] for item in items} == set(meta["choices"]), option.name
        return EnumProperty(items=items, default=default, **common)
    if isinstance(default, bool):
        return BoolProperty(default=default, **common)
    if isinstance(default, int):
        return IntProperty(default=default, **common, **{k: v for k, v in bounds.items() if k != "precision"})
    if isinstance(default, float):
        return FloatProperty(default=default, **common, **bounds)
    return StringProperty(default=default, **common)


def text_property(path: str, label: str):
    return StringProperty(name=label, description=field_of(path).metadata["doc"], default=default_of(path))


ENCODERS = [
    ("vae", "VAE", "The image model's own VAE encoder: the paper's SDS"),
    (
        "tiny",
        "Tiny (TAESD)",
        "A tiny encoder with the same latents: about 2x faster per iteration on a CPU, less memory; "
        "quality with real weights not yet measured",
    ),
]
ENUM_ITEMS = {"device": DEVICES, "precision": PRECISIONS, "mesh_up": MESH_UP_AXES, "encoder": ENCODERS}

# The panel's own settings (what to draw, how the result lands in the scene), then every option of
# core.config.requests.OPTIONS, then the run state the operators write and the panel shows.
_annotations = {
    "prompt": text_property("generate.prompt", "Prompt"),
    "motion_prompt": text_property("animate.motion_prompt", "Motion"),
    "mesh_file": StringProperty(
        name="Mesh File",
        description=field_of("generate.mesh").metadata["doc"]
        + " with Generate (then the prompt is optional)",
        default="",
        subtype="FILE_PATH",
    ),
    **{option.name: option_property(option) for option in OPTIONS},
    "output": EnumProperty(name="Output", items=OUTPUTS, default="CURVE"),
    "depth_colours": BoolProperty(name="Depth Colours", description="Colour strokes by depth", default=True),
    "start_frame": IntProperty(name="Start Frame", default=1),
    "frame_step": IntProperty(name="Frame Step", default=3, soft_min=1),
    "bake_mode": EnumProperty(
        name="Bake Mode",
        description="How a Curve's motion is keyed (Bake, Animate and Import)",
        items=BAKE_MODES,
        default="RIG",
    ),
    "key_tolerance": key_tolerance_property(),
    "keep_keys": BoolProperty(
        name="Keep My Keys",
        description="Animate keeps the frames whose keys you set or moved, and optimises the motion "
        "around them",
        default=True,
    ),
}
Doodle4DSettings = type(
    "Doodle4DSettings",
    (bpy.types.PropertyGroup,),
    {"__annotations__": _annotations, "__doc__": "The panel's settings (stored in the scene)."},
)


class Doodle4DRunState(bpy.types.PropertyGroup):
    """The job this Blender runs now, as the operators write it and the panel shows it
    (``context.window_manager.doodle4d_run``)."""

    running: BoolProperty(default=False)
    stage: StringProperty(default="")
    iteration: IntProperty(default=0)
    total: IntProperty(default=0)
    loss: FloatProperty(default=0.0)
    seconds_left: FloatProperty(default=-1.0, description="Time left in this stage; -1: not known yet")
    message: StringProperty(default="")


def register() -> None:
    bpy.utils.register_class(Doodle4DSettings)
    bpy.utils.register_class(Doodle4DRunState)
    bpy.types.Scene.doodle4d = bpy.props.PointerProperty(type=Doodle4DSettings)
    bpy.types.WindowManager.doodle4d_run = bpy.props.PointerProperty(type=Doodle4DRunState)


def unregister() -> None:
    del bpy.types.WindowManager.doodle4d_run
    del bpy.types.Scene.doodle4d
    bpy.utils.unregister_class(Doodle4DRunState)
    bpy.utils.unregister_class(Doodle4DSettings)
