"""Typed dataclasses from plain dicts (YAML configs, checkpoint JSON).

One builder for every configuration the project reads: each value is checked against the field's
type hint and nested dataclasses are built recursively, so a bad file fails with one line that
names the dotted field (``policy.base.head.down_dims[1]: expected int, got 'x'``).
"""

from __future__ import annotations

import dataclasses
import difflib
import types
import typing
from collections.abc import Callable, Mapping
from typing import Any

from bridge.errors import ConfigError

Hooks = Mapping[type, Callable[[Any, str], Any]]


def build_dataclass(cls: type, data: Any, where: str, *, hooks: Hooks | None = None,
                    skip: tuple[str, ...] = ()) -> Any:
    """``cls`` from a (possibly partial) dict: missing fields keep their defaults.

    ``hooks`` map a field type to a builder of its own (``hook(value, where)``); ``skip`` names
    fields that files never set.  Errors are :class:`ConfigError` naming ``where`` and the field.
    """
    if data is None:
        return cls()
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name not in skip}
    kwargs = {}
    for key, value in data.items():
        if key not in fields:
            close = difflib.get_close_matches(str(key), list(fields), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else f" (known: {', '.join(fields)})"
            raise ConfigError(f"{where}.{key}: unknown field{hint}")
        kwargs[key] = coerce(hints[key], value, f"{where}.{key}", hooks=hooks)
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


def float_text(value: Any) -> Any:
    """YAML 1.1 (PyYAML) reads ``1e-4`` (no dot) as text: for a float field, the number it spells;
    anything else unchanged (the caller's type check names it)."""
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            pass
    return value


def coerce(tp: Any, value: Any, where: str, *, hooks: Hooks | None = None) -> Any:
    """``value`` checked (and converted where lossless) to the type hint ``tp``."""
    if hooks and isinstance(tp, type) and tp in hooks:
        return hooks[tp](value, where)
    if dataclasses.is_dataclass(tp):
        return build_dataclass(tp, value, where, hooks=hooks)
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return coerce(inner[0], value, where, hooks=hooks)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is float:
        value = float_text(value)
    if tp in (int, float):
        not_number = isinstance(value, bool) or not isinstance(value, (int, float))
        if not_number or (tp is int and not float(value).is_integer()):
            raise ConfigError(f"{where}: expected {tp.__name__}, got {value!r}")
        return tp(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
            return tuple(coerce(a, v, f"{where}[{i}]", hooks=hooks) for i, (a, v) in enumerate(zip(args, value)))
        elem = args[0] if args else Any
        out = [coerce(elem, v, f"{where}[{i}]", hooks=hooks) for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    return value
