"""Wall-clock laps of the product's own optimisation step, for the speed benchmarks.

``core.optim.stage1.run_stage1`` and ``core.optim.stage2.run_stage2`` take a ``hook`` told as each phase of an
iteration ends (``core.optim.loop.Hook``: ``render``, ``guidance``, ``backward``, ``step``).
:class:`StepLaps` is that hook; the benchmarks run the stages themselves and only split the phases
finer, by timing what the product calls anyway, never by calling anything of their own:

    motion          Stage II: from the iteration's start to the motion field's displacements
                    (``MotionField.displacement``, wrapped while :meth:`StepLaps.motion` is active)
    render          to the ``render`` phase: the rasterizer forward (Stage I: and the top-view coin;
                    Stage II: and p⁽⁰⁾ + Δp)
    encode          to the return of the guidance's ``encode_images`` / ``encode_frames`` (wrapped
                    on the instance): the VAE encoder forward
    unet            to the ``guidance`` phase: the timestep/noise draw and the CFG UNet call(s)
    vae_backward    to the gradient w.r.t. the rendered images (a tensor hook on them, registered
                    in the ``render`` phase): the SDS gradient back through the VAE encoder. It also
                    holds ``zero_grad`` and the small geometric (Stage I) / smoothness (Stage II)
                    loss, forward and backward: the loss is built after the guidance's, so autograd
                    takes its branch first
    render_backward Stage I: to the ``backward`` phase; Stage II: to the gradient w.r.t. the
                    displacements (a tensor hook on them): back through the rasterizer
    motion_backward Stage II: to the ``backward`` phase: back through the motion field
    step            to the ``step`` phase: Adam

An iteration starts when the loop checks its cancel token (:attr:`StepLaps.cancel`, which never
cancels; ``core.optim.loop.optimise`` checks it once as each iteration begins), so the stage's set-up
before the first iteration and what runs after Adam (re-seeding, progress) stay out of the laps.
On CUDA every lap synchronizes the device first.
"""

from __future__ import annotations

import argparse
import functools
import statistics
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import torch

from doodle4d.core.config.requests import Stage2Settings
from doodle4d.core.config.settings import Stage1Settings
from doodle4d.core.optim.loop import CancelToken
from doodle4d.core.optim.stage1 import run_stage1
from doodle4d.core.optim.stage2 import MotionField, run_stage2

ENCODERS = ("encode_images", "encode_frames")
OWN = ("motion", "render", "render_backward", "motion_backward", "step")  # the project's own code

# The tiny model runs with the CPU knobs off and in fp32, as when these figures were first taken:
# bf16, channels-last, slicing and checkpointing pay off at real size (bench/stage_speed.py), but
# on a model this small they only add overhead and would hide the share of the project's own code.
PLAIN = dict(dtype="fp32", channels_last=False, enable_vae_slicing=False, gradient_checkpointing=False)


def speed_parser(doc: str, model_help: str, iterations: int, warmup: int) -> argparse.ArgumentParser:
    """The options both speed benchmarks take: the model (default: the tiny test model), how many
    iterations to time after how many warm-up ones, and the device; each adds its own."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--model", default="", help=model_help)
    parser.add_argument("--iterations", type=int, default=iterations)
    parser.add_argument("--warmup", type=int, default=warmup)
    parser.add_argument("--device", default="cpu")
    return parser


class IterationStart(CancelToken):
    """A cancel token that never cancels: reading it (the loop does, as each iteration begins)
    calls ``begin``."""

    def __init__(self, begin: Callable[[], None]) -> None:
        super().__init__()
        self._begin = begin

    @property
    def cancelled(self) -> bool:
        self._begin()
        return False


class StepLaps:
    """The ``hook`` (and ``cancel``) of one ``run_stage1`` / ``run_stage2`` call: ``iterations``
    gets one dict per iteration, piece → seconds (in the order they ran) and ``total``, their sum.

    ``on_lap(name)`` is told as each piece ends, ``on_iteration(done, spans)`` as each iteration
    ends. The guidance's ``encode_images`` / ``encode_frames`` is wrapped on the instance (for
    good: a bench builds its guidance for one run).
    """

    def __init__(
        self,
        guidance: Any,
        device: torch.device | str,
        *,
        on_lap: Callable[[str], None] | None = None,
        on_iteration: Callable[[int, dict[str, float]], None] | None = None,
    ) -> None:
        self.device = torch.device(device)
        self.iterations: list[dict[str, float]] = []
        self.on_lap, self.on_iteration = on_lap, on_iteration
        self.cancel = IterationStart(self.begin)
        self._spans: dict[str, float] | None = None  # None between iterations
        self._last = 0.0
        self._backward = "render_backward"  # what the backward phase ends: motion_backward in Stage II
        for name in ENCODERS:
            if hasattr(guidance, name):
                setattr(guidance, name, self._timed(getattr(guidance, name), "encode"))

    def now(self) -> float:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        return time.perf_counter()

    def begin(self) -> None:
        self._spans = {}
        self._last = self.now()

    def lap(self, name: str) -> None:
        """The time since the last lap, added to ``name``; nothing outside an iteration."""
        if self._spans is None:
            return
        now = self.now()
        self._spans[name] = self._spans.get(name, 0.0) + now - self._last
        self._last = now
        if self.on_lap is not None:
            self.on_lap(name)

    def __call__(self, phase: str, tensor: torch.Tensor | None) -> None:
        if phase == "render":
            self.lap("render")
            if tensor is not None and tensor.requires_grad:
                tensor.register_hook(self._marker("vae_backward"))  # fires once ∂L/∂images is ready
        elif phase == "guidance":
            self.lap("unet")
        elif phase == "backward":
            self.lap(self._backward)
        elif phase == "step":
            self.lap("step")
            spans, self._spans = self._spans, None
            if spans is not None:
                spans["total"] = sum(spans.values())
                self.iterations.append(spans)
                if self.on_iteration is not None:
                    self.on_iteration(len(self.iterations), spans)
        else:  # a phase this bench does not know yet: its own piece
            self.lap(phase)

    def _marker(self, name: str) -> Callable[[torch.Tensor], None]:
        def hook(grad: torch.Tensor) -> None:  # returns None: the gradient passes unchanged
            self.lap(name)

        return hook

    def _timed(self, method: Callable[..., Any], name: str) -> Callable[..., Any]:
        @functools.wraps(method)
        def timed(*args: Any, **kwargs: Any) -> Any:
            out = method(*args, **kwargs)
            self.lap(name)
            return out

        return timed

    @contextmanager
    def motion(self) -> Iterator[StepLaps]:
        """Stage II: while active, ``MotionField.displacement`` ends the ``motion`` lap and marks
        (a tensor hook on its output) where ``render_backward`` ends and ``motion_backward``
        begins. Only calls inside an iteration that build a graph are timed (not the final frames
        ``run_stage2`` takes under ``no_grad``)."""
        original = MotionField.displacement
        laps = self

        @functools.wraps(original)
        def displacement(field: MotionField, *args: Any, **kwargs: Any) -> torch.Tensor:
            out = original(field, *args, **kwargs)
            if laps._spans is not None and out.requires_grad:
                laps.lap("motion")
                out.register_hook(laps._marker("render_backward"))
            return out

        MotionField.displacement = displacement  # type: ignore[method-assign]
        self._backward = "motion_backward"
        try:
            yield self
        finally:
            MotionField.displacement = original  # type: ignore[method-assign]
            self._backward = "render_backward"


def time_stage1(
    guidance: Any, settings: Stage1Settings, *, device: torch.device | str, **laps_options: Any
) -> list[dict[str, float]]:
    """``run_stage1(guidance, settings)`` with :class:`StepLaps`: the laps of every iteration."""
    laps = StepLaps(guidance, device, **laps_options)
    run_stage1(guidance, settings, device=device, hook=laps, cancel=laps.cancel)
    assert len(laps.iterations) == settings.iterations, "an iteration went untimed"
    return laps.iterations


def time_stage2(
    guidance: Any,
    control_points: np.ndarray | torch.Tensor,
    settings: Stage2Settings,
    *,
    device: torch.device | str,
    **laps_options: Any,
) -> list[dict[str, float]]:
    """``run_stage2(guidance, control_points, settings)`` with :class:`StepLaps`."""
    laps = StepLaps(guidance, device, **laps_options)
    with laps.motion():
        run_stage2(guidance, control_points, settings, device=device, hook=laps, cancel=laps.cancel)
    assert len(laps.iterations) == settings.iterations, "an iteration went untimed"
    return laps.iterations


def medians(runs: list[dict[str, float]]) -> dict[str, float]:
    """Each piece's median over ``runs`` (the pieces in the order they first ran)."""
    names = list(dict.fromkeys(name for run in runs for name in run))
    return {name: statistics.median(run.get(name, 0.0) for run in runs) for name in names}


def own_seconds(median: dict[str, float]) -> float:
    """The project's own code in ``median``: motion, render, the backwards through them, Adam."""
    return sum(median.get(name, 0.0) for name in OWN)
