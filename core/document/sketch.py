"""The sketch document: what Stage I and II produce and what Blender, the batch CLI and exports read.

A sketch is N cubic Bézier strokes, 4 control points each, in Blender world coordinates (Z up,
metres). An animated sketch also holds ``frames``: the absolute control points of every frame.
The JSON form is the interchange format between the worker process and the add-on, and the file
that ``sketch.json`` and ``doodle4d.export_sketch`` write.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..config.fields import printable, shown
from ..config.limits import MAX_COORDINATE, MAX_FPS, MAX_ITERATIONS, MAX_SEED, MIN_FPS
from ..errors import Doodle4DError
from ..files import MAX_JSON_BYTES, parse_json, write_atomic

FORMAT = "doodle4d.sketch"
VERSION = 1

# The largest document read: beyond these a file is not a sketch anyone drew, and building it in
# Blender or rendering its previews would run for hours. Coordinates are metres (or the mesh's
# units): a thousand kilometres is not a sketch either, and larger values overflow the cameras.
MAX_DOCUMENT_STROKES = 100_000
MAX_DOCUMENT_FRAMES = 10_000
MAX_FRAME_STROKES = 5_000_000  # frames × strokes: 480 MB of control points
# A loss history: per stage at most this many terms, each one value per iteration of a run.
MAX_HISTORY_STAGES, MAX_HISTORY_TERMS = 8, 64


@dataclass
class SketchDocument:
    """A 3D sketch, optionally animated.

    ``control_points``: (N, 4, 3) float, the static strokes.
    ``frames``: (K, N, 4, 3) float absolute control points per frame, or None when not animated.
    ``settings``: the settings the sketch was made with (JSON-serialisable), for reproducibility.
    ``history``: per stage (``"stage1"``, ``"stage2"``), the loss and each of its terms at every
    iteration (numbers, null where not finite), for convergence curves
    (``core.document.exports.write_loss_plot``).
    ``pinned``: indices of the frames an animator set (their ``frames`` are kept as they are when
    the sketch is animated again; :func:`core.optim.stage2.run_stage2` ``pins``).
    """

    control_points: np.ndarray
    frames: np.ndarray | None = None
    fps: float = 24.0
    prompt: str = ""
    motion_prompt: str = ""
    seed: int | None = None
    settings: dict[str, Any] = field(default_factory=dict)
    history: dict[str, dict[str, list[float | None]]] = field(default_factory=dict)
    pinned: list[int] = field(default_factory=list)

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
            if self.frames.shape[0] * self.frames.shape[1] > MAX_FRAME_STROKES:
                raise Doodle4DError(
                    f"The sketch has {self.frames.shape[0]:,} frames of {self.frames.shape[1]:,} strokes; "
                    f"at most {MAX_FRAME_STROKES:,} strokes in all frames together are read."
                )
        fps = self.fps
        if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not MIN_FPS <= fps <= MAX_FPS:
            raise Doodle4DError(
                f"The sketch's fps must be a number from {MIN_FPS:g} to {MAX_FPS:g}, not {fps!r}."
            )
        self.fps = float(fps)
        if not isinstance(self.prompt, str) or not isinstance(self.motion_prompt, str):
            raise Doodle4DError("The sketch's prompt and motion_prompt must be text.")
        # What SVG, USD, glTF and Blender names cannot hold (a NUL, an ESC, a lone surrogate).
        self.prompt, self.motion_prompt = printable(self.prompt), printable(self.motion_prompt)
        seed = self.seed
        if seed is not None and (
            isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED
        ):
            raise Doodle4DError(
                f"The sketch's seed must be null or an integer from 0 to {MAX_SEED}, not {shown(seed)}."
            )
        _check_settings(self.settings)
        self.pinned = _check_pinned(self.pinned, self.num_frames)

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
            "pinned": self.pinned,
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
        seed = data.get("seed")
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
            pinned=data.get("pinned") or [],
        )

    def to_json(self) -> str:
        import json

        return json.dumps(self.to_dict(), allow_nan=False)

    @classmethod
    def from_json(cls, text: str | bytes) -> SketchDocument:
        return cls.from_dict(parse_json(text, "This sketch"))

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the document as JSON; atomically, so a crash never leaves a half-written file."""
        return write_atomic(path, self.to_json())

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> SketchDocument:
        path = Path(path)
        try:
            size = path.stat().st_size
            if size > MAX_JSON_BYTES:
                raise Doodle4DError(
                    f"The sketch file {path} is {size:,} bytes; at most {MAX_JSON_BYTES:,} are read."
                )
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
    if len(history) > MAX_HISTORY_STAGES:
        raise Doodle4DError(
            f"The sketch's 'history' has {len(history):,} stages; at most {MAX_HISTORY_STAGES} are read."
        )
    for stage, terms in history.items():
        if not isinstance(stage, str) or not isinstance(terms, dict):
            raise Doodle4DError(problem)
        if len(terms) > MAX_HISTORY_TERMS:
            raise Doodle4DError(
                f"The sketch's 'history' of {shown(stage)} has {len(terms):,} terms; at most "
                f"{MAX_HISTORY_TERMS} are read."
            )
        checked[stage] = {}
        for name, values in terms.items():
            if not isinstance(name, str) or not isinstance(values, list):
                raise Doodle4DError(problem)
            if len(values) > MAX_ITERATIONS:
                raise Doodle4DError(
                    f"The sketch's 'history' of {shown(stage)} holds {len(values):,} values of "
                    f"{shown(name)}; at most {MAX_ITERATIONS:,} (one an iteration) are read: remove "
                    "'history' from the file."
                )
            for value in values:
                if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))):
                    raise Doodle4DError(problem)
            checked[stage][name] = [None if v is None or not math.isfinite(v) else float(v) for v in values]
    return checked


def _check_pinned(pinned: Any, frames: int) -> list[int]:
    """Distinct frame indices, sorted, each one of the document's frames."""
    if not isinstance(pinned, list) or any(isinstance(k, bool) or not isinstance(k, int) for k in pinned):
        raise Doodle4DError("The sketch's 'pinned' must be a list of frame numbers (0 for the first frame).")
    bad = [k for k in pinned if not 0 <= k < frames]
    if bad:
        raise Doodle4DError(
            f"The sketch pins frame {bad[0]}, but it has {frames} frames (numbered from 0)."
            if frames
            else "The sketch pins frames but has no motion: pins need frames."
        )
    return sorted(set(pinned))


def _check_settings(settings: Any) -> None:
    """The parts of a document's settings that previews, exports and Blender read (Stage I's and
    Stage II's camera and strokes, a mesh sketch's frame), checked as a request's are: the field
    that is wrong is named. Keys this version does not read are kept as they are."""
    from ..config.fields import from_dict, known_fields
    from ..config.requests import Stage2Settings
    from ..config.settings import Stage1Settings

    if not isinstance(settings, dict):
        raise Doodle4DError(f"The sketch's settings must be an object, not {type(settings).__name__}.")
    motion = settings.get("motion")
    if motion is not None and not isinstance(motion, dict):
        raise Doodle4DError("The sketch's settings.motion must be an object.")
    for node, cls, where in (
        (settings.get("stage1"), Stage1Settings, "The sketch's settings.stage1"),
        ((motion or {}).get("stage2"), Stage2Settings, "The sketch's settings.motion.stage2"),
    ):
        if node is None:
            continue
        if not isinstance(node, dict):
            raise Doodle4DError(f"{where} must be an object.")
        try:
            from_dict(cls, known_fields(cls, node), where.removeprefix("The sketch's settings.")).validate()
        except Doodle4DError as exc:
            message = str(exc)
            raise Doodle4DError(f"In the sketch's settings, {message[0].lower()}{message[1:]}") from exc
    frame = settings.get("mesh_frame")
    if frame is not None:
        center = frame.get("center") if isinstance(frame, dict) else None
        scale = frame.get("scale") if isinstance(frame, dict) else None
        numbers = [scale, *center] if isinstance(center, list) and len(center) == 3 else []
        if not numbers or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in numbers):
            raise Doodle4DError(
                "The sketch's settings.mesh_frame must be {center: [x, y, z], scale: number}."
            )
        if (
            not (0 < scale <= MAX_COORDINATE and 1 / scale <= MAX_COORDINATE)
            or max(map(abs, center)) > MAX_COORDINATE
        ):
            raise Doodle4DError(
                f"The sketch's settings.mesh_frame needs a scale between {1 / MAX_COORDINATE:g} and "
                f"{MAX_COORDINATE:g} and a center within {MAX_COORDINATE:g} of the origin."
            )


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
    counts = [(array.shape[-3], MAX_DOCUMENT_STROKES, "strokes")] + (
        [(array.shape[0], MAX_DOCUMENT_FRAMES, "frames")] if ndim == 4 else []
    )
    for count, most, what in counts:
        if count > most:
            raise Doodle4DError(
                f"The sketch's {name!r} holds {count:,} {what}; at most {most:,} {what} are read."
            )
    if not np.isfinite(array).all():
        raise Doodle4DError(f"The sketch's {name!r} contains NaN or infinite values.")
    if np.abs(array).max() > MAX_COORDINATE:
        raise Doodle4DError(
            f"The sketch's {name!r} reach {np.abs(array).max():.3g} from the origin; at most "
            f"{MAX_COORDINATE:g} (metres, or the mesh's units) are read."
        )
    return array
