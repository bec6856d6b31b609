"""What a prompt leaves in ``OUT/``: its folder written whole or not at all (a hidden partial
folder, every file verified, ``done.json`` last, renamed into place), its one line when it fails
(with the traceback in ``OUT/errors.log``), and ``summary.json``. Every runner (in process, worker,
Ray) writes through here, so ``OUT/`` is the same whichever ran the prompt."""

from __future__ import annotations

import errno
import json
import os
import shutil
import stat
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from pathlib import Path

from ..core.errors import Doodle4DError
from ..core.files import parse_json, write_atomic
from .blend import save_blend
from .fingerprint import file_hash
from .lock import forget_holder
from .plan import MARKER, Plan, PromptEntry, PromptFailed, Refused, entry_record, one_line


# ------------------------------------------------------------------------------- output folder
def prepare_out(out: Path) -> list[Path]:
    """Check the output folder before anything runs: it is (or is made as) a folder a file can be
    written in. Returns the folders it made (removed again if the batch writes nothing)."""
    if out.exists() and not out.is_dir():
        raise Refused(f"--out {out} is a file, not a folder; name a folder")
    for name in ("summary.json", "errors.log"):  # written at the end: found out at the start
        if (out / name).is_dir() and not (out / name).is_symlink():
            raise Refused(
                f"{out / name} is a folder, where the batch writes its {name}: move it out of {out}, "
                "or choose another --out"
            )
    made = [p for p in (out, *out.parents) if not os.path.lexists(p)]
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        remove_made(made)  # the parents it made before it failed
        raise Refused(f"cannot make the output folder {out}: {exc.strerror or exc}") from exc
    try:
        fd, probe = tempfile.mkstemp(prefix=".doodle4d-probe-", dir=out)
        try:
            os.write(fd, b"4-Doodle checks it can write here\n")
            os.fsync(fd)
        finally:
            os.close(fd)
            os.unlink(probe)
    except OSError as exc:
        remove_made(made)
        raise Refused(f"cannot write in the output folder {out}: {exc.strerror or exc}") from exc
    return made  # deepest first


def remove_made(made: list[Path]) -> None:
    """Remove the folders :func:`prepare_out` made, deepest first, while they are empty (but for
    this batch's own note of its lock on the output folder)."""
    for folder in made:
        forget_holder(folder)
        try:
            os.rmdir(folder)
        except OSError:
            return


def clear(path: Path) -> None:
    """Remove whatever is at ``path`` without following links: a link or a file is unlinked, a real
    folder removed with what it holds (shutil.rmtree does not follow the links inside)."""
    if path.is_symlink() or (os.path.lexists(path) and not path.is_dir()):
        path.unlink()
    elif path.is_dir():
        shutil.rmtree(path)


# ------------------------------------------------------------------------------ a prompt's folder
def write_prompt(
    folder: Path, entry: PromptEntry, plan: Plan, signals, fill: Callable[[Path], tuple]
) -> dict:
    """One prompt's folder, written whole or not at all: a fresh ``.<folder>.partial/`` that
    ``fill(partial)`` fills with the sketch's files (in this process, from a worker, from the Ray
    cluster) and answers ``(document, objects, seconds)`` with (``objects``: those of a
    ``scene.blend`` already built, else None and it is built here; ``seconds`` spent before it was
    called), every file verified, ``done.json`` last, then renamed into place. Returns the timings."""
    start = time.perf_counter()
    partial = folder.with_name(f".{folder.name}.partial")
    with signals.deferred():
        clear(partial)  # a stale one (a killed run), or a link or file planted there: never followed
    try:
        try:
            os.mkdir(partial)  # exclusive: a fresh, real folder of our own
        except FileExistsError:
            raise PromptFailed(
                f"{partial} appeared while it was being made; is another batch writing to {folder.parent}?"
            ) from None
        document, objects, seconds = fill(partial)
        source = sources(plan)
        if source:  # the document says what it was made from (the file may change or go later)
            document.settings["source"] = source
            document.save(partial / "sketch.json")
        if objects is None:
            objects = save_blend(document, partial / "scene.blend", folder.name, plan.args.output)
        verify_outputs(partial, objects)
        seconds += time.perf_counter() - start
        timings = {"seconds": round(seconds, 2), "frames": document.num_frames, **threads_used(document)}
        written = sorted(partial.iterdir())
        files = {p.name: p.stat().st_size for p in written}
        hashes = {p.name: file_hash(p) for p in written}
        marker = {**entry_record(entry, plan), "files": files, "sha256": hashes, **timings}
        write_atomic(partial / MARKER, json.dumps(marker, indent=2))
        with signals.deferred():
            commit(partial, folder)
    except BaseException:
        with signals.deferred():  # a signal now waits until the partial folder is gone
            try:
                clear(partial)
            except OSError:
                pass
        raise
    return timings


def threads_used(document) -> dict:
    """``{"threads": {"stage1": 1, "stage2": 2}}``: the CPU threads each stage of the document ran
    on, as its settings record them (``core.models.threads``; None on a GPU); {} for neither."""
    records = {"stage1": document.settings, "stage2": document.settings.get("motion")}
    used = {
        stage: record["threads_used"].get("count")
        for stage, record in records.items()
        if isinstance(record, dict) and isinstance(record.get("threads_used"), dict)
    }
    return {"threads": used} if used else {}


def sources(plan: Plan) -> dict:
    """The sketch files a prompt's result was made from (``--init``, ``--document``): each one's
    path and content hash, as its document records them."""
    given = {"init": plan.args.init, "document": plan.args.document}
    return {flag: {"path": str(Path(path).resolve()), "sha256": file_hash(Path(path))}
            for flag, path in given.items() if path}  # fmt: skip


def commit(partial: Path, folder: Path) -> None:
    """Rename the verified ``partial`` folder to ``folder``; whatever was at ``folder`` (an older
    run, a link, a file) is moved aside first and removed after, never followed."""
    if partial.is_symlink() or not partial.is_dir():
        raise PromptFailed(f"{partial} was replaced while the prompt ran; is another batch writing here?")
    old = folder.with_name(f".{folder.name}.old")
    clear(old)
    if os.path.lexists(folder):
        os.rename(folder, old)
    try:
        os.rename(partial, folder)
    except BaseException:
        if os.path.lexists(old) and not os.path.lexists(folder):
            os.rename(old, folder)
        raise
    try:
        clear(old)  # the prompt is done now: what cannot be removed is tried again by the next run
    except OSError:
        pass
    fsync_folder(folder.parent)


def fsync_folder(folder: Path) -> None:
    """Flush a folder's entries (the renames) to disk, where the system allows it."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def verify_outputs(folder: Path, objects: list[str]) -> None:
    """The files of a prompt, read back before it counts as done: sketch.json parses and holds the
    strokes, no file is empty, the .blend was checked by :func:`save_blend`."""
    for name in ("sketch.json", "views.png", "scene.blend"):
        if not (folder / name).is_file():
            raise PromptFailed(f"{name} was not written")
    for path in folder.iterdir():
        if path.is_symlink() or not path.is_file():
            raise PromptFailed(f"{path.name} in the prompt's folder is not a plain file")
        if path.stat().st_size == 0:
            raise PromptFailed(f"{path.name} was written empty; is the disk full?")
    try:
        document = parse_json((folder / "sketch.json").read_bytes(), "The sketch.json just written")
    except Doodle4DError as exc:
        raise PromptFailed(str(exc)) from exc
    if not isinstance(document, dict) or "control_points" not in document:
        raise PromptFailed("The sketch.json just written holds no strokes.")
    if not objects:
        raise PromptFailed("scene.blend holds no sketch object.")


# -------------------------------------------------------------------------------------- failures
def describe(exc: BaseException, own: tuple[type, ...] = (PromptFailed, Doodle4DError)) -> tuple[str, str]:
    """A prompt's failure as ``(message, traceback)``: the project's own errors (``own``) are their
    sentence with no traceback; any other exception its type and message, and its traceback."""
    if isinstance(exc, own):
        return str(exc), ""
    if isinstance(exc, OSError) and exc.strerror:
        where = f" ({exc.filename})" if exc.filename else ""
        message = f"{type(exc).__name__}: {exc.strerror}{where}"
    else:
        message = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    return message, "".join(traceback.format_exception(exc))


def failure_line(
    message: str,
    trace: str,
    folder: Path,
    entry: PromptEntry,
    log: Path,
    where: str = "",
    limit: int | None = 1000,
) -> str:
    """The one line a failed prompt gets: its message; with a traceback, that is appended to
    ``log`` (OUT/errors.log) and the line says so. ``where``: after the prompt in the log's header
    (", on a Ray worker"); ``limit``: the line's length (None: a remote message is kept whole)."""
    flat = (lambda text: one_line(text, limit)) if limit else (lambda text: " ".join(str(text).split()))
    if not trace:
        return flat(message)
    stamp = time.strftime("%Y-%m-%d %H:%M:%S")
    header = f"--- {stamp} {folder.name} (prompt {entry.prompt!r}, seed {entry.seed}{where})"
    try:
        append_to_log(log, f"{header}\n{trace}\n")
    except OSError as log_exc:
        return flat(f"{message} (its traceback could not be written to {log}: {log_exc.strerror})")
    return flat(f"{message} (traceback in {log})")


LOG_FLAGS = (
    os.O_WRONLY | os.O_APPEND | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0)
)


def append_to_log(log: Path, text: str) -> None:
    """Append ``text`` to OUT/errors.log, a plain file of its own: never through a link (nor a
    hard link's other name), never into a pipe or device planted at its name (an ``OSError``)."""
    fd = os.open(log, LOG_FLAGS, 0o666)
    try:
        found = os.fstat(fd)
        if not stat.S_ISREG(found.st_mode) or found.st_nlink > 1:
            raise OSError(errno.EPERM, "it is not a plain file of its own", str(log))
        os.write(fd, text.encode("utf-8"))
    finally:
        os.close(fd)


def failure_message(exc: BaseException, folder: Path, entry: PromptEntry, log: Path) -> str:
    """The one line of a prompt that failed here (:func:`describe`, :func:`failure_line`)."""
    return failure_line(*describe(exc), folder, entry, log)


def write_summary(out: Path, summary: dict, made: list) -> bool:
    """OUT/summary.json, when any prompt is done or skipped (else nothing is written and the
    folders the batch made are removed again). False, with one line, if it cannot be written."""
    if not any(p["status"] != "failed" for p in summary["prompts"]):
        remove_made(made)
        return True
    try:
        write_atomic(out / "summary.json", json.dumps(summary, indent=2))
    except OSError as exc:
        print(
            f"doodle4d.batch: error: cannot write {out / 'summary.json'}: {exc.strerror or exc}",
            file=sys.stderr,
        )
        return False
    return True
