"""Checking nested plain-dict parameters against a tree of defaults (the schema).

A defaults tree doubles as the schema: a dict fixes its keys, a value fixes the type of what
may replace it (bool, int, float - which also takes an int -, str, list), ``None`` admits
anything, and :data:`OPEN` marks a section whose keys are free. Errors are ``ConfigError``s that
name the full key path and list the valid options, closest first. Kept below the worlds and the
config layer so both can use it.
"""

from __future__ import annotations

import numbers
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from armhand_jax.errors import ConfigError, closest_first


class _Open(dict):
    """Marker for a mapping whose keys are not checked (controller params, task, tune)."""

    def __repr__(self) -> str:
        return "OPEN"


OPEN: Any = _Open()


def is_open(x) -> bool:
    return isinstance(x, _Open)


def _join(path: str, key) -> str:
    return f"{path}.{key}" if path else str(key)


def type_name(x) -> str:
    if x is None:
        return "null"
    if isinstance(x, bool):
        return "bool"
    if isinstance(x, numbers.Integral):
        return "int"
    if isinstance(x, numbers.Real):
        return "float"
    if isinstance(x, str):
        return "str"
    if isinstance(x, Mapping):
        return "mapping"
    if isinstance(x, list | tuple):
        return "list"
    return type(x).__name__


def check_keys(d: Any, valid: Iterable[str], path: str) -> None:
    """Raise ConfigError unless ``d`` is a mapping whose keys are all in ``valid``.

    The message names the full path of the offending key and the valid keys, closest first.
    """
    valid = list(valid)
    where = f"'{path}'" if path else "the top level"
    if not isinstance(d, Mapping):
        raise ConfigError(f"{path or 'config'}: expected a mapping with keys "
                          f"{', '.join(repr(v) for v in valid)}; got {type_name(d)} ({d!r})")
    for k in d:
        if k not in valid:
            opts = ", ".join(repr(v) for v in closest_first(str(k), valid))
            raise ConfigError(f"unknown key '{_join(path, k)}'; valid keys in {where}: {opts}")


def _is_number(x) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


def check_value(value: Any, default: Any, path: str) -> None:
    """Check ``value`` against the schema node ``default`` (recursively)."""
    if default is None or is_open(default) and isinstance(value, Mapping):
        return
    if is_open(default):
        raise ConfigError(f"{path}: expected a mapping, got {type_name(value)} ({value!r})")
    if isinstance(default, Mapping):
        check_tree(value, default, path)
        return
    if isinstance(default, bool):
        ok = isinstance(value, bool)
        want = "bool (true/false)"
    elif isinstance(default, numbers.Integral):
        ok = isinstance(value, numbers.Integral) and not isinstance(value, bool)
        want = "int"
    elif isinstance(default, numbers.Real):
        ok = _is_number(value)
        want = "float"
    elif isinstance(default, str):
        ok = isinstance(value, str)
        want = "str"
    elif isinstance(default, Sequence):
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{path}: expected list, got {type_name(value)} ({value!r})")
        if default and len(value) != len(default):
            raise ConfigError(f"{path}: expected a list of {len(default)} entries, got "
                              f"{len(value)} ({list(value)!r})")
        for i, v in enumerate(value):
            proto = default[i] if default else None
            check_value(v, proto, f"{path}[{i}]")
        return
    else:
        return
    if not ok:
        raise ConfigError(f"{path}: expected {want}, got {type_name(value)} ({value!r})")


def check_tree(d: Any, schema: Mapping, path: str) -> None:
    """Check a nested mapping ``d`` against the defaults tree ``schema`` (keys and types)."""
    if is_open(schema):
        if not isinstance(d, Mapping):
            raise ConfigError(f"{path}: expected a mapping, got {type_name(d)} ({d!r})")
        return
    check_keys(d, list(schema), path)
    for k, v in d.items():
        check_value(v, schema[k], _join(path, k))
