"""The bake maths of the Blender side, with no bpy: the stroke geometry and colours Blender's objects
are made of (``strokes``) and the fit of a motion onto a rig of keyframes (``rig``, numpy)."""
