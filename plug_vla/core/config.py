"""Bind untyped recipe mappings to typed config dataclasses, with errors that name the bad key."""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping, Sequence
from typing import Any

from plug_vla.core.registry import did_you_mean


class ConfigError(ValueError):
    """A recipe key or value that does not fit the component it configures."""


def _to_plain(value: Any) -> Any:
    try:
        from omegaconf import DictConfig, ListConfig, OmegaConf

        if isinstance(value, DictConfig | ListConfig):
            return OmegaConf.to_container(value, resolve=True)
    except ImportError:  # pragma: no cover - omegaconf is a hard dependency
        pass
    return value


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Light coercion for what YAML gives us (lists for tuples, ints for floats, nested dataclasses)."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any or tp is typing.Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"{where}: bad value {value!r}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{where}: {value!r} is not one of {list(args)}")
        return value
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if isinstance(value, tp):
            return value
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a mapping for {tp.__name__}, got {type(value).__name__}")
        return bind(tp, value, where=where)
    if origin in (tuple, list) or tp in (tuple, list):
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis and len(args) == len(value):
            items = [_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True))]
        else:
            inner = args[0] if args else Any
            items = [_coerce(v, inner, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if (origin is tuple or tp is tuple) else list(items)
    if origin is dict or tp is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        return dict(value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    return value


def bind[C](cls: type[C], values: Mapping[str, Any] | None, where: str = "") -> C:
    """Build ``cls`` (a dataclass) from ``values``; unknown keys and bad types name the key."""
    values = dict(_to_plain(values) or {})
    prefix = f"{where}." if where else ""
    hints = typing.get_type_hints(cls)
    known = {f.name: f for f in dataclasses.fields(cls) if f.init}  # type: ignore[arg-type]
    for k in values:
        if k not in known:
            raise ConfigError(
                f"{prefix}{k}: unknown key for {cls.__name__}.{did_you_mean(k, list(known))} "
                f"Known keys: {', '.join(known)}"
            )
    kwargs = {k: _coerce(v, hints.get(k, Any), f"{prefix}{k}") for k, v in values.items()}
    missing = [
        n
        for n, f in known.items()
        if n not in kwargs and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    ]
    if missing:
        raise ConfigError(f"{prefix}{missing[0]}: required key missing for {cls.__name__}")
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where or cls.__name__}: {e}") from e


def to_dict(cfg: Any) -> dict[str, Any]:
    """A config dataclass as plain JSON-able data (tuples become lists)."""

    def conv(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, list | tuple):
            return [conv(x) for x in v]
        if isinstance(v, dict):
            return {k: conv(x) for k, x in v.items()}
        return v

    return conv(cfg)


def parse_key_values(items: Sequence[str], flag: str, prefix: str, example: str) -> dict[str, Any]:
    """A command's repeated ``FLAG KEY=VALUE`` items -> ``{key: value}``, values read as YAML
    (``skip=[backbone.vision]``), an optional ``<prefix>.`` dropped from the key (``accel.mode=off``).
    A malformed item is named with ``flag`` and an ``example``."""
    import yaml

    out: dict[str, Any] = {}
    for it in items:
        key, eq, value = it.partition("=")
        key = key.strip().removeprefix(f"{prefix}.")
        if not eq or not key:
            raise ConfigError(f"{flag} {it!r}: expected KEY=VALUE, e.g. {flag} {example}")
        out[key] = yaml.safe_load(value)
    return out
