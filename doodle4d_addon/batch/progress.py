"""The batch's progress on stderr: tqdm bars where tqdm is installed, else (a stock Blender's
Python) a line at every tenth of a stage. Like the estimate, these are not ``doodle4d.batch:`` lines
(those report what happened)."""

from __future__ import annotations

import sys
from typing import Any

from ..core.config.estimate import RateTracker, format_duration  # standard library only
from ..core.config.stages import stage_label
from ..core.worker.protocol import Progress, RayProgress


def padded_label(stage: str) -> str:
    """The stage's label, padded so that the bars of Stage I and Stage II line up."""
    return f"{stage_label(stage):<8}"


class Bars:
    """One progress bar per stage, fed by progress events: tqdm where it is installed (its time
    left is from its own measured rate; ``initial`` keeps a resumed run's jump out of that rate),
    else (a stock Blender's Python) a line at every tenth of the stage with the time left from the
    measured rate (core.config.estimate.RateTracker, as the panel shows it)."""

    def __init__(self, name: str) -> None:
        self.name, self.shown = name, -1
        self.bar: Any = None  # a tqdm bar, where tqdm is installed
        self.stage: str | None = None
        self.rate: RateTracker | None = None
        self.drawing = False  # a tqdm bar's line ("\r…", no newline) may be open on stderr

    def __call__(self, event: Progress) -> None:
        if event.stage != self.stage:
            self.close()
            self.stage = event.stage
            label = padded_label(event.stage)
            self.label = f"{label} {self.name}"
            try:
                from tqdm import tqdm
            except ImportError:
                self.bar = None
            else:
                self.drawing = True  # tqdm draws as it is made: a signal may cut in before it is ours
                self.bar = tqdm(
                    total=event.total,
                    initial=event.iteration,
                    desc=self.label,
                    unit="it",
                    file=sys.stderr,
                )
            self.rate = RateTracker(event.total)
        if self.bar is not None:
            self.bar.update(event.iteration - self.bar.n)
            self.bar.set_postfix(loss=f"{event.loss:.4g}")
            return
        assert self.rate is not None  # set with the stage above
        left = self.rate.update(event.iteration)
        tenth = 10 * event.iteration // event.total
        if tenth != self.shown:
            self.shown = tenth
            done, total, loss = event.iteration, event.total, event.loss
            eta = "" if left is None else f", about {format_duration(left)} left"
            print(f"{self.label}: {done}/{total} loss {loss:.4g}{eta}", file=sys.stderr, flush=True)

    def close(self) -> None:
        """Close the stage's bar, ending its line, so that the next ``doodle4d.batch:`` line is one of
        its own: also when a signal cut in as tqdm was making the bar (drawn, never returned)."""
        bar, cut = self.bar, self.drawing and self.bar is None
        self.bar, self.shown, self.drawing = None, -1, False
        if bar is not None:
            try:
                bar.close()  # ends its line
            except BaseException:  # a signal as tqdm wrote its last state: end the line it left open
                print(file=sys.stderr, flush=True)
                raise
        elif cut:
            print(file=sys.stderr, flush=True)


class BatchBar:
    """One bar over the batch's prompts (done, failed, running) that shows the latest stage
    progress of any of them; without tqdm (a stock Blender's Python) a line per progress event
    (each tenth of a stage), as the local batch's bars print them."""

    def __init__(self, total: int) -> None:
        try:
            from tqdm import tqdm
        except ImportError:
            self.bar = None
        else:
            self.bar = tqdm(total=total, desc="Ray batch", unit="prompt", file=sys.stderr)
        self.done = self.failed = 0
        self.running: set[str] = set()
        self.latest = ""

    def __enter__(self) -> BatchBar:
        return self

    def __exit__(self, *exc_info) -> None:
        if self.bar is not None:
            self.bar.close()

    def say(self, line: str) -> None:
        if self.bar is not None:
            self.bar.write(line, file=sys.stderr)
        else:
            print(line, file=sys.stderr, flush=True)

    def _show(self) -> None:
        if self.bar is not None:
            counts = f"done {self.done}, failed {self.failed}, running {len(self.running)}"
            self.bar.set_postfix_str(f"{counts} · {self.latest}" if self.latest else counts, refresh=True)

    def started(self, key: str) -> None:
        self.running.add(key)
        self._show()

    def progress(self, key: str, event: RayProgress) -> None:
        label = padded_label(event.stage)
        self.latest = f"{label} {key}: {event.iteration}/{event.total} loss {event.loss:.4g}"
        if self.bar is None:
            print(self.latest, file=sys.stderr, flush=True)
        self._show()

    def retried(self, key: str) -> None:
        self.running.discard(key)
        self._show()

    def finished(self, key: str, done: bool) -> None:
        self.running.discard(key)
        self.done += done
        self.failed += not done
        if self.bar is not None:
            self.bar.update(1)
        self._show()
