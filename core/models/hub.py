"""The model libraries, kept quiet: when a model cannot be fetched, the loaders raise one
:class:`~core.errors.Doodle4DError` sentence that says what to do, so the hub client's retry log
(five "Retrying in 8s" lines for an unreachable host) and transformers' notes on optional packages
(torchvision) only bury it."""

from __future__ import annotations

import os
import sys
import warnings


def quiet_model_libraries() -> None:
    """Errors only, from the hub client and transformers: set on those already imported, and
    through their environment variables for those imported later (by this process or its
    workers), so a run that loads no model (a mesh run) does not import transformers for it."""
    os.environ.setdefault("HF_HUB_VERBOSITY", "error")
    os.environ.setdefault("TRANSFORMERS_VERBOSITY", "error")
    warnings.filterwarnings("ignore", message="The `local_dir_use_symlinks` argument is deprecated")
    if "huggingface_hub" in sys.modules:
        from huggingface_hub.utils import logging as hub_logging

        hub_logging.set_verbosity_error()
    if "transformers" in sys.modules:
        from transformers.utils import logging as transformers_logging

        transformers_logging.set_verbosity_error()
