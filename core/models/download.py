"""Fetching models into the Hugging Face cache ahead of a job (the worker's ``download`` request).

A first Generate with a 5 GB model would otherwise sit in ``from_pretrained`` for many minutes
with nothing to show. *Download Models* fetches the panel's models here, with progress: model k
of n and, where the hub client reports them, bytes done of the total. Only the files the loaders
read are fetched (:func:`files_to_fetch`): a diffusers repo also holds single-file checkpoints,
fp16 copies and other frameworks' weights, several times the size of what loads. The cache is
the hub client's (``HF_HUB_CACHE``, which the add-on sets to the preferences' models folder).
A local folder or file is already there and is skipped. Standard library only at import.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path, PurePosixPath
from typing import Any

from ..config import toy_settings
from ..config.fields import shown
from ..config.limits import MAX_MODEL_REF_CHARS
from ..errors import Doodle4DError
from . import toy
from .loading import REPO_ID, cached_snapshot, first_line, hub_offline

WEIGHT_SUFFIXES = (".safetensors", ".bin", ".ckpt", ".pt", ".pth", ".onnx", ".msgpack", ".h5", ".pb", ".gguf")
LOADED_WEIGHTS = (".safetensors", ".bin")  # what from_pretrained reads, in order of preference
SMALL_SUFFIXES = (".json", ".txt", ".model")  # configs, tokenizer vocabularies and merges
REPORT_EVERY_S = 0.5

# Told of each step: (model, k, n, **fields): model k of n, and its status or bytes and files so far;
# the worker turns it into its ``progress`` message of stage ``download``.
Emit = Callable[..., None]


def files_to_fetch(names: Sequence[str]) -> list[str]:
    """The files of a hub repo (its ``/``-separated names) that ``from_pretrained`` reads.

    A diffusers pipeline repo (``model_index.json`` at the top) loads from its component folders:
    each one's small files and its weights; the top level's checkpoints are single files the
    loaders do not read. A model repo without ``model_index.json`` (a lone autoencoder) loads
    from its top level. Weights: the plain ``.safetensors`` (possibly sharded), else the plain
    ``.bin``; variants (``*.fp16.safetensors``, ``*.non_ema.bin``) are not what loads by default.
    """
    pipeline = "model_index.json" in names
    groups: dict[str, list[PurePosixPath]] = {}
    for name in names:
        path = PurePosixPath(name)
        folder = path.parts[0] if len(path.parts) > 1 else ""
        if pipeline and folder == "":
            continue
        groups.setdefault(folder, []).append(path)
    chosen = ["model_index.json"] if pipeline else []
    for paths in groups.values():
        chosen += [str(p) for p in paths if p.suffix in SMALL_SUFFIXES]
        plain = [p for p in paths if p.suffix in WEIGHT_SUFFIXES and "." not in p.stem]
        for suffix in LOADED_WEIGHTS:
            weights = [str(p) for p in plain if p.suffix == suffix]
            if weights:
                chosen += weights
                break
    return sorted(set(chosen))


def download_models(refs: Sequence[str], emit: Emit) -> list[dict[str, str]]:
    """Fetch each reference in turn, telling ``emit`` of each step; returns for each model its
    status (``local``, ``cached``, ``downloaded``) and its folder or file (the worker's
    ``downloaded`` message)."""
    results = []
    for k, ref in enumerate(refs, start=1):
        status, path = _fetch(str(ref).strip(), k, len(refs), emit)
        results.append({"model": ref, "status": status, "path": path})
    return results


def _fetch(ref: str, k: int, n: int, emit: Emit) -> tuple[str, str]:
    if not ref:
        raise Doodle4DError("A model to download is empty: set the image and video models in the panel.")
    if toy_settings.is_toy(ref):  # shipped with the extension: nothing to fetch
        emit(ref, k, n, status="local")
        return "local", str(toy.FOLDER)
    path = Path(ref).expanduser()
    try:
        exists = len(ref) <= MAX_MODEL_REF_CHARS and path.exists()
    except OSError:  # a name the system will not open (too long a component): not a local model
        exists = False
    if exists:
        emit(ref, k, n, status="local")
        return "local", str(path)
    if not REPO_ID.match(ref):
        raise Doodle4DError(
            f"The model {shown(ref)} is neither a local folder or file nor a hub id (owner/name): "
            "fix it in the panel."
        )
    if hub_offline():
        snapshot = cached_snapshot(ref)
        if snapshot is None:
            raise Doodle4DError(
                f"The model '{ref}' is not in the models folder and downloads are off (offline): allow "
                "online access in Blender's preferences (System > Network), or set the model to a "
                "local folder."
            )
        emit(ref, k, n, status="cached")
        return "cached", str(snapshot)
    return "downloaded", _from_hub(ref, k, n, emit)


def _from_hub(ref: str, k: int, n: int, emit: Emit) -> str:
    from huggingface_hub import HfApi, snapshot_download, try_to_load_from_cache

    try:
        info = HfApi().model_info(ref, files_metadata=True)
        sizes = {sibling.rfilename: sibling.size or 0 for sibling in info.siblings or ()}
        wanted = files_to_fetch(list(sizes))
        # Only what is not cached yet counts: files already there are never reported as fetched.
        missing = [
            name
            for name in wanted
            if not isinstance(try_to_load_from_cache(ref, name, revision=info.sha), str)
        ]
        reporter = _Reporter(ref, k, n, emit, sum(sizes[name] for name in missing))
        reporter.report(force=True)
        folder = snapshot_download(
            ref, revision=info.sha, allow_patterns=wanted, tqdm_class=reporter.bar_class()
        )
    except Doodle4DError:
        raise
    except Exception as err:  # network, auth or hub errors: one sentence, whichever library raised it
        raise Doodle4DError(_hub_failure(ref, err)) from err
    reporter.report(force=True, finished=True)
    return str(folder)


def _hub_failure(ref: str, err: BaseException) -> str:
    from huggingface_hub.utils import GatedRepoError, RepositoryNotFoundError

    if isinstance(err, GatedRepoError):
        return (
            f"The model '{ref}' is gated: accept its licence on huggingface.co and log in with "
            "`hf auth login`, then download it again."
        )
    if isinstance(err, RepositoryNotFoundError):
        return f"There is no model '{ref}' on the hub (or it is private): check the model id in the panel."
    return (
        f"The model '{ref}' could not be downloaded ({first_line(err)}): check the network connection and "
        "download again, it resumes where it stopped."
    )


class _Reporter:
    """Turns the hub client's progress bars into steps told to ``emit``, at most every
    ``REPORT_EVERY_S`` (the bars update from several download threads at once)."""

    def __init__(self, model: str, k: int, n: int, emit: Emit, bytes_total: int) -> None:
        self.model, self.k, self.n, self.emit = model, k, n, emit
        self.bytes_total = bytes_total
        self.bars: list[Any] = []
        self.lock = threading.Lock()
        self.last = 0.0

    def report(self, force: bool = False, finished: bool = False) -> None:
        with self.lock:
            now = time.monotonic()
            if not force and now - self.last < REPORT_EVERY_S:
                return
            self.last = now
            # Newer hub clients hand this class their byte bars (received and written: both
            # reach the file sizes); older ones only the bar that counts files.
            done = max((bar.n for bar in self.bars if bar.unit == "B"), default=0)
            files = [bar for bar in self.bars if bar.unit != "B"]
            fields: dict[str, Any] = {
                "bytes": self.bytes_total if finished else min(int(done), self.bytes_total),
                "bytes_total": self.bytes_total,
            }
            if files:
                fields["files"], fields["files_total"] = int(files[-1].n), int(files[-1].total or 0)
            self.emit(self.model, self.k, self.n, **fields)

    def bar_class(self) -> type:
        from tqdm.auto import tqdm

        reporter = self

        class _NullStream:
            def write(self, text: str) -> None:
                pass

            def flush(self) -> None:
                pass

        class ReportingBar(tqdm):
            """A silent tqdm whose every update becomes a progress event."""

            def __init__(self, *args: Any, **kwargs: Any) -> None:
                kwargs.pop("name", None)
                kwargs.update(file=_NullStream(), disable=False)
                super().__init__(*args, **kwargs)
                with reporter.lock:
                    reporter.bars.append(self)

            def update(self, n: float | None = 1) -> bool | None:
                shown = super().update(n)
                reporter.report()
                return shown

        return ReportingBar
