"""Shared test setup: float64 by default (MuJoCo C agreement to 1e-6), a persistent
compilation cache (MJX compiles slowly on CPU), and the small test worlds as fixtures."""

import os
import sys
import warnings

import jax

jax.config.update("jax_enable_x64", True)
_cache = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), ".jax_cache")
jax.config.update("jax_compilation_cache_dir", _cache)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
warnings.filterwarnings("ignore", message=".*warp.*")

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import pytest  # noqa: E402
from worlds import TWO_ARM_SPEC, TWO_ARM_XML  # noqa: E402


@pytest.fixture(scope="session")
def two_arm():
    """The two-arm test system of tests/worlds.py (arms of 3 and 4 joints, 2 and 3 fingers)."""
    from armhand_jax import System

    return System.from_mjcf(TWO_ARM_XML, TWO_ARM_SPEC)
