"""Models kept between jobs: a :class:`ModelCache` handed to a job (the Ray batch's actors hold one
for their life) keeps the last thing each loader loaded, so the next job that asks a loader for the
same model gets it without loading it again.

It reaches the loaders as an argument, along the job's own path
(``core.worker.service.run_job`` → ``core.optim.pipeline`` → ``core.guidance.registry.build_guidance``
→ the guidances' ``models=``), never by replacing a module's functions. Standard library only.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

T = TypeVar("T")


class ModelCache:
    """The last result of each loader, by the arguments it was called with. One model per loader is
    kept (the last), so a worker holds at most an image model, a video model and a tiny encoder.
    ``loads`` counts the loads that ran (kept or not); :meth:`use` turns keeping off for a job whose
    Stage I models must be gone before Stage II loads its own (``low_memory``)."""

    def __init__(self) -> None:
        self.kept: dict[Callable[..., Any], tuple[tuple, Any]] = {}
        self.loads = 0
        self.enabled = True

    def load(self, loader: Callable[..., T], *args: Any, **kwargs: Any) -> T:
        """``loader(*args, **kwargs)``, or what it returned last time when called so again."""
        key = (args, tuple(sorted(kwargs.items())))
        if self.enabled and loader in self.kept and self.kept[loader][0] == key:
            return self.kept[loader][1]
        self.kept.pop(loader, None)  # the previous model goes before the next one loads
        loaded = loader(*args, **kwargs)
        self.loads += 1
        if self.enabled:
            self.kept[loader] = (key, loaded)
        return loaded

    def use(self, enabled: bool) -> None:
        """Keep models (True) or load each afresh, letting go of what is kept (False)."""
        self.enabled = enabled
        if not enabled:
            self.kept.clear()


def load_with(models: ModelCache | None, loader: Callable[..., T], *args: Any, **kwargs: Any) -> T:
    """``loader``'s result through ``models`` when a job was given one, else loaded afresh."""
    if models is None:
        return loader(*args, **kwargs)
    return models.load(loader, *args, **kwargs)
