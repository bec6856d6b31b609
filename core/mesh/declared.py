"""How many triangles a mesh file holds, read before the file is loaded: from the header where the
format states it (binary STL's count, PLY's ``element face``, OFF's counts, glTF's accessors), else
by streaming the file's face lines (OBJ, ASCII STL) and stopping as soon as the bound is passed.
So a mesh too large to sketch is refused in moments, at a few megabytes of memory, not after
trimesh has built it (a 2.5M-triangle STL took 22 s and 2 GB to refuse that way).

Standard library only. Each reader returns a lower bound that is exact for a well-formed file; a
file it cannot make sense of returns None and is left to trimesh's own errors.
"""

from __future__ import annotations

import json
import re
import struct
from collections.abc import Iterator
from pathlib import Path

CHUNK = 1 << 20  # bytes read at a time when streaming


def declared_triangles(path: Path, limit: int) -> int | None:
    """The triangles ``path`` declares (at least ``limit + 1`` once it is known to be over), or
    None when the format states nothing this can read."""
    reader = READERS.get(path.suffix.lower())
    if reader is None:
        return None
    try:
        return reader(path, limit)
    except (OSError, ValueError, UnicodeDecodeError, struct.error, KeyError, TypeError, IndexError):
        return None


def _stl(path: Path, limit: int) -> int | None:
    size = path.stat().st_size
    with open(path, "rb") as handle:
        head = handle.read(84)
    if len(head) == 84:
        (count,) = struct.unpack("<I", head[80:84])
        if size == 84 + 50 * count:  # binary: the count is the file's own
            return count
    return _count_lines(path, (b"facet",), limit, lambda line: 1)


def _obj(path: Path, limit: int) -> int | None:
    # "f a b c d" is a polygon of 4 corners: 2 triangles once fanned out
    return _count_lines(path, (b"f ", b"f\t"), limit, lambda line: max(1, len(line.split()) - 3))


def _ply(path: Path, limit: int) -> int | None:
    with open(path, "rb") as handle:
        for _ in range(4096):  # a header is short; give up on a file that never ends one
            line = handle.readline()
            if not line or line.strip() == b"end_header":
                break
            words = line.split()
            if words[:2] == [b"element", b"face"] and len(words) == 3:
                return int(words[2])  # polygons: at least one triangle each
    return None


def _off(path: Path, limit: int) -> int | None:
    with open(path, "rb") as handle:
        lines = (line.split(b"#")[0].strip() for line in handle)
        words: list[bytes] = []
        for line in lines:
            if line:
                words += line.split()
            if len(words) >= 3 and not words[0].endswith(b"OFF"):
                return int(words[1])
            if len(words) >= 4 and words[0].endswith(b"OFF"):
                return int(words[2])
    return None


def _gltf_document(path: Path) -> dict:
    if path.suffix.lower() == ".gltf":
        return json.loads(path.read_text(encoding="utf-8"))
    with open(path, "rb") as handle:
        magic, _version, _length = struct.unpack("<4sII", handle.read(12))
        chunk_length, chunk_type = struct.unpack("<I4s", handle.read(8))
        if magic != b"glTF" or chunk_type != b"JSON":
            raise ValueError("not a GLB")
        return json.loads(handle.read(chunk_length))


def _gltf(path: Path, limit: int) -> int | None:
    """The triangles of every mesh primitive, once per node that instances its mesh."""
    document = _gltf_document(path)
    accessors = document.get("accessors", [])
    per_mesh = []
    for mesh in document.get("meshes", []):
        triangles = 0
        for primitive in mesh.get("primitives", []):
            if primitive.get("mode", 4) != 4:  # points and lines: no surface
                continue
            index = primitive.get("indices", primitive.get("attributes", {}).get("POSITION"))
            if index is not None:
                triangles += int(accessors[index]["count"]) // 3
        per_mesh.append(triangles)
    instances = [node["mesh"] for node in document.get("nodes", []) if "mesh" in node]
    return sum(per_mesh[i] for i in instances) if instances else sum(per_mesh)


def _count_lines(path: Path, starts: tuple[bytes, ...], limit: int, weight) -> int:
    total = 0
    for line in _lines(path):
        stripped = line.lstrip()
        if stripped.startswith(starts):
            total += weight(stripped)
            if total > limit:
                break
    return total


def _lines(path: Path) -> Iterator[bytes]:
    with open(path, "rb") as handle:
        rest = b""
        while block := handle.read(CHUNK):
            lines = re.split(rb"\r?\n", rest + block)
            rest = lines.pop()
            yield from lines
        if rest:
            yield rest


READERS = {".stl": _stl, ".obj": _obj, ".ply": _ply, ".off": _off, ".glb": _gltf, ".gltf": _gltf}
