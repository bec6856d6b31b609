"""The relay: a Python without Ray (a stock Blender, ``blender -c doodle4d``) drives the batch's
Ray cluster through its backend Python, ``python -m doodle4d.batch.relay``, which reads the jobs as
one JSON line and writes the events as JSON lines (the files' bytes in base64); Blender writes
``OUT/`` and builds the ``.blend`` itself.

Standard library only at import: Blender's Python imports this module; ray is imported by the
relay's own process only, through :mod:`.cluster`."""

from __future__ import annotations

import base64
import importlib.util
import os
import queue
import signal
import subprocess
import sys
import threading
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import asdict, replace
from typing import IO

from ..core.errors import Doodle4DError
from ..core.worker.launch import start_module
from ..core.worker.protocol import (
    RELAY_EVENTS,
    RELAY_REQUESTS,
    ClusterEvent,
    End,
    Exit,
    Fatal,
    Message,
    RayBatch,
    RayResult,
    decode,
    encode,
)
from .cluster import POLL_SECONDS, ClusterSettings, RayCluster

RELAY_MODULE = "batch.relay"
RELAY_GRACE_SECONDS = 20  # for the relay to stop its workers and its Ray before it is told, then killed


class RelayCluster:
    """The same cluster driven by a backend Python (``python -m doodle4d.batch.relay``), for a batch whose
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
        self.process = start_module(
            self.python, RELAY_MODULE, remedy="pass --backend-python /path/to/python-with-ray."
        )
        threading.Thread(target=self._read_stdout, daemon=True).start()
        threading.Thread(target=self._read_stderr, daemon=True).start()
        return self

    def _read_stdout(self) -> None:
        assert self.process is not None and self.process.stdout is not None  # __enter__'s pipes
        for line in self.process.stdout:
            try:
                event = decode(line, RELAY_EVENTS)
            except Doodle4DError:  # not the protocol (a library's print): passed on
                self.say(line.rstrip())
                continue
            self.events.put(event)
        self.events.put(Exit(code=self.process.wait()))

    def _read_stderr(self) -> None:
        assert self.process is not None and self.process.stderr is not None  # __enter__'s pipes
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
            if process.stdin is not None:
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

    def run(self, jobs: list[dict]) -> Iterator[ClusterEvent]:
        assert self.process is not None and self.process.stdin is not None  # run inside `with`
        try:
            self.process.stdin.write(encode(RayBatch(cluster=asdict(self.settings), jobs=jobs)))
            self.process.stdin.flush()
        except (BrokenPipeError, OSError):
            pass  # the relay is gone; its exit says how
        while True:
            try:
                event = self.events.get(timeout=POLL_SECONDS)
            except queue.Empty:
                continue
            if isinstance(event, End):
                return
            if isinstance(event, Fatal):
                raise Doodle4DError(event.message)
            if isinstance(event, Exit):
                last = self.stderr_tail[-1] if self.stderr_tail else "no output"
                raise Doodle4DError(
                    f"The backend Python that drives the Ray cluster stopped (exit code {event.code}): {last}"
                )
            assert isinstance(event, ClusterEvent)  # what RELAY_EVENTS reads, End and Fatal aside
            if isinstance(event, RayResult):
                event = replace(event, files={n: base64.b64decode(d) for n, d in event.files.items()})
            yield event


def relay_main(stdin: IO[str] | None = None) -> int:
    """The backend side of :class:`RelayCluster`: one ``ray_batch`` line in, events out. stdin
    closed (the batch went away) or SIGTERM stops it as Ctrl-C stops a batch."""
    stdin = stdin or sys.stdin
    stdout = os.fdopen(os.dup(sys.stdout.fileno()), "w", encoding="utf-8")
    sys.stdout = sys.stderr  # stray prints from libraries must not corrupt the protocol

    def emit(event: Message) -> None:
        stdout.write(encode(event))
        stdout.flush()

    def interrupt(signum, frame) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, interrupt)
    try:
        try:
            message = decode(stdin.readline(), RELAY_REQUESTS)
        except Doodle4DError as exc:
            raise Doodle4DError(f"The Ray relay got no batch request ({exc}); update 4-Doodle.") from exc
        assert isinstance(message, RayBatch)  # the one kind RELAY_REQUESTS reads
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
        with RayCluster(ClusterSettings(**message.cluster)) as cluster:
            for event in cluster.run(message.jobs, stop=stop):
                if isinstance(event, RayResult):
                    event = replace(
                        event, files={n: base64.b64encode(d).decode() for n, d in event.files.items()}
                    )
                emit(event)
        emit(End())
        return 0
    except Doodle4DError as exc:
        emit(Fatal(message=str(exc)))
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(relay_main())
