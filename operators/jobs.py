"""Generate, Sketch Selected Mesh, Animate, Cancel: modal operators that drive the worker process.

The worker (``core/worker.py``) runs the optimisation; these operators only start it, drain its
messages from a timer on Blender's main thread (the only thread that touches bpy), update the
live preview and turn the final document into objects. In background mode (``blender -b``) modal
operators do not run, so the same job runs blocking.
"""

from __future__ import annotations

import time
from pathlib import Path

import bpy
import numpy as np
from bpy.props import BoolProperty, EnumProperty, StringProperty

from ..core.config import stroke_radius, to_dict
from ..core.errors import Doodle4DError
from ..core.settings import OPTION, OPTIONS, build_requests
from ..core.sketch import SketchDocument
from ..ui.properties import option_property
from . import documents, objects
from .worker_client import WorkerJob

PREVIEW_EVERY = 5
CANCEL_GRACE_S = 1.0  # after Esc, how long the worker may take to answer before it is killed
_ACTIVE: dict[str, object] = {"operator": None}


def _settings(context):
    return context.scene.doodle4d


class _WorkerOperator:
    """What the worker's operators share: start a job, pump its messages, finish or clean up."""

    _job: WorkerJob | None = None

    def request(self, context) -> dict:
        raise NotImplementedError

    def preview(self, context, points) -> None:
        raise NotImplementedError

    def finish(self, context, document: SketchDocument, cancelled: bool) -> None:
        raise NotImplementedError

    def discard(self, context) -> None:
        """Undo what the preview made, after an error."""

    def start(self, context) -> bool:
        from ..preferences import backend_python, package_root

        if _ACTIVE["operator"] is not None:
            self.report({"ERROR"}, "4-Doodle is already running a job; cancel it first.")
            return False
        try:
            message = self.request(context)
            self._job = WorkerJob(backend_python(), package_root(), message)
        except (Doodle4DError, RuntimeError) as exc:
            self.report({"ERROR"}, str(exc))
            _settings(context).message = str(exc)
            return False
        state = _settings(context)
        state.running, state.iteration, state.loss, state.message = True, 0, 0.0, "starting the worker"
        self._cancel_at = None
        self._done = False
        _ACTIVE["operator"] = self
        return True

    def request_cancel(self) -> None:
        if self._job is not None and self._cancel_at is None:
            self._job.cancel()
            self._cancel_at = time.monotonic()

    def pump(self, context) -> bool:
        """Handle the worker's messages; True once the job is over. Whatever goes wrong here,
        the job ends cleanly: the worker is stopped and the operator reports it."""
        try:
            return self._pump(context)
        except Exception as exc:  # a bug must not leave a worker running and the panel locked
            self._job.kill()
            self.discard(context)
            self._end(context, f"4-Doodle failed while updating the scene: {exc}", {"ERROR"})
            return True

    def _pump(self, context) -> bool:
        state = _settings(context)
        if self._cancel_at is not None and time.monotonic() - self._cancel_at > CANCEL_GRACE_S:
            self._job.kill()  # it did not stop in time: keep what the preview shows
            self._end(context, "Cancelled; the sketch keeps its last preview.", {"WARNING"})
            return True
        for message in self._job.poll():
            kind = message["type"]
            if kind == "ready":
                state.message = "running"
            elif kind == "progress":
                state.stage, state.iteration, state.total = (
                    message["stage"],
                    message["iteration"],
                    message["total"],
                )
                state.loss = float(message["loss"])
                if message.get("control_points") is not None:
                    self.preview(context, message["control_points"])
            elif kind == "result":
                document = SketchDocument.from_dict(message["document"])
                self.finish(context, document, message["cancelled"])
                note = "Cancelled; the sketch so far is kept." if message["cancelled"] else "Done."
                self._end(context, note, {"INFO"})
                return True
            elif kind == "error":
                self.discard(context)
                self._end(context, message["message"], {"ERROR"})
                return True
            elif kind == "exit":
                self.discard(context)
                self._end(context, self._job.crash_message(message["code"]), {"ERROR"})
                return True
        return False

    def _end(self, context, text: str, level: set[str]) -> None:
        state = _settings(context)
        state.running, state.message = False, text
        self.report(level, text)
        _ACTIVE["operator"] = None
        self._done = True

    def execute(self, context):
        if not self.start(context):
            return {"CANCELLED"}
        while not self.pump(context):  # background mode: block, but never on a dead worker
            time.sleep(0.05)
        return {"FINISHED"}

    def invoke(self, context, event):
        if bpy.app.background:
            return self.execute(context)
        if not self.start(context):
            return {"CANCELLED"}
        self._timer = context.window_manager.event_timer_add(0.1, window=context.window)
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type == "ESC":
            self.request_cancel()
        if event.type == "TIMER":
            over = self.pump(context)
            for area in context.screen.areas if context.screen else ():
                area.tag_redraw()
            if over:
                context.window_manager.event_timer_remove(self._timer)
                return {"FINISHED"}
        return {"PASS_THROUGH"}


def _option_values(op, context, keywords: dict[str, str]) -> dict:
    """The panel's values of core.settings.OPTIONS, with the operator's keyword arguments (those
    set by the caller, ``is_property_set``) in place of the panel's: ``keywords`` maps the
    operator's property names to option names."""
    s = _settings(context)
    values = {option.name: getattr(s, option.name) for option in OPTIONS}
    for prop, name in keywords.items():
        if op.properties.is_property_set(prop):
            values[name] = getattr(op, prop)
    return values


GENERATE_KEYWORDS = {
    name: name
    for name in (
        "strokes",
        "iterations",
        "seed",
        "guidance_scale",
        "image_model",
        "device",
        "size",
        "sds_resolution",
    )
}
ANIMATE_KEYWORDS = {
    "iterations": "motion_iterations",
    "frames": "frames",
    "seed": "seed",
    "video_model": "video_model",
    "device": "device",
    "size": "motion_size",
}


def _stage1_request(op, context) -> dict:
    """Generate's worker message: the prompt (the operator's, else the panel's) and the panel's
    mesh file, if one is chosen (then the prompt may be empty)."""
    prompt = op.prompt if op.properties.is_property_set("prompt") else _settings(context).prompt
    mesh_file = _settings(context).mesh_file
    mesh = bpy.path.abspath(mesh_file) if mesh_file else ""
    if not prompt.strip() and not mesh:
        raise Doodle4DError(
            "The prompt is empty: describe what to draw, for example 'a horse', or choose a mesh file."
        )
    generate, _ = build_requests(_option_values(op, context, GENERATE_KEYWORDS), prompt=prompt, mesh=mesh)
    generate.stage1.preview_every = PREVIEW_EVERY
    return {"type": "generate", "request": to_dict(generate)}


# Object types whose evaluated geometry ``to_mesh()`` turns into a surface (a curve only with a
# bevel or extrusion, a text always).
MESH_TYPES = ("MESH", "CURVE", "SURFACE", "META", "FONT")
SKETCH_MESH_KEYWORDS = {**GENERATE_KEYWORDS, **{name: name for name in ("mesh_strokes", "mesh_iterations")}}


def mesh_of(obj, depsgraph) -> dict:
    """The worker's ``mesh`` of an object: its evaluated surface (modifiers applied) as triangles,
    the vertices in world space (``matrix_world`` applied; Blender's axes, Z up)."""
    if obj is None or obj.type not in MESH_TYPES:
        raise Doodle4DError("Select a mesh object to sketch: the sketch follows the active object's surface.")
    evaluated = obj.evaluated_get(depsgraph)
    mesh = evaluated.to_mesh()
    try:
        mesh.calc_loop_triangles()
        count = len(mesh.loop_triangles)
        if count == 0:
            raise Doodle4DError(f"{obj.name} has no faces: a sketch of a mesh needs a surface to follow.")
        co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
        mesh.vertices.foreach_get("co", co)
        faces = np.empty(count * 3, dtype=np.int32)
        mesh.loop_triangles.foreach_get("vertices", faces)
    finally:
        evaluated.to_mesh_clear()
    matrix = np.array(evaluated.matrix_world, dtype=np.float64)
    world = co.reshape(-1, 3).astype(np.float64) @ matrix[:3, :3].T + matrix[:3, 3]
    return {"name": obj.name, "vertices": world.tolist(), "faces": faces.reshape(-1, 3).tolist()}


def sketch_mesh_request(op, context) -> dict:
    """The worker message of Sketch Selected Mesh: the active object's world-space surface, and
    the prompt (the operator's, else the panel's) when there is one; with none, the mesh guides
    alone, with the mesh run's strokes and iterations."""
    prompt = op.prompt if op.properties.is_property_set("prompt") else _settings(context).prompt
    mesh = mesh_of(context.active_object, context.evaluated_depsgraph_get())
    generate, _ = build_requests(_option_values(op, context, SKETCH_MESH_KEYWORDS), prompt=prompt)
    generate.stage1.preview_every = PREVIEW_EVERY
    return {"type": "generate", "request": to_dict(generate), "mesh": mesh}


class _SketchOperator(_WorkerOperator):
    """What Generate and Sketch Selected Mesh share: a Stage I run whose live preview and result
    are a new sketch, and their keyword arguments (unset ones take the panel's values,
    ``is_property_set``)."""

    prompt: StringProperty(name="Prompt", description="What to draw (unset: the panel's prompt)", default="")
    strokes: option_property(OPTION["strokes"])
    iterations: option_property(OPTION["iterations"])
    seed: option_property(OPTION["seed"])
    guidance_scale: option_property(OPTION["guidance_scale"])
    image_model: option_property(OPTION["image_model"])
    device: option_property(OPTION["device"])
    output: EnumProperty(
        name="Output",
        items=[
            ("PANEL", "Panel's", "The panel's choice"),
            ("CURVE", "Curve", ""),
            ("GPENCIL", "Grease Pencil", ""),
            ("BOTH", "Both", ""),
        ],
        default="PANEL",
    )
    size: option_property(OPTION["size"])
    sds_resolution: option_property(OPTION["sds_resolution"])

    _name = "4-Doodle Sketch"  # the preview's name, and the sketch's when there is no prompt

    def preview(self, context, points) -> None:
        if self._preview_obj is None:
            self._preview_obj = objects.build_curve_object(self._name, points, "")
        else:
            objects.set_curve_points(self._preview_obj, points)

    def finish(self, context, document: SketchDocument, cancelled: bool) -> None:
        s = _settings(context)
        objects.build_sketch_objects(
            document.prompt or self._name,
            document.control_points,
            document.to_json(),
            output=s.output if self.output == "PANEL" else self.output,
            depth_colours=s.depth_colours,
            preview=self._preview_obj,
            radius=stroke_radius(document.settings),
        )

    def discard(self, context) -> None:
        if self._preview_obj is not None:
            bpy.data.objects.remove(self._preview_obj)
            self._preview_obj = None


class DOODLE4D_OT_generate(_SketchOperator, bpy.types.Operator):
    """Draw a 3D sketch from the prompt (Stage I); Esc cancels and keeps the sketch so far"""

    bl_idname = "doodle4d.generate"
    bl_label = "Generate 3D Sketch"
    bl_options = {"REGISTER", "UNDO"}

    def request(self, context) -> dict:
        self._preview_obj = None
        message = _stage1_request(self, context)
        if message["request"]["mesh"]:
            self._name = f"{Path(message['request']['mesh']).stem} Sketch"
        return message


class DOODLE4D_OT_sketch_mesh(_SketchOperator, bpy.types.Operator):
    """Draw a 3D sketch of the active mesh object (modifiers applied) over it; a prompt, when
    given, guides it too. Esc cancels and keeps the sketch so far"""

    bl_idname = "doodle4d.sketch_mesh"
    bl_label = "Sketch Selected Mesh"
    bl_options = {"REGISTER", "UNDO"}

    prompt: StringProperty(
        name="Prompt",
        description="Optional: image guidance from this prompt as well (unset: the panel's prompt)",
        default="",
    )
    mesh_strokes: option_property(OPTION["mesh_strokes"])
    mesh_iterations: option_property(OPTION["mesh_iterations"])

    @classmethod
    def poll(cls, context):
        obj = context.active_object
        if obj is None or obj.type not in MESH_TYPES:
            cls.poll_message_set("Select a mesh object: the sketch follows the active object's surface")
            return False
        return True

    def request(self, context) -> dict:
        self._preview_obj = None
        message = sketch_mesh_request(self, context)
        self._name = f"{message['mesh']['name']} Sketch"
        return message


class DOODLE4D_OT_animate(_WorkerOperator, bpy.types.Operator):
    """Animate the active sketch (generated or drawn by hand) from the motion prompt (Stage II)"""

    bl_idname = "doodle4d.animate"
    bl_label = "Animate Sketch"
    bl_options = {"REGISTER", "UNDO"}

    # Unset keyword arguments take the panel's values (``is_property_set``).
    motion_prompt: StringProperty(name="Motion", description="How it moves (unset: the panel's)", default="")
    iterations: option_property(OPTION["motion_iterations"])
    frames: option_property(OPTION["frames"])
    seed: option_property(OPTION["seed"])
    video_model: option_property(OPTION["video_model"])
    device: option_property(OPTION["device"])
    size: option_property(OPTION["motion_size"])
    bake: BoolProperty(name="Bake", description="Bake the motion into keyframes when done", default=True)
    keep_keys: BoolProperty(
        name="Keep My Keys",
        description="Keep the frames whose keys you set or moved, and optimise the motion around them "
        "(unset: the panel's)",
        default=True,
    )

    @classmethod
    def poll(cls, context):
        obj = context.active_object
        return obj is not None and obj.type in objects.SKETCH_TYPES

    def request(self, context) -> dict:
        s = _settings(context)
        self._target = context.active_object
        document = documents.document_of(self._target)
        if self._target.type == "CURVE" and not documents.is_stroke_curve(self._target):
            # A hand-made curve (long or poly splines): animate a stroke copy, leave the original be.
            copy = objects.build_curve_object(
                f"{self._target.name} Sketch", document.control_points.tolist(), ""
            )
            copy.matrix_world.identity()
            self._target = copy
        motion = self.motion_prompt or s.motion_prompt or document.prompt
        if not motion.strip():
            raise Doodle4DError("The motion prompt is empty: describe the motion, e.g. 'a horse galloping'.")
        keep = self.keep_keys if self.properties.is_property_set("keep_keys") else s.keep_keys
        values = _option_values(self, context, ANIMATE_KEYWORDS)
        if not keep or document.frames is None:
            document.pinned = []
        elif document.pinned:  # the pins are frames of this motion: animate the same frames again
            values["frames"] = document.num_frames
        self._static = document
        _, animate = build_requests(values, motion_prompt=motion)
        animate.stage2.preview_every = PREVIEW_EVERY
        return {"type": "animate", "document": document.to_dict(), "request": to_dict(animate)}

    def preview(self, context, frames) -> None:
        if self._target.type == "CURVE":
            k = (context.scene.frame_current - 1) % len(frames)
            objects.set_curve_points(self._target, frames[k])

    def finish(self, context, document: SketchDocument, cancelled: bool) -> None:
        self._target[objects.DOCUMENT_PROPERTY] = document.to_json()
        if self._target.type == "CURVE":
            objects.set_curve_points(self._target, document.control_points.tolist())
        if self.bake and not cancelled:
            s = _settings(context)
            documents.bake_document(
                self._target,
                document,
                s.start_frame,
                s.frame_step,
                mode=s.bake_mode,
                key_tolerance=s.key_tolerance,
            )
        elif self._target.type == "CURVE":
            objects.forget_bake(self._target)  # the new frames are the motion, not the old keys

    def discard(self, context) -> None:
        if self._target.type == "CURVE":
            objects.set_curve_points(self._target, self._static.control_points.tolist())


class DOODLE4D_OT_cancel(bpy.types.Operator):
    """Stop the running 4-Doodle job after its current iteration, keeping what it made"""

    bl_idname = "doodle4d.cancel"
    bl_label = "Cancel"

    @classmethod
    def poll(cls, context):
        return _ACTIVE["operator"] is not None

    def execute(self, context):
        _ACTIVE["operator"].request_cancel()
        return {"FINISHED"}


classes = (DOODLE4D_OT_generate, DOODLE4D_OT_sketch_mesh, DOODLE4D_OT_animate, DOODLE4D_OT_cancel)
