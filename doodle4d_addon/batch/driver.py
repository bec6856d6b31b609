"""The batch's driver: every prompt in the entries' order, its ``--resume`` check, its folder
written through :mod:`.outputs`, its one line, its record in ``summary.json``, and how the batch
ends (the exit status; SIGINT and SIGTERM in one line). The runners feed it: in this process
(:mod:`.local`), through the backend worker (:mod:`.worker`), or as events from a Ray cluster
(:mod:`.cluster`, directly or through :mod:`.relay`)."""

from __future__ import annotations

import json
import os
import signal
import socket
import sys
import threading
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path
from types import FrameType
from typing import Any

from ..core.errors import Doodle4DError
from ..core.files import write_atomic
from ..core.worker.protocol import PromptEvent, RayError, RayProgress, RayReady, RayResult, Retry, Started
from .outputs import failure_line, failure_message, write_prompt, write_summary
from .plan import (
    ERRORS_LOG,
    EXIT_REFUSED,
    MARKER,
    Plan,
    PromptEntry,
    PromptFailed,
    completion,
    kept_settings,
    requests,
)
from .progress import Bars, BatchBar


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM arrived: the batch stops (a KeyboardInterrupt, so no ``except Exception``
    on the way up swallows it)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


# ------------------------------------------------------------------------------------- signals
# How long a signal waits for the main thread before the batch stops at once: Python runs a
# handler only between two of its own steps, and one torch call (an iteration of a model at many
# times the size it was made for, on a CPU) can hold the main thread for minutes.
STOP_WAIT_S = 10.0


class Signals:
    """SIGINT and SIGTERM raise :class:`Interrupted` in the main thread, once: a second signal
    while the batch cleans up is ignored, and one that arrives while a prompt's folder is being
    renamed into place waits for the rename (:meth:`deferred`). A watcher thread hears the signal
    as it arrives (``signal.set_wakeup_fd``); if the main thread has not taken it ``wait_s``
    later (it is inside one long computation), the batch says so in one line and ends at once
    with the same exit status, as a killed batch would (the prompt's hidden partial folder is
    cleared by the next run, the lock on the folder goes with the process)."""

    def __init__(self, wait_s: float = STOP_WAIT_S) -> None:
        self.received: int | None = None
        self.deferring = False
        self.previous: dict[int, Callable[[int, FrameType | None], Any] | int | None] = {}
        self.wait_s = wait_s
        self.taken = threading.Event()
        self.watch: tuple[socket.socket, socket.socket, int] | None = None

    def install(self) -> None:
        for signum in (signal.SIGINT, signal.SIGTERM):
            try:
                self.previous[signum] = signal.signal(signum, self.handle)
            except ValueError:  # not the main thread (an embedding host): leave its handlers
                return
        self._start_watch()

    def restore(self) -> None:
        for signum, handler in self.previous.items():
            signal.signal(signum, handler)
        self.previous.clear()
        if self.watch is not None:
            reader, writer, previous = self.watch
            self.watch = None
            signal.set_wakeup_fd(previous)
            try:
                writer.send(b"\0")  # a watcher still reading wakes, finds no watch, and ends
            except OSError:  # it had heard a signal and ended already, its end of the pair closed
                pass
            self.taken.set()  # a watcher waiting on a signal's fate ends too
            writer.close()

    def _start_watch(self) -> None:
        reader, writer = socket.socketpair()
        writer.setblocking(False)
        previous = signal.set_wakeup_fd(writer.fileno(), warn_on_full_buffer=False)
        self.watch = (reader, writer, previous)
        threading.Thread(target=self._watcher, args=(reader,), name="doodle4d-signals", daemon=True).start()

    def _watcher(self, reader: socket.socket) -> None:
        with reader:
            while self.watch is not None:
                data = reader.recv(1)
                if not data or self.watch is None:
                    return
                if data[0] in (signal.SIGINT, signal.SIGTERM):
                    break
            if self.taken.wait(self.wait_s) or self.watch is None:
                return
            name = signal.Signals(data[0]).name
            print(
                f"\nbatch.py: interrupted by {name}: the running step had not ended {self.wait_s:g} s "
                "later, so the batch stopped at once; rerun with --resume to finish",
                file=sys.stderr,
                flush=True,
            )
            os._exit(128 + data[0])

    def handle(self, signum: int, frame) -> None:
        self.taken.set()
        if self.received is not None:
            return
        self.received = signum
        if not self.deferring:
            raise Interrupted(signum)

    @contextmanager
    def deferred(self):
        self.deferring = True
        try:
            yield
        finally:
            self.deferring = False

    def check(self) -> None:
        if self.received is not None:
            raise Interrupted(self.received)


# ------------------------------------------------------------------------------------- the report
class Report:
    """The batch's account of its prompts: one record each (kept in the entries' order), the
    failures, and how the batch ends: ``summary.json`` and the exit status."""

    def __init__(self, plan: Plan) -> None:
        self.plan = plan
        self.records: dict[int, dict] = {}
        self.failures = 0
        self.log = plan.out / ERRORS_LOG

    def record(self, index: int, entry: PromptEntry, name: str, status: str, **more: Any) -> None:
        self.records[index] = {"prompt": entry.prompt, "motion": entry.motion, "seed": entry.seed,
                               "folder": name, "status": status, **more}  # fmt: skip
        self.failures += status == "failed"

    def summary(self, **more: Any) -> dict:
        prompts = [self.records[i] for i in sorted(self.records)]
        return {"settings": self.plan.settings(), "prompts": prompts, **more}

    def resumed(self, index: int, entry: PromptEntry, name: str, folder: Path) -> bool:
        """``--resume``: True (and the prompt recorded as skipped) when its folder is complete."""
        if not self.plan.args.resume:
            return False
        why = completion(folder, entry, self.plan)
        if why is None:
            print(f"doodle4d.batch: {name}: already done, skipped (--resume)", file=sys.stderr)
            self.record(index, entry, name, "skipped", made_with=kept_settings(folder))
            return True
        if os.path.lexists(folder):
            print(f"doodle4d.batch: {name}: not done ({why}); running it again", file=sys.stderr)
        return False

    def interrupted(self, exc: KeyboardInterrupt) -> int:
        signum = getattr(exc, "signum", signal.SIGINT)
        name = signal.Signals(signum).name
        print(
            f"doodle4d.batch: interrupted by {name} after {len(self.records)} of {len(self.plan.entries)} "
            "prompts; rerun with --resume to finish",
            file=sys.stderr,
        )
        write_summary(self.plan.out, self.summary(interrupted=name), self.plan.made)
        return 128 + signum

    def refused(self, exc: Doodle4DError) -> int:
        """The runner could not go on (the Ray cluster cannot be reached, or its relay stopped)."""
        print(f"doodle4d.batch: error: {exc}", file=sys.stderr)
        write_summary(self.plan.out, self.summary(), self.plan.made)
        return 1 if self.records else EXIT_REFUSED

    def finish(self) -> int:
        if not write_summary(self.plan.out, self.summary(), self.plan.made):
            return 1
        return 1 if self.failures else 0


# ------------------------------------------------------------------------ in process, or a worker
def run_batch(plan: Plan, signals: Signals) -> int:
    """The prompts one after the other, in this process or (``plan.backend``) a worker's."""
    from ..core.models.hub import quiet_model_libraries

    report = Report(plan)
    try:
        quiet_model_libraries()
        for index, (entry, name, folder) in enumerate(plan.folders()):
            signals.check()  # a signal that came while a prompt's folder was renamed or removed
            if report.resumed(index, entry, name, folder):
                continue
            try:
                timings = write_prompt(folder, entry, plan, signals, run_here(plan, entry, name))
            except KeyboardInterrupt:
                raise
            except Exception as exc:  # noqa: BLE001  (any failure is this prompt's one line)
                message = failure_message(exc, folder, entry, report.log)
                print(f"doodle4d.batch: {name}: {message}", file=sys.stderr)
                report.record(index, entry, name, "failed", error=message)
                continue
            report.record(index, entry, name, "done", **timings)
            print(f"doodle4d.batch: {name}: wrote {folder} ({json.dumps(timings)})", file=sys.stderr)
        signals.check()
    except KeyboardInterrupt as exc:
        return report.interrupted(exc)
    return report.finish()


def run_here(plan: Plan, entry: PromptEntry, name: str):
    """:func:`.outputs.write_prompt`'s ``fill`` for one prompt run in this process (Stage I then
    II, or --document's Stage II alone) or, with ``plan.backend``, in a worker."""
    from .local import run_in_process
    from .worker import run_in_worker

    generate, animate = requests(entry, plan.args)
    static, start = plan.source.static, plan.source.start

    def fill(partial: Path) -> tuple:
        bars = Bars(name)
        try:
            if plan.backend is None:
                document = run_in_process(generate, animate, partial, bars, static, start)
            else:
                document = run_in_worker(generate, animate, partial, bars, plan.backend, static, start)
        finally:
            bars.close()
        return document, None, 0.0

    return fill


# ------------------------------------------------------------------------------ on a Ray cluster
def run_ray(plan: Plan, signals: Signals) -> int:
    """The batch on Ray: every prompt's resume check first, then one job per prompt to the cluster
    (driven from here, or, with ``plan.backend``, by that Python through the relay), and each
    prompt's folder written from its result as it comes, exactly as the local batch writes it;
    its record also says its attempts, its worker and how many models it loaded."""
    from .blend import save_blend
    from .cluster import RayCluster, has_bpy, job_of, settings_of
    from .relay import RelayCluster

    settings = settings_of(plan.args)
    report = Report(plan)
    blend_on_worker = plan.backend is None and not has_bpy()
    if blend_on_worker:
        import ray.cloudpickle

        # The workers get the batch's own save_blend by value (as Ray ships a script's functions).
        ray.cloudpickle.register_pickle_by_value(sys.modules[save_blend.__module__])
    prompts: dict[str, tuple[int, PromptEntry, Path]] = {}
    jobs = []
    try:
        for index, (entry, name, folder) in enumerate(plan.folders()):
            if report.resumed(index, entry, name, folder):
                continue
            prompts[name] = (index, entry, folder)
            jobs.append(job_of(entry, name, plan, blend_on_worker))
        if jobs:
            cluster: RayCluster | RelayCluster
            if plan.backend is None:
                cluster = RayCluster(settings, save_blend if blend_on_worker else None)
            else:
                cluster = RelayCluster(plan.backend, settings)
            with cluster, BatchBar(len(jobs)) as bar:  # the bar shows once the cluster is reached
                if isinstance(cluster, RelayCluster):
                    cluster.say = bar.say
                for event in cluster.run(jobs):
                    if isinstance(event, RayReady):
                        where = "one CPU" if event.num_gpus is None else f"{event.num_gpus:g} GPU"
                        count, workers = len(jobs), event.workers
                        bar.say(
                            f"doodle4d.batch: {count} prompt{'s' * (count != 1)} on {workers} Ray "
                            f"worker{'s' * (workers != 1)} ({where} each)"
                        )
                        continue
                    on_event(plan, report, bar, settings.retries, prompts[event.key], event, signals)
        signals.check()
    except KeyboardInterrupt as exc:
        return report.interrupted(exc)
    except Doodle4DError as exc:  # the cluster cannot be reached, or its relay stopped
        return report.refused(exc)
    return report.finish()


def on_event(
    plan: Plan,
    report: Report,
    bar: BatchBar,
    retries: int,
    prompt: tuple,
    event: PromptEvent,
    signals: Signals,
) -> None:
    """One event of one prompt from the cluster: the bar moved, a line said, a folder written."""
    index, entry, folder = prompt
    name = folder.name
    if isinstance(event, Started):
        bar.started(name)
    elif isinstance(event, RayProgress):
        bar.progress(name, event)
    elif isinstance(event, Retry):
        bar.retried(name)
        bar.say(
            f"doodle4d.batch: {name}: its Ray worker died ({event.reason}); running it again "
            f"(attempt {event.attempts + 1} of {retries + 1})"
        )
    elif isinstance(event, RayError):
        message = failure_line(
            event.message, event.traceback, folder, entry, report.log,
            where=", on a Ray worker", limit=None,
        )  # fmt: skip
        bar.finished(name, done=False)
        bar.say(f"doodle4d.batch: {name}: {message}")
        report.record(index, entry, name, "failed", error=message, attempts=event.attempts)
    elif isinstance(event, RayResult):
        try:
            timings = write_prompt(folder, entry, plan, signals, received(event))
        except KeyboardInterrupt:
            raise
        except Exception as exc:  # noqa: BLE001  (any failure is this prompt's one line)
            message = failure_message(exc, folder, entry, report.log)
            bar.finished(name, done=False)
            bar.say(f"doodle4d.batch: {name}: {message}")
            report.record(index, entry, name, "failed", error=message, attempts=event.attempts)
            return
        bar.finished(name, done=True)
        bar.say(f"doodle4d.batch: {name}: wrote {folder} ({json.dumps(timings)})")
        report.record(index, entry, name, "done", **timings, attempts=event.attempts,
                      worker=event.worker, models_loaded=event.models_loaded)  # fmt: skip


def received(event: RayResult):
    """:func:`.outputs.write_prompt`'s ``fill`` for a prompt's result from the cluster: the files'
    bytes written as they came, the ``.blend``'s objects when the worker built it."""
    from ..core.document.sketch import SketchDocument

    def fill(partial: Path) -> tuple:
        for name, data in event.files.items():
            if name != Path(name).name or name.startswith(".") or name == MARKER:
                raise PromptFailed(f"the worker sent a file named {name!r}; update 4-Doodle on that node")
            write_atomic(partial / name, data)
        return SketchDocument.from_dict(event.document), event.objects, event.seconds

    return fill
