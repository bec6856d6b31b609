"""A batch never writes over one of its own inputs.

Every prompt's result replaces its folder ``OUT/<folder>/`` whole (a fresh partial folder renamed
into place), and the batch writes ``OUT/summary.json`` and ``OUT/errors.log``. An input file (the
``--init`` sketch, the ``--document``, the ``--mesh``, the ``--prompts-file``) or a local model
(a folder or file given as ``--image-model``, ``--video-model``, ``--tiny-encoder-model``) that
lies where the batch writes would be destroyed by the very run that reads it, and an ``--out``
that is a model folder or lies inside one would write into the model; each is refused in one line
before anything runs, with what to do instead. Links are followed to the file itself: a link inside
OUT to a file elsewhere is harmless, a link elsewhere to a file inside OUT is not.

Standard library only.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path

WRITTEN_AT_TOP = ("summary.json", "errors.log")


def overwritten_input(inputs: Mapping[str, Path | None], out: Path, folders: Iterable[str]) -> str | None:
    """The one-line refusal when an input lies in a place the batch writes (a prompt's folder it
    may replace, or one of the files it writes at OUT's top), else None. ``inputs``: flag name
    (``init``, ``document``, ``mesh``, ``prompts-file``) → path; ``folders``: the prompts' folder
    names in OUT."""
    out = out.resolve()
    folders = list(folders)
    for flag, path in inputs.items():
        if path is None:
            continue
        real = Path(path).resolve()
        if not real.is_relative_to(out):
            continue
        parts = real.relative_to(out).parts
        if not parts:
            continue
        if parts[0] in folders or parts[0].startswith("."):
            return (
                f"--{flag} {path} lies inside {out / parts[0]}, which this batch replaces with a new "
                f"result: copy it out of {out} first, or choose another --out."
            )
        if len(parts) == 1 and parts[0] in WRITTEN_AT_TOP:
            return f"--{flag} {path} is the {parts[0]} this batch writes: copy it elsewhere first."
    return None


def overwritten_model(models: Mapping[str, str], out: Path, folders: Iterable[str]) -> str | None:
    """The one-line refusal when ``out`` is, or lies inside, a local model (``models``: flag name →
    model reference; hub ids are not paths and pass), or a local model lies where the batch writes
    (:func:`overwritten_input`), else None."""
    local = {
        flag: Path(ref).expanduser()
        for flag, ref in models.items()
        if ref and Path(ref).expanduser().exists()
    }
    real_out = out.resolve()
    for flag, path in local.items():
        model = path.resolve()
        if real_out == model or real_out.is_relative_to(model):
            where = "is" if real_out == model else "lies inside"
            return (
                f"--out {out} {where} the --{flag} model {path}, which the batch would write into: "
                "choose an --out outside the model's folder."
            )
    return overwritten_input(local, out, folders)
