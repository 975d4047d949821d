"""Strict typed parameters: build a dataclass from a rosparam/YAML mapping or fail naming the key.

A node declares its private parameters as a dataclass with defaults and a docstring per field;
``load_params(NodeParams, rospy.get_param("~", {}), where="~")`` then refuses keys nobody
reads and values of the wrong type, so ``_robot_raduis:=0.3`` stops the node at start-up
instead of silently running with the default radius.

Kept free of rospy and of box2d_sim so every planner node (and its tests) can use it.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from typing import Any, Dict, Mapping, Type, TypeVar

__all__ = ["ParamError", "load_params"]

T = TypeVar("T")

_NoneType = type(None)


class ParamError(ValueError):
    """A parameter is unknown, missing or invalid; the message starts with ``where.key``."""


def load_params(cls: Type[T], mapping: Any, where: str = "~") -> T:
    """Build dataclass ``cls`` from ``mapping``; errors are ParamError naming ``where.key``.

    Supported field annotations: ``float`` (ints accepted, bools and NaN refused), ``int``,
    ``bool``, ``str``, ``List[X]``, ``Tuple[X, ...]`` / ``Tuple[X, Y]``, ``Dict[K, V]``,
    ``Optional[X]``, ``Any``. A ``ValueError`` raised by the dataclass' ``__post_init__`` is
    re-raised as ParamError with ``where`` in front.
    """
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    if mapping is None:
        mapping = {}
    if not isinstance(mapping, Mapping):
        raise ParamError(f"{where}: expected a mapping of parameters, got {_describe(mapping)}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(str(key) for key in mapping if key not in fields)
    if unknown:
        raise ParamError(
            f"{_join(where, unknown[0])}: unknown parameter (known: {', '.join(sorted(fields))})"
        )
    kwargs: Dict[str, Any] = {}
    for name, field in fields.items():
        key = _join(where, name)
        if name not in mapping:
            if (
                field.default is dataclasses.MISSING
                and field.default_factory is dataclasses.MISSING  # type: ignore[misc]
            ):
                raise ParamError(f"{key}: required parameter is missing")
            continue
        kwargs[name] = _convert(hints[name], mapping[name], key)
    try:
        return cls(**kwargs)
    except ParamError:
        raise
    except (TypeError, ValueError) as exc:
        raise ParamError(f"{where}: {exc}") from None


def _join(where: str, key: str) -> str:
    return f"{where}{key}" if where.endswith(("~", "/")) else f"{where}.{key}"


def _describe(value: Any) -> str:
    text = repr(value)
    if len(text) > 40:
        text = text[:37] + "..."
    return f"{type(value).__name__} {text}"


def _convert(tp: Any, value: Any, where: str) -> Any:
    if tp is Any:
        return value
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is typing.Union:
        if value is None and _NoneType in args:
            return None
        options = [a for a in args if a is not _NoneType]
        if len(options) == 1:
            return _convert(options[0], value, where)
        for option in options:
            try:
                return _convert(option, value, where)
            except ParamError:
                continue
        raise ParamError(f"{where}: {_describe(value)} fits none of {options}")
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ParamError(f"{where}: expected a list, got {_describe(value)}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ParamError(f"{where}: expected {len(args)} values, got {len(value)}")
            return tuple(
                _convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value))
            )
        item = args[0] if args else Any
        items = [_convert(item, v, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ParamError(f"{where}: expected a mapping, got {_describe(value)}")
        key_tp, val_tp = args if args else (Any, Any)
        return {
            _convert(key_tp, k, where): _convert(val_tp, v, f"{where}.{k}")
            for k, v in value.items()
        }
    if tp is float:
        # bool is an int subclass, but `true` for a distance is a typo, not 1.0.
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParamError(f"{where}: expected a number, got {_describe(value)}")
        value = float(value)
        if math.isnan(value):
            raise ParamError(f"{where}: NaN is not allowed")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ParamError(f"{where}: expected an integer, got {_describe(value)}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ParamError(f"{where}: expected true or false, got {_describe(value)}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ParamError(f"{where}: expected a string, got {_describe(value)}")
        return value
    if isinstance(tp, type):
        if not isinstance(value, tp):
            raise ParamError(f"{where}: expected {tp.__name__}, got {_describe(value)}")
        return value
    raise TypeError(f"unsupported annotation {tp!r} at {where}")
