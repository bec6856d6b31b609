"""The worker process: runs one job for the Blender add-on and talks in JSON lines.

    <backend python> -m core.worker          (with the folder that holds ``core/`` on the path)

A stock Blender has no torch, and a long optimisation must never freeze its UI or take it down
(CUDA out of memory, a driver crash), so the add-on runs the core here. The protocol:

stdin, one JSON object per line — first the request, then optionally a cancel:
    {"type": "probe"}
    {"type": "generate", "request": GenerateRequest, "checkpoint": path|null, "init_points": [[[x,y,z]]]|null,
     "locked": [i, ...]|null, "mesh": {"name": str, "vertices": [[x,y,z]], "faces": [[i,j,k]]}|null}
    {"type": "animate", "document": SketchDocument, "request": AnimateRequest, "checkpoint": path|null,
     "outputs": folder|null}
    {"type": "pipeline", "generate": GenerateRequest, "animate": AnimateRequest|null, "outputs": folder|null,
     "mesh": ...|null, "init_points": ...|null, "locked": ...|null}
    {"type": "export", "document": SketchDocument, "path": file}  (.glb, .usd, .usda, .usdc)
    {"type": "download", "models": [hub id | folder | file, ...]}
    {"type": "cancel"}

``init_points``: the artist's strokes to start from (*Refine*); ``locked``: indices of those that
stay exactly as given while ``request.new_strokes`` are added (*Complete*).
``mesh``: geometry to sketch instead of the request's mesh file (Sketch Selected Mesh sends the
active object's evaluated triangles in world space, Blender's axes); the sketch comes back in
those coordinates.

stdout, one JSON object per line:
    {"type": "ready", "torch": "2.13.0", "device": "cpu"}
    {"type": "progress", "stage": ..., "iteration": ..., "total": ..., "loss": ..., "terms": {...},
     "control_points": [...] | null}
    then exactly one of
    {"type": "result", "document": SketchDocument, "cancelled": bool}
    {"type": "error", "message": "one sentence for the user"}
    and, for a probe, {"type": "probe", "torch": ..., "cuda": bool, "devices": [...], "diffusers": ...};
    for an export, {"type": "exported", "path": file} (or an error), without loading torch;
    for a download (no torch either), progress events of stage "download" — "iteration"/"total"
    count the models, with "model": ref, and "bytes"/"bytes_total" (and "files"/"files_total")
    where the hub client reports them — then {"type": "downloaded", "models": [{"model": ref,
    "status": "local" | "cached" | "downloaded", "path": folder or file}]} (or an error).
    A generate, animate or pipeline job whose hub model is not in the cache emits
    {"type": "progress", "stage": "download", "iteration": 0, "total": 0, "loss": 0.0, "model": ref,
     "what": "Stable Diffusion" | ...} before that model is fetched (``core.models.on_download``).

Library output that would land on stdout is sent to stderr, so stdout carries only the protocol.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import traceback
from typing import IO, Any

from ..config.fields import from_dict, shown
from ..errors import Doodle4DError
from ..files import parse_json
from ..models.download import download_models, progress_event
from ..models.hub import quiet_model_libraries
from ..models.loading import on_download
from ..optim.loop import CancelToken, Progress


def _watch_for_cancel(stream: IO[str], token: CancelToken) -> None:
    for line in stream:
        try:
            message = parse_json(line, "A message to the worker")
        except Doodle4DError:
            continue
        if isinstance(message, dict) and message.get("type") == "cancel":
            token.cancel()
            return
    token.cancel()  # the add-on went away (stdin closed): stop rather than run on unseen


def probe() -> dict[str, Any]:
    import torch

    from ..models.devices import available_devices

    info: dict[str, Any] = {
        "type": "probe",
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "cuda": torch.cuda.is_available(),
        "devices": available_devices(),
    }
    try:
        from huggingface_hub import constants

        info["models"] = constants.HF_HUB_CACHE  # where hub ids are cached: the models folder
    except ImportError:
        info["models"] = None
    try:
        import diffusers

        info["diffusers"] = diffusers.__version__
    except ImportError:
        info["diffusers"] = None
    return info


def mesh_from_message(message: dict[str, Any]):
    """The mesh a request message carries as ``{"vertices": [[x, y, z]], "faces": [[i, j, k]]}``
    (world space, Blender's axes: no up-axis conversion), or None."""
    data = message.get("mesh")
    if data is None:
        return None

    from ..mesh.loading import mesh_from_arrays

    if not isinstance(data, dict) or "vertices" not in data or "faces" not in data:
        raise Doodle4DError("The mesh sent to the worker needs vertices and faces; update the extension.")
    return mesh_from_arrays(data["vertices"], data["faces"])


def _field(message: dict[str, Any], key: str, kinds: tuple[type, ...]) -> Any:
    """``message[key]``, None when absent, or one sentence naming the field when of a wrong type."""
    value = message.get(key)
    if value is not None and (isinstance(value, bool) or not isinstance(value, kinds)):
        names = " or ".join({str: "text", dict: "an object", list: "a list"}[k] for k in kinds)
        raise Doodle4DError(f"The request's {key!r} must be {names} or null, not {shown(value)}.")
    return value


def request_from(cls: type, data: Any, where: str):
    """A request from its message dict: every field checked (``core.config.from_dict``), then
    the request's own checks (``validate``); every problem is one sentence naming the field."""
    request = from_dict(cls, data, where)
    request.validate()
    return request


def export(message: dict[str, Any]) -> dict[str, Any]:
    """Write the message's document as the file its ``path`` names (the formats of
    :mod:`core.interchange`), for a Blender whose Python lacks pxr or pygltflib."""
    from ..document.interchange import write_motion
    from ..document.sketch import SketchDocument

    path = _field(message, "path", (str,))
    if not path:
        raise Doodle4DError("The export request has no 'path'; update the extension.")
    return {
        "type": "exported",
        "path": str(write_motion(SketchDocument.from_dict(message.get("document")), path)),
    }


def run(message: dict[str, Any], emit, cancel: CancelToken) -> None:
    """Carry out one request, emitting protocol messages."""
    from ..config.requests import AnimateRequest, GenerateRequest
    from ..document.exports import write_outputs
    from ..document.sketch import SketchDocument
    from ..optim.pipeline import animate, generate, pipeline

    def progress(event: Progress) -> None:
        emit(event.to_dict())

    kind = message.get("type")
    checkpoint = _field(message, "checkpoint", (str,))
    if kind == "generate":
        request = request_from(GenerateRequest, message.get("request"), "request")
        document, cancelled = generate(
            request,
            progress=progress,
            cancel=cancel,
            checkpoint=checkpoint,
            init_points=_field(message, "init_points", (list,)),
            locked=_field(message, "locked", (list,)) or (),
            mesh=mesh_from_message(message),
        )
    elif kind == "pipeline":
        generate_request = request_from(GenerateRequest, message.get("generate"), "generate")
        animate_request = _field(message, "animate", (dict,))
        outputs = _field(message, "outputs", (str,))
        document, cancelled = pipeline(
            generate_request,
            None if animate_request is None else request_from(AnimateRequest, animate_request, "animate"),
            progress=progress,
            cancel=cancel,
            mesh=mesh_from_message(message),
            init_points=_field(message, "init_points", (list,)),
            locked=_field(message, "locked", (list,)) or (),
        )
        if outputs and not cancelled:
            write_outputs(document, outputs)
    elif kind == "animate":
        document = SketchDocument.from_dict(message.get("document"))
        request = request_from(AnimateRequest, message.get("request"), "request")
        outputs = _field(message, "outputs", (str,))
        document, cancelled = animate(
            document, request, progress=progress, cancel=cancel, checkpoint=checkpoint
        )
        if outputs and not cancelled:
            write_outputs(document, outputs)
    else:
        raise Doodle4DError(f"The worker does not know the request {shown(kind)}; update the extension.")
    emit({"type": "result", "document": document.to_dict(), "cancelled": cancelled})


def main(stdin: IO[str] | None = None, stdout: IO[str] | None = None) -> int:
    stdin = stdin or sys.stdin
    if stdout is None:
        stdout = os.fdopen(os.dup(sys.stdout.fileno()), "w", encoding="utf-8")
        sys.stdout = sys.stderr  # stray prints from libraries must not corrupt the protocol
    lock = threading.Lock()
    quiet_model_libraries()

    def emit(obj: dict[str, Any]) -> None:
        with lock:
            stdout.write(json.dumps(obj, allow_nan=True) + "\n")
            stdout.flush()

    try:
        message = parse_json(stdin.readline() or "null", "The request to the worker")
        if not isinstance(message, dict):
            raise Doodle4DError("The worker got no request object; update the extension.")
    except Doodle4DError as exc:
        emit({"type": "error", "message": str(exc)})
        return 2
    except Exception as exc:  # e.g. a line of gigabytes (MemoryError is not an Exception: it ends us)
        emit({"type": "error", "message": f"The worker cannot read its request: {type(exc).__name__}: {exc}"})
        return 2
    try:
        if message.get("type") == "probe":
            emit(probe())
            return 0
        if message.get("type") == "export":
            emit(export(message))
            return 0
        if message.get("type") == "download":
            emit(download_models(_field(message, "models", (list,)) or [], emit))
            return 0
        import torch

        emit({"type": "ready", "torch": torch.__version__})
        cancel = CancelToken()
        threading.Thread(target=_watch_for_cancel, args=(stdin, cancel), daemon=True).start()
        on_download(lambda what, ref: emit(progress_event(ref, 0, 0, what=what)))
        run(message, emit, cancel)
        return 0
    except Doodle4DError as exc:
        emit({"type": "error", "message": str(exc)})
        return 1
    except ImportError as exc:
        message = f"The backend Python lacks a package ({exc}); reinstall the backend."
        emit({"type": "error", "message": message})
        return 1
    except Exception as exc:  # report, never a silent death: the add-on shows the message
        traceback.print_exc(file=sys.stderr)
        emit({"type": "error", "message": f"The worker failed: {type(exc).__name__}: {exc}"})
        return 1


if __name__ == "__main__":
    sys.exit(main())
