"""Meshes: loading in Blender's axes and the unit frame (``loading``), feature and outline lines
(``lines``), and how close a sketch lies to a mesh (``metrics``). The mesh's guidance is
``core.guidance.mesh``.
"""
