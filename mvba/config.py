"""Typed configs: dataclasses loaded from YAML, with unknown keys and wrong types rejected.

Every stage has a config dataclass whose fields carry one-line comments; this module turns a YAML
mapping into such a dataclass (recursively for nested dataclasses), naming the file and the dotted
key of anything it cannot accept::

    cfg = load_config(TrackConfig, "configs/track.yaml")
    cfg = load_config(TrackConfig, {"max_features": 300}, source="--config")
    cfg = override(cfg, {"max_features": 200})       # CLI options win over the file
"""
from __future__ import annotations

import dataclasses
import math
import types
import typing
from pathlib import Path
from typing import Any, Literal, TypeVar, Union, get_args, get_origin

import yaml

from mvba.errors import ConfigError

T = TypeVar("T")


def read_yaml(path: str | Path) -> Any:
    """Parse a YAML file; a missing, unreadable or malformed file is a `ConfigError`."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found; expected a YAML file at this path")
    try:
        with path.open("r", encoding="utf-8") as f:
            return yaml.safe_load(f)
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: cannot read config file ({e})") from None
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML ({str(e).splitlines()[0]})") from None


def load_config(cls: type[T], data: str | Path | dict | None, source: str | None = None) -> T:
    """Build dataclass `cls` from a YAML file path or a mapping (None gives the defaults)."""
    if isinstance(data, (str, Path)):
        source = source or str(data)
        data = read_yaml(data)
    source = source or "<config>"
    if data is None:
        data = {}
    return _build(cls, data, source, prefix="")


def override(cfg: T, values: dict[str, Any], source: str = "command line") -> T:
    """Return a copy of `cfg` with `values` (dotted keys allowed; None values ignored) applied."""
    merged = to_dict(cfg)
    for key, value in values.items():
        if value is None:
            continue
        node = merged
        parts = key.split(".")
        for p in parts[:-1]:
            if not isinstance(node.get(p), dict):
                raise ConfigError(f"{source}: unknown config key '{key}'")
            node = node[p]
        if parts[-1] not in node:
            raise ConfigError(f"{source}: unknown config key '{key}'")
        node[parts[-1]] = value
    return _build(type(cfg), merged, source, prefix="")


def to_dict(cfg: Any) -> Any:
    """Dataclass -> plain dict/list tree (tuples become lists), suitable for YAML/JSON."""
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        return {f.name: to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, (list, tuple)):
        return [to_dict(v) for v in cfg]
    if isinstance(cfg, dict):
        return {k: to_dict(v) for k, v in cfg.items()}
    return cfg


def _build(cls: type, data: Any, source: str, prefix: str) -> Any:
    where = prefix.rstrip(".") or "top level"
    if not isinstance(data, dict):
        raise ConfigError(
            f"{source}: expected a mapping at {where}, found {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = [k for k in data if k not in fields]
    if unknown:
        known = ", ".join(sorted(fields))
        raise ConfigError(
            f"{source}: unknown config key '{prefix}{unknown[0]}' (known keys: {known}); "
            "check its spelling")
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _convert(hints[name], value, source, f"{prefix}{name}")
    try:
        obj = cls(**kwargs)
    except TypeError as e:  # a required field without default is missing
        raise ConfigError(f"{source}: {e}") from None
    validate = getattr(obj, "validate", None)
    if callable(validate):
        try:
            validate()
        except ConfigError as e:
            raise ConfigError(f"{source}: {e}") from None
    return obj


def _convert(tp: Any, value: Any, source: str, key: str) -> Any:
    """Check `value` against type annotation `tp`, coercing int->float where harmless."""
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin in (Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(a, value, source, key)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"{source}: bad value for '{key}'")
    if origin is Literal:
        allowed = get_args(tp)
        if value not in allowed:
            raise ConfigError(
                f"{source}: '{key}' must be one of {', '.join(map(repr, allowed))}, "
                f"found {value!r}")
        return value
    if dataclasses.is_dataclass(tp):
        return _build(tp, value if value is not None else {}, source, prefix=f"{key}.")
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(
                f"{source}: '{key}' must be a list, found {type(value).__name__} {value!r}")
        args = get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(
                    f"{source}: '{key}' must have {len(args)} entries, found {len(value)}")
            return tuple(_convert(a, v, source, f"{key}[{i}]")
                         for i, (a, v) in enumerate(zip(args, value)))
        item = args[0] if args else Any
        out = [_convert(item, v, source, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{source}: '{key}' must be a mapping, found {value!r}")
        return dict(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{source}: '{key}' must be true or false, found {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{source}: '{key}' must be an integer, found {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{source}: '{key}' must be a number, found {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{source}: '{key}' must be finite, found {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{source}: '{key}' must be a string, found {value!r}")
        return value
    if tp is Path:
        if not isinstance(value, str):
            raise ConfigError(f"{source}: '{key}' must be a path string, found {value!r}")
        return Path(value)
    return value
