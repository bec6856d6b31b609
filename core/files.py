"""Atomic writes: a file appears whole under its name, or not at all.

Every file the project writes (sketch documents, checkpoints, exports, the batch's summary and
``.blend``, the extension zip) goes through :func:`atomic_path`: the writer fills a temporary file
in the same folder, which is flushed to disk and renamed over the target only when the writer
returns; on any error the temporary file is removed and the old target, if any, is untouched.
Standard library only, so Blender's Python, the worker and ``build.py`` all use it.
"""

from __future__ import annotations

import os
import re
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def slug(text: str, fallback: str) -> str:
    """A folder name for ``text``: lower case, runs of other characters as one dash, at most 60
    characters; ``fallback`` when nothing is left."""
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")[:60] or fallback


@contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same suffix, so tools that look at it are happy);
    once the ``with`` body returns, flush it to disk and rename it onto ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".partial{path.suffix}", dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        with open(tmp, "rb") as handle:
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_atomic(path: str | os.PathLike[str], data: str | bytes) -> Path:
    """Write ``data`` (text as UTF-8, or bytes) to ``path`` atomically; returns the path."""
    path = Path(path)
    with atomic_path(path) as tmp:
        if isinstance(data, bytes):
            tmp.write_bytes(data)
        else:
            tmp.write_text(data, encoding="utf-8")
    return path
