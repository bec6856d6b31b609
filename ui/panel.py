"""The sidebar panel: View3D > Sidebar (N) > 4-Doodle."""

from __future__ import annotations

import bpy


class VIEW3D_PT_doodle4d(bpy.types.Panel):
    bl_label = "4-Doodle"
    bl_idname = "VIEW3D_PT_doodle4d"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "4-Doodle"

    def draw(self, context):
        s = context.scene.doodle4d
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        col = layout.column()
        col.prop(s, "prompt")
        col.prop(s, "motion_prompt")
        col.separator()
        col.prop(s, "strokes")
        col.prop(s, "stroke_width")
        col.prop(s, "iterations")
        col.prop(s, "motion_iterations")
        col.prop(s, "frames")
        col.prop(s, "seed")
        col.prop(s, "guidance_scale")
        col.prop(s, "motion_guidance_scale")
        col.prop(s, "augment")
        col.separator()
        col.prop(s, "image_model")
        col.prop(s, "video_model")
        col.prop(s, "device")
        col.prop(s, "precision")
        col.prop(s, "low_memory")
        col.prop(s, "output")
        col.prop(s, "depth_colours")
        col.separator()
        row = layout.row(align=True)
        row.enabled = not s.running
        row.operator("doodle4d.generate", icon="GREASEPENCIL")
        row.operator("doodle4d.animate", icon="PLAY")
        # A mesh to sketch: a file (Generate reads it, with its up axis) or the active object
        # (Sketch Selected Mesh); no prompt needed, and a prompt guides it too.
        mesh = layout.column(align=True)
        mesh.prop(s, "mesh_file")
        mesh.prop(s, "mesh_up")
        mesh.prop(s, "mesh_strokes")
        mesh.prop(s, "mesh_iterations")
        row = mesh.row()
        row.enabled = not s.running
        row.operator("doodle4d.sketch_mesh", icon="OUTLINER_OB_MESH")
        row = layout.row(align=True)
        row.operator("doodle4d.cancel", icon="CANCEL")
        row.operator("doodle4d.bake", icon="KEYFRAME")
        sub = layout.column(align=True)
        sub.prop(s, "keep_keys")
        sub.prop(s, "bake_mode")
        sub.prop(s, "key_tolerance")
        sub.prop(s, "start_frame")
        sub.prop(s, "frame_step")
        if s.running and s.total:
            fraction = s.iteration / s.total
            text = f"{s.stage}: {s.iteration}/{s.total}  loss {s.loss:.4g}"
            if hasattr(layout, "progress"):  # Blender 4.0+
                layout.progress(factor=fraction, type="BAR", text=text)
            else:
                layout.label(text=text)
        if s.message:
            layout.label(text=s.message, icon="INFO")


classes = (VIEW3D_PT_doodle4d,)
