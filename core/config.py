"""Settings dataclasses to and from JSON-ready dicts (nested dataclasses included)."""

from __future__ import annotations

import dataclasses
import typing
from typing import Any, TypeVar

from .errors import Doodle4DError

T = TypeVar("T")


def to_dict(settings: Any) -> dict[str, Any]:
    """A settings dataclass as plain JSON types (tuples become lists)."""
    return _plain(dataclasses.asdict(settings))


def from_dict(cls: type[T], data: dict[str, Any] | None) -> T:
    """Build ``cls`` from a (possibly partial) dict; unknown keys are a user error, not ignored."""
    data = dict(data or {})
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise Doodle4DError(
            f"Unknown setting {unknown[0]!r} for {cls.__name__}; known: {', '.join(sorted(names))}."
        )
    kwargs = {}
    for name, value in data.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint) and isinstance(value, dict):
            value = from_dict(hint, value)
        elif typing.get_origin(hint) is tuple and isinstance(value, list):
            value = tuple(value)
        kwargs[name] = value
    return cls(**kwargs)


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value
