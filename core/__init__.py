"""4-Doodle core: everything numeric, with no dependency on Blender.

This package imports only itself relatively, so it works both as ``<extension>.core`` inside the
Blender extension and as a top-level ``core`` package in the worker process and in tests.
"""
