"""The worker process: JSON lines in, progress and results out (``service``), each line one of
``protocol``'s typed messages; run it with ``python -m doodle4d.core.worker``.
"""
