"""Generate (Refine, Complete), Sketch Selected Mesh, Animate, Cancel: modal operators that drive
the worker process.

The worker (``core/worker/service.py``) runs the optimisation; these operators only start it, drain its
messages from a timer on Blender's main thread (the only thread that touches bpy), update the
live preview and turn the final document into objects. In background mode (``blender -b``) modal
operators do not run, so the same job runs blocking.

One job runs at a time. Its state is the WindowManager's (``doodle4d_run``: never saved), and it
belongs to this Blender: loading a file, quitting or disabling the extension stops its worker
(:func:`stop_active`), so nothing runs on unseen and the next Generate can start.

Every job runs in one worker kept between runs (:func:`warm_worker`, ``keep_alive``): the next
Generate, Animate or Sketch Selected Mesh starts at once instead of waiting for Python, torch and
diffusers to import again (each job still loads its models and lets them go, as a fresh worker
would), and a second mesh run on the same mesh finds the mesh's lines in the worker's memory and
shows the strokes on them at once. Opening the Mesh panel starts that worker ahead of the first run
(:func:`prestart_worker`). Quitting or disabling stops it, and so does a file load that stops a
running job; an idle one stays through a file load. A worker killed on cancel, crashed, or
started with another backend Python or environment (the preferences' models folder, online
access), or one that answered an error is replaced by the next run.
"""

from __future__ import annotations

import atexit
import dataclasses
import time
from pathlib import Path

import bpy
from bpy.app.handlers import persistent
from bpy.props import BoolProperty, EnumProperty, StringProperty

from ..backend.worker_client import WorkerJob, current_environment, download_status_text
from ..blender_data import documents, objects
from ..core.config.estimate import RateTracker
from ..core.config.fields import to_dict
from ..core.config.recorded import stroke_radius
from ..core.config.requests import OPTION, build_requests
from ..core.config.stages import Stage
from ..core.document.sketch import SketchDocument
from ..core.errors import Doodle4DError
from ..core.worker.protocol import Animate, Error, Exit, Generate, Probe, Progress, Ready, Result
from ..properties.groups import OUTPUTS, option_property
from ..properties.job_requests import (
    ANIMATE_KEYWORDS,
    MESH_TYPES,
    PREVIEW_EVERY,
    option_values,
    set_by_user,
    sketch_mesh_request,
    stage1_request,
)
from ..properties.job_requests import settings as _settings
from .sketch_files import active_object_is, sketch_selected

CANCEL_GRACE_S = 1.0  # after Esc, how long the worker may take to answer before it is killed
STOP_WAIT_S = 2.0  # how long a stopped worker may take to exit before it is left to the OS
_ACTIVE: dict[str, object] = {"operator": None}
_WARM: dict[str, WorkerJob | None] = {"job": None}  # the worker kept between runs
SELECT_MESH = "Select a mesh object: the sketch follows the active object's surface"
BUSY = "4-Doodle is already running a job: wait for it or cancel it first"


def run_state(context=None):
    """The running job's state, on the WindowManager (never saved with the file)."""
    return (context or bpy.context).window_manager.doodle4d_run


def job_running() -> bool:
    return _ACTIVE["operator"] is not None


def _idle(cls) -> bool:
    """An operator's poll while one job is enforced: False, with the reason, while one runs."""
    if job_running():
        cls.poll_message_set(BUSY)
        return False
    return True


def _stop(job: WorkerJob | None) -> None:
    if job is not None:
        job.kill()
        try:
            job.process.wait(timeout=STOP_WAIT_S)
        except Exception:  # noqa: BLE001  (a worker that will not die must not block Blender)
            pass


def _retire(job: WorkerJob | None) -> None:
    """Stop ``job``'s worker if it is the kept one, so that the next run starts a new one."""
    if job is not None and _WARM["job"] is job:
        _stop(job)
        _WARM["job"] = None


def _kept(python: str) -> WorkerJob | None:
    """The kept worker if it can take the next job: alive, with the backend ``python`` and the
    environment a new one would get; otherwise it is stopped and None."""
    job = _WARM["job"]
    if job is not None and (
        job.process.poll() is not None or job.python != python or job.env != current_environment()
    ):
        _retire(job)
        job = None
    return job


def warm_worker(python: str, request: Generate | Animate) -> WorkerJob:
    """The worker that runs ``request``: the one kept alive since the last run (its imports done,
    a mesh's lines it extracted still in its memory, :mod:`core.mesh.cache`), else a new one
    started with ``keep_alive``. One that died (killed on cancel, crashed), runs another backend
    or has another environment than a new one would get is replaced (:func:`_kept`)."""
    request = dataclasses.replace(request, keep_alive=True)
    job = _kept(python)
    if job is None:
        job = _WARM["job"] = WorkerJob(python, request)
    else:
        job.send(request)
    return job


def prestart_worker(python: str | None = None) -> WorkerJob:
    """Start the kept worker ahead of the first run (the Mesh panel does, when it
    opens): a probe with ``keep_alive``, after which the worker imports what a job runs and waits,
    so the first run's strokes show in the viewport without waiting for Python and torch to start.
    A kept worker that can take the next job (:func:`_kept`) is kept as it is."""
    if python is None:
        from ..preferences import backend_python

        python = backend_python()
    job = _kept(python)
    if job is None:
        job = _WARM["job"] = WorkerJob(python, Probe(keep_alive=True))
    return job


def stop_active(reason: str) -> bool:
    """Stop the running job, if any, without touching the scene (it may be going away): its worker
    is killed and waited for (at most ``STOP_WAIT_S``), the run state reset to ``reason``; the warm
    worker kept between runs goes with it. True when a job was stopped."""
    _retire(_WARM["job"])
    operator = _ACTIVE["operator"]
    if operator is None:
        return False
    operator._abandoned = True
    _ACTIVE["operator"] = None
    _stop(operator._job)
    try:
        state = run_state()
        state.running, state.seconds_left, state.message = False, -1.0, reason
    except (AttributeError, ReferenceError):  # quitting: the window manager is already gone
        pass
    return True


_LOAD_STOPPED = "The running 4-Doodle job was stopped because another file was loaded."
_loaded: dict[str, str] = {}  # what load_pre did, for load_post to show (the file's WM may be new)


@persistent
def _stop_on_load(*_args) -> None:
    # Only a running job: an idle kept worker holds nothing of the file, and the next file's first
    # job then needs no new start.
    if job_running() and stop_active(_LOAD_STOPPED):
        _loaded["message"] = _LOAD_STOPPED


@persistent
def _reset_after_load(*_args) -> None:
    if not job_running():
        state = run_state()
        state.running, state.stage, state.iteration, state.total = False, "", 0, 0
        state.message = _loaded.pop("message", "")


def _stop_on_exit() -> None:
    stop_active("Blender is quitting.")


def register_handlers() -> None:
    bpy.app.handlers.load_pre.append(_stop_on_load)
    bpy.app.handlers.load_post.append(_reset_after_load)
    atexit.register(_stop_on_exit)


def unregister_handlers() -> None:
    stop_active("4-Doodle was disabled.")
    for handlers, handler in (
        (bpy.app.handlers.load_pre, _stop_on_load),
        (bpy.app.handlers.load_post, _reset_after_load),
    ):
        if handler in handlers:
            handlers.remove(handler)
    atexit.unregister(_stop_on_exit)


class _WorkerOperator:
    """What the worker's operators share: start a job, pump its messages, finish or clean up; and
    the keyword arguments every job takes (unset ones take the panel's values)."""

    seed: option_property(OPTION["seed"])
    device: option_property(OPTION["device"])
    _job: WorkerJob | None = None
    _abandoned = False  # stopped from outside (a file load): the scene it worked on is gone

    def request(self, context) -> Generate | Animate:
        raise NotImplementedError

    def preview(self, context, points) -> None:
        raise NotImplementedError

    def worker(self, python: str, request: Generate | Animate) -> WorkerJob:
        """The worker that runs ``request``: the kept one (:func:`warm_worker`)."""
        return warm_worker(python, request)

    def finish(self, context, document: SketchDocument, cancelled: bool) -> None:
        raise NotImplementedError

    def discard(self, context) -> None:
        """Undo what the preview made, after an error."""

    def start(self, context) -> bool:
        from ..preferences import backend_python

        if job_running():
            self.report({"ERROR"}, BUSY + ".")
            return False
        try:
            message = self.request(context)
            self._job = self.worker(backend_python(), message)
        except (Doodle4DError, RuntimeError) as exc:
            self.report({"ERROR"}, str(exc))
            run_state(context).message = str(exc)
            return False
        state = run_state(context)
        state.running, state.iteration, state.loss, state.message = True, 0, 0.0, "starting the worker"
        state.stage, state.total, state.seconds_left = "", 0, -1.0
        self._tracker = None  # the time left of the stage running now (core.config.estimate.RateTracker)
        self._abandoned = False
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
        if self._abandoned:
            return True
        try:
            return self._pump(context)
        except Exception as exc:  # noqa: BLE001  (a bug must not leave a worker running and the panel locked)
            self._job.kill()
            self.discard(context)
            self._end(context, f"4-Doodle failed while updating the scene: {exc}", {"ERROR"})
            return True

    def _pump(self, context) -> bool:
        state = run_state(context)
        if self._cancel_at is not None and time.monotonic() - self._cancel_at > CANCEL_GRACE_S:
            self._job.kill()  # it did not stop in time: keep what the preview shows
            self._end(context, "Cancelled; the sketch keeps its last preview.", {"WARNING"})
            return True
        for message in self._job.poll():
            if isinstance(message, Ready):
                state.message = "running"
            elif isinstance(message, Progress):
                self._progress(context, message)
            elif isinstance(message, Result):
                document = SketchDocument.from_dict(message.document)
                self.finish(context, document, message.cancelled)
                note = "Cancelled; the sketch so far is kept." if message.cancelled else "Done."
                self._end(context, note, {"INFO"})
                return True
            elif isinstance(message, Error | Exit):
                _retire(self._job)  # the next run starts afresh, whatever state this one left
                self.discard(context)
                text = self._job.crash_message(message.code) if isinstance(message, Exit) else message.message
                self._end(context, text, {"ERROR"})
                return True
        return False

    def _progress(self, context, message: Progress) -> None:
        state = run_state(context)
        state.stage, state.iteration, state.total = message.stage, message.iteration, message.total
        state.loss = float(message.loss)
        if message.stage == Stage.DOWNLOAD:  # a model not in the cache: fetched before it runs
            state.message = download_status_text(message)
        if self._tracker is None or self._tracker_stage != state.stage:
            self._tracker, self._tracker_stage = RateTracker(state.total), state.stage
        left = self._tracker.update(state.iteration)
        state.seconds_left = -1.0 if left is None else left
        if message.control_points is not None:
            self.preview(context, message.control_points)

    def _end(self, context, text: str, level: set[str]) -> None:
        state = run_state(context)
        state.running, state.seconds_left, state.message = False, -1.0, text
        self.report(level, text)
        _ACTIVE["operator"] = None
        self._done = True

    def execute(self, context):
        if not self.start(context):
            return {"CANCELLED"}
        while not self.pump(context):  # background mode: block, but never on a dead worker
            time.sleep(0.05)
        return {"CANCELLED"} if self._abandoned else {"FINISHED"}

    def invoke(self, context, event):
        if bpy.app.background:
            return self.execute(context)
        if not self.start(context):
            return {"CANCELLED"}
        self._timer = context.window_manager.event_timer_add(0.1, window=context.window)
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def cancel(self, context):
        """Blender ends the modal operator itself (a file load, the window closed): stop the job."""
        if _ACTIVE["operator"] is self:
            stop_active("The running 4-Doodle job was stopped.")

    def modal(self, context, event):
        if self._abandoned:
            context.window_manager.event_timer_remove(self._timer)
            return {"CANCELLED"}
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


class _SketchOperator(_WorkerOperator):
    """What Generate and Sketch Selected Mesh share: a Stage I run whose live preview and result
    are a new sketch, and their keyword arguments (unset ones take the panel's values,
    ``is_property_set``)."""

    prompt: StringProperty(name="Prompt", description="What to draw (unset: the panel's prompt)", default="")
    strokes: option_property(OPTION["strokes"])
    iterations: option_property(OPTION["iterations"])
    guidance_scale: option_property(OPTION["guidance_scale"])
    image_model: option_property(OPTION["image_model"])
    output: EnumProperty(name="Output", description="The objects made (unset: the panel's)", items=OUTPUTS)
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
        from_strokes = bool(getattr(self, "_sources", None))  # Refine/Complete: named by what it came from
        objects.build_sketch_objects(
            self._name if from_strokes else (document.prompt or self._name),
            document.control_points,
            document.to_json(),
            output=self.output if self.properties.is_property_set("output") else s.output,
            depth_colours=s.depth_colours,
            preview=self._preview_obj,
            radius=stroke_radius(document.settings),
        )

    def discard(self, context) -> None:
        if self._preview_obj is not None:
            bpy.data.objects.remove(self._preview_obj)
            self._preview_obj = None


START_MODES = [
    ("RANDOM", "New", "From the paper's random strokes"),
    (
        "REFINE",
        "Refine",
        "From the selected strokes (Curve or Grease Pencil, drawn by hand or not): all optimised",
    ),
    (
        "COMPLETE",
        "Complete",
        "The selected strokes kept exactly as they are, and New Strokes added around them for the "
        "model to place",
    ),
]


class DOODLE4D_OT_generate(_SketchOperator, bpy.types.Operator):
    """Draw a 3D sketch from the prompt (Stage I), from random strokes or the selected ones; Esc
    cancels and keeps the sketch so far"""

    bl_idname = "doodle4d.generate"
    bl_label = "Generate 3D Sketch"
    bl_options = {"REGISTER", "UNDO"}

    start_from: EnumProperty(name="Start From", items=START_MODES, default="RANDOM")
    new_strokes: option_property(OPTION["new_strokes"])

    @classmethod
    def poll(cls, context):
        return _idle(cls)

    @classmethod
    def description(cls, context, properties):
        return {
            "REFINE": "Refine the selected strokes from the prompt (Stage I); Esc cancels",
            "COMPLETE": "Keep the selected strokes exactly and let the prompt add New Strokes around "
            "them (Stage I); Esc cancels",
        }.get(properties.start_from, cls.__doc__)

    def request(self, context) -> Generate:
        self._preview_obj = None
        self._sources = []
        message = stage1_request(self, context)
        if message.request["mesh"]:
            self._name = f"{Path(message.request['mesh']).stem} Sketch"
        elif self._sources:
            verb = "Refined" if self.start_from == "REFINE" else "Completed"
            self._name = f"{self._sources[0].name} {verb}"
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
        return active_object_is(cls, context, lambda obj: obj.type in MESH_TYPES, SELECT_MESH) and _idle(cls)

    def request(self, context) -> Generate:
        self._preview_obj = None
        message = sketch_mesh_request(self, context)
        self._name = f"{message.mesh['name']} Sketch"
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
    video_model: option_property(OPTION["video_model"])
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
        return sketch_selected(cls, context) and _idle(cls)

    def request(self, context) -> Animate:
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
        if self.bake:  # refused now, not once the motion is made
            documents.check_bake(s.frame_step, s.key_tolerance)
        keep = self.keep_keys if self.properties.is_property_set("keep_keys") else s.keep_keys
        values = option_values(self, context, ANIMATE_KEYWORDS)
        given = set_by_user(self, context, ANIMATE_KEYWORDS)
        if not keep or document.frames is None:
            document.pinned = []
        elif document.pinned:  # the pins are frames of this motion: animate the same frames again
            values["frames"] = document.num_frames
            given.add("frames")
        self._static = document
        _, animate = build_requests(values, motion_prompt=motion, given=given)
        animate.stage2.preview_every = PREVIEW_EVERY
        return Animate(document=document.to_dict(), request=to_dict(animate))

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
