"""The add-on's side of the worker protocol (``core/worker.py``): start, feed, read, cancel, kill.

Stdlib only (no bpy, no torch): a reader thread turns the worker's stdout lines into messages on a
queue, which the modal operator drains on Blender's main thread from a timer, so the UI never
waits on the worker.
"""

from __future__ import annotations

import json
import os
import queue
import subprocess
import threading
from collections import deque
from pathlib import Path
from typing import Any


class WorkerJob:
    """One worker process running one request.

    ``package_root``: the folder that holds ``core/`` (the extension's folder), put on the
    worker's ``PYTHONPATH`` so ``python -m core.worker`` finds it.
    """

    def __init__(self, python: str, package_root: str | Path, request: dict[str, Any]) -> None:
        env = dict(os.environ, PYTHONPATH=str(package_root), PYTHONUNBUFFERED="1")
        env.pop("PYTHONHOME", None)  # Blender's own; the backend Python has its own home
        try:
            self.process = subprocess.Popen(
                [python, "-m", "core.worker"],
                cwd=str(package_root),
                env=env,
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                encoding="utf-8",
            )
        except OSError as exc:
            raise RuntimeError(
                f"The backend Python {python!r} cannot be started ({exc.strerror}); set it in the "
                "4-Doodle preferences or install the backend there."
            ) from exc
        self.messages: queue.Queue[dict[str, Any]] = queue.Queue()
        self.stderr_tail: deque[str] = deque(maxlen=20)
        self.finished = threading.Event()
        self._send(request)
        threading.Thread(target=self._read_stdout, daemon=True).start()
        threading.Thread(target=self._read_stderr, daemon=True).start()

    def _send(self, message: dict[str, Any]) -> None:
        try:
            self.process.stdin.write(json.dumps(message) + "\n")
            self.process.stdin.flush()
        except (BrokenPipeError, OSError, ValueError):
            pass  # the worker is gone; the reader reports how it ended

    def _read_stdout(self) -> None:
        for line in self.process.stdout:
            try:
                message = json.loads(line)
            except (ValueError, RecursionError):  # not the protocol: never let it stop the reader
                continue
            if isinstance(message, dict):
                self.messages.put(message)
        code = self.process.wait()
        self.messages.put({"type": "exit", "code": code})
        self.finished.set()

    def _read_stderr(self) -> None:
        for line in self.process.stderr:
            if line.strip():
                self.stderr_tail.append(line.rstrip())

    def poll(self) -> list[dict[str, Any]]:
        """All messages that arrived since the last call, without waiting."""
        out = []
        while True:
            try:
                out.append(self.messages.get_nowait())
            except queue.Empty:
                return out

    def cancel(self) -> None:
        """Ask the worker to stop after its current iteration (it still sends a result)."""
        self._send({"type": "cancel"})

    def kill(self) -> None:
        if self.process.poll() is None:
            self.process.kill()

    def crash_message(self, code: int) -> str:
        last = self.stderr_tail[-1] if self.stderr_tail else "no output"
        return f"The 4-Doodle worker stopped unexpectedly (exit code {code}): {last}"


def probe_backend(python: str, package_root: str | Path, timeout: float = 60.0) -> dict[str, Any]:
    """Ask a backend Python what it has (torch, CUDA, devices); raises RuntimeError with a message."""
    job = WorkerJob(python, package_root, {"type": "probe"})
    if not job.finished.wait(timeout):
        job.kill()
        raise RuntimeError(f"The backend Python {python!r} did not answer within {timeout:.0f} s.")
    for message in job.poll():
        if message.get("type") == "probe":
            return message
        if message.get("type") == "error":
            raise RuntimeError(message["message"])
    raise RuntimeError(
        f"The backend Python {python!r} cannot run 4-Doodle: "
        f"{job.stderr_tail[-1] if job.stderr_tail else 'no answer'}"
    )
