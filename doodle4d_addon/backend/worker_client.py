"""The add-on's side of the worker protocol (``core/worker/service.py``): start, feed, read,
cancel, kill.

Stdlib only (no bpy, no torch): a reader thread turns the worker's stdout lines into messages
(:func:`core.worker.protocol.decode`: typed dataclasses, read by their attributes) on a
queue, which the modal operator drains on Blender's main thread from a timer, so the UI never
waits on the worker; a blocking caller (the batch, an export, background mode) waits for the
answer with :meth:`WorkerJob.run_until_done` instead.

Every worker gets Blender's environment plus what :func:`set_environment` supplies: the
preferences set it (the models folder as ``HF_HUB_CACHE``, ``HF_HUB_OFFLINE`` while Blender's
online access is off), so Generate, Animate, Export and Check Backend all start the same worker.
"""

from __future__ import annotations

import json
import queue
import subprocess
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from typing import Any

from ..core.errors import Doodle4DError
from ..core.worker.launch import start_module
from ..core.worker.protocol import (
    Cancel,
    Downloaded,
    Error,
    Exit,
    Message,
    Probe,
    ProbeInfo,
    Progress,
    Result,
    decode,
    encode,
)

_environment: Callable[[], Mapping[str, str]] = dict


def set_environment(source: Callable[[], Mapping[str, str]]) -> None:
    """Who says, each time a worker starts, what to add to its environment."""
    global _environment
    _environment = source


def current_environment() -> dict[str, str]:
    """What a worker started now would add to its environment (:func:`set_environment`)."""
    return dict(_environment())


def worker_environment(models_folder: str, online: bool) -> dict[str, str]:
    """What a worker adds to Blender's environment: ``HF_HUB_CACHE`` when a models folder is set
    (empty: the hub client's default cache), ``HF_HUB_OFFLINE=1`` when going online is not
    allowed, so no hub id is fetched behind Blender's *Allow Online Access*."""
    env = {"HF_HUB_CACHE": models_folder} if models_folder else {}
    if not online:
        env["HF_HUB_OFFLINE"] = "1"
    return env


KILL_WAIT_S = 30  # how long a killed worker may take to exit before it is left to the OS


class WorkerFailed(RuntimeError):
    """The worker answered an error, or stopped without its answer: the message says which;
    ``exit_code`` is the worker's exit status when it stopped without one."""

    def __init__(self, message: str, exit_code: int | None = None) -> None:
        super().__init__(message)
        self.exit_code = exit_code


class WorkerJob:
    """One worker process running one request.

    The worker is ``python -m doodle4d.core.worker`` (:func:`core.worker.launch.module_command`:
    the package this file belongs to, found the same way in the extension and in the repository).
    ``request``: a :mod:`core.worker.protocol` request (a bare dict is sent as it is);
    ``env``: added to this process's environment; None: what :func:`set_environment`'s source gives.
    """

    def __init__(
        self,
        python: str,
        request: Message | dict[str, Any],
        env: Mapping[str, str] | None = None,
    ) -> None:
        self.env = current_environment() if env is None else dict(env)
        try:
            self.process = start_module(
                python,
                "core.worker",
                self.env,
                remedy="set it in the 4-Doodle preferences or install the backend there.",
            )
        except Doodle4DError as exc:
            raise RuntimeError(str(exc)) from exc.__cause__
        self.python = python
        self.messages: queue.Queue[Message] = queue.Queue()
        self.stderr_tail: deque[str] = deque(maxlen=20)
        self.finished = threading.Event()
        self._send(request)
        threading.Thread(target=self._read_stdout, daemon=True).start()
        threading.Thread(target=self._read_stderr, daemon=True).start()

    def _send(self, message: Message | dict[str, Any]) -> None:
        line = encode(message) if isinstance(message, Message) else json.dumps(message) + "\n"
        assert self.process.stdin is not None  # start_module pipes stdin, stdout and stderr
        try:
            self.process.stdin.write(line)
            self.process.stdin.flush()
        except (BrokenPipeError, OSError, ValueError):
            pass  # the worker is gone; the reader reports how it ended

    def _read_stdout(self) -> None:
        assert self.process.stdout is not None  # start_module's pipe
        for line in self.process.stdout:
            try:
                self.messages.put(decode(line))
            except Doodle4DError:  # not the protocol (or a newer worker's): never stop the reader
                continue
        self.messages.put(Exit(code=self.process.wait()))
        self.finished.set()

    def _read_stderr(self) -> None:
        assert self.process.stderr is not None  # start_module's pipe
        for line in self.process.stderr:
            if line.strip():
                self.stderr_tail.append(line.rstrip())

    def poll(self) -> list[Message]:
        """All messages that arrived since the last call, without waiting."""
        out = []
        while True:
            try:
                out.append(self.messages.get_nowait())
            except queue.Empty:
                return out

    def send(self, request: Message) -> None:
        """The next request to a worker kept alive (``keep_alive``), once it answered the last;
        what the last left unread is dropped."""
        self.poll()
        self._send(request)

    def cancel(self) -> None:
        """Ask the worker to stop after its current iteration (it still sends a result)."""
        self._send(Cancel())

    def kill(self) -> None:
        if self.process.poll() is None:
            self.process.kill()

    def step(
        self,
        on_progress: Callable[[Progress], None] | None = None,
        answers: tuple[str, ...] = (Result.kind,),
    ) -> Message | None:
        """The messages that arrived, without waiting: the worker's answer (the first message
        whose type is in ``answers``) if it came, else None; every ``progress`` message before it
        goes to ``on_progress``. An ``error`` raises :class:`WorkerFailed` with its message, the
        worker's exit before its answer :class:`WorkerFailed` with :meth:`crash_message`. For a
        caller that ticks from a timer; :meth:`run_until_done` is the same, blocking."""
        for message in self.poll():
            if message.kind in answers:
                return message
            if isinstance(message, Progress) and on_progress is not None:
                on_progress(message)
            elif isinstance(message, Error):
                raise WorkerFailed(message.message)
            elif isinstance(message, Exit):
                raise WorkerFailed(self.crash_message(message.code), message.code)
        return None

    def run_until_done(
        self,
        on_progress: Callable[[Progress], None] | None = None,
        answers: tuple[str, ...] = (Result.kind,),
        timeout: float | None = None,
    ) -> Message:
        """Block until the worker's answer (:meth:`step`, over and over) and return it; no answer
        within ``timeout`` seconds raises TimeoutError. Whatever ends the wait without an answer
        (an error, an interruption too) kills the worker and waits for it, so it writes nothing
        more."""
        deadline = None if timeout is None else time.monotonic() + timeout
        try:
            while True:
                answer = self.step(on_progress, answers)
                if answer is not None:
                    return answer
                if deadline is not None and time.monotonic() >= deadline:
                    raise TimeoutError(f"the worker did not answer within {timeout:.0f} s")
                self.finished.wait(0.05)
        except BaseException:
            self.kill()
            try:
                self.process.wait(timeout=KILL_WAIT_S)
            except subprocess.TimeoutExpired:
                pass
            raise

    def crash_message(self, code: int) -> str:
        last = self.stderr_tail[-1] if self.stderr_tail else "no output"
        return f"The 4-Doodle worker stopped unexpectedly (exit code {code}): {last}"


def probe_backend(python: str, timeout: float = 60.0, env: Mapping[str, str] | None = None) -> ProbeInfo:
    """Ask a backend Python what it has (torch, CUDA, devices, the models folder it uses); raises
    RuntimeError with a message (:class:`WorkerFailed` is one)."""
    job = WorkerJob(python, Probe(), env)
    try:
        info = job.run_until_done(answers=(ProbeInfo.kind,), timeout=timeout)
        assert isinstance(info, ProbeInfo)  # the one answer it waits for
        return info
    except TimeoutError as exc:
        raise RuntimeError(f"The backend Python {python!r} did not answer within {timeout:.0f} s.") from exc
    except WorkerFailed as exc:
        if exc.exit_code is None:  # the worker's own sentence
            raise
        last = job.stderr_tail[-1] if job.stderr_tail else "no answer"
        text = f"The backend Python {python!r} cannot run 4-Doodle: {last}"
        raise WorkerFailed(text, exc.exit_code) from exc


def _size(count: float) -> str:
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if count >= scale:
            return f"{count / scale:.1f} {unit}"
    return f"{int(count)} B"


def download_status_text(message: Progress) -> str:
    """What a ``progress`` event of stage ``download`` means, for a status line: "downloading
    owner/name (model 1 of 2): 1.2 GB of 4.9 GB", or "downloading owner/name …" when the worker
    only knows that a job's model is being fetched."""
    model = message.model or "a model"
    k, n = message.iteration or 0, message.total or 0
    where = f" (model {k} of {n})" if n else ""
    if message.status == "local":
        return f"{model}{where}: already local"
    if message.status == "cached":
        return f"{model}{where}: already in the models folder"
    if message.bytes_total:
        return f"downloading {model}{where}: {_size(message.bytes or 0)} of {_size(message.bytes_total)}"
    if message.files_total:
        return f"downloading {model}{where}: file {message.files or 0} of {message.files_total}"
    return f"downloading {model}{where} …"


def downloaded_text(message: Downloaded) -> str:
    """The ``downloaded`` message as one sentence: what is now there, and how it got there."""
    said = {"local": "already local", "cached": "already in the models folder", "downloaded": "downloaded"}
    models = message.models or []
    if not models:
        return "No models to download: set the image and video models in the panel."
    parts = [f"{entry['model']} ({said.get(entry['status'], entry['status'])})" for entry in models]
    return "Models ready: " + ", ".join(parts) + "."
