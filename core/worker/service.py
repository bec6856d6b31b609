"""The worker process: runs one job for the Blender add-on and talks in JSON lines.

    <backend python> -m doodle4d.core.worker

A stock Blender has no torch, and a long optimisation must never freeze its UI or take it down
(CUDA out of memory, a driver crash), so the add-on runs the core here. The messages are
:mod:`.protocol`'s dataclasses, each field documented there:

stdin: one request (:class:`~.protocol.Generate`, :class:`~.protocol.Animate`,
:class:`~.protocol.Pipeline`, :class:`~.protocol.Export`, :class:`~.protocol.Download` or
:class:`~.protocol.Probe`), then optionally a :class:`~.protocol.Cancel`. A job request with ``keep_alive``
keeps the worker serving: after its answer it reads the next request (a cancel stops the job
running now), until stdin ends.

stdout: for a job, :class:`~.protocol.Ready`, :class:`~.protocol.Progress` events, then exactly
one :class:`~.protocol.Result` or :class:`~.protocol.Error`; for a probe a
:class:`~.protocol.ProbeInfo`; for an export (no torch loaded) :class:`~.protocol.Exported`; for a
download (no torch either) progress events of stage ``download`` (``iteration``/``total`` count
the models) then :class:`~.protocol.Downloaded`. A job whose hub model is not in the cache emits
a ``download`` progress event naming it before that model is fetched (``core.models.loading.on_download``).

Library output that would land on stdout is sent to stderr, so stdout carries only the protocol.
"""

from __future__ import annotations

import os
import queue
import sys
import threading
import traceback
from collections.abc import Callable
from typing import IO, Any

from ..config.fields import from_dict
from ..errors import Doodle4DError
from ..models.cache import ModelCache
from ..models.hub import quiet_model_libraries
from ..models.loading import on_download
from ..optim.loop import CancelToken, ProgressReport
from .protocol import (
    REQUESTS,
    Animate,
    Cancel,
    Download,
    Downloaded,
    Error,
    Export,
    Exported,
    Generate,
    Message,
    Pipeline,
    Probe,
    ProbeInfo,
    Progress,
    Ready,
    Result,
    decode,
    download_progress,
    encode,
)

Job = Generate | Animate | Pipeline


def _requests(stream: IO[str]):
    """The requests read from ``stream`` (lines that are not one are skipped), until it ends."""
    for line in stream:
        try:
            yield decode(line, REQUESTS)
        except Doodle4DError:
            continue


def _watch_for_cancel(stream: IO[str], token: CancelToken) -> None:
    for message in _requests(stream):
        if isinstance(message, Cancel):
            token.cancel()
            return
    token.cancel()  # the add-on went away (stdin closed): stop rather than run on unseen


def probe() -> ProbeInfo:
    import torch

    from ..models.devices import available_devices

    try:
        from huggingface_hub import constants

        models = constants.HF_HUB_CACHE  # where hub ids are cached: the models folder
    except ImportError:
        models = None
    try:
        import diffusers

        diffusers_version = diffusers.__version__
    except ImportError:
        diffusers_version = None
    return ProbeInfo(
        python=sys.version.split()[0],
        torch=torch.__version__,
        cuda=torch.cuda.is_available(),
        devices=available_devices(),
        models=models,
        diffusers=diffusers_version,
    )


def mesh_from_message(message: Generate | Pipeline):
    """The mesh a request carries as ``{"vertices": [[x, y, z]], "faces": [[i, j, k]]}``
    (world space, Blender's axes: no up-axis conversion), or None."""
    data = message.mesh
    if data is None:
        return None

    from ..mesh.loading import mesh_from_arrays

    if not isinstance(data, dict) or "vertices" not in data or "faces" not in data:
        raise Doodle4DError("The mesh sent to the worker needs vertices and faces; update the extension.")
    return mesh_from_arrays(data["vertices"], data["faces"])


def request_from(cls: type, data: Any, where: str):
    """A request from its message dict: every field checked (``core.config.fields.from_dict``), then
    the request's own checks (``validate``); every problem is one sentence naming the field."""
    request = from_dict(cls, data, where)
    request.validate()
    return request


def export(message: Export) -> Exported:
    """Write the message's document as the file its ``path`` names (the formats of
    :mod:`core.document.interchange`), for a Blender whose Python lacks pxr or pygltflib."""
    from ..document.interchange import write_motion
    from ..document.sketch import SketchDocument

    if not message.path:
        raise Doodle4DError("The export request has no 'path'; update the extension.")
    return Exported(path=str(write_motion(SketchDocument.from_dict(message.document), message.path)))


def progress_message(report: ProgressReport) -> Progress:
    """The worker's ``progress`` message of one report of the loop (the control points as nested
    lists)."""
    points = None if report.control_points is None else report.control_points.tolist()
    return Progress(
        report.stage,
        report.iteration,
        report.total,
        report.loss,
        report.terms,
        points,
        lines_cached=report.lines_cached,
    )


def run_job(
    message: Job, emit: Callable[[Progress], None], cancel: CancelToken, models: ModelCache | None = None
):
    """Carry out one ``generate``, ``animate`` or ``pipeline`` message: its progress emitted as
    protocol messages (:func:`progress_message`), its files written into the folder its
    ``outputs`` names (unless cancelled); returns the document and whether it was cancelled. The
    worker (:func:`main`, which emits the result), the batch in process and its Ray workers all
    run their jobs here; ``models``: the cache the job's models are loaded through (a Ray worker's,
    kept for its next prompts), or None to load them afresh."""
    from ..config.requests import AnimateRequest, GenerateRequest
    from ..document.exports import write_outputs
    from ..document.sketch import SketchDocument
    from ..optim.pipeline import animate, generate, pipeline

    def progress(event: ProgressReport) -> None:
        emit(progress_message(event))

    if isinstance(message, Generate):
        request = request_from(GenerateRequest, message.request, "request")
        return generate(
            request,
            progress=progress,
            cancel=cancel,
            checkpoint=message.checkpoint,
            init_points=message.init_points,
            locked=message.locked or (),
            mesh=mesh_from_message(message),
            models=models,
        )
    if isinstance(message, Pipeline):
        generate_request = request_from(GenerateRequest, message.generate, "generate")
        animate_request = message.animate
        document, cancelled = pipeline(
            generate_request,
            None if animate_request is None else request_from(AnimateRequest, animate_request, "animate"),
            progress=progress,
            cancel=cancel,
            mesh=mesh_from_message(message),
            init_points=message.init_points,
            locked=message.locked or (),
            models=models,
        )
    else:
        document = SketchDocument.from_dict(message.document)
        request = request_from(AnimateRequest, message.request, "request")
        document, cancelled = animate(
            document, request, progress=progress, cancel=cancel, checkpoint=message.checkpoint, models=models
        )
    if message.outputs and not cancelled:
        write_outputs(document, message.outputs)
    return document, cancelled


def main(stdin: IO[str] | None = None, stdout: IO[str] | None = None) -> int:
    stdin = stdin or sys.stdin
    if stdout is None:
        stdout = os.fdopen(os.dup(sys.stdout.fileno()), "w", encoding="utf-8")
        sys.stdout = sys.stderr  # stray prints from libraries must not corrupt the protocol
    lock = threading.Lock()
    quiet_model_libraries()

    def emit(message: Message) -> None:
        with lock:
            stdout.write(encode(message))
            stdout.flush()

    try:
        message = decode(stdin.readline(), REQUESTS)
        if isinstance(message, Cancel):
            raise Doodle4DError("The worker got a cancel before its request; update the extension.")
    except Doodle4DError as exc:
        emit(Error(str(exc)))
        return 2
    except Exception as exc:  # noqa: BLE001  (e.g. a line of gigabytes; MemoryError is not an Exception: it ends us)
        emit(Error(f"The worker cannot read its request: {type(exc).__name__}: {exc}"))
        return 2
    on_download(lambda what, ref: emit(download_progress(ref, 0, 0, what=what)))
    if not getattr(message, "keep_alive", None):
        cancel = CancelToken()
        if isinstance(message, Job):
            threading.Thread(target=_watch_for_cancel, args=(stdin, cancel), daemon=True).start()
        return answer(message, emit, cancel)
    inbox = _Inbox(stdin)
    while message is not None:
        answer(message, emit, inbox.token)
        message = inbox.next_request()
    return 0


class _Inbox:
    """stdin after a ``keep_alive`` request, read on one thread for the worker's whole life: a
    cancel stops the job running now, the next request waits here until that job has answered,
    a hostile line is ignored, and EOF (the add-on went away or is done) cancels and ends."""

    def __init__(self, stream: IO[str]) -> None:
        self.token = CancelToken()
        self.requests: queue.Queue[Message | None] = queue.Queue()
        threading.Thread(target=self._read, args=(stream,), daemon=True).start()

    def _read(self, stream: IO[str]) -> None:
        for message in _requests(stream):
            if isinstance(message, Cancel):
                self.token.cancel()
            else:
                self.requests.put(message)
        self.token.cancel()
        self.requests.put(None)

    def next_request(self) -> Message | None:
        """The next request, with a fresh cancel token for it (a cancel sent between jobs is
        dropped); None at EOF."""
        message = self.requests.get()
        self.token = CancelToken()
        return message


def warm_up() -> None:
    """Import what a job runs (the pipeline, diffusers' and trimesh's modules, torch's optimiser),
    so a worker started ahead of its job answers the job at once."""
    import torch

    from ..guidance import registry  # noqa: F401
    from ..mesh import lines  # noqa: F401  (trimesh)
    from ..optim import pipeline  # noqa: F401

    torch.optim.Adam([torch.zeros(1, requires_grad=True)])


def _download(models: list[str], emit: Callable[[Message], None]) -> Message:
    """The models fetched; the listing build (build.py ``--listing``) has no downloader."""
    try:
        from ..models.download import download_models
    except ModuleNotFoundError as exc:
        raise Doodle4DError(
            "This build of 4-Doodle downloads no models: fetch them with the command that Copy Setup "
            "Command (Preferences > Add-ons > 4-Doodle) gives."
        ) from exc

    def step(model: str, k: int, n: int, **fields: Any) -> None:
        emit(download_progress(model, k, n, **fields))

    return Downloaded(models=download_models(models, step))


def answer(message: Message, emit: Callable[[Message], None], cancel: CancelToken) -> int:
    """Answer one request: a probe, an export, a download, or a job (``ready``, its progress,
    then its ``result``); any failure is one ``error``. Returns the exit status it means."""
    try:
        if isinstance(message, Probe):
            if message.keep_alive:
                warm_up()  # before the answer: once it came, the worker is ready for a job
            emit(probe())
            return 0
        if isinstance(message, Export):
            emit(export(message))
            return 0
        if isinstance(message, Download):
            emit(_download(message.models, emit))
            return 0
        import torch

        emit(Ready(torch=torch.__version__))
        document, cancelled = run_job(message, emit, cancel)
        emit(Result(document=document.to_dict(), cancelled=cancelled))
        return 0
    except Doodle4DError as exc:
        emit(Error(str(exc)))
        return 1
    except ImportError as exc:
        emit(Error(f"The backend Python lacks a package ({exc}); reinstall the backend."))
        return 1
    except Exception as exc:  # noqa: BLE001  (report, never a silent death: the add-on shows the message)
        traceback.print_exc(file=sys.stderr)
        emit(Error(f"The worker failed: {type(exc).__name__}: {exc}"))
        return 1


if __name__ == "__main__":
    sys.exit(main())
