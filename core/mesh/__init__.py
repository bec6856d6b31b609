"""Meshes: loading in Blender's axes and the unit frame (``loading``), feature and outline lines
(``lines``), how close a sketch lies to a mesh (``metrics``), and the in-process cache of a mesh's
lines and targets (``cache``). The mesh's guidance is ``core.guidance.mesh``.
"""
