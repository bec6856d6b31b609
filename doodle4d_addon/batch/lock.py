"""One batch at a time on an output folder: an exclusive lock held for the whole batch.

The folder itself is locked with the operating system's own lock (``fcntl.flock`` on the folder on
Linux and macOS; on Windows, ``msvcrt.locking`` on ``OUT/.doodle4d.lock``), which the system
releases when its process ends however it ends: a lock whose process is gone is simply free, so it
is taken over without any guessing about pids. While held, ``OUT/.doodle4d.lock`` names its holder
(pid, host, since when, the command), so a second batch is refused in one line that says who holds
the folder, or waits for it when asked (``--wait SECONDS``); the holder removes it on release.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import time
from pathlib import Path

LOCK_NAME = ".doodle4d.lock"
POLL_SECONDS = 0.2

if sys.platform == "win32":  # pragma: no cover - exercised on Windows only
    import msvcrt

    LOCKS_THE_FOLDER = False  # a folder cannot be locked there: the holder's file is

    def _try_lock(fd: int) -> bool:
        try:
            os.lseek(fd, 0, os.SEEK_SET)
            msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)
        except OSError:
            return False
        return True

    def _unlock(fd: int) -> None:
        os.lseek(fd, 0, os.SEEK_SET)
        msvcrt.locking(fd, msvcrt.LK_UNLCK, 1)

else:
    import fcntl

    LOCKS_THE_FOLDER = True

    def _try_lock(fd: int) -> bool:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return False
        return True

    def _unlock(fd: int) -> None:
        fcntl.flock(fd, fcntl.LOCK_UN)


class FolderBusy(Exception):
    """Another batch holds the folder; the message names it."""


class FolderLock:
    """``with FolderLock(out, wait=0):`` the batch's hold on ``out``. ``wait``: seconds to wait for
    another batch to finish before giving up (0: refuse at once)."""

    def __init__(self, out: Path, wait: float = 0.0) -> None:
        self.folder = Path(out)
        self.path = self.folder / LOCK_NAME
        self.wait = wait
        self.fd: int | None = None

    def __enter__(self) -> FolderLock:
        self.acquire()
        return self

    def __exit__(self, *exc_info) -> None:
        self.release()

    def acquire(self) -> None:
        if LOCKS_THE_FOLDER:
            fd = os.open(self.folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
        else:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        deadline = time.monotonic() + self.wait
        while not _try_lock(fd):
            if time.monotonic() >= deadline:
                holder = holder_of(self.path)
                os.close(fd)
                raise FolderBusy(
                    f"{self.path.parent} is in use by another batch ({holder}): wait for it to finish, "
                    "pass --wait SECONDS to wait for it, or choose another --out."
                )
            time.sleep(POLL_SECONDS)
        self.fd = fd
        since = time.strftime("%Y-%m-%d %H:%M:%S")
        command = " ".join(sys.argv)[:300]
        record = {"pid": os.getpid(), "host": socket.gethostname(), "since": since, "command": command}
        if LOCKS_THE_FOLDER:
            self.path.write_text(json.dumps(record), encoding="utf-8")
        else:
            os.ftruncate(fd, 0)
            os.write(fd, json.dumps(record).encode())

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            forget_holder(self.folder)  # no holder named once it is free
            _unlock(self.fd)
        finally:
            os.close(self.fd)
            self.fd = None


def forget_holder(folder: Path) -> None:
    """Remove the holder's note from ``folder`` (by its holder, before it lets go, or before it
    removes a folder it made and wrote nothing in)."""
    if LOCKS_THE_FOLDER:
        try:
            (Path(folder) / LOCK_NAME).unlink()
        except OSError:  # none there (or no folder at all: one that could not be made)
            pass


def holder_of(path: Path) -> str:
    """Who holds the lock at ``path``, in words (as much as its file says)."""
    try:
        record = json.loads(path.read_text(encoding="utf-8") or "{}")
    except (OSError, ValueError):
        record = {}
    if not isinstance(record, dict) or "pid" not in record:
        return "its holder has not written its name yet"
    return f"pid {record['pid']} on {record.get('host', '?')} since {record.get('since', '?')}"
