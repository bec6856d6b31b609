"""Atomic writes (a file appears whole under its name, or not at all) and the one JSON reader.

Every file the project writes (sketch documents, checkpoints, exports, the batch's summary and
``.blend``, the extension zip) goes through :func:`atomic_path`: the writer fills a temporary file
in the same folder, which is flushed to disk and renamed over the target only when the writer
returns; on any error the temporary file is removed and the old target, if any, is untouched.
Files are made with the permissions the user's umask gives (0644 usually), as ``open`` makes them.

:func:`parse_json` reads every JSON the project is handed (sketch documents, worker messages, the
batch's prompts file, the document stored on a Blender object), so hostile input (deep nesting,
integers of thousands of digits, NaN, a file of gigabytes) is refused in one sentence everywhere.
Standard library only, so Blender's Python, the worker and ``build.py`` all use it.
"""

from __future__ import annotations

import json
import os
import re
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from .errors import Doodle4DError

MAX_JSON_BYTES = 1 << 30  # 1 GiB: a 100k-stroke, 240-frame sketch is about 600 MB


def parse_json(text: str | bytes, what: str) -> Any:
    """``text`` parsed as JSON, or :class:`Doodle4DError` saying in one sentence why ``what`` (e.g.
    "This sketch") cannot be read: not JSON, nested too deeply, an integer too long to read, NaN or
    Infinity, or more than :data:`MAX_JSON_BYTES`."""
    if len(text) > MAX_JSON_BYTES:
        raise Doodle4DError(f"{what} is {len(text):,} bytes; at most {MAX_JSON_BYTES:,} are read.")
    try:
        return json.loads(text, parse_constant=lambda name: _reject_constant(name, what))
    except json.JSONDecodeError as exc:
        raise Doodle4DError(f"{what} is not valid JSON ({exc.msg} at line {exc.lineno}).") from exc
    except RecursionError as exc:
        raise Doodle4DError(
            f"{what} is nested too deeply to be read (it is not what 4-Doodle writes)."
        ) from exc
    except ValueError as exc:  # an integer beyond Python's limit for reading text
        raise Doodle4DError(
            f"{what} holds an integer of more than {sys.get_int_max_str_digits()} digits, too long to read."
        ) from exc


def _reject_constant(name: str, what: str) -> None:
    raise Doodle4DError(f"{what} holds {name}, which is not a number; numbers must be finite.")


def slug(text: str, fallback: str) -> str:
    """A folder name for ``text``: lower case, runs of other characters as one dash, at most 60
    characters; ``fallback`` when nothing is left."""
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")[:60] or fallback


def file_to_write(path: str | os.PathLike[str], suffix: str = "") -> Path:
    """``path`` as a file to write (with ``suffix`` added unless it ends so already, as Blender's
    exporters add theirs), or :class:`Doodle4DError` in one sentence when it names none: empty (an
    export with no file name chosen), or a folder (``out/``, ``.``, an existing folder)."""
    text = os.fspath(path)
    if not text.strip():
        raise Doodle4DError("No file name was given to write to: choose a file.")
    named = text + suffix if suffix and not text.lower().endswith(suffix.lower()) else text
    if text.endswith(("/", os.sep)) or os.path.isdir(text) or os.path.isdir(named):
        raise Doodle4DError(f"{text} is a folder, not a file: add a file name to write to.")
    return Path(named)


@contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same suffix, so tools that look at it are happy);
    once the ``with`` body returns, flush it to disk and rename it onto ``path``. A path that names
    no file (:func:`file_to_write`) is refused before anything is made."""
    path = file_to_write(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".partial{path.suffix}", dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; the file gets what open() would give
        yield tmp
        with open(tmp, "rb") as handle:
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_atomic(path: str | os.PathLike[str], data: str | bytes) -> Path:
    """Write ``data`` (text as UTF-8, or bytes) to ``path`` atomically; returns the path."""
    path = file_to_write(path)  # before Path(), which reads "" as "." and drops a trailing "/"
    with atomic_path(path) as tmp:
        if isinstance(data, bytes):
            tmp.write_bytes(data)
        else:
            tmp.write_text(data, encoding="utf-8")
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
