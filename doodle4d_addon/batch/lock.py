"""One batch at a time on an output folder: an exclusive lock held for the whole batch.

The folder itself is locked with the operating system's own lock (``fcntl.flock`` on the folder on
Linux and macOS; on Windows, ``msvcrt.locking`` on ``OUT/.doodle4d.lock``), which the system
releases when its process ends however it ends: a lock whose process is gone is simply free, so it
is taken over without any guessing about pids. While held, ``OUT/.doodle4d.lock`` names its holder
(pid, host, since when, the command), so a second batch is refused in one line that says who holds
the folder, or waits for it when asked (``--wait SECONDS``); the holder removes it on release.

The note is written beside the folder's other entries and renamed into place, never written
through what sits at its name: anything there but a stale note of a batch that was killed (a link,
a hard link, a folder, a pipe, a socket, someone's file) is refused in one sentence and left as it
is, and the holder removes only the note it wrote itself.
"""

from __future__ import annotations

import json
import os
import socket
import stat
import sys
import time
from pathlib import Path

from ..core.files import write_atomic

LOCK_NAME = ".doodle4d.lock"
POLL_SECONDS = 0.2
MAX_NOTE_BYTES = 4096  # a holder's note is a line of JSON; anything longer is not one
_WRITTEN: set[tuple] = set()  # the notes this process wrote, as :func:`identity` sees them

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


class NoteBlocked(Exception):
    """Something that is not a holder's note sits at the note's name; the message says what."""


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
        try:
            self._wait_for(fd)
        except BaseException:  # refused, or a signal while it waited
            os.close(fd)
            raise
        try:
            self._write_note(fd)
        except BaseException:
            _unlock(fd)
            os.close(fd)
            raise
        self.fd = fd

    def _wait_for(self, fd: int) -> None:
        """Take the lock, waiting up to ``self.wait`` seconds: :class:`FolderBusy` if it stays held."""
        deadline = time.monotonic() + self.wait
        while not _try_lock(fd):
            if time.monotonic() >= deadline:
                raise FolderBusy(
                    f"{self.path.parent} is in use by another batch ({holder_of(self.path)}): wait for it "
                    "to finish, pass --wait SECONDS to wait for it, or choose another --out."
                )
            time.sleep(POLL_SECONDS)

    def _write_note(self, fd: int) -> None:
        """Name this batch as the holder: a fresh file renamed over a stale note, never written
        through a link or into someone's file (:class:`NoteBlocked`)."""
        since = time.strftime("%Y-%m-%d %H:%M:%S")
        command = " ".join(sys.argv)[:300]
        record = {"pid": os.getpid(), "host": socket.gethostname(), "since": since, "command": command}
        if not LOCKS_THE_FOLDER:
            os.ftruncate(fd, 0)
            os.write(fd, json.dumps(record).encode())
            return
        what = not_a_note(self.path)
        if what is not None:
            raise NoteBlocked(
                f"{self.path} is {what}, where a batch names its holder: move it out of {self.folder}, "
                "or choose another --out."
            )
        try:
            write_atomic(self.path, json.dumps(record))
            _WRITTEN.add(identity(os.lstat(self.path)))
        except OSError as exc:
            raise NoteBlocked(
                f"cannot write the holder's note {self.path} ({exc.strerror or exc}): choose another --out."
            ) from exc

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
    """Remove the holder's note from ``folder`` if this process wrote it (by its holder, before it
    lets go, or before it removes a folder it made and wrote nothing in); whatever else is there
    stays."""
    if not LOCKS_THE_FOLDER:
        return
    path = Path(folder) / LOCK_NAME
    try:
        found = identity(os.lstat(path))
        if found in _WRITTEN:
            path.unlink()
            _WRITTEN.discard(found)
    except OSError:  # none there (or no folder at all: one that could not be made)
        pass


def identity(found: os.stat_result) -> tuple:
    """A file as the note it is: an inode number alone can be reused by what replaces it."""
    return found.st_dev, found.st_ino, found.st_mode, found.st_size, found.st_mtime_ns, found.st_ctime_ns


KINDS = {
    stat.S_ISLNK: "a symbolic link",
    stat.S_ISDIR: "a folder",
    stat.S_ISFIFO: "a named pipe (FIFO)",
    stat.S_ISSOCK: "a socket",
    stat.S_ISCHR: "a device",
    stat.S_ISBLK: "a device",
}


def not_a_note(path: Path) -> str | None:
    """None when ``path`` is free or holds a stale holder's note (a batch killed before it removed
    its own), else what is there instead, in words."""
    try:
        found = os.lstat(path)
    except FileNotFoundError:
        return None
    for test, kind in KINDS.items():
        if test(found.st_mode):
            return kind
    if found.st_nlink > 1:
        return "a hard link to a file that has another name too"
    if read_note(path) is None:
        return "a file that is not a holder's note"
    return None


def read_note(path: Path) -> dict | None:
    """The holder's note at ``path`` (``{}`` for an empty one), or None when ``path`` is not a
    regular file holding one: it is never followed as a link nor opened as a pipe or device."""
    flags = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0)
    try:
        fd = os.open(path, flags)
    except OSError:
        return None
    try:
        found = os.fstat(fd)
        if not stat.S_ISREG(found.st_mode) or found.st_size > MAX_NOTE_BYTES:
            return None
        text = os.read(fd, MAX_NOTE_BYTES + 1)
    except OSError:
        return None
    finally:
        os.close(fd)
    try:
        record = json.loads(text or b"{}")
    except ValueError:
        return None
    return record if isinstance(record, dict) and (not record or "pid" in record) else None


def holder_of(path: Path) -> str:
    """Who holds the lock at ``path``, in words (as much as its note says)."""
    record = read_note(path) or {}
    if "pid" not in record:
        return "its holder has not written its name yet"
    return f"pid {record['pid']} on {record.get('host', '?')} since {record.get('since', '?')}"
