"""Guidance: the priors (and weight-free targets) that turn rendered views into a loss."""

from .base import Guidance, GuidanceOutput

__all__ = ["Guidance", "GuidanceOutput"]
