"""The batch on a Ray cluster (``doodle4d.batch --ray [ADDRESS]``): one prompt, one Ray task, one GPU.

    driver (doodle4d.batch, driver.run_ray)          cluster (Ray)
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
models: its :class:`~core.models.cache.ModelCache`, handed to each prompt's job
(``core.worker.service.run_job``'s ``models``), keeps the last model each loader loaded, so
consecutive prompts that use the same models (every prompt of a batch does) load them once per
worker (off for ``low_memory`` requests, whose Stage I models must be gone before Stage II loads
its own). The driver sends a worker its next prompt only when it is idle, so the prompts spread
over the workers as they finish.

*Faults.* A worker process that dies in a prompt (killed, out of memory, its node lost) is
restarted by Ray (``max_restarts=-1``) and the prompt is sent again, at most
``ClusterSettings.retries`` times; a prompt that fails for its own reason (a model that does not
load, a bad mesh) comes back as an error event, is never retried, and the worker goes on with the
next prompt. Ctrl-C kills the workers (and a Ray this batch started), so nothing more comes back.

*No shared filesystem.* The code the workers run is shipped with the actors (``runtime_env``
``py_modules``: the package, staged as the extension zip lays it out); a mesh file
is read on the driver and put in Ray's object store; results come back as bytes. Each node needs
only the backend Python (torch, diffusers, ray; bpy too where the workers build the ``.blend``)
and the models in its Hugging Face cache.

*The relay* (:mod:`.relay`): a Python without Ray drives the same cluster through its backend.

Standard library only at import (the batch's flags are declared here, and Blender's Python reads
them): ray and torch are imported where they are used.
"""

from __future__ import annotations

import argparse
import importlib.util
import logging
import math
import os
import queue
import shutil
import signal
import sys
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, TextIO

from ..core.errors import Doodle4DError
from ..core.models.cache import ModelCache
from ..core.worker import protocol
from ..core.worker.launch import package_folder
from .outputs import describe
from .plan import Plan, PromptEntry, requests
from .reach import LOCAL, init_within, reach

POLL_SECONDS = 0.25  # how long the driver waits for an event before it looks at signals again


@dataclass
class ClusterSettings:
    """How the batch runs on Ray. Each default is declared here, once; doodle4d.batch's flags, their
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
    timeout: float = field(
        default=30.0,
        metadata={
            "flag": "--ray-timeout",
            "doc": "seconds to reach the Ray cluster's address (HOST:PORT, ray://HOST:PORT) before the "
            "batch gives up in one line",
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
    group = parser.add_argument_group("on a Ray cluster (docs/batch.md: On a Ray cluster)")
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


def _renamed(value: Any, old: str, new: str) -> Any:
    """``value`` with every string equal to ``old`` replaced by ``new`` (dicts and lists walked)."""
    if isinstance(value, dict):
        return {k: _renamed(v, old, new) for k, v in value.items()}
    if isinstance(value, list):
        return [_renamed(v, old, new) for v in value]
    return new if value == old else value


def failure_event(exc: BaseException) -> protocol.RayError:
    """A prompt's own failure as an event (:func:`.outputs.describe`); its traceback goes to errors.log."""
    message, trace = describe(exc, own=(Doodle4DError,))
    return protocol.RayError(message=message, traceback=trace)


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

    def run(self, job: dict) -> Iterator[protocol.Message]:
        """Stream one prompt: ``started``, ``progress`` at every tenth of each stage, then one
        ``result`` (the document and every file's bytes) or ``error``. The optimisation runs in a
        thread so its progress can be yielded while it runs; the ``.blend`` is built here, on the
        actor's own thread."""
        import ray

        start = time.perf_counter()
        where = f"{ray.util.get_node_ip_address()}:{os.getpid()}"
        yield protocol.Started(worker=where)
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
                yield replace(self._result(job, folder, outcome["document"], loads, start), worker=where)
            except Exception as exc:  # noqa: BLE001
                yield failure_event(exc)
        finally:
            shutil.rmtree(folder, ignore_errors=True)

    def _optimise(self, job: dict, folder: Path, emit: Callable[[protocol.Message], None]):
        """The local batch's run_in_process (the worker's run_job), on this worker: Stage I then
        II (or, for a document, Stage II alone), the files written into ``folder / "out"``; its
        progress sent on at every tenth of each stage."""
        import ray

        from ..core.document.exports import write_outputs
        from ..core.models.hub import quiet_model_libraries
        from ..core.optim.loop import CancelToken
        from ..core.worker.service import run_job

        quiet_model_libraries()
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
                emit(protocol.RayProgress(event.stage, event.iteration, event.total, event.loss))

        message: protocol.Animate | protocol.Pipeline
        if job.get("document") is not None:
            message = protocol.Animate(document=job["document"], request=animate)
        else:
            message = protocol.Pipeline(generate=generate, animate=animate, **(job.get("start") or {}))
        document, _ = run_job(message, progress, CancelToken(), models=self.cache)
        if mesh is not None:  # the document names the mesh as the batch was given it, not this copy
            document.settings = _renamed(document.settings, generate["mesh"], mesh["path"])
        write_outputs(document, folder / "out")
        return document

    def _result(self, job: dict, folder: Path, document, loads: int, start: float) -> protocol.RayResult:
        out = folder / "out"
        objects = None
        if job.get("blend") is not None:
            if self.build_blend is None:
                raise Doodle4DError("This worker was not given the batch's .blend builder; update 4-Doodle.")
            blend = job["blend"]
            objects = self.build_blend(document, out / "scene.blend", blend["name"], blend["output"])
        return protocol.RayResult(
            document=document.to_dict(),
            files={p.name: p.read_bytes() for p in sorted(out.iterdir()) if p.is_file()},
            objects=objects,
            models_loaded=self.cache.loads - loads,
            seconds=time.perf_counter() - start,
        )


# ------------------------------------------------------------------------ the cluster, driven here
def _worker_died() -> tuple[type[BaseException], ...]:
    """Ray's errors that say the worker process (or its node) went away, not that the prompt failed."""
    from ray import exceptions as rx

    return (
        rx.RayActorError,
        rx.WorkerCrashedError,
        rx.NodeDiedError,
        rx.ObjectLostError,
        rx.OutOfMemoryError,
    )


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
        self.stdout: TextIO | None = None
        self.staging: list[Path] = []  # copies of the code for ray.init to upload, removed on close

    def __enter__(self) -> RayCluster:
        self.connect()
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def connect(self) -> None:
        import ray

        address = self.settings.address
        try:
            reach(address, self.settings.timeout)  # Ray itself retries an address for minutes
        except ConnectionError as exc:
            raise Doodle4DError(
                f"Cannot reach the Ray cluster '{address}' ({exc}): check the address (HOST:PORT of the "
                "head's GCS, or ray://HOST:10001) and that the cluster is up."
            ) from exc
        # Ray prints its notes (a worker died) to sys.stdout; the batch keeps stdout empty.
        self.stdout, sys.stdout = sys.stdout, sys.stderr
        options: dict[str, Any] = {
            "log_to_driver": False,
            "logging_level": logging.WARNING,
            "runtime_env": self.runtime_env(),  # Ray uploads local code only for a job's whole env
        }
        if address == LOCAL:
            options["include_dashboard"] = False
        else:  # Ray tries a cluster's GCS once a second, 20 times by default: as long as --ray-timeout
            tries = str(max(1, math.ceil(self.settings.timeout)))
            os.environ.setdefault("RAY_gcs_server_port_wait_time_s", tries)
        main_thread = threading.current_thread() is threading.main_thread()
        sigterm = signal.getsignal(signal.SIGTERM) if main_thread else None
        try:
            if address == LOCAL:
                ray.init(address=address, **options)
            else:
                init_within(self.settings.timeout, address=address, **options)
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

    def run(self, jobs: list[dict], stop: threading.Event | None = None) -> Iterator[protocol.ClusterEvent]:
        """Every job's events, as they come: ``ready`` first (the workers asked for), then per job
        ``started``, ``progress``, ``retry`` (its worker died; it runs again), and one ``result``
        or ``error``. A worker gets its next job when it is idle; one that died gets its next job
        once Ray has restarted it. ``stop`` set (the relay's driver went away) ends the run as
        Ctrl-C does."""
        import ray
        from ray.exceptions import ActorUnavailableError, RayActorError

        died = _worker_died()
        pending = deque(self.shipped(jobs))
        yield protocol.RayReady(**self.start_workers(len(pending)))
        idle = list(self.workers)
        attempts = {job["key"]: 0 for job in pending}
        running: dict[Any, tuple[Any, dict]] = {}  # a prompt's call (its stream) -> (worker, job)
        waking: dict[Any, Any] = {}  # a died worker's ready() call -> the worker
        ready: list[Any]  # the streams of running prompts (ObjectRefGenerator) and ready() calls
        while pending or running:
            if not (idle or running or waking):  # every worker is gone for good
                while pending:
                    job = pending.popleft()
                    message = "no Ray worker of the batch is left (each died and Ray could not restart it)"
                    yield protocol.RayError(message, key=job["key"], attempts=attempts[job["key"]])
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
                        yield protocol.Retry(key=key, attempts=attempt, reason=_first_line(exc))
                    else:
                        message = (
                            f"its Ray worker died in each of its {attempt} attempts (the last: "
                            f"{_first_line(exc)}); see that node's Ray logs (out of memory?)"
                        )
                        yield protocol.RayError(message, key=key, attempts=attempt)
                    continue
                except ray.exceptions.RayError as exc:  # e.g. the code or its packages missing on that node
                    del running[ref]
                    idle.append(worker)
                    yield protocol.RayError(
                        f"Ray could not run it: {_first_line(exc, 400)}", key=key, attempts=attempt
                    )
                    continue
                yield replace(event, key=key, attempts=attempt)


def has_bpy() -> bool:
    try:
        return importlib.util.find_spec("bpy") is not None
    except (ImportError, ValueError):
        return False


def job_of(entry: PromptEntry, name: str, plan: Plan, blend_on_worker: bool) -> dict:
    """One prompt's job, as plain data: the requests the local batch builds for it (and the
    document, for --document; the strokes to start from, for --init), the mesh file by its path."""
    generate, animate = requests(entry, plan.args)
    static = plan.source.static
    return {
        "key": name,
        "generate": generate,
        "animate": animate,
        "document": None if static is None else static.to_dict(),
        "start": plan.source.start,
        "mesh": generate.get("mesh") or None,
        "blend": {"name": name, "output": plan.args.output} if blend_on_worker else None,
    }
