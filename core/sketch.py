"""The sketch document: what Stage I and II produce and what Blender, the batch CLI and exports read.

A sketch is N cubic Bézier strokes, 4 control points each, in Blender world coordinates (Z up,
metres). An animated sketch also holds ``frames``: the absolute control points of every frame.
The JSON form is the interchange format between the worker process and the add-on, and the file
that ``sketch.json`` and ``doodle4d.export_sketch`` write.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import Doodle4DError
from .files import write_atomic

FORMAT = "doodle4d.sketch"
VERSION = 1


@dataclass
class SketchDocument:
    """A 3D sketch, optionally animated.

    ``control_points``: (N, 4, 3) float, the static strokes.
    ``frames``: (K, N, 4, 3) float absolute control points per frame, or None when not animated.
    ``settings``: the settings the sketch was made with (JSON-serialisable), for reproducibility.
    ``history``: per stage (``"stage1"``, ``"stage2"``), the loss and each of its terms at every
    iteration (numbers, null where not finite), for convergence curves (``core.exports.write_loss_plot``).
    """

    control_points: np.ndarray
    frames: np.ndarray | None = None
    fps: float = 24.0
    prompt: str = ""
    motion_prompt: str = ""
    seed: int | None = None
    settings: dict[str, Any] = field(default_factory=dict)
    history: dict[str, dict[str, list[float | None]]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.history = _check_history(self.history)
        self.control_points = _check_points(self.control_points, 3, "control_points")
        if self.frames is not None:
            self.frames = _check_points(self.frames, 4, "frames")
            if self.frames.shape[1:] != self.control_points.shape:
                raise Doodle4DError(
                    f"The sketch's frames have shape {self.frames.shape} but its control points "
                    f"{self.control_points.shape}: every frame must hold the same strokes."
                )
        if not (isinstance(self.fps, (int, float)) and math.isfinite(self.fps) and self.fps > 0):
            raise Doodle4DError(f"The sketch's fps must be a positive number, not {self.fps!r}.")
        self.fps = float(self.fps)

    @property
    def num_strokes(self) -> int:
        return int(self.control_points.shape[0])

    @property
    def num_frames(self) -> int:
        return 0 if self.frames is None else int(self.frames.shape[0])

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "version": VERSION,
            "prompt": self.prompt,
            "motion_prompt": self.motion_prompt,
            "seed": self.seed,
            "fps": self.fps,
            "control_points": self.control_points.tolist(),
            "frames": None if self.frames is None else self.frames.tolist(),
            "settings": self.settings,
            "history": self.history,
        }

    @classmethod
    def from_dict(cls, data: Any) -> SketchDocument:
        if not isinstance(data, dict):
            raise Doodle4DError("This is not a 4-Doodle sketch: the JSON top level is not an object.")
        if data.get("format") != FORMAT:
            raise Doodle4DError(
                f"This is not a 4-Doodle sketch: its format is {data.get('format')!r}, expected {FORMAT!r}."
            )
        version = data.get("version")
        if not isinstance(version, int) or isinstance(version, bool):
            raise Doodle4DError("This sketch has no integer 'version'; it was not written by 4-Doodle.")
        if version > VERSION or version < 1:
            raise Doodle4DError(
                f"This sketch has version {version}, but this 4-Doodle reads versions 1 to {VERSION}; "
                "update the extension to open it."
            )
        if "control_points" not in data:
            raise Doodle4DError("This sketch has no 'control_points'.")
        for key, kind in (("prompt", str), ("motion_prompt", str), ("settings", dict)):
            if key in data and not isinstance(data[key], kind):
                raise Doodle4DError(f"The sketch's {key!r} must be a {kind.__name__}.")
        seed = data.get("seed")
        if seed is not None and (not isinstance(seed, int) or isinstance(seed, bool)):
            raise Doodle4DError(f"The sketch's seed must be an integer or null, not {seed!r}.")
        frames = data.get("frames")
        return cls(
            control_points=_as_array(data["control_points"], "control_points"),
            frames=None if frames is None else _as_array(frames, "frames"),
            fps=data.get("fps", 24.0),
            prompt=data.get("prompt", ""),
            motion_prompt=data.get("motion_prompt", ""),
            seed=seed,
            settings=data.get("settings", {}),
            history=data.get("history") or {},
        )

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), allow_nan=False)

    @classmethod
    def from_json(cls, text: str) -> SketchDocument:
        try:
            data = json.loads(text, parse_constant=_reject_constant)
        except json.JSONDecodeError as exc:
            raise Doodle4DError(f"This is not a 4-Doodle sketch: not valid JSON ({exc.msg}).") from exc
        return cls.from_dict(data)

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the document as JSON; atomically, so a crash never leaves a half-written file."""
        path = Path(path)
        return write_atomic(path, self.to_json())

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> SketchDocument:
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError as exc:
            raise Doodle4DError(f"There is no sketch file at {path}.") from exc
        except (OSError, UnicodeDecodeError) as exc:
            raise Doodle4DError(f"The sketch file {path} cannot be read: {exc}.") from exc
        return cls.from_json(text)


def _check_history(history: Any) -> dict[str, dict[str, list[float | None]]]:
    """{stage: {term: [number or None, ...]}}, refused in one sentence otherwise."""
    problem = "The sketch's 'history' must map each stage to {term: [numbers]}."
    if not isinstance(history, dict):
        raise Doodle4DError(problem)
    checked = {}
    for stage, terms in history.items():
        if not isinstance(stage, str) or not isinstance(terms, dict):
            raise Doodle4DError(problem)
        checked[stage] = {}
        for name, values in terms.items():
            if not isinstance(name, str) or not isinstance(values, list):
                raise Doodle4DError(problem)
            for value in values:
                if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))):
                    raise Doodle4DError(problem)
            checked[stage][name] = [
                None if v is None or not math.isfinite(v) else float(v) for v in values
            ]
    return checked


def _reject_constant(name: str) -> None:
    raise Doodle4DError(f"This sketch contains {name}; control points must be finite numbers.")


def _as_array(value: Any, name: str) -> np.ndarray:
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise Doodle4DError(f"The sketch's {name!r} is not a regular array of numbers ({exc}).") from exc


def _check_points(value: Any, ndim: int, name: str) -> np.ndarray:
    array = _as_array(value, name)
    expected = "(N, 4, 3)" if ndim == 3 else "(K, N, 4, 3)"
    if array.ndim != ndim or array.shape[-2:] != (4, 3) or array.shape[0] == 0:
        raise Doodle4DError(
            f"The sketch's {name!r} has shape {array.shape}; expected {expected} with at least one "
            "stroke (4 control points of x, y, z each)."
        )
    if ndim == 4 and array.shape[1] == 0:
        raise Doodle4DError(f"The sketch's {name!r} holds no strokes.")
    if not np.isfinite(array).all():
        raise Doodle4DError(f"The sketch's {name!r} contains NaN or infinite values.")
    return array
