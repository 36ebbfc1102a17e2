"""Typed config loading: unknown keys, wrong types and overrides are handled as promised."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import pytest
from conftest import REPO

from mvba.config import load_config, override, to_dict
from mvba.errors import ConfigError


@dataclass
class Inner:
    radius: float = 1.0   # metres
    count: int = 3        # how many


@dataclass
class Outer:
    name: str = "x"                       # a label
    mode: Literal["a", "b"] = "a"         # one of two
    size: tuple[int, int] = (752, 480)    # width, height
    inner: Inner = field(default_factory=Inner)
    flag: bool = False                    # a switch
    maybe: float | None = None            # optional


def test_defaults_and_values(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("name: y\nsize: [10, 20]\ninner: {radius: 2}\nmaybe: 3\n")
    cfg = load_config(Outer, p)
    assert cfg.name == "y" and cfg.size == (10, 20)
    assert cfg.inner.radius == 2.0 and isinstance(cfg.inner.radius, float)
    assert cfg.inner.count == 3 and cfg.maybe == 3.0
    assert load_config(Outer, None) == Outer()


@pytest.mark.parametrize("text, fragment", [
    ("nmae: y\n", "unknown config key 'nmae'"),
    ("inner: {raduis: 2}\n", "unknown config key 'inner.raduis'"),
    ("size: [1, 2, 3]\n", "'size' must have 2 entries"),
    ("inner: {count: 2.5}\n", "'inner.count' must be an integer"),
    ("flag: 1\n", "'flag' must be true or false"),
    ("mode: c\n", "'mode' must be one of"),
    ("inner: {radius: .nan}\n", "must be finite"),
    ("[1, 2]\n", "expected a mapping"),
    ("a: [\n", "not valid YAML"),
])
def test_bad_configs_name_file_and_key(tmp_path, text, fragment):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_config(Outer, p)
    assert fragment in str(e.value)
    assert str(p) in str(e.value)


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(Outer, tmp_path / "nope.yaml")


def test_override_and_roundtrip():
    cfg = override(Outer(), {"inner.count": 7, "name": None, "flag": True})
    assert cfg.inner.count == 7 and cfg.name == "x" and cfg.flag is True
    assert load_config(Outer, to_dict(cfg)) == cfg
    with pytest.raises(ConfigError, match="unknown config key 'inner.nope'"):
        override(Outer(), {"inner.nope": 1})


def test_track_defaults_file_is_what_its_generator_writes():
    """configs/track.yaml is generated from mvba/tracking/config.py (field comments at the end
    of a field's line or on the lines above it): the two never drift apart."""
    from mvba.tracking.config import defaults_yaml

    text = (REPO / "configs" / "track.yaml").read_text(encoding="utf-8")
    assert defaults_yaml() == text, ("regenerate: python -m mvba.tracking.config > "
                                     "configs/track.yaml")


def test_exponent_floats_without_dot_or_sign_are_numbers(tmp_path):
    """YAML 1.1 (PyYAML) reads `1e6` and `1.0e6` as strings; mvba's reader takes them as the
    numbers users mean (YAML 1.2), and leaves everything else as PyYAML reads it."""
    from mvba.config import read_yaml

    p = tmp_path / "c.yaml"
    p.write_text("a: 1.0e6\nb: 1e-3\nc: -2.5E+2\nd: 2\ne: 1e6x\nf: '1e6'\ng: 1.5\nh: .5e1\n")
    d = read_yaml(p)
    assert d == {"a": 1e6, "b": 1e-3, "c": -250.0, "d": 2, "e": "1e6x", "f": "1e6", "g": 1.5,
                 "h": 5.0}
    assert isinstance(d["a"], float) and isinstance(d["d"], int)


def test_command_line_values_are_read_as_config_values():
    """`KEY=VALUE` of a benchmark's --set: `1e-3` a number as in a config file (it was a string,
    which SolverOptions then refused)."""
    from mvba.config import yaml_value

    assert yaml_value("1e-3") == 1e-3 and isinstance(yaml_value("1e-3"), float)
    assert yaml_value("100000") == 100000 and yaml_value("relative") == "relative"
    assert yaml_value("[1, 2]") == [1, 2] and yaml_value("true") is True
