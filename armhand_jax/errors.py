"""Exception types of armhand_jax: one root, messages a person can act on."""

from __future__ import annotations

import difflib
from collections.abc import Iterable


class ArmhandError(Exception):
    """Root of every error raised by armhand_jax on bad input."""


class SpecError(ArmhandError, ValueError):
    """A system spec (arms, palms, fingers, tips, object) that does not fit its MJCF model."""


class ConfigError(ArmhandError, ValueError):
    """A malformed configuration: the message names the key path and the valid options."""


class InputError(ArmhandError, ValueError):
    """Arrays of the wrong shape or outside the domain of a function (normals, friction, ...)."""


def closest_first(name: str, valid: Iterable[str]) -> list[str]:
    """Valid names ordered by similarity to ``name`` (closest first)."""
    valid = [v for v in valid if v]
    return sorted(valid, key=lambda v: (-difflib.SequenceMatcher(None, name, v).ratio(), v))


def unknown_name(kind: str, name: str, valid: Iterable[str], where: str = "") -> SpecError:
    """A ``SpecError`` for an unknown ``kind`` name that lists the valid ones, closest first."""
    ordered = closest_first(name, valid)
    shown = ", ".join(repr(v) for v in ordered[:25])
    more = f" (and {len(ordered) - 25} more)" if len(ordered) > 25 else ""
    loc = f" in {where}" if where else ""
    return SpecError(f"unknown {kind} {name!r}{loc}; valid {kind} names: {shown}{more}")
