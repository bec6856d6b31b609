"""The one loader of model references: a hub id, a local folder, or a single file, with the pickle
policy, for every part of the project that loads a model (image SDS, video SDS, the evaluation).

A reference is resolved by :func:`locate` into a :class:`ModelSource` (what it is, and the path or
id to hand ``from_pretrained``); :func:`load_model` then calls the caller's loader on it and turns
the libraries' failures (offline, gated, a broken folder) into one :class:`Doodle4DError` sentence
that says what to do. Hub ids are fetched into the Hugging Face cache (``HF_HUB_OFFLINE``,
``HF_HOME`` and ``HF_HUB_CACHE`` are honoured); before a hub id that is not cached yet is fetched,
the listener set with :func:`on_download` hears of it, so the worker can say "downloading" rather
than look frozen for the minutes a first download takes. A pickle file
(``.ckpt``/``.pt``/``.pth``/``.bin``) can run code when loaded: it is refused unless the user
allows pickles, and even then callers read it only with ``torch.load(weights_only=True)``.
Standard library only at import; the hub client is imported when a hub id loads or a load fails.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from ..config.fields import shown
from ..errors import Doodle4DError

REPO_ID = re.compile(r"^[A-Za-z0-9][\w.-]{0,95}/[\w.-]{1,96}$")  # the hub's ids: at most 96 a part
PICKLE_SUFFIXES = (".ckpt", ".pt", ".pth", ".bin")
SINGLE_FILE_SUFFIXES = (".safetensors", *PICKLE_SUFFIXES)

T = TypeVar("T")

# Told (what, hub id) before a model that is not in the cache is fetched: the worker's one job
# per process makes one listener per process enough, without threading it through every loader.
_download_listener: Callable[[str, str], None] | None = None


@dataclass(frozen=True)
class ModelSource:
    """``kind``: ``hub``, ``folder`` or ``file``; ``ref``: what ``from_pretrained`` takes (the
    id, or the path as a string); ``path``: the local path (None for a hub id); ``parts``: the
    files a complete copy holds (``locate``'s), which :func:`cached_snapshot` looks for."""

    kind: str
    ref: str
    path: Path | None = None
    parts: tuple[str, ...] = ()


def use_safetensors(allow_pickle: bool) -> bool | None:
    """``from_pretrained``'s ``use_safetensors``: only safetensors unless pickles are allowed."""
    return None if allow_pickle else True


def first_line(err: BaseException) -> str:
    return str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__


def locate(
    ref: str,
    what: str,
    default: str,
    *,
    files: bool = False,
    allow_pickle: bool = False,
    parts: Sequence[str] = (),
    folder_hint: str = "",
) -> ModelSource:
    """Resolve ``ref`` for a ``what`` model ("Stable Diffusion", "CLIP"): an empty reference,
    a path that does not exist, a file where ``files`` are not taken, a pickle file without
    ``allow_pickle`` and a folder missing one of ``parts`` are refused here, before any loading."""
    ref = (ref or "").strip()
    if not ref:
        raise Doodle4DError(
            f"No {what} model is set: enter a hub id such as {default}"
            + (", a local diffusers folder or a .safetensors file." if files else " or a local folder.")
        )
    path = Path(ref).expanduser()
    try:
        path.is_dir() and path.is_file()  # what the system says of the name, before it is used
    except OSError as exc:  # e.g. a name longer than a folder's entries may be
        raise Doodle4DError(
            f"The {what} model '{shown(ref)}' is neither a hub id nor a path this system opens "
            f"({exc.strerror}): set it to a hub id such as {default} or a local folder."
        ) from exc
    if path.is_dir():
        missing = [name for name in parts if not (path / name).exists()]
        if missing:
            raise Doodle4DError(
                f"'{path}' is not a diffusers {what} folder (missing {', '.join(missing)}): "
                + (folder_hint or "point the model to a folder saved with save_pretrained or `hf download`.")
            )
        return ModelSource("folder", str(path), path)
    if path.is_file():
        if not files:
            raise Doodle4DError(
                f"'{path.name}' is a single file, but {what} models are only published as diffusers "
                "folders: set the "
                f"model to a hub id such as {default} or to a folder made with "
                f"`hf download {default} --local-dir <folder>`."
            )
        suffix = path.suffix.lower()
        if suffix not in SINGLE_FILE_SUFFIXES:
            raise Doodle4DError(
                f"'{path.name}' is not a model file: use a .safetensors checkpoint or a diffusers folder."
            )
        if suffix in PICKLE_SUFFIXES and not allow_pickle:
            raise Doodle4DError(
                f"'{path.name}' is a pickle checkpoint, which can run code when loaded: convert it to "
                ".safetensors, or turn on allow_pickle if you trust where it came from."
            )
        return ModelSource("file", str(path), path)
    if REPO_ID.match(ref) and not ref.lower().endswith(SINGLE_FILE_SUFFIXES):
        return ModelSource("hub", ref, parts=tuple(parts))
    kind = "model file or folder" if files else f"{what} model folder"
    raise Doodle4DError(
        f"The {kind} '{ref}' does not exist: check the path, or use a hub id such as "
        + (default if not files else "owner/name")
        + "."
    )


def load_model(
    source: ModelSource,
    what: str,
    load: Callable[[ModelSource], T],
    *,
    allow_pickle: bool = False,
    folder_hint: str = "",
) -> T:
    """``load(source)`` with the libraries' errors as one sentence each: a gated or unreachable
    hub id, a hub repo without safetensors weights (when pickles are not allowed), a folder that
    does not load. A :class:`Doodle4DError` raised by ``load`` itself passes through."""
    if (
        source.kind == "hub"
        and _download_listener is not None
        and not hub_offline()
        and cached_snapshot(source.ref, source.parts) is None
    ):
        _download_listener(what, source.ref)
    try:
        return load(source)
    except Doodle4DError:
        raise
    except (OSError, ValueError, RuntimeError, KeyError, TypeError, json.JSONDecodeError) as err:
        if source.kind != "hub":
            raise Doodle4DError(
                f"The model {'folder' if source.kind == 'folder' else 'file'} '{source.ref}' could not "
                f"be loaded: it does not hold a {what} model that loads ({first_line(err)}): "
                + (
                    folder_hint
                    or "download it again, or turn on allow_pickle if it only has .bin "
                    "weights from a source you trust."
                )
            ) from err
        if _is_gated(err):
            raise Doodle4DError(
                f"{what} model '{source.ref}' is gated: accept its licence on huggingface.co and log in "
                "with `hf auth login`, or set the model to a local folder."
            ) from err
        if not allow_pickle and ".safetensors" in str(err):
            raise Doodle4DError(
                f"{what} model '{source.ref}' has no .safetensors weights ({first_line(err)}): turn on "
                "allow_pickle if you trust where it came from, or use a copy with .safetensors weights."
            ) from err
        raise Doodle4DError(
            f"{what} model '{source.ref}' could not be fetched (offline, not cached, or not a "
            f"diffusers repo?): download it with `hf download {source.ref}` or set the model to a "
            "local folder" + (" / .safetensors file." if what == "Stable Diffusion" else ".")
        ) from err


def on_download(listener: Callable[[str, str], None] | None) -> None:
    """Set (or clear, with None) who is told ``(what, hub id)`` before an uncached model is fetched."""
    global _download_listener
    _download_listener = listener


def hub_offline() -> bool:
    """Whether the hub client may not go online (``HF_HUB_OFFLINE``, read when it was imported)."""
    try:
        from huggingface_hub import constants
    except ImportError:
        return False
    return bool(constants.HF_HUB_OFFLINE)


def cached_snapshot(ref: str, parts: Sequence[str] = (), cache_dir: str | Path | None = None) -> Path | None:
    """The hub id's snapshot folder in the cache (``cache_dir``, default ``HF_HUB_CACHE``) when it
    holds weights and every one of ``parts``, each part's folder with its weights; else None.
    No network: this is how a loader knows, before ``from_pretrained``, that it is about to fetch.

    A folder whose ``config.json`` is there without weights is a download that stopped half way.
    """
    try:
        from huggingface_hub import snapshot_download
    except ImportError:
        return None
    try:
        folder = Path(snapshot_download(ref, local_files_only=True, cache_dir=cache_dir))
    except (OSError, ValueError):  # LocalEntryNotFoundError, an incomplete snapshot, a bad id
        return None
    if any(not (folder / part).exists() for part in parts):
        return None
    model_folders = {folder / Path(part).parent for part in parts if Path(part).name == "config.json"}
    for sub in model_folders or {folder}:
        if not any(p.suffix in (".safetensors", ".bin") for p in sub.rglob("*") if p.is_file()):
            return None
    return folder


def _is_gated(err: BaseException) -> bool:
    try:
        from huggingface_hub.utils import GatedRepoError
    except ImportError:
        return False
    return isinstance(err, GatedRepoError)


def pickled_only(folder: Path, subfolders: Sequence[str]) -> list[str]:
    """The ``subfolders`` of a diffusers folder whose weights are only pickles (``.bin``)."""
    return [
        name
        for name in subfolders
        if not list((folder / name).glob("*.safetensors")) and list((folder / name).glob("*.bin"))
    ]


def freeze(*modules: Any, device: Any) -> None:
    """Frozen inference copies on ``device``: no gradients to the weights, eval mode."""
    for module in modules:
        module.requires_grad_(False).eval().to(device)
