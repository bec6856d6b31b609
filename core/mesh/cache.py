"""An in-process cache of what a mesh's guidance derives from the mesh before Stage I runs: its
feature lines, outer silhouettes, the shared 3D lines and the rendered target views.

Sketching the same mesh again (another seed, more strokes, a second try after a cancel) finds
them here instead of extracting them again. An entry is keyed by the mesh's content (a hash of its
vertices and faces, so an edited or reloaded-and-changed mesh misses) and by every setting that
decides the lines or the targets (the crease angle, the feature line count, the gap and length
limits, the views, the cameras, the unit frame's radius; the raster settings for the targets).
Each :class:`core.guidance.mesh.MeshGuidance` says whether a run would skip the extraction
(``MeshGuidance.is_cached``) and whether it did (``cache_hit``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np

# Entries kept (least recently used first out): a few meshes an artist goes back and forth between.
CACHE_SIZE = 8


@dataclass(frozen=True)
class MeshLines:
    """What the guidance derives from a mesh, in its unit frame: ``features`` (vertex-id chains),
    ``outlines`` (view name → (E, 2) vertex ids; the side views only with shared lines), ``lines``
    (the shared 3D polylines) and ``targets`` (view name → (1, H, W) target image)."""

    features: list[np.ndarray]
    outlines: dict[str, np.ndarray]
    lines: list[np.ndarray]
    targets: dict[str, Any]


_ENTRIES: OrderedDict[str, MeshLines] = OrderedDict()
_STATS = {"hits": 0, "misses": 0}


def mesh_digest(mesh) -> str:
    """A hash of the mesh's content: its vertex coordinates and its faces."""
    digest = hashlib.blake2b(digest_size=16)
    for array, dtype in ((mesh.vertices, np.float64), (mesh.faces, np.int64)):
        array = np.ascontiguousarray(array, dtype=dtype)
        digest.update(repr(array.shape).encode())
        digest.update(array.tobytes())
    return digest.hexdigest()


def cache_key(mesh, decided_by: dict[str, Any]) -> str:
    """The key of ``mesh`` under the settings (``decided_by``: name → a dataclass or a plain
    value) that decide its lines and targets."""
    plain = {
        name: dataclasses.asdict(value) if dataclasses.is_dataclass(value) else value
        for name, value in decided_by.items()
    }
    return mesh_digest(mesh) + ":" + json.dumps(plain, sort_keys=True, default=str)


def lookup(key: str) -> MeshLines | None:
    """The entry under ``key`` (counted as a hit), or None (a miss)."""
    entry = _ENTRIES.get(key)
    _STATS["hits" if entry is not None else "misses"] += 1
    if entry is not None:
        _ENTRIES.move_to_end(key)
    return entry


def store(key: str, entry: MeshLines) -> None:
    _ENTRIES[key] = entry
    _ENTRIES.move_to_end(key)
    while len(_ENTRIES) > CACHE_SIZE:
        _ENTRIES.popitem(last=False)


def contains(key: str) -> bool:
    """Whether ``key`` has an entry, without counting a hit or a miss."""
    return key in _ENTRIES


def cache_stats() -> dict[str, int]:
    """Hits and misses since the process started (or the last :func:`clear`), and entries held."""
    return {**_STATS, "entries": len(_ENTRIES)}


def clear() -> None:
    """Forget every entry and the counts (e.g. to measure a cold run)."""
    _ENTRIES.clear()
    _STATS.update(hits=0, misses=0)
