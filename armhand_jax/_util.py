"""Small helpers shared across the package."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any


def plain(x: Any) -> Any:
    """Nested mappings and sequences (configs included) as plain dicts and lists."""
    to_dict = getattr(x, "to_dict", None)
    if callable(to_dict):
        return to_dict()
    if isinstance(x, Mapping):
        return {k: plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [plain(v) for v in x]
    return x
