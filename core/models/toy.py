"""The toy priors' files: two small diffusion models trained on this product's own drawings
(``bench/train_toy.py``) ship with it in diffusers' folder layout under ``core/models/toy/``
(``image/``: Stable Diffusion's classes; ``video/``: ModelScope's). They know a closed world only
(``toy/toy.json``: ten objects seen from the five views, four motions), and they run in minutes on
a CPU with nothing to download: the offline demo, and the product's proof that the prompt decides
the sketch. What choosing them sets is :mod:`core.config.toy_settings`'. Standard library only.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ..config.toy_settings import KINDS, is_toy

FOLDER = Path(__file__).resolve().parent / "toy"


def folder(kind: str) -> Path:
    """The shipped folder of the ``image`` or ``video`` toy prior."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, not {kind!r}")
    return FOLDER / kind


def resolve(ref: str, kind: str) -> str:
    """``ref`` as the loader takes it: the shipped folder for ``toy``, else ``ref`` unchanged."""
    return str(folder(kind)) if is_toy(ref) else ref


def world() -> dict:
    """What the toy priors know (``toy.json``): objects, motions, views, sizes and training record."""
    return json.loads((FOLDER / "toy.json").read_text(encoding="utf-8"))


def announcement(models: dict[str, str], applied: list[tuple[str, Any]]) -> str:
    """The one line a run on the toy priors says: which priors, what they know, what they set."""
    kinds = [kind for kind in KINDS if is_toy(models.get(f"{kind}_model"))]
    try:
        known = world()
        objects = ", ".join(item["name"] for item in known["objects"])
        motions = ", ".join(item["name"] for item in known["motions"])
        knows = f"they know {objects}" + (f"; moving: {motions}" if "video" in kinds else "")
    except (OSError, ValueError, KeyError):
        knows = "their toy.json is missing"
    shown = [(name.rsplit(".", 1)[-1], value) for name, value in applied]
    settings = ", ".join(f'{n} "{v}"' if n.endswith("prompt") else f"{n} {v}" for n, v in shown) or "none"
    return (
        f"toy {' and '.join(kinds)} prior{'s' if len(kinds) > 1 else ''} (small models trained on this "
        f"product's own drawings, not Stable Diffusion or ModelScope): {knows}; set for them: {settings}"
    )
