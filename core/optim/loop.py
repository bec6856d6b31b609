"""The optimisation loop both stages share, and what it offers whoever drives it: progress,
cancellation, checkpoints.

Stage I and Stage II take a ``progress`` callback and a :class:`CancelToken`; the worker process
turns each :class:`ProgressReport` into a JSON line, the Blender add-on into a progress bar and a live
preview, the batch CLI into a tqdm bar. A checkpoint holds everything the loop needs to go on
(parameters, optimizer state, random generator state, iteration), so a resumed run ends bit for bit
where an uninterrupted one would.
"""

from __future__ import annotations

import math
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..config.stages import stage_label
from ..errors import Doodle4DError
from ..files import atomic_path


@dataclass
class ProgressReport:
    """One progress report. ``control_points`` ((N, 4, 3), or (K, N, 4, 3) frames in Stage II) is
    set every ``preview_every`` iterations and on the last one, for a live preview; Stage I from a
    mesh's lines also shows them at iteration 0, ``lines_cached`` saying whether their extraction
    was skipped (:mod:`core.mesh.cache`)."""

    stage: str
    iteration: int
    total: int
    loss: float
    terms: dict[str, float] = field(default_factory=dict)
    control_points: np.ndarray | None = None
    lines_cached: bool | None = None


ProgressCallback = Callable[[ProgressReport], None]


class CancelToken:
    """Cooperative cancellation: set from any thread, checked by the loop once per iteration."""

    def __init__(self) -> None:
        self._event = threading.Event()

    def cancel(self) -> None:
        self._event.set()

    @property
    def cancelled(self) -> bool:
        return self._event.is_set()


def save_checkpoint(path: str | os.PathLike[str], state: dict[str, Any]) -> None:
    """Write a checkpoint atomically (temporary file + rename). Only tensors, numbers, strings,
    lists and dicts, so it loads back with ``weights_only=True`` and runs no code."""
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def load_checkpoint(path: str | os.PathLike[str], stage: str) -> dict[str, Any]:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError as exc:
        raise Doodle4DError(f"There is no checkpoint at {path}.") from exc
    except Exception as exc:  # a truncated or foreign file: torch raises many kinds
        raise Doodle4DError(
            f"The checkpoint {path} cannot be read ({exc}); delete it to start over."
        ) from exc
    if not isinstance(state, dict) or state.get("stage") != stage:
        raise Doodle4DError(f"The checkpoint {path} is not a {stage} checkpoint; delete it to start over.")
    return state


def restore_run(
    path: str | os.PathLike[str] | None,
    stage: str,
    seed: int,
    fingerprint: tuple[int, ...],
    optimizer: torch.optim.Optimizer,
    generator: torch.Generator,
) -> dict[str, Any] | None:
    """Load a run's checkpoint if there is one: restore the optimizer and the generator and return
    the state (with its ``iteration`` and the stage's own entries), or None to start afresh.
    ``fingerprint`` (e.g. the sketch's shape) and ``seed`` must match the run that saved it."""
    if path is None or not Path(path).exists():
        return None
    state = load_checkpoint(path, stage)
    if state.get("seed") != seed or tuple(state.get("fingerprint", ())) != tuple(fingerprint):
        raise Doodle4DError(
            f"The checkpoint {path} belongs to another run (sketch or seed differ); "
            "delete it or pick another output folder."
        )
    optimizer.load_state_dict(state["optimizer"])
    generator.set_state(state["generator"])
    return state


def store_run(
    path: str | os.PathLike[str] | None,
    stage: str,
    iteration: int,
    seed: int,
    fingerprint: tuple[int, ...],
    optimizer: torch.optim.Optimizer,
    generator: torch.Generator,
    **payload: Any,
) -> None:
    """Save what :func:`restore_run` needs, plus the stage's own ``payload`` (its parameters)."""
    if path is None:
        return
    save_checkpoint(
        path,
        {
            "stage": str(stage),  # a plain string: the checkpoint holds no class to load
            "iteration": iteration,
            "seed": seed,
            "fingerprint": list(fingerprint),
            "optimizer": optimizer.state_dict(),
            "generator": generator.get_state(),
            **payload,
        },
    )


Hook = Callable[[str, "torch.Tensor | None"], None]
"""Told of each phase of an iteration as it ends: ``("render", images)``, ``("guidance", loss)``,
``("backward", None)``, ``("step", None)``; the benchmarks time the real step with it."""


@dataclass
class StepOutput:
    """What a stage's step gives the loop: the loss to minimise, its terms for the progress
    report, and the live preview's control points (called only when a preview is due)."""

    loss: torch.Tensor
    terms: dict[str, float]
    preview: Callable[[], np.ndarray]


@dataclass
class Run:
    """One optimisation as :func:`optimise` drives it. ``step(iteration, hook)`` builds the loss;
    ``after_step`` runs after Adam's step (re-seeding); ``stop(done, history)`` ends the run early
    (a plateau, not a cancel) when it returns True; ``state()``/``load(state)`` are the
    stage's own checkpoint entries (its parameters); ``fingerprint`` and the seed ``generator``
    was seeded with (``initial_seed()``) identify the run a checkpoint belongs to."""

    stage: str
    total: int
    step: Callable[[int, Hook | None], StepOutput]
    optimizer: torch.optim.Optimizer
    generator: torch.Generator
    fingerprint: tuple[int, ...]
    state: Callable[[], dict[str, Any]]
    load: Callable[[dict[str, Any]], None]
    after_step: Callable[[int], None] | None = None
    stop: Callable[[int, dict[str, list[float | None]]], bool] | None = None
    preview_every: int = 10
    checkpoint_every: int = 100
    diverged: str = "lower its guidance scale or its learning rate"  # what to do when the loss is not finite


@dataclass
class Outcome:
    """``history``: the loss and each of its terms at every iteration done (resumed runs
    included), e.g. ``{"loss": [...], "sds": [...], "geometric": [...]}``."""

    iterations_done: int
    cancelled: bool
    last_loss: float
    history: dict[str, list[float | None]] = field(default_factory=dict)


def record(history: dict[str, list[float | None]], iteration: int, values: dict[str, float]) -> None:
    """Append one iteration's values, six significant digits, None where not finite; a term that
    appears late is padded with None for the iterations before it."""
    for name, value in values.items():
        column = history.setdefault(name, [])
        column.extend([None] * (iteration - len(column)))
        number = float(value)
        column.append(float(f"{number:.6g}") if math.isfinite(number) else None)


def check_finite(run: Run, iteration: int, loss: torch.Tensor) -> None:
    """Stop a run whose loss is no longer a number before Adam's step turns every parameter into
    NaN (which the document then refuses, naming its control points, not the cause)."""
    value = float(loss.detach())
    if not math.isfinite(value):
        raise Doodle4DError(
            f"{stage_label(run.stage)}'s loss became {value} at iteration {iteration + 1}: {run.diverged}."
        )


def optimise(
    run: Run,
    *,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
    checkpoint: str | os.PathLike[str] | None = None,
    hook: Hook | None = None,
) -> Outcome:
    """The loop both stages share: resume from ``checkpoint`` if one is there, then per
    iteration check ``cancel``, take the step, back-propagate, step Adam, report ``progress``
    and save a checkpoint every ``checkpoint_every`` iterations, until ``total`` or until
    ``run.stop`` says the run is done. On cancel the state is saved
    (so the run can go on later, bit-identical to an uninterrupted one); once done the
    checkpoint is removed."""
    seed = run.generator.initial_seed()  # read before a checkpoint's generator state is restored
    state = restore_run(checkpoint, run.stage, seed, run.fingerprint, run.optimizer, run.generator)
    first = 0
    history: dict[str, list[float | None]] = {}
    if state is not None:
        run.load(state)
        first = int(state["iteration"])
        history = {name: list(values)[:first] for name, values in state.get("history", {}).items()}

    def save(iteration: int) -> None:
        store_run(
            checkpoint, run.stage, iteration, seed, run.fingerprint, run.optimizer, run.generator,
            history=history, **run.state(),
        )  # fmt: skip

    last_loss, done = float("nan"), first
    for iteration in range(first, run.total):
        if cancel is not None and cancel.cancelled:
            save(iteration)
            return Outcome(iteration, True, last_loss, history)
        out = run.step(iteration, hook)
        check_finite(run, iteration, out.loss)
        run.optimizer.zero_grad(set_to_none=True)
        out.loss.backward()
        if hook is not None:
            hook("backward", None)
        run.optimizer.step()
        if hook is not None:
            hook("step", None)
        if run.after_step is not None:
            run.after_step(iteration)
        last_loss = float(out.loss.detach())
        record(history, iteration, {"loss": last_loss, **out.terms})
        done = iteration + 1
        finished = done == run.total or (run.stop is not None and run.stop(done, history))
        if progress is not None:
            preview = done % run.preview_every == 0 or finished
            progress(
                ProgressReport(
                    stage=run.stage,
                    iteration=done,
                    total=run.total,
                    loss=last_loss,
                    terms=out.terms,
                    control_points=out.preview() if preview else None,
                )
            )
        if finished:
            break
        if done % run.checkpoint_every == 0:
            save(done)
    if checkpoint is not None:
        Path(checkpoint).unlink(missing_ok=True)
    return Outcome(done, False, last_loss, history)
