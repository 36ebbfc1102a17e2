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
import re
import types
import typing
from pathlib import Path
from typing import Any, Literal, TypeVar, Union, get_args, get_origin

import yaml

from mvba.errors import ConfigError

T = TypeVar("T")


class _StrictLoader(yaml.SafeLoader):
    """`yaml.SafeLoader` that rejects a key given twice in one mapping (PyYAML keeps the last,
    silently dropping the first value)."""

    def construct_mapping(self, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":  # `<<: *base` may be overridden
                continue
            key = self.construct_object(key_node, deep=deep)
            try:
                duplicate = key in seen
                seen.add(key)
            except TypeError:  # unhashable key: the base class reports it
                continue
            if duplicate:
                raise yaml.constructor.ConstructorError(
                    "while constructing a mapping", node.start_mark,
                    f"found duplicate key {short_repr(key, 40)}", key_node.start_mark)
        return super().construct_mapping(node, deep=deep)


MAX_YAML_BYTES = 10_000_000      # a rig.yaml or stage config is a few kB
MAX_YAML_VALUES = 1_000_000     # values after expanding aliases (a YAML "billion laughs" bomb)


# PyYAML reads YAML 1.1, whose floats need a dot and a signed exponent: ``1e6`` and ``1.0e6``
# would be strings (and a config then refused as "not a number"); YAML 1.2 and users mean numbers
_StrictLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."))


def yaml_value(text: str) -> Any:
    """A value typed on a command line (``KEY=VALUE``), read as a config file's value is:
    ``1e-3`` a number."""
    return yaml.load(text, Loader=_StrictLoader)  # noqa: S506 - a SafeLoader


def read_yaml(path: str | Path) -> Any:
    """Parse a YAML file; a missing, unreadable, malformed or oversized file is a `ConfigError`.

    Bounded work: at most `MAX_YAML_BYTES` bytes, and at most `MAX_YAML_VALUES` values once
    aliases are expanded (`_check_expanded_size`; an alias bomb is refused, not expanded).
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found; expected a YAML file at this path")
    try:
        size = path.stat().st_size
    except OSError as e:
        raise ConfigError(f"{path}: cannot read config file ({e})") from None
    if size > MAX_YAML_BYTES:
        raise ConfigError(f"{path}: YAML file of {size / 1e6:.1f} MB, mvba reads at most "
                          f"{MAX_YAML_BYTES / 1e6:.0f} MB (a rig.yaml or config is a few kB); "
                          "pass the right file")
    data = _parse_yaml(path)
    _check_expanded_size(data, path)
    return data


def _check_expanded_size(data: Any, path: Path) -> None:
    """`ConfigError` when `data` holds more than `MAX_YAML_VALUES` values counting every
    alias expansion (a reference cycle, `&a [*a]`, counts once). Stops at the limit."""
    budget = MAX_YAML_VALUES
    on_path: set[int] = set()
    leave = object()                    # marks the end of a container's elements on the stack
    stack: list[Any] = [data]
    containers = (dict, list, set)      # what safe_load builds
    while stack:
        v = stack.pop()
        if v is leave:
            on_path.discard(stack.pop())
            continue
        budget -= 1
        if budget < 0:
            raise ConfigError(f"{path}: YAML expands to more than {MAX_YAML_VALUES:,} values "
                              "(aliases `*name` repeated inside each other); fix the file")
        if type(v) in containers and id(v) not in on_path:
            on_path.add(id(v))
            stack += (id(v), leave)
            stack.extend(v.values() if type(v) is dict else v)


def _parse_yaml(path: Path) -> Any:
    """`yaml.load` with `_StrictLoader`; every failure a one-line `ConfigError`."""
    try:
        with path.open("r", encoding="utf-8") as f:
            return yaml.load(f, Loader=_StrictLoader)  # noqa: S506 - a SafeLoader
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not a UTF-8 text file (byte {e.start}: {e.reason}); "
                          "save it as UTF-8 YAML") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot read config file ({e})") from None
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML ({_yaml_problem(e)}); fix the file") from None
    except RecursionError:
        raise ConfigError(f"{path}: not valid YAML for mvba (nested too deeply); "
                          "fix the file") from None
    except Exception as e:  # noqa: BLE001 - PyYAML's own failures on odd scalars/tags
        # e.g. ValueError for the date 2024-13-45, AttributeError for !!timestamp 'yesterday':
        # only the parser runs in this try, so whatever it raises is about the file
        what = (str(e).splitlines() or [""])[0][:100]
        raise ConfigError(f"{path}: not valid YAML (a value cannot be read: "
                          f"{type(e).__name__}: {what}); quote it if it is meant as a "
                          "string") from None


def _yaml_problem(e: yaml.YAMLError) -> str:
    """One line from a PyYAML error: the problem and where (line, column; 1-based)."""
    problem = getattr(e, "problem", None) or str(e).splitlines()[0]
    mark = getattr(e, "problem_mark", None)
    if mark is not None:
        return f"{problem} at line {mark.line + 1}, column {mark.column + 1}"
    return problem


class _Enough(Exception):
    pass


def short_repr(value: Any, limit: int = 80) -> str:
    """`repr(value)` cut to `limit` characters, for error messages on arbitrary input.

    Bounded work: containers are written element by element and the writing stops once past
    `limit` (never `repr()` of a whole value, which a YAML alias bomb makes astronomically
    long); the text is the same as `repr(value)`'s first characters.
    """
    parts: list[str] = []
    size = 0

    def emit(s: str) -> None:
        nonlocal size
        parts.append(s)
        size += len(s)
        if size > limit:
            raise _Enough

    def walk(v: Any, on_path: frozenset) -> None:
        if type(v) in (list, tuple, dict, set, frozenset):
            if id(v) in on_path:                      # a reference cycle, as repr() shows it
                emit("[...]" if isinstance(v, list) else "{...}" if isinstance(v, dict)
                     else "(...)")
                return
            _walk_container(v, on_path | {id(v)}, emit, walk)
        else:
            emit(repr(v))

    try:
        walk(value, frozenset())
    except _Enough:
        pass
    text = "".join(parts)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _walk_container(v, on_path: frozenset, emit, walk) -> None:
    """The repr() text of list/tuple/dict/set `v`, its elements through `walk`."""
    if isinstance(v, dict):
        emit("{")
        for i, (k, x) in enumerate(v.items()):
            emit(", " if i else "")
            walk(k, on_path)
            emit(": ")
            walk(x, on_path)
        emit("}")
        return
    if isinstance(v, (set, frozenset)) and not v:
        emit(f"{type(v).__name__}()")
        return
    open_, close = {list: "[]", tuple: "()", set: "{}", frozenset: "{}"}[type(v)]
    emit("frozenset(" + open_ if type(v) is frozenset else open_)
    for i, x in enumerate(v):
        emit(", " if i else "")
        walk(x, on_path)
    emit("," if type(v) is tuple and len(v) == 1 else "")
    emit(close + (")" if type(v) is frozenset else ""))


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
                raise ConfigError(f"{source}: unknown config key '{printable(key)}'")
            node = node[p]
        if parts[-1] not in node:
            raise ConfigError(f"{source}: unknown config key '{printable(key)}'")
        node[parts[-1]] = value
    return _build(type(cfg), merged, source, prefix="")


def printable(text: Any) -> str:
    """`text` with control characters escaped, so that an error message stays one line."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(text))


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
            f"{source}: unknown config key '{printable(f'{prefix}{unknown[0]}')}' "
            f"(known keys: {known}); check its spelling")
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


def finite_float(value: Any, source: str, key: str) -> float:
    """A finite scalar (int or float, not bool) from a YAML tree, as float; else `ConfigError`."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{source}: '{key}' must be a number, found {short_repr(value)}")
    try:
        number = float(value)
    except OverflowError:  # an integer beyond the float range
        number = math.inf
    if not math.isfinite(number):
        raise ConfigError(f"{source}: '{key}' must be finite, found {short_repr(value)}")
    return number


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
                f"found {short_repr(value)}")
        return value
    if dataclasses.is_dataclass(tp):
        return _build(tp, value if value is not None else {}, source, prefix=f"{key}.")
    if tp in (list, tuple, dict):  # bare annotation: check the container type only
        origin = tp
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(
                f"{source}: '{key}' must be a list, found {type(value).__name__} "
                f"{short_repr(value)}")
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
            raise ConfigError(f"{source}: '{key}' must be a mapping, found {short_repr(value)}")
        return dict(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{source}: '{key}' must be true or false, "
                              f"found {short_repr(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{source}: '{key}' must be an integer, found {short_repr(value)}")
        return value
    if tp is float:
        return finite_float(value, source, key)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{source}: '{key}' must be a string, found {short_repr(value)}")
        return value
    if tp is Path:
        if not isinstance(value, str):
            raise ConfigError(f"{source}: '{key}' must be a path string, "
                              f"found {short_repr(value)}")
        return Path(value)
    return value
