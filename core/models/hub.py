"""The model libraries, kept quiet: when a model cannot be fetched, the loaders raise one
:class:`~core.errors.Doodle4DError` sentence that says what to do, so the hub client's retry log
(five "Retrying in 8s" lines for an unreachable host) and transformers' notes on optional packages
(torchvision) only bury it."""

from __future__ import annotations

import warnings


def quiet_model_libraries() -> None:
    try:
        from huggingface_hub.utils import logging as hub_logging
    except ImportError:  # a Python without the hub client loads no models either
        return
    hub_logging.set_verbosity_error()
    warnings.filterwarnings("ignore", message="The `local_dir_use_symlinks` argument is deprecated")
    try:
        from transformers.utils import logging as transformers_logging
    except ImportError:
        return
    transformers_logging.set_verbosity_error()
