"""The batch's prompts run through the backend worker (``python -m doodle4d.core.worker``): how a
stock Blender, which has no torch, runs the batch."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from ..core.worker.protocol import Progress, Result
from .local import job_message
from .plan import PromptFailed


def run_in_worker(
    generate: dict,
    animate: dict | None,
    folder: Path,
    bars: Callable[[Progress], None],
    python: str,
    static=None,
    start: dict | None = None,
):
    """The same job in a worker process: how a stock Blender (no torch) runs the batch. Whatever
    ends the wait (an error, an interruption) kills the worker and waits for it, so it writes
    nothing more into ``folder`` (:meth:`WorkerJob.run_until_done`)."""
    from ..backend.worker_client import WorkerFailed, WorkerJob
    from ..core.document.sketch import SketchDocument

    message = job_message(generate, animate, folder, static, start)
    try:
        job = WorkerJob(python, message)
    except RuntimeError as exc:
        raise PromptFailed(str(exc)) from exc
    try:
        reply = job.run_until_done(on_progress=bars)
    except WorkerFailed as exc:
        raise PromptFailed(str(exc)) from exc
    assert isinstance(reply, Result)  # the one answer it waits for
    return SketchDocument.from_dict(reply.document)
