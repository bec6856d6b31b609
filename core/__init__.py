"""4-Doodle core: everything numeric, with no dependency on Blender.

It imports itself only relatively, so the same modules run as ``<extension>.core`` inside Blender
and as ``doodle4d.core`` in the worker, the batch and the tests. Its rooms (sub-packages) are listed
in docs/architecture.md.
"""
