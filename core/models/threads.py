"""How many CPU threads torch uses for a job: chosen from the size of the work and the cores that
are free when the job starts, or set by the ``threads`` setting.

Torch's default is one thread per core, each spinning while it waits for the others. Beside
another busy process that collapses: on a 2-core machine the toy Stage I ran 10× slower on two
threads than on one (docs/performance.md, "Beside other work"). So a stage takes the cores other
processes leave free when it starts, and follows them while it runs (:class:`ThreadPolicy`); work
too small to pay for a second thread runs on one. On CUDA and MPS the thread count is left as it is.

:func:`choose_threads` decides from given numbers (tested without timing anything);
:func:`busy_cores` reads the machine; :class:`ThreadPolicy` does both and sets torch.
Standard library only, but for :func:`apply_thread_policy`'s torch.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass

# Multiply-adds per iteration below which a second thread cannot pay for itself, so the stage runs
# on one whatever the machine. Above it a stage takes the cores other processes leave free and
# follows them (:class:`ThreadPolicy`): on the quiet 2-core machine two threads were faster for the
# rasterizer at 4 × 512² (2.1e9: 17.6 against 23.2 ms) and the mesh path (6e8: 5.5 against 6.0 s),
# about even for the toy image prior's UNet at its 8 × 8 latents (1.2e9: 28-41 against 32-35 ms)
# and 1.5× faster at 16 × 16 (4.9e9; docs/performance.md).
SMALL_WORK = 1e8
# What one rendered pixel costs, roughly, in the same multiply-adds (the rasterizer's splat, its
# backward and the per-pixel image ops): 4 views × 512² come to 2.1e9.
PIXEL_WORK = 2000.0
SAMPLE_SECONDS = 0.1  # how long the machine's CPU use is watched before a job


@dataclass(frozen=True)
class ThreadChoice:
    """What a job ran on: ``threads`` (None: left as it was, on a GPU) and why, from the
    ``setting`` (0: automatic), the usable ``cores``, the ``busy`` cores other processes used (None:
    not measured, as small work and a setting need not), the
    ``work`` per iteration (multiply-adds), and ``cap``, an OMP_NUM_THREADS the environment set."""

    threads: int | None
    reason: str
    setting: int = 0
    cores: int = 1
    busy: float | None = None
    work: float = 0.0
    cap: int | None = None

    def record(self) -> dict:
        """What a document records of it (``settings["threads_used"]``): not the busy cores
        measured, which differ from run to run, so a document repeats byte for byte wherever its
        thread count does."""
        return {
            "count": self.threads,
            "reason": self.reason,
            "setting": self.setting,
            "cores": self.cores,
            "work": float(f"{self.work:.3g}"),
        }


def choose_threads(
    *, setting: int, device_type: str, work: float, cores: int, busy: float | None, cap: int | None = None
) -> ThreadChoice:
    """The thread count for a job. A ``setting`` above 0 is used as it is. Otherwise: one thread
    for work under :data:`SMALL_WORK`, else the cores other processes leave free (at least one),
    never more than an OMP_NUM_THREADS ``cap``. On a GPU (``device_type`` not ``cpu``): None."""

    def chosen(threads: int | None, reason: str) -> ThreadChoice:
        return ThreadChoice(threads, reason, setting=setting, cores=cores, busy=busy, work=work, cap=cap)

    if device_type != "cpu":
        return chosen(None, f"{device_type}: left as it is")
    if setting > 0:
        return chosen(setting, "the threads setting")
    if work < SMALL_WORK:
        return chosen(1, "small work")
    if cap == 1:  # whatever the machine does, as the tests and Ray's one-CPU workers have it
        return chosen(1, "OMP_NUM_THREADS")
    threads = max(1, min(cores, math.floor(cores - (busy or 0.0) + 0.5)))
    if cap is not None and threads > cap:
        return chosen(cap, "OMP_NUM_THREADS")
    return chosen(threads, "the cores other processes leave free")


def usable_cores() -> int:
    """The cores this process may run on (its affinity mask where the system has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def environment_cap() -> int | None:
    """OMP_NUM_THREADS as a positive integer, when the environment sets one."""
    value = os.environ.get("OMP_NUM_THREADS", "").strip()
    return int(value) if value.isdigit() and int(value) > 0 else None


def busy_cores(seconds: float = SAMPLE_SECONDS) -> float:
    """How many cores other processes kept busy over the next ``seconds``: the machine's busy
    share (Linux ``/proc/stat``) times its cores, less this process's own use; elsewhere the
    1-minute load average."""
    try:
        before, own_before, start = _machine_ticks(), _own_cpu(), time.monotonic()
    except OSError:
        return _load_average()
    time.sleep(seconds)
    after, own_after, elapsed = _machine_ticks(), _own_cpu(), time.monotonic() - start
    share = (after[0] - before[0]) / max(after[1] - before[1], 1)
    return max(0.0, share * (os.cpu_count() or 1) - (own_after - own_before) / max(elapsed, 1e-6))


def _machine_ticks() -> tuple[int, int]:
    """(busy, total) CPU ticks of all cores since boot, from ``/proc/stat``."""
    with open("/proc/stat", encoding="ascii") as stat:
        fields = [int(v) for v in stat.readline().split()[1:9]]  # guest time is inside user time
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
    return sum(fields) - idle, sum(fields)


def _own_cpu() -> float:
    times = os.times()
    return times.user + times.system


def _load_average() -> float:
    try:
        return os.getloadavg()[0]
    except (AttributeError, OSError):  # Windows: nothing to read, take the machine as quiet
        return 0.0


def work_of(prior_work: float, pixels: int) -> float:
    """A stage's multiply-adds per iteration: its prior's (``Guidance.work``) and its renders'."""
    return prior_work + PIXEL_WORK * pixels


class ThreadPolicy:
    """The thread policy over one stage: :meth:`start` chooses the count (:func:`choose_threads`,
    the machine read now) and sets torch to it; :meth:`tick`, called once per iteration, reads the
    machine again every ``interval`` seconds (no waiting: the busy time since the last reading) and
    follows it, so a job that started on a quiet machine gives cores back when another process
    starts, and takes them again when it ends. Small work, a ``threads`` setting and a GPU stay as
    chosen. The inter-op pool, which these jobs do not use, gets one thread once per process."""

    def __init__(self, setting: int, device_type: str, work: float, interval: float = 1.0) -> None:
        self.setting, self.device_type, self.work, self.interval = setting, device_type, work, interval
        self.adapts = setting <= 0 and device_type == "cpu" and work >= SMALL_WORK
        self.choice: ThreadChoice | None = None
        self.used: set[int] = set()
        self._reading: tuple[tuple[int, int], float, float] | None = None

    def start(self) -> ThreadChoice:
        busy = busy_cores() if self.adapts else None
        self.choice = self._choose(busy)
        try:
            self._reading = (_machine_ticks(), _own_cpu(), time.monotonic())
        except OSError:
            self.adapts = False  # no /proc: the count chosen at the start stays
        return self.choice

    def tick(self) -> None:
        if not self.adapts or self._reading is None:
            return
        ticks, own, when = self._reading
        now = time.monotonic()
        if now - when < self.interval:
            return
        current = (_machine_ticks(), _own_cpu(), now)
        self._reading = current
        share = (current[0][0] - ticks[0]) / max(current[0][1] - ticks[1], 1)
        self.follow(max(0.0, share * (os.cpu_count() or 1) - (current[1] - own) / max(now - when, 1e-6)))

    def follow(self, busy: float) -> int | None:
        """Take the count for ``busy`` cores used by other processes (what :meth:`tick` read);
        returns the count set (None on a GPU)."""
        if not self.adapts:
            return None if self.choice is None else self.choice.threads
        return self._choose(busy).threads

    def watching(self, progress):
        """``progress`` (or nothing) with :meth:`tick` run before it, for the optimisation loop."""

        def report(event) -> None:
            self.tick()
            if progress is not None:
                progress(event)

        return report

    def record(self) -> dict:
        """What the document records: the choice at the start, and every count the stage ran on."""
        assert self.choice is not None, "start() first"
        return {**self.choice.record(), "counts_used": sorted(self.used) or [None]}

    def _choose(self, busy: float | None) -> ThreadChoice:
        import torch

        choice = choose_threads(
            setting=self.setting,
            device_type=self.device_type,
            work=self.work,
            cores=usable_cores(),
            busy=busy,
            cap=environment_cap(),
        )
        if choice.threads is not None:
            if choice.threads != torch.get_num_threads():
                torch.set_num_threads(choice.threads)
            self.used.add(choice.threads)
            try:
                torch.set_num_interop_threads(1)
            except RuntimeError:  # set already, or inter-op work started: it can be set once only
                pass
        return choice


def apply_thread_policy(setting: int, device_type: str, work: float) -> ThreadChoice:
    """:class:`ThreadPolicy` started once, without following the machine afterwards."""
    return ThreadPolicy(setting, device_type, work).start()
