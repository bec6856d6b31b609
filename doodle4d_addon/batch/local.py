"""The batch's prompts run in this process (a Python with torch and the ``bpy`` module)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from ..core.worker.protocol import Animate, Pipeline, Progress


def run_in_process(
    generate: dict,
    animate: dict | None,
    folder: Path,
    bars: Callable[[Progress], None],
    static=None,
    start: dict | None = None,
):
    """Stage I then II (or, for ``static``, a document given with --document, Stage II alone),
    the files written into ``folder``: the worker's own :func:`run_job`, run here, with the
    message :func:`job_message` builds for the worker; ``start``: the strokes to start from and
    those locked (:func:`.plan.start_of`)."""
    from ..core.optim.loop import CancelToken
    from ..core.worker.service import run_job

    document, _ = run_job(job_message(generate, animate, folder, static, start), bars, CancelToken())
    return document


def job_message(
    generate: dict, animate: dict | None, folder: Path, static=None, start: dict | None = None
) -> Animate | Pipeline:
    """The worker's message for one prompt: ``pipeline`` (with ``start``'s strokes), or ``animate``
    for a document given with --document; its files go into ``folder``."""
    if static is not None:
        assert animate is not None  # the command line refuses --document with --no-motion
        return Animate(document=static.to_dict(), request=animate, outputs=str(folder))
    return Pipeline(generate=generate, animate=animate, outputs=str(folder), **(start or {}))
