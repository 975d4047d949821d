"""Typed configuration: build dataclasses from plain dicts (YAML, rosparam) strictly.

Every component declares its settings as a dataclass with defaults. `load_dataclass`
refuses keys nobody reads, missing required keys and values of the wrong type, and names
the offending key as `where.key`, so a typo in a YAML file fails at start-up instead of
silently falling back to a default.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from typing import Any, Dict, Mapping, Type, TypeVar

from box2d_sim.errors import ConfigError

__all__ = ["check", "load_dataclass"]

T = TypeVar("T")

_NoneType = type(None)


def check(condition: bool, field: str, message: str) -> None:
    """Raise ConfigError('field: message') unless `condition`; for `__post_init__` checks."""
    if not condition:
        raise ConfigError(f"{field}: {message}")


def load_dataclass(cls: Type[T], data: Any, where: str) -> T:
    """Build dataclass `cls` from the mapping `data`; `where` prefixes error messages."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a mapping, got {_describe(data)}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(str(k) for k in data if k not in fields)
    if unknown:
        raise ConfigError(
            f"{where}.{unknown[0]}: unknown key (known keys: {', '.join(sorted(fields))})"
        )
    kwargs: Dict[str, Any] = {}
    for name, field in fields.items():
        key_where = f"{where}.{name}"
        if name not in data:
            if (
                field.default is dataclasses.MISSING
                and field.default_factory is dataclasses.MISSING  # type: ignore[misc]
            ):
                raise ConfigError(f"{key_where}: required key is missing")
            continue
        kwargs[name] = _convert(hints[name], data[name], key_where)
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        # __post_init__ names the field; prefix where the dataclass came from.
        raise ConfigError(f"{where}.{exc}") from None
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


def _describe(value: Any) -> str:
    text = repr(value)
    if len(text) > 40:
        text = text[:37] + "..."
    return f"{type(value).__name__} {text}"


def _convert(tp: Any, value: Any, where: str) -> Any:
    """Check `value` against annotation `tp`, converting lists to tuples where declared."""
    if tp is Any:
        return value
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is typing.Union:
        if value is None and _NoneType in args:
            return None
        options = [a for a in args if a is not _NoneType]
        errors = []
        for option in options:
            try:
                return _convert(option, value, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(
            errors[0] if len(errors) == 1 else f"{where}: {_describe(value)} fits none of {options}"
        )
    if dataclasses.is_dataclass(tp):
        return load_dataclass(tp, value, where)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {_describe(value)}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
            return tuple(
                _convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value))
            )
        item = args[0] if args else Any
        items = [_convert(item, v, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a mapping, got {_describe(value)}")
        key_tp, val_tp = args if args else (Any, Any)
        return {
            _convert(key_tp, k, f"{where}"): _convert(val_tp, v, f"{where}.{k}")
            for k, v in value.items()
        }
    if tp is float:
        # bool is an int subclass; `true` for a distance is a typo, not 1.0.
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected float, got {_describe(value)}")
        value = float(value)
        if math.isnan(value):
            raise ConfigError(f"{where}: NaN is not allowed")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected int, got {_describe(value)}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected bool, got {_describe(value)}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected str, got {_describe(value)}")
        return value
    if isinstance(tp, type):
        if not isinstance(value, tp):
            raise ConfigError(f"{where}: expected {tp.__name__}, got {_describe(value)}")
        return value
    raise TypeError(f"unsupported annotation {tp!r} at {where}")
