"""Helpers shared by the bench scripts (run as `python bench/NAME.py`: this folder is on
sys.path)."""
from __future__ import annotations

import argparse


def add_set_option(ap: argparse.ArgumentParser, example: str) -> None:
    """`--set KEY=VALUE` (repeatable): a config value by its dotted key."""
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help=f"a config value (dotted key), e.g. {example} (repeatable)")


def set_overrides(items: list[str]) -> dict:
    """{dotted key: value} of the `--set` items, each value read as YAML; exits with a
    one-line message for an item without `=`."""
    from mvba.config import yaml_value

    out = {}
    for kv in items:
        key, eq, value = kv.partition("=")
        if not eq or not key:
            raise SystemExit(f"--set expects KEY=VALUE (e.g. klt.blur_match=false), "
                             f"found {kv!r}")
        out[key] = yaml_value(value)
    return out
