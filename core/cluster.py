"""The batch on a Ray cluster (``batch.py --ray [ADDRESS]``): one prompt, one Ray task, one GPU.

    driver (batch.py, this module's run_batch)        cluster (Ray)
    resume check, one job per prompt          ──▶    PromptWorker actors, one per GPU (per CPU
                                                      where the cluster has none); a prompt is one
                                                      call: Stage I then II (pipeline), the files
    one bar: done / failed / running          ◀──    written in the worker's temporary folder,
      and each prompt's stage every tenth            streamed back: progress, then the result
    OUT/.<folder>.partial/ ◀── the files' bytes       (the files' bytes and the document)
    scene.blend where bpy is, done.json, rename,
    summary.json (exactly as the local batch)

*Why actors.* A Ray task that asks for a GPU runs, by Ray's default (``max_calls=1``), in a fresh
worker process that exits after it, so every prompt would load Stable Diffusion and the video
model again; a process-wide cache in a task's worker would not survive that, nor be placed by
Ray. An actor is one long-lived process that holds its GPU (``num_gpus=gpus_per_prompt``) and its
models: :class:`ModelCache` keeps the last model each loader loaded, so consecutive prompts that
use the same models (every prompt of a batch does) load them once per worker. The driver sends a
worker its next prompt only when it is idle, so the prompts spread over the workers as they finish.

*Faults.* A worker process that dies in a prompt (killed, out of memory, its node lost) is
restarted by Ray (``max_restarts=-1``) and the prompt is sent again, at most
``ClusterSettings.retries`` times; a prompt that fails for its own reason (a model that does not
load, a bad mesh) comes back as an error event, is never retried, and the worker goes on with the
next prompt. Ctrl-C kills the workers (and a Ray this batch started), so nothing more comes back.

*No shared filesystem.* The code the workers run is shipped with the actors (``runtime_env``
``py_modules``: ``core/``, and ``operators/`` when the workers build the ``.blend``); a mesh file
is read on the driver and put in Ray's object store; results come back as bytes. Each node needs
only the backend Python (torch, diffusers, ray; bpy too where the workers build the ``.blend``)
and the models in its Hugging Face cache.

*The relay.* A Python without Ray (a stock Blender, ``blender -c doodle4d``) drives the same
cluster through its backend Python: ``python -m core.cluster`` reads the jobs as one JSON line and
writes the events as JSON lines (file bytes in base64); Blender writes ``OUT/`` and builds the
``.blend`` itself.

Standard library only at import: Blender's Python imports this module for the relay; ray and
torch are imported where they are used.
"""

from __future__ import annotations

import argparse
import base64
import importlib.util
import json
import logging
import os
import queue
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from types import ModuleType
from typing import IO, Any

from .errors import Doodle4DError
from .files import parse_json, write_atomic
from .worker.launch import module_command, package_folder

LOCAL = "local"  # --ray alone: a Ray started on this machine for the batch (ray.init's own word)
POLL_SECONDS = 0.25  # how long the driver waits for an event before it looks at signals again


@dataclass
class ClusterSettings:
    """How the batch runs on Ray. Each default is declared here, once; batch.py's flags, their
    help and the README read them from here."""

    address: str = field(
        default=LOCAL,
        metadata={
            "doc": "the Ray cluster: 'auto' (RAY_ADDRESS, or the cluster `ray start` made here), "
            "HOST:PORT or ray://HOST:10001; without an address, a Ray started on this machine"
        },
    )
    gpus_per_prompt: float = field(
        default=1.0,
        metadata={
            "flag": "--gpus-per-prompt",
            "doc": "GPUs each prompt's worker asks for where the cluster has GPUs (0.5: two share one)",
        },
    )
    retries: int = field(
        default=3,
        metadata={
            "flag": "--ray-retries",
            "doc": "times a prompt runs again when its worker process dies (a prompt's own error "
            "is never retried)",
        },
    )
    workers: int = field(
        default=0,
        metadata={
            "flag": "--ray-workers",
            "doc": "at most this many workers; 0: one per GPU (or, without GPUs, per CPU) the "
            "cluster has when the batch starts",
        },
    )


# ----------------------------------------------------------------------------------- arguments
def _positive_number(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive number, not {text!r}") from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number, not {text}")
    return value


def _count(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer of 0 or more, not {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be an integer of 0 or more, not {value}")
    return value


def _flags() -> list:
    return [f for f in fields(ClusterSettings) if "flag" in f.metadata]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``--ray [ADDRESS]``, ``--gpus-per-prompt``, ``--ray-retries`` and ``--ray-workers``."""
    group = parser.add_argument_group("on a Ray cluster (README: On a Ray cluster)")
    address = next(f for f in fields(ClusterSettings) if f.name == "address")
    group.add_argument("--ray", nargs="?", const=LOCAL, metavar="ADDRESS", help=address.metadata["doc"])
    for spec in _flags():
        kind = _positive_number if isinstance(spec.default, float) else _count
        help_text = f"{spec.metadata['doc']} (default: {spec.default}; with --ray)"
        group.add_argument(
            spec.metadata["flag"], dest=f"ray_{spec.name}", type=kind, default=spec.default, help=help_text
        )


def check_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """A Ray flag without ``--ray`` is refused in one line rather than ignored."""
    if args.ray is not None:
        return
    given = [s.metadata["flag"] for s in _flags() if getattr(args, f"ray_{s.name}") != s.default]
    if given:
        parser.error(f"{' and '.join(given)} {'is' if len(given) == 1 else 'are'} for a Ray batch: add --ray")


def settings_of(args: argparse.Namespace) -> ClusterSettings:
    values = {s.name: getattr(args, f"ray_{s.name}") for s in _flags()}
    return ClusterSettings(address=args.ray or LOCAL, **values)


def driver_python(args: argparse.Namespace) -> str | None:
    """None: this Python drives the cluster (it has ray); else the backend Python that does, through
    the relay (``--backend-python``, then ``$DOODLE4D_BACKEND_PYTHON``)."""
    if args.backend_python:
        return args.backend_python
    if importlib.util.find_spec("ray") is not None:
        return None
    if os.environ.get("DOODLE4D_BACKEND_PYTHON"):
        return os.environ["DOODLE4D_BACKEND_PYTHON"]
    raise Doodle4DError(
        "ray is not importable in this Python (a stock Blender has none): pass --backend-python "
        "/path/to/python-with-ray (or set DOODLE4D_BACKEND_PYTHON), or install the cluster extra "
        "(pip install -e '.[cluster]')."
    )


# -------------------------------------------------------------------------------- the worker side
# Each loader the guidances call by name (``core.guidance.sd``/``video`` look them up at call time).
LOADERS = (
    ("sd", "load_sd_components"),
    ("sd", "load_tiny_encoder"),
    ("video", "load_video_components"),
)


class ModelCache:
    """The models a worker loaded, kept for its next prompts: each loader in :data:`LOADERS` is
    wrapped so that a call with the same arguments as the last returns the components it loaded
    then. One model per loader is kept (the last), so a worker holds at most an image model, a
    video model and a tiny encoder; the pipeline itself runs unchanged. Off for ``low_memory``
    requests, whose Stage I models must be gone before Stage II loads its own."""

    def __init__(self) -> None:
        self.kept: dict[str, tuple[tuple, Any]] = {}
        self.loads = 0
        self.enabled = True

    def install(self) -> None:
        from .guidance import sd, video

        modules = {"sd": sd, "video": video}
        for module_name, name in LOADERS:
            module = modules[module_name]
            load = getattr(module, name, None)
            if load is not None and getattr(load, "model_cache", None) is not self:
                setattr(module, name, self.keeping(name, load))

    def keeping(self, name: str, load: Callable) -> Callable:
        def cached(*args, **kwargs):
            if kwargs.get("weights", True) is False:  # check_video_model: reads no weights, keeps nothing
                return load(*args, **kwargs)
            key = (args, tuple(sorted(kwargs.items())))
            if self.enabled and name in self.kept and self.kept[name][0] == key:
                return self.kept[name][1]
            self.kept.pop(name, None)  # the previous model goes before the next one loads
            components = load(*args, **kwargs)
            self.loads += 1
            if self.enabled:
                self.kept[name] = (key, components)
            return components

        cached.model_cache = self
        return cached

    def use(self, enabled: bool) -> None:
        self.enabled = enabled
        if not enabled:
            self.kept.clear()


def _renamed(value: Any, old: str, new: str) -> Any:
    """``value`` with every string equal to ``old`` replaced by ``new`` (dicts and lists walked)."""
    if isinstance(value, dict):
        return {k: _renamed(v, old, new) for k, v in value.items()}
    if isinstance(value, list):
        return [_renamed(v, old, new) for v in value]
    return new if value == old else value


def failure_event(exc: BaseException) -> dict:
    """A prompt's own failure as an event: the project's errors are their sentence; any other
    exception its type and message, with its traceback for the driver's ``errors.log``."""
    if isinstance(exc, Doodle4DError):
        return {"type": "error", "message": str(exc), "traceback": ""}
    if isinstance(exc, OSError) and exc.strerror:
        where = f" ({exc.filename})" if exc.filename else ""
        message = f"{type(exc).__name__}: {exc.strerror}{where}"
    else:
        message = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    return {"type": "error", "message": message, "traceback": "".join(traceback.format_exception(exc))}


class PromptWorker:
    """One worker of a Ray batch (a Ray actor: one process holding its GPU and its models) that
    runs prompts one at a time. ``build_blend``: the batch's ``save_blend``, when the driver has no
    bpy and the worker builds ``scene.blend`` (and ``scene.abc``) itself."""

    def __init__(self, build_blend: Callable | None = None) -> None:
        self.cache = ModelCache()
        self.build_blend = build_blend

    def ready(self) -> int:
        """Answers once this worker runs (again, after Ray restarted it)."""
        return os.getpid()

    def run(self, job: dict) -> Iterator[dict]:
        """Stream one prompt: ``started``, ``progress`` at every tenth of each stage, then one
        ``result`` (the document and every file's bytes) or ``error``. The optimisation runs in a
        thread so its progress can be yielded while it runs; the ``.blend`` is built here, on the
        actor's own thread."""
        import ray

        start = time.perf_counter()
        where = f"{ray.util.get_node_ip_address()}:{os.getpid()}"
        yield {"type": "started", "worker": where}
        folder = Path(tempfile.mkdtemp(prefix="doodle4d-ray-"))
        events: queue.Queue = queue.Queue()
        finished = object()
        outcome: dict[str, Any] = {}

        def work() -> None:
            try:
                outcome["document"] = self._optimise(job, folder, events.put)
            except BaseException as exc:  # noqa: BLE001  (any failure is this prompt's, sent back)
                outcome["error"] = failure_event(exc)
            finally:
                events.put(finished)

        try:
            loads = self.cache.loads
            thread = threading.Thread(target=work, name="doodle4d-prompt", daemon=True)
            thread.start()
            while (event := events.get()) is not finished:
                yield event
            thread.join()
            if "error" in outcome:
                yield outcome["error"]
                return
            try:
                yield {**self._result(job, folder, outcome["document"], loads, start), "worker": where}
            except Exception as exc:  # noqa: BLE001
                yield failure_event(exc)
        finally:
            shutil.rmtree(folder, ignore_errors=True)

    def _optimise(self, job: dict, folder: Path, emit: Callable[[dict], None]):
        """The local batch's run_in_process, on this worker: Stage I then II (or, for a document,
        Stage II alone), the files written into ``folder / "out"``."""
        import ray

        from .config.fields import from_dict
        from .config.requests import AnimateRequest, GenerateRequest
        from .document.exports import write_outputs
        from .document.sketch import SketchDocument
        from .models.hub import quiet_model_libraries
        from .optim.pipeline import animate as animate_document
        from .optim.pipeline import pipeline

        quiet_model_libraries()
        self.cache.install()
        generate, animate = job["generate"], job["animate"]
        self.cache.use(not any((r or {}).get("low_memory") for r in (generate, animate)))
        mesh = job.get("mesh")
        if mesh is not None:  # the driver's file, here under its own name (its suffix is its format)
            local = folder / "mesh" / mesh["name"]
            local.parent.mkdir()
            local.write_bytes(ray.get(mesh["data"]))
            generate = {**generate, "mesh": str(local)}
        shown: dict[str, int] = {}

        def progress(event) -> None:
            tenth = 10 * event.iteration // max(event.total, 1)
            if shown.get(event.stage) != tenth:
                shown[event.stage] = tenth
                emit({"type": "progress", "stage": event.stage, "iteration": event.iteration,
                      "total": event.total, "loss": event.loss})  # fmt: skip

        if job.get("document") is not None:
            static = SketchDocument.from_dict(job["document"])
            request = from_dict(AnimateRequest, animate)
            document, _ = animate_document(static, request, progress=progress)
        else:
            document, _ = pipeline(
                from_dict(GenerateRequest, generate),
                None if animate is None else from_dict(AnimateRequest, animate),
                progress=progress,
                **(job.get("start") or {}),
            )
        if mesh is not None:  # the document names the mesh as the batch was given it, not this copy
            document.settings = _renamed(document.settings, generate["mesh"], mesh["path"])
        write_outputs(document, folder / "out")
        return document

    def _result(self, job: dict, folder: Path, document, loads: int, start: float) -> dict:
        out = folder / "out"
        objects = None
        if job.get("blend") is not None:
            if self.build_blend is None:
                raise Doodle4DError("This worker was not given the batch's .blend builder; update 4-Doodle.")
            blend = job["blend"]
            objects = self.build_blend(document, out / "scene.blend", blend["name"], blend["output"])
        return {
            "type": "result",
            "document": document.to_dict(),
            "files": {p.name: p.read_bytes() for p in sorted(out.iterdir()) if p.is_file()},
            "objects": objects,
            "models_loaded": self.cache.loads - loads,
            "seconds": time.perf_counter() - start,
        }


# ------------------------------------------------------------------------------ the driver's side
def _worker_died() -> tuple[type, ...]:
    """Ray's errors that say the worker process (or its node) went away, not that the prompt failed."""
    from ray import exceptions as rx

    return (
        rx.RayActorError,
        rx.WorkerCrashedError,
        rx.NodeDiedError,
        rx.ObjectLostError,
        rx.OutOfMemoryError,
    )


def ray_error(key: Any, attempts: int, message: str) -> dict:
    """The error event of a prompt that Ray itself could not finish (no traceback of ours)."""
    return {"type": "error", "key": key, "attempts": attempts, "message": message, "traceback": ""}


def _first_line(exc: BaseException, limit: int = 120) -> str:
    """``Type: message`` on one line, cut at ``limit`` characters (Ray's messages run long)."""
    text = " ".join(str(exc).split())
    text = f"{type(exc).__name__}: {text}" if text else type(exc).__name__
    return text if len(text) <= limit else text[: limit - 1] + "…"


class RayCluster:
    """The batch's workers on a Ray cluster, driven from this process (which has ray).

    ``with RayCluster(settings) as cluster: for event in cluster.run(jobs): ...``: connects (or
    starts a local Ray), makes the workers, and yields each job's events with its ``key`` and
    ``attempts``; leaving the ``with`` (at the end, on an error or Ctrl-C) kills the workers and
    stops a Ray it started (one on this machine), or leaves the cluster it joined."""

    def __init__(self, settings: ClusterSettings, build_blend: Callable | None = None) -> None:
        self.settings = settings
        self.build_blend = build_blend
        self.workers: list = []
        self.connected = False
        self.stdout = None
        self.staging: list[Path] = []  # copies of the code for ray.init to upload, removed on close

    def __enter__(self) -> RayCluster:
        self.connect()
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def connect(self) -> None:
        import ray

        # Ray prints its notes (a worker died) to sys.stdout; the batch keeps stdout empty.
        self.stdout, sys.stdout = sys.stdout, sys.stderr
        address = self.settings.address
        options: dict[str, Any] = {
            "log_to_driver": False,
            "logging_level": logging.WARNING,
            "runtime_env": self.runtime_env(),  # Ray uploads local code only for a job's whole env
        }
        if address == LOCAL:
            options["include_dashboard"] = False
        main_thread = threading.current_thread() is threading.main_thread()
        sigterm = signal.getsignal(signal.SIGTERM) if main_thread else None
        try:
            ray.init(address=address, **options)
        except (ConnectionError, RuntimeError, ValueError, TimeoutError) as exc:
            sys.stdout, self.stdout = self.stdout, None  # no __exit__ follows a failed __enter__
            hint = (
                "start one with `ray start --head` (or set RAY_ADDRESS), or give --ray alone for a Ray on "
                "this machine"
                if address == "auto"
                else "check the address (HOST:PORT of the head's GCS, or ray://HOST:10001) and that "
                "this Python's ray version is the cluster's"
            )
            raise Doodle4DError(
                f"Cannot reach the Ray cluster '{address}' ({_first_line(exc)}): {hint}."
            ) from exc
        finally:
            if main_thread:  # ray.init makes SIGTERM exit at once; the batch's own handler cleans up first
                signal.signal(signal.SIGTERM, sigterm)
        self.connected = True

    def close(self) -> None:
        import ray

        for worker in self.workers:
            try:
                ray.kill(worker, no_restart=True)
            except Exception:  # noqa: BLE001  (already gone with its node, or Ray shut down)
                pass
        self.workers = []
        if self.connected:
            ray.shutdown()  # a Ray it started stops with it; a cluster it joined goes on
            self.connected = False
        if self.stdout is not None:
            sys.stdout, self.stdout = self.stdout, None
        for staging in self.staging:
            shutil.rmtree(staging, ignore_errors=True)
        self.staging = []

    def runtime_env(self) -> dict:
        """The code the workers run, shipped with them (no shared filesystem): the package, with the
        operators that build the .blend when the workers do (a checkout's is staged as the zip)."""
        staging = Path(tempfile.mkdtemp(prefix="doodle4d-code-"))
        self.staging.append(staging)
        return {"py_modules": [str(package_folder(staging))], "excludes": ["__pycache__", "*.pyc"]}

    def start_workers(self, prompts: int) -> dict:
        """One worker per GPU (``gpus_per_prompt`` each) or, on a cluster without GPUs, per CPU; at
        most ``settings.workers`` and never more than there are prompts. Returns what was asked."""
        import ray

        resources = ray.cluster_resources()
        gpus = resources.get("GPU", 0.0)
        if gpus:
            need = {"num_gpus": self.settings.gpus_per_prompt, "num_cpus": 1}
            room = int(gpus / self.settings.gpus_per_prompt + 1e-9)
        else:
            need = {"num_cpus": 1}
            room = int(resources.get("CPU", 1))
        count = max(1, min(prompts, self.settings.workers or room))
        actor = ray.remote(PromptWorker).options(**need, max_restarts=-1, max_task_retries=0)
        self.workers = [actor.remote(self.build_blend) for _ in range(count)]
        return {"workers": count, **need}

    def shipped(self, jobs: list[dict]) -> list[dict]:
        """The jobs with their mesh file read here and put once into the object store."""
        import ray

        stored: dict[str, Any] = {}
        ready = []
        for job in jobs:
            path = job.get("mesh")
            if path:
                if path not in stored:
                    try:
                        stored[path] = ray.put(Path(path).read_bytes())
                    except OSError as exc:
                        raise Doodle4DError(
                            f"Cannot read the mesh file {path}: {exc.strerror or exc}."
                        ) from exc
                job = {**job, "mesh": {"name": Path(path).name, "path": path, "data": stored[path]}}
            else:
                job = {**job, "mesh": None}
            ready.append(job)
        return ready

    def run(self, jobs: list[dict], stop: threading.Event | None = None) -> Iterator[dict]:
        """Every job's events, as they come: ``ready`` first (the workers asked for), then per job
        ``started``, ``progress``, ``retry`` (its worker died; it runs again), and one ``result``
        or ``error``. A worker gets its next job when it is idle; one that died gets its next job
        once Ray has restarted it. ``stop`` set (the relay's driver went away) ends the run as
        Ctrl-C does."""
        import ray
        from ray.exceptions import ActorUnavailableError, RayActorError

        died = _worker_died()
        pending = deque(self.shipped(jobs))
        yield {"type": "ready", **self.start_workers(len(pending))}
        idle = list(self.workers)
        attempts = {job["key"]: 0 for job in pending}
        running: dict[Any, tuple[Any, dict]] = {}  # a prompt's call (its stream) -> (worker, job)
        waking: dict[Any, Any] = {}  # a died worker's ready() call -> the worker
        while pending or running:
            if not (idle or running or waking):  # every worker is gone for good
                while pending:
                    job = pending.popleft()
                    message = "no Ray worker of the batch is left (each died and Ray could not restart it)"
                    yield {"type": "error", "key": job["key"], "attempts": attempts[job["key"]],
                           "message": message, "traceback": ""}  # fmt: skip
                return
            while idle and pending:
                worker, job = idle.pop(0), pending.popleft()
                attempts[job["key"]] += 1
                running[worker.run.remote(job)] = (worker, job)
            ready, _ = ray.wait([*running, *waking], num_returns=1, timeout=POLL_SECONDS)
            if stop is not None and stop.is_set():
                raise KeyboardInterrupt
            for ref in ready:
                if ref in waking:
                    worker = waking.pop(ref)
                    try:
                        ray.get(ref)
                        idle.append(worker)
                    except ActorUnavailableError:  # still restarting: ask again shortly
                        time.sleep(POLL_SECONDS)
                        waking[worker.ready.remote()] = worker
                    except RayActorError:  # dead for good: the others go on
                        pass
                    continue
                worker, job = running[ref]
                key, attempt = job["key"], attempts[job["key"]]
                try:
                    event = ray.get(next(ref))
                except StopIteration:
                    del running[ref]
                    idle.append(worker)
                    continue
                except died as exc:  # Ray restarts the worker; the prompt goes first in line again
                    del running[ref]
                    waking[worker.ready.remote()] = worker
                    if attempt <= self.settings.retries:
                        pending.appendleft(job)
                        yield {"type": "retry", "key": key, "attempts": attempt, "reason": _first_line(exc)}
                    else:
                        message = (
                            f"its Ray worker died in each of its {attempt} attempts (the last: "
                            f"{_first_line(exc)}); see that node's Ray logs (out of memory?)"
                        )
                        yield ray_error(key, attempt, message)
                    continue
                except ray.exceptions.RayError as exc:  # e.g. the code or its packages missing on that node
                    del running[ref]
                    idle.append(worker)
                    yield ray_error(key, attempt, f"Ray could not run it: {_first_line(exc, 400)}")
                    continue
                yield {**event, "key": key, "attempts": attempt}


# ------------------------------------------------------------------------------------ the relay
RELAY_MODULE = "core.cluster"
RELAY_GRACE_SECONDS = 20  # for the relay to stop its workers and its Ray before it is told, then killed


class RelayCluster:
    """The same cluster driven by a backend Python (``python -m core.cluster``), for a batch whose
    Python has no ray (a stock Blender): the jobs go in as one JSON line, the events come back as
    JSON lines, the files' bytes in base64. Its stderr (Ray's own notes) is passed on."""

    def __init__(
        self, python: str, settings: ClusterSettings, say: Callable[[str], None] | None = None
    ) -> None:
        self.python, self.settings = python, settings
        self.say = say or (lambda line: print(line, file=sys.stderr, flush=True))
        self.process: subprocess.Popen | None = None
        self.events: queue.Queue = queue.Queue()
        self.stderr_tail: deque[str] = deque(maxlen=20)

    def __enter__(self) -> RelayCluster:
        command, env = module_command(self.python, RELAY_MODULE)
        try:
            self.process = subprocess.Popen(
                command,
                env=env,
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                encoding="utf-8",
            )
        except OSError as exc:
            raise Doodle4DError(
                f"The backend Python {self.python!r} cannot be started ({exc.strerror}); pass "
                "--backend-python /path/to/python-with-ray."
            ) from exc
        threading.Thread(target=self._read_stdout, daemon=True).start()
        threading.Thread(target=self._read_stderr, daemon=True).start()
        return self

    def _read_stdout(self) -> None:
        for line in self.process.stdout:
            try:
                event = json.loads(line)
            except (ValueError, RecursionError):  # not the protocol (a library's print): passed on
                self.say(line.rstrip())
                continue
            self.events.put(event)
        self.events.put({"type": "exit", "code": self.process.wait()})

    def _read_stderr(self) -> None:
        for line in self.process.stderr:
            if line.strip():
                self.stderr_tail.append(line.rstrip())
                self.say(line.rstrip())

    def __exit__(self, *exc_info) -> None:
        """Close its stdin (the relay stops, kills its workers and the Ray it started), then wait."""
        process = self.process
        if process is None:
            return
        try:
            process.stdin.close()
        except OSError:
            pass
        for stop in (None, process.terminate, process.kill):  # asked, then told, then ended
            if stop is not None:
                stop()
            try:
                process.wait(timeout=RELAY_GRACE_SECONDS)
                return
            except subprocess.TimeoutExpired:
                continue

    def run(self, jobs: list[dict]) -> Iterator[dict]:
        message = {"type": "ray_batch", "cluster": asdict(self.settings), "jobs": jobs}
        try:
            self.process.stdin.write(json.dumps(message) + "\n")
            self.process.stdin.flush()
        except (BrokenPipeError, OSError):
            pass  # the relay is gone; its exit says how
        while True:
            try:
                event = self.events.get(timeout=POLL_SECONDS)
            except queue.Empty:
                continue
            if event["type"] == "end":
                return
            if event["type"] == "fatal":
                raise Doodle4DError(event["message"])
            if event["type"] == "exit":
                last = self.stderr_tail[-1] if self.stderr_tail else "no output"
                raise Doodle4DError(
                    f"The backend Python that drives the Ray cluster stopped (exit code {event['code']}): "
                    f"{last}"
                )
            if event["type"] == "result":
                event["files"] = {name: base64.b64decode(data) for name, data in event["files"].items()}
            yield event


def relay_main(stdin: IO[str] | None = None) -> int:
    """The backend side of :class:`RelayCluster`: one ``ray_batch`` line in, events out. stdin
    closed (the batch went away) or SIGTERM stops it as Ctrl-C stops a batch."""
    stdin = stdin or sys.stdin
    stdout = os.fdopen(os.dup(sys.stdout.fileno()), "w", encoding="utf-8")
    sys.stdout = sys.stderr  # stray prints from libraries must not corrupt the protocol

    def emit(event: dict) -> None:
        stdout.write(json.dumps(event) + "\n")
        stdout.flush()

    def interrupt(signum, frame) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, interrupt)
    try:
        message = parse_json(stdin.readline() or "null", "The Ray batch request")
        if not isinstance(message, dict) or message.get("type") != "ray_batch":
            raise Doodle4DError("The Ray relay got no batch request; update 4-Doodle.")
        if importlib.util.find_spec("ray") is None:
            raise Doodle4DError(
                f"The backend Python {sys.executable} has no ray: install it there with "
                f"`{sys.executable} -m pip install 'ray>=2.9'`."
            )
        stop = threading.Event()

        def watch() -> None:
            for _ in stdin:
                pass
            stop.set()

        threading.Thread(target=watch, daemon=True).start()
        with RayCluster(ClusterSettings(**message["cluster"])) as cluster:
            for event in cluster.run(message["jobs"], stop=stop):
                if event["type"] == "result":
                    event = {
                        **event,
                        "files": {n: base64.b64encode(d).decode() for n, d in event["files"].items()},
                    }
                emit(event)
        emit({"type": "end"})
        return 0
    except Doodle4DError as exc:
        emit({"type": "fatal", "message": str(exc)})
        return 1
    except KeyboardInterrupt:
        return 130


# ------------------------------------------------------------------------- the batch on the cluster
class BatchBar:
    """One bar over the batch's prompts (done, failed, running) that shows the latest stage
    progress of any of them; without tqdm (a stock Blender's Python) a line per progress event
    (each tenth of a stage), as the local batch's bars print them."""

    STAGES = {"stage1": "Stage I ", "stage2": "Stage II"}

    def __init__(self, total: int) -> None:
        try:
            from tqdm import tqdm
        except ImportError:
            self.bar = None
        else:
            self.bar = tqdm(total=total, desc="Ray batch", unit="prompt", file=sys.stderr)
        self.done = self.failed = 0
        self.running: set[str] = set()
        self.latest = ""

    def __enter__(self) -> BatchBar:
        return self

    def __exit__(self, *exc_info) -> None:
        if self.bar is not None:
            self.bar.close()

    def say(self, line: str) -> None:
        if self.bar is not None:
            self.bar.write(line, file=sys.stderr)
        else:
            print(line, file=sys.stderr, flush=True)

    def _show(self) -> None:
        if self.bar is not None:
            counts = f"done {self.done}, failed {self.failed}, running {len(self.running)}"
            self.bar.set_postfix_str(f"{counts} · {self.latest}" if self.latest else counts, refresh=True)

    def started(self, key: str) -> None:
        self.running.add(key)
        self._show()

    def progress(self, key: str, event: dict) -> None:
        label = self.STAGES.get(event["stage"], event["stage"])
        self.latest = f"{label} {key}: {event['iteration']}/{event['total']} loss {event['loss']:.4g}"
        if self.bar is None:
            print(self.latest, file=sys.stderr, flush=True)
        self._show()

    def retried(self, key: str) -> None:
        self.running.discard(key)
        self._show()

    def finished(self, key: str, done: bool) -> None:
        self.running.discard(key)
        self.done += done
        self.failed += not done
        if self.bar is not None:
            self.bar.update(1)
        self._show()


def has_bpy() -> bool:
    try:
        return importlib.util.find_spec("bpy") is not None
    except (ImportError, ValueError):
        return False


def job_of(batch: ModuleType, entry, name: str, args: argparse.Namespace, blend_on_worker: bool) -> dict:
    """One prompt's job, as plain data: the requests the local batch builds for it (and the
    document, for --document; the strokes to start from, for --init), the mesh file by its path."""
    generate, animate = batch.requests(entry, args)
    static = getattr(args, "static", None)
    return {
        "key": name,
        "generate": generate,
        "animate": animate,
        "document": None if static is None else static.to_dict(),
        "start": getattr(args, "start", None),
        "mesh": generate.get("mesh") or None,
        "blend": {"name": name, "output": args.output} if blend_on_worker else None,
    }


def write_result(
    batch: ModuleType, entry, args: argparse.Namespace, folder: Path, event: dict, signals
) -> dict:
    """A prompt's files from the cluster into ``folder``, written whole or not at all, with the
    steps of the local batch's run_one: a fresh ``.<folder>.partial/``, the ``.blend`` built (here,
    unless the worker did), every file verified, ``done.json`` last, then renamed into place."""
    from .document.sketch import SketchDocument

    start = time.perf_counter()
    partial = folder.with_name(f".{folder.name}.partial")
    with signals.deferred():
        batch.clear(partial)  # a stale one (a killed run), or a link or file planted there: never followed
    try:
        try:
            os.mkdir(partial)  # exclusive: a fresh, real folder of our own
        except FileExistsError:
            raise batch.PromptFailed(
                f"{partial} appeared while it was being made; is another batch writing to {folder.parent}?"
            ) from None
        for name, data in event["files"].items():
            if name != Path(name).name or name.startswith(".") or name == batch.MARKER:
                raise batch.PromptFailed(
                    f"the worker sent a file named {name!r}; update 4-Doodle on that node"
                )
            write_atomic(partial / name, data)
        document = SketchDocument.from_dict(event["document"])
        objects = event.get("objects")
        if objects is None:
            objects = batch.save_blend(document, partial / "scene.blend", folder.name, args.output)
        batch.verify_outputs(partial, objects)
        seconds = event["seconds"] + time.perf_counter() - start
        timings = {"seconds": round(seconds, 2), "frames": document.num_frames}
        files = {p.name: p.stat().st_size for p in sorted(partial.iterdir())}
        marker = {**batch.entry_record(entry, args), "files": files, **timings}
        write_atomic(partial / batch.MARKER, json.dumps(marker, indent=2))
        with signals.deferred():
            batch.commit(partial, folder)
    except BaseException:
        with signals.deferred():  # a signal now waits until the partial folder is gone
            try:
                batch.clear(partial)
            except OSError:
                pass
        raise
    return timings


def remote_failure(event: dict, folder: Path, entry, log: Path) -> str:
    """The one line of a prompt that failed on a worker, as the local batch's failure_message
    words it: the project's errors as they are; any other exception with its traceback appended
    to ``log`` (OUT/errors.log)."""
    message = " ".join(event["message"].split())
    if not event.get("traceback"):
        return message
    stamp = time.strftime("%Y-%m-%d %H:%M:%S")
    try:
        with open(log, "a", encoding="utf-8") as handle:
            header = (
                f"--- {stamp} {folder.name} (prompt {entry.prompt!r}, seed {entry.seed}, on a Ray worker)"
            )
            handle.write(f"{header}\n{event['traceback']}\n")
    except OSError as exc:
        return f"{message} (its traceback could not be written to {log}: {exc.strerror})"
    return f"{message} (traceback in {log})"


def run_batch(
    batch: ModuleType, args: argparse.Namespace, entries: list, backend: str | None, signals, made: list
) -> int:
    """The batch on Ray: ``batch`` is the batch module itself (doodle4d_addon/batch.py as a script,
    the extension's module, or a test's), whose folder, ``.blend``, summary and failure helpers
    write ``OUT/`` exactly as its local run does; ``backend``: None to drive the cluster from
    here, else the Python that relays to it. The same lines, summary and exit status as the local
    batch, plus per prompt its attempts, its worker and how many models it loaded."""
    settings = settings_of(args)
    summary: dict = {"settings": {k: str(v) for k, v in vars(args).items()}, "prompts": []}
    records: dict[int, dict] = {}
    failures = 0
    log = args.out / batch.ERRORS_LOG
    blend_on_worker = backend is None and not has_bpy()
    if blend_on_worker and batch.save_blend.__module__ != "__main__":
        import ray.cloudpickle

        # The workers get the batch's own save_blend by value (as Ray ships a script's functions).
        ray.cloudpickle.register_pickle_by_value(sys.modules[batch.save_blend.__module__])
    prompts: dict[str, tuple[int, Any, Path, dict]] = {}
    jobs = []

    def ordered() -> list[dict]:
        return [records[i] for i in sorted(records)]

    try:
        for index, (entry, name) in enumerate(zip(entries, batch.folder_names(entries, args), strict=True)):
            folder = args.out / name
            record = {"prompt": entry.prompt, "motion": entry.motion, "seed": entry.seed, "folder": name}
            if args.resume:
                why = batch.completion(folder, entry, args)
                if why is None:
                    print(f"batch.py: {name}: already done, skipped (--resume)", file=sys.stderr)
                    records[index] = {**record, "status": "skipped"}
                    continue
                if os.path.lexists(folder):
                    print(f"batch.py: {name}: not done ({why}); running it again", file=sys.stderr)
            prompts[name] = (index, entry, folder, record)
            jobs.append(job_of(batch, entry, name, args, blend_on_worker))
        if jobs:
            if backend is None:
                cluster = RayCluster(settings, batch.save_blend if blend_on_worker else None)
            else:
                cluster = RelayCluster(backend, settings)
            with cluster, BatchBar(len(jobs)) as bar:  # the bar shows once the cluster is reached
                if isinstance(cluster, RelayCluster):
                    cluster.say = bar.say
                for event in cluster.run(jobs):
                    kind = event["type"]
                    if kind == "ready":
                        where = f"{event['num_gpus']:g} GPU" if "num_gpus" in event else "one CPU"
                        count, workers = len(jobs), event["workers"]
                        bar.say(
                            f"batch.py: {count} prompt{'s' * (count != 1)} on {workers} Ray "
                            f"worker{'s' * (workers != 1)} ({where} each)"
                        )
                        continue
                    index, entry, folder, record = prompts[event["key"]]
                    name = folder.name
                    if kind == "started":
                        bar.started(name)
                    elif kind == "progress":
                        bar.progress(name, event)
                    elif kind == "retry":
                        bar.retried(name)
                        tries = settings.retries + 1
                        bar.say(
                            f"batch.py: {name}: its Ray worker died ({event['reason']}); running it again "
                            f"(attempt {event['attempts'] + 1} of {tries})"
                        )
                    elif kind == "error":
                        failures += 1
                        message = remote_failure(event, folder, entry, log)
                        bar.finished(name, done=False)
                        bar.say(f"batch.py: {name}: {message}")
                        records[index] = {
                            **record,
                            "status": "failed",
                            "error": message,
                            "attempts": event["attempts"],
                        }
                    elif kind == "result":
                        try:
                            timings = write_result(batch, entry, args, folder, event, signals)
                        except KeyboardInterrupt:
                            raise
                        except Exception as exc:  # noqa: BLE001  (any failure is this prompt's one line)
                            failures += 1
                            message = batch.failure_message(exc, folder, entry, log)
                            bar.finished(name, done=False)
                            bar.say(f"batch.py: {name}: {message}")
                            records[index] = {**record, "status": "failed", "error": message,
                                              "attempts": event["attempts"]}  # fmt: skip
                            continue
                        bar.finished(name, done=True)
                        bar.say(f"batch.py: {name}: wrote {folder} ({json.dumps(timings)})")
                        records[index] = {
                            **record,
                            "status": "done",
                            **timings,
                            "attempts": event["attempts"],
                            "worker": event["worker"],
                            "models_loaded": event["models_loaded"],
                        }
        signals.check()
    except KeyboardInterrupt as exc:
        signum = getattr(exc, "signum", signal.SIGINT)
        summary["prompts"] = ordered()
        summary["interrupted"] = signal.Signals(signum).name
        print(
            f"batch.py: interrupted by {signal.Signals(signum).name} after {len(records)} of {len(entries)} "
            "prompts; rerun with --resume to finish",
            file=sys.stderr,
        )
        batch.write_summary(args.out, summary, made)
        return 128 + signum
    except Doodle4DError as exc:  # the cluster cannot be reached, or its relay stopped
        print(f"batch.py: error: {exc}", file=sys.stderr)
        summary["prompts"] = ordered()
        batch.write_summary(args.out, summary, made)
        return 1 if records else batch.EXIT_REFUSED
    summary["prompts"] = ordered()
    if not batch.write_summary(args.out, summary, made):
        return 1
    return 1 if failures else 0


if __name__ == "__main__":
    # Run as the imported module (by its own name, core.cluster), not as __main__, so that Ray ships
    # PromptWorker by reference to the module the workers import.
    import importlib

    sys.exit(importlib.import_module(__spec__.name).relay_main())
