"""The worker process: JSON lines in, progress and results out (``service``); run it with
``python -m doodle4d.core.worker``.
"""
