"""Typed configuration for both packages: build a dataclass from a plain mapping, strictly.

Every component (a node's private parameters, a world file's entries, a training config
block) declares its settings as a dataclass with defaults and a docstring per field.
``load_dataclass(NodeParams, rospy.get_param("~", {}), where="~")`` (or the same call on a
YAML mapping or parsed CLI options) refuses keys nobody reads, missing required keys and
values of the wrong type, and names the offending key from the top (``~robot_radius``,
``world.yaml.obstacles[0].colour``, ``env.reward.arival``), so ``_robot_raduis:=0.3`` or a
typo in a YAML file stops the program at start-up instead of silently running with a
default.

It lives in box2d_sim because drl_local_planner already depends on box2d_sim (not the other
way round); it imports neither rospy nor Box2D, so a robot running only the planner pays
nothing for it.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from typing import Any, Dict, Mapping, Type, TypeVar

from box2d_sim.errors import ConfigError

__all__ = ["ConfigError", "check", "join_key", "load_dataclass"]

T = TypeVar("T")

_NoneType = type(None)


def check(condition: bool, field: str, message: str) -> None:
    """Raise ConfigError('field: message') unless `condition`; for `__post_init__` checks.

    :func:`load_dataclass` puts the dataclass' own `where` in front of `field`.
    """
    if not condition:
        raise ConfigError(f"{field}: {message}")


def join_key(where: str, key: str) -> str:
    """The full name of `key` inside `where`: ``~`` + ``mode`` -> ``~mode``, else dotted."""
    if not where:
        return key
    return f"{where}{key}" if where.endswith(("~", "/")) else f"{where}.{key}"


def load_dataclass(
    cls: Type[T], data: Any, where: str = "", error: Type[Exception] = ConfigError
) -> T:
    """Build dataclass `cls` from the mapping `data`; errors are ConfigError naming the key.

    `where` names the mapping (``~`` for private rosparams, a file name, ``env.sim``); every
    message starts with the full key. Supported field annotations: ``float`` (ints accepted;
    bools and NaN refused), ``int``, ``bool``, ``str``, ``List[X]``, ``Tuple[X, ...]``,
    ``Tuple[X, Y]``, ``Dict[K, V]``, ``Optional[X]``, ``Union``, nested dataclasses, ``Any``.
    ``None`` for `data` means "all defaults". An error from the dataclass' ``__post_init__``
    is re-raised as ConfigError with `where` in front, unless its message already starts
    with `where` (a node that writes ``~backend must be ...`` itself).

    `error` is the class raised instead, with the same message, for a module that has its own
    (``ObservationConfig.from_dict`` raises ObservationError).
    """
    try:
        return _load(cls, data, where)
    except ConfigError as exc:
        if isinstance(exc, error):
            raise
        raise error(str(exc)) from None


def _load(cls: Type[T], data: Any, where: str) -> T:
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where or 'config'}: expected a mapping, got {_describe(data)}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(str(k) for k in data if k not in fields)
    if unknown:
        raise ConfigError(
            f"{join_key(where, unknown[0])}: unknown key (known: {', '.join(sorted(fields))})"
        )
    kwargs: Dict[str, Any] = {}
    for name, field in fields.items():
        key = join_key(where, name)
        if name not in data:
            if (
                field.default is dataclasses.MISSING
                and field.default_factory is dataclasses.MISSING  # type: ignore[misc]
            ):
                raise ConfigError(f"{key}: required key is missing")
            continue
        kwargs[name] = _convert(hints[name], data[name], key)
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        text = str(exc)
        if not where or text.startswith(where):
            raise
        # check() names the field relative to the dataclass; say where the dataclass was,
        # keeping the error's own class (a CurriculumError stays one).
        raise type(exc)(join_key(where, text)) from None
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where or cls.__name__}: {exc}") from None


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
        if len(options) == 1:
            # Optional[X]: the error is X's, with its own wording.
            return _convert(options[0], value, where)
        for option in options:
            try:
                return _convert(option, value, where)
            except ConfigError:
                continue
        raise ConfigError(f"{where}: {_describe(value)} fits none of {options}")
    if dataclasses.is_dataclass(tp):
        return _load(tp, value, where)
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
            _convert(key_tp, k, where): _convert(val_tp, v, join_key(where, str(k)))
            for k, v in value.items()
        }
    if tp is float:
        # bool is an int subclass, but `true` for a distance is a typo, not 1.0.
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {_describe(value)}")
        value = float(value)
        if math.isnan(value):
            raise ConfigError(f"{where}: NaN is not allowed")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {_describe(value)}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {_describe(value)}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {_describe(value)}")
        return value
    if isinstance(tp, type):
        if not isinstance(value, tp):
            raise ConfigError(f"{where}: expected {tp.__name__}, got {_describe(value)}")
        return value
    raise TypeError(f"unsupported annotation {tp!r} at {where}")
