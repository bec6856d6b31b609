"""Bake, export and import: the sketch document to keyframes and files, and back."""

from __future__ import annotations

import os

import bpy
from bpy.props import CollectionProperty, StringProperty
from bpy_extras.io_utils import ExportHelper, ImportHelper

from ..blender_data import documents, objects
from ..core.config.recorded import stroke_radius
from ..core.document.sketch import SketchDocument
from ..core.errors import Doodle4DError
from ..core.files import file_to_write
from ..properties.groups import BAKE_MODES, key_tolerance_property

SELECT_SKETCH = "Select a sketch: a Curve or Grease Pencil object"
SELECT_DOCUMENT = "Select a 4-Doodle sketch (made by Generate or Import) to bake its motion"


def active_object_is(cls, context, accepts, reason: str) -> bool:
    """An operator's poll on the active object: True when there is one and ``accepts(obj)``, else
    False with ``reason`` as the poll message (what to select)."""
    obj = context.active_object
    if obj is None or not accepts(obj):
        cls.poll_message_set(reason)
        return False
    return True


def sketch_selected(cls, context) -> bool:
    """An operator's poll for a sketch: a Curve or Grease Pencil object is active, else the reason."""
    return active_object_is(cls, context, lambda obj: obj.type in objects.SKETCH_TYPES, SELECT_SKETCH)


class DOODLE4D_OT_bake(bpy.types.Operator):
    """Bake the sketch's motion into keyframes (replaces earlier baked keys, one undo step)"""

    bl_idname = "doodle4d.bake"
    bl_label = "Bake Motion"
    bl_options = {"REGISTER", "UNDO"}

    # Unset, these take the panel's values (``is_property_set``).
    start_frame: bpy.props.IntProperty(name="Start Frame", description="The first frame keyed", default=1)
    frame_step: bpy.props.IntProperty(
        name="Frame Step", description="Frames between keys", default=3, soft_min=1
    )
    bake_mode: bpy.props.EnumProperty(name="Bake Mode", items=BAKE_MODES, default="RIG")
    key_tolerance: key_tolerance_property()

    @classmethod
    def poll(cls, context):
        return active_object_is(cls, context, lambda obj: objects.DOCUMENT_PROPERTY in obj, SELECT_DOCUMENT)

    def execute(self, context):
        settings = context.scene.doodle4d
        obj = context.active_object
        try:
            document = documents.stored_document(obj)
        except Doodle4DError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        if document.frames is None:
            self.report({"ERROR"}, "This sketch has no motion yet: press Animate first.")
            return {"CANCELLED"}
        given = self.properties.is_property_set
        start = self.start_frame if given("start_frame") else settings.start_frame
        step = self.frame_step if given("frame_step") else settings.frame_step
        mode = self.bake_mode if given("bake_mode") else settings.bake_mode
        tolerance = self.key_tolerance if given("key_tolerance") else settings.key_tolerance
        try:
            documents.check_bake(step, tolerance)
            # The motion as the keys show it (an animator's edits included), read at the frames it
            # was baked at, then keyed again at these.
            document = documents.with_baked_motion(obj, document)
            documents.bake_document(obj, document, start, step, mode=mode, key_tolerance=tolerance)
        except Doodle4DError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        obj[objects.DOCUMENT_PROPERTY] = document.to_json()
        self.report(
            {"INFO"}, f"Baked {document.num_frames} frames ({mode.lower()}) from frame {start}, every {step}."
        )
        return {"FINISHED"}


class DOODLE4D_OT_export_sketch(bpy.types.Operator, ExportHelper):
    """Write the active sketch as a 4-Doodle sketch document (.json)"""

    bl_idname = "doodle4d.export_sketch"
    bl_label = "Export 4-Doodle Sketch"
    filename_ext = ".json"
    filter_glob: StringProperty(default="*.json", options={"HIDDEN"})

    @classmethod
    def poll(cls, context):
        return sketch_selected(cls, context)

    def execute(self, context):
        path = bpy.path.abspath(self.filepath)  # "//sketch.json": beside the .blend, not at /
        try:
            file_to_write(path)
            document = documents.document_of(context.active_object)
            document.save(path)
        except (Doodle4DError, OSError) as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, f"Wrote {path}")
        return {"FINISHED"}


class DOODLE4D_OT_import_sketch(bpy.types.Operator, ImportHelper):
    """Read a 4-Doodle sketch document (.json) as a Curve object, with its motion baked"""

    bl_idname = "doodle4d.import_sketch"
    bl_label = "Import 4-Doodle Sketch"
    bl_options = {"REGISTER", "UNDO"}
    filename_ext = ".json"
    filter_glob: StringProperty(default="*.json", options={"HIDDEN"})
    # Several files at once: from the file browser's multi-select, or dropped on the viewport.
    directory: StringProperty(subtype="DIR_PATH", options={"HIDDEN", "SKIP_SAVE"})
    files: CollectionProperty(type=bpy.types.OperatorFileListElement, options={"HIDDEN", "SKIP_SAVE"})

    def invoke(self, context, event):
        if self.properties.is_property_set("filepath") or len(self.files):
            return self.execute(context)  # dropped on the viewport (DOODLE4D_FH_sketch): no browser
        return ImportHelper.invoke(self, context, event)

    def execute(self, context):
        paths = [os.path.join(self.directory, f.name) for f in self.files if f.name] if self.directory else []
        imported = 0
        for path in paths or [self.filepath]:
            imported += self.import_one(context, path)
        return {"FINISHED"} if imported else {"CANCELLED"}

    def import_one(self, context, path: str) -> bool:
        settings = context.scene.doodle4d
        try:
            documents.check_bake(settings.frame_step, settings.key_tolerance)
            document = SketchDocument.load(path)
        except Doodle4DError as exc:
            self.report({"ERROR"}, str(exc))
            return False
        name = document.prompt or bpy.path.display_name_from_filepath(path)
        refusal = documents.too_many_to_key("CURVE", name, document)
        made = objects.build_sketch_objects(
            name,
            document.control_points,
            document.to_json(),
            output="CURVE",
            frames=None if refusal else document.frames,
            start_frame=settings.start_frame,
            frame_step=settings.frame_step,
            radius=stroke_radius(document.settings),
            bake_mode=settings.bake_mode,
            key_tolerance=settings.key_tolerance,
        )
        if refusal and document.frames is not None:
            self.report({"WARNING"}, f"Imported {made[0].name} without its motion: {refusal}")
        return True


class DOODLE4D_FH_sketch(bpy.types.FileHandler):
    """A 4-Doodle sketch (.json) dropped on the 3D viewport is imported (Blender 4.1+)."""

    bl_idname = "DOODLE4D_FH_sketch"
    bl_label = "4-Doodle Sketch"
    bl_import_operator = DOODLE4D_OT_import_sketch.bl_idname
    bl_file_extensions = ".json"

    @classmethod
    def poll_drop(cls, context):
        return context.area is not None and context.area.type == "VIEW_3D"


def menu_export(self, context):
    self.layout.operator(DOODLE4D_OT_export_sketch.bl_idname, text="4-Doodle Sketch (.json)")


def menu_import(self, context):
    self.layout.operator(DOODLE4D_OT_import_sketch.bl_idname, text="4-Doodle Sketch (.json)")


classes = (DOODLE4D_OT_bake, DOODLE4D_OT_export_sketch, DOODLE4D_OT_import_sketch, DOODLE4D_FH_sketch)
