"""Strict configuration from YAML or TOML into frozen dataclasses.

Each stage keeps its own small frozen dataclass next to its code; :mod:`lorna_geo.config`
composes them. This module only knows how to read such a tree strictly: an unknown key or
a value of the wrong type is a :class:`ConfigError` naming the dotted key path.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, Literal, TypeVar, Union, get_args, get_origin, get_type_hints

import yaml

from lorna_geo.core.errors import ConfigError
from lorna_geo.core.io import atomic_write_text

T = TypeVar("T")


def read_mapping(path: str | Path) -> dict[str, Any]:
    """Read a YAML (.yaml/.yml) or TOML (.toml) file into a mapping."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError("", f"file not found: {path}")
    text = path.read_text()
    try:
        if path.suffix.lower() == ".toml":
            data = tomllib.loads(text)
        elif path.suffix.lower() in (".yaml", ".yml"):
            data = yaml.safe_load(text)
        else:
            raise ConfigError("", f"{path}: expected a .yaml, .yml or .toml file")
    except (yaml.YAMLError, tomllib.TOMLDecodeError) as e:
        raise ConfigError("", f"{path}: cannot parse: {e}") from e
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError("", f"{path}: top level must be a mapping, got {type(data).__name__}")
    return data


def from_dict(cls: type[T], data: Any, key: str = "") -> T:
    """Build dataclass ``cls`` from a mapping, strictly. Missing keys take the defaults."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls} is not a dataclass")
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(key, f"expected a mapping, got {type(data).__name__} {data!r}")
    hints = get_type_hints(cls)
    flds = {f.name: f for f in dataclasses.fields(cls) if f.init}
    kwargs: dict[str, Any] = {}
    for k, v in data.items():
        sub = f"{key}.{k}" if key else str(k)
        if k not in flds:
            raise ConfigError(sub, f"unknown key (known: {', '.join(sorted(flds))})")
        kwargs[k] = _coerce(hints[k], v, sub)
    for name, f in flds.items():
        if name not in kwargs and f.default is dataclasses.MISSING and (
            f.default_factory is dataclasses.MISSING
        ):
            raise ConfigError(f"{key}.{name}" if key else name, "required key is missing")
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as e:
        raise ConfigError(key, str(e)) from e


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _coerce(tp: Any, v: Any, key: str) -> Any:  # noqa: C901 - one branch per type form
    origin = get_origin(tp)
    if tp is Any:
        return v
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, v, key)  # type: ignore[arg-type]
    if origin in (Union, types.UnionType):
        args = get_args(tp)
        if v is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(a, v, key)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(key, f"expected {_type_name(tp)}, got {type(v).__name__} {v!r}")
    if origin is Literal:
        if v not in get_args(tp):
            raise ConfigError(key, f"expected one of {list(get_args(tp))}, got {v!r}")
        return v
    if tp is bool:
        if not isinstance(v, bool):
            raise ConfigError(key, f"expected bool, got {type(v).__name__} {v!r}")
        return v
    if tp is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise ConfigError(key, f"expected int, got {type(v).__name__} {v!r}")
        return v
    if tp is float:
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise ConfigError(key, f"expected float, got {type(v).__name__} {v!r}")
        return float(v)
    if tp is str:
        if not isinstance(v, str):
            raise ConfigError(key, f"expected str, got {type(v).__name__} {v!r}")
        return v
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(v, list | tuple):
            raise ConfigError(key, f"expected a list, got {type(v).__name__} {v!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], x, f"{key}[{i}]") for i, x in enumerate(v))
        if len(v) != len(args):
            raise ConfigError(key, f"expected a list of {len(args)} items, got {len(v)}")
        return tuple(_coerce(a, x, f"{key}[{i}]") for i, (a, x) in enumerate(zip(args, v, strict=True)))
    if origin in (dict, typing.Dict):  # noqa: UP006
        kt, vt = get_args(tp) or (str, Any)
        if not isinstance(v, dict):
            raise ConfigError(key, f"expected a mapping, got {type(v).__name__} {v!r}")
        return {_coerce(kt, k, key): _coerce(vt, x, f"{key}.{k}") for k, x in v.items()}
    if isinstance(tp, type):
        if not isinstance(v, tp):
            raise ConfigError(key, f"expected {tp.__name__}, got {type(v).__name__} {v!r}")
        return v
    raise ConfigError(key, f"unsupported config type {tp}")


def to_dict(obj: Any) -> Any:
    """Plain mapping of a (nested) dataclass, tuples as lists — the resolved config."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple | list):
        return [to_dict(x) for x in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def load(cls: type[T], path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> T:
    """Config of type ``cls`` from a file (or defaults), with nested ``overrides`` merged in."""
    data = read_mapping(path) if path is not None else {}
    if overrides:
        data = merge(data, overrides)
    return from_dict(cls, data)


def merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """Recursive dict merge; ``over`` wins."""
    out = dict(base)
    for k, v in over.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def save(obj: Any, path: str | Path) -> None:
    """Write the resolved config as YAML, atomically."""
    atomic_write_text(path, yaml.safe_dump(to_dict(obj), sort_keys=False))
