"""What decides a prompt's result, as a record ``done.json`` keeps and ``--resume`` compares.

A fingerprint has three parts: each input file's content hash (the ``--init`` sketch, the
``--document``, the ``--mesh``), the resolved settings (both requests exactly as they run, with the
entry's prompt, motion and seed), and the models (each model reference and, where it is a local
folder or file, the names and content hashes of its files: a weight replaced in place is a
different model, even one of the same size whose time was kept, as ``cp -p``, ``rsync -a`` and
``tar x`` keep it). ``changes`` says in words which part differs, for the line ``--resume``
prints when it redoes a prompt.

Contents are hashed, never trusted from sizes and times. A hash is kept for the rest of the
process (a batch asks for the same model once per prompt) under the file's device, inode, size,
modification time and status-change time: a write, a ``utime`` that puts an old time back, a
rename or a replacement all give the file a new ctime (which no call sets back, short of the system
clock), so a file that changes is hashed again. Nothing is kept between runs: a first hash per run
costs about a second per GB (400 MB in 0.37 s on this project's 2-core machine).

Standard library only.
"""

from __future__ import annotations

import functools
import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

CHUNK = 1 << 20
MODEL_KEYS = (
    ("image", "model"), ("image", "tiny_encoder_model"), ("video", "model"), ("video", "tiny_encoder_model"),
)  # fmt: skip
SHOWN_SETTINGS = 3  # settings named in a line before "and N more"


def file_hash(path: Path) -> str:
    """The SHA-256 of ``path``'s bytes (a link: of the file it points at), read once in this
    process for as long as the file's inode, size and times are unchanged (see the module's note)."""
    found = Path(path).stat()
    key = (found.st_dev, found.st_ino, found.st_size, found.st_mtime_ns, found.st_ctime_ns)
    return _file_hash(str(Path(path).resolve()), key)


@functools.lru_cache(maxsize=4096)  # a model folder's files, for every model of a batch
def _file_hash(path: str, key: tuple) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(CHUNK):
            digest.update(block)
    return digest.hexdigest()


def model_state(ref: str) -> str:
    """A model reference as it stands: a hub id as itself; a local folder or file with the names
    and content hashes of its files."""
    path = Path(ref).expanduser() if ref else None
    try:
        if path is None or not path.exists():
            return ref
        files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
        listing = [(p.name if p == path else p.relative_to(path).as_posix(), file_hash(p)) for p in files]
    except OSError:
        return ref
    return f"{ref} {hashlib.sha256(json.dumps(listing).encode()).hexdigest()[:16]}"


def fingerprint(requests: Mapping[str, Any], inputs: Mapping[str, Path | None]) -> dict:
    """``requests``: the resolved request dicts by name (``generate``, ``animate``); ``inputs``: the
    input files by name (``init``, ``document``, ``mesh``; None where not given)."""
    models = {}
    for name, request in requests.items():
        for key in MODEL_KEYS:
            ref = request.get(key[0], {}).get(key[1]) if isinstance(request, Mapping) else None
            if isinstance(ref, str) and ref:
                models[f"{name}.{'.'.join(key)}"] = model_state(ref)
    return {
        "inputs": {name: file_hash(path) for name, path in inputs.items() if path is not None},
        "settings": json.loads(json.dumps(requests, sort_keys=True, default=str)),
        "models": models,
    }


def changes(old: Any, new: dict) -> list[str]:
    """What differs between a recorded fingerprint and this run's, each part in words; empty when
    they are the same. A record from before fingerprints were kept differs in every part."""
    if not isinstance(old, dict):
        return ["it records no fingerprint (an older batch made it)"]
    said = []
    for name in sorted(set(old.get("inputs", {})) | set(new["inputs"])):
        if old.get("inputs", {}).get(name) != new["inputs"].get(name):
            said.append(f"the --{name} file's content")
    models = {f"{name}.{'.'.join(key)} " for name in new["settings"] for key in MODEL_KEYS}
    differing = _differing(old.get("settings"), new["settings"])
    differing = [line for line in differing if not line.startswith(tuple(models))]
    if differing:
        shown = ", ".join(differing[:SHOWN_SETTINGS])
        more = len(differing) - SHOWN_SETTINGS
        said.append(f"the settings ({shown}{f' and {more} more' if more > 0 else ''})")
    for name in sorted(set(old.get("models", {})) | set(new["models"])):
        if old.get("models", {}).get(name) != new["models"].get(name):
            said.append(f"the model {name.split('.', 1)[1]}")
    return said


def _differing(old: Any, new: Any, path: str = "") -> list[str]:
    if isinstance(old, dict) and isinstance(new, dict):
        found = []
        for key in sorted(set(old) | set(new)):
            found += _differing(old.get(key), new.get(key), f"{path}.{key}" if path else str(key))
        return found
    if old == new:
        return []
    return [f"{path} {_short(old)} → {_short(new)}"]


def _short(value: Any) -> str:
    text = json.dumps(value) if not isinstance(value, str) else repr(value)
    return text if len(text) <= 40 else text[:37] + "..."
