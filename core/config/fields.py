"""Settings dataclasses to and from JSON-ready dicts (nested dataclasses included)."""

from __future__ import annotations

import dataclasses
import math
import types
import typing
import unicodedata
from typing import TYPE_CHECKING, Any, TypeVar

from ..errors import Doodle4DError

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

T = TypeVar("T", bound="DataclassInstance")


def to_dict(settings: Any) -> dict[str, Any]:
    """A settings dataclass as plain JSON types (tuples become lists)."""
    return _plain(dataclasses.asdict(settings))


def from_dict(cls: type[T], data: Any, where: str = "") -> T:
    """Build ``cls`` from a (possibly partial) dict, each value checked against its field's type
    (finite numbers, integers that are not booleans, text, nested settings) and bounds (``min``,
    ``max``, ``choices`` in the field's metadata). Unknown keys and wrong values are a user error
    (:class:`Doodle4DError`) that names the setting by its dotted path from ``where``."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise Doodle4DError(f"The settings {where or cls.__name__} must be an object, not {shown(data)}.")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise Doodle4DError(
            f"Unknown setting {_join(where, str(unknown[0]))!r}; known: {', '.join(sorted(fields))}."
        )
    kwargs = {
        name: checked(value, hints[name], fields[name].metadata, _join(where, name))
        for name, value in data.items()
    }
    return cls(**kwargs)


def checked(value: Any, hint: Any, meta: Any, name: str) -> Any:
    """``value`` as a field of type ``hint`` holds it (a list as a tuple, an int as a float, a dict
    as nested settings), or :class:`Doodle4DError` naming the setting ``name``."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        (hint,) = [a for a in args if a is not type(None)]
        return checked(value, hint, meta, name)
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        if isinstance(value, hint):
            check_fields(value, name)
            return value
        return from_dict(hint, value, name)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise Doodle4DError(f"The setting {name} must be a list, not {shown(value)}.")
        if args[-1] is Ellipsis:
            return tuple(checked(v, args[0], meta, f"{name}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise Doodle4DError(f"The setting {name} must hold {len(args)} values, not {len(value)}.")
        return tuple(
            checked(v, a, meta, f"{name}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True))
        )
    if hint is bool:
        if not isinstance(value, bool):
            raise Doodle4DError(f"The setting {name} must be true or false, not {shown(value)}.")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise Doodle4DError(f"The setting {name} must be an integer, not {shown(value)}.")
    elif hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise Doodle4DError(f"The setting {name} must be a number, not {shown(value)}.")
        if not math.isfinite(value):
            raise Doodle4DError(f"The setting {name} must be a finite number, not {shown(value)}.")
        value = float(value)
    elif hint is str:
        if not isinstance(value, str):
            raise Doodle4DError(f"The setting {name} must be text, not {shown(value)}.")
        bad = control_character(value)
        if bad is not None:
            raise Doodle4DError(
                f"The setting {name} holds the control character {bad!r} at position {value.index(bad)}: "
                "remove it (text lands in SVG titles, USD data and Blender names)."
            )
    check_bounds(value, meta, name)
    return value


def check_fields(settings: Any, where: str) -> None:
    """Check every field of a settings dataclass as :func:`from_dict` checks what it reads (for
    settings built in code or set option by option, e.g. by ``core.config.requests.build_requests``)."""
    hints = typing.get_type_hints(type(settings))
    for f in dataclasses.fields(settings):
        checked(getattr(settings, f.name), hints[f.name], f.metadata, _join(where, f.name))


def check_bounds(value: Any, meta: Any, name: str) -> None:
    """The ``min``, ``above``, ``max``, ``max_chars`` and ``choices`` of a field's metadata, as one
    sentence; text may hold no control characters (they would land in SVG, USD and Blender names)."""
    label = f"The setting {name} ({meta['doc']})" if meta.get("doc") else f"The setting {name}"
    if "choices" in meta and value not in meta["choices"]:
        raise Doodle4DError(f"{label} must be one of {', '.join(meta['choices'])}, not {shown(value)}.")
    if "above" in meta and value <= meta["above"]:
        raise Doodle4DError(f"{label} must be above {meta['above']}, not {shown(value)}.")
    if "min" in meta and value < meta["min"]:
        raise Doodle4DError(f"{label} must be at least {meta['min']}, not {shown(value)}.")
    if "max" in meta and value > meta["max"]:
        raise Doodle4DError(f"{label} must be at most {meta['max']}, not {shown(value)}.")
    if "max_chars" in meta and len(value) > meta["max_chars"]:
        raise Doodle4DError(f"{label} must be at most {meta['max_chars']} characters, not {len(value)}.")


def control_character(text: str) -> str | None:
    """The first character of ``text`` that XML 1.0 cannot hold or that moves a terminal (C0 and
    C1 controls, DEL, lone surrogates, U+FFFE/U+FFFF; tab and newline too: a prompt is one line),
    or None."""
    for char in text:
        if unicodedata.category(char) in ("Cc", "Cs") or char in "\ufffe\uffff":
            return char
    return None


def printable(text: str) -> str:
    """``text`` with each character :func:`control_character` finds replaced by U+FFFD."""
    if control_character(text) is None:
        return text
    return "".join("\ufffd" if control_character(char) else char for char in text)


def shown(value: Any, limit: int = 40) -> str:
    """``value`` for a message: short, and safe for integers too long to print."""
    if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 128:
        return f"an integer of about {int(value.bit_length() * math.log10(2)) + 1} digits"
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _join(where: str, name: str) -> str:
    return f"{where}.{name}" if where else name


def known_fields(cls: type, data: dict) -> dict:
    """``data`` without the keys ``cls`` (a settings dataclass) does not have, nested ones too."""
    hints = typing.get_type_hints(cls)
    known = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        value, hint = data[f.name], hints[f.name]
        if isinstance(hint, type) and dataclasses.is_dataclass(hint) and isinstance(value, dict):
            value = known_fields(hint, value)
        known[f.name] = value
    return known


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value
