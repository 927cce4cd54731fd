"""Import a script of ``benchmarks/`` as a module, for the tests of its bookkeeping."""

import importlib.util
import os
import sys

_BENCH = os.path.join(os.path.dirname(os.path.abspath(__file__)), os.pardir, "benchmarks")


def load_benchmark(name: str):
    """``benchmarks/<name>.py`` as a module named ``bench_<name>`` (with ``benchmarks/`` on
    the path while it loads, for its ``_meta`` import)."""
    sys.path.insert(0, _BENCH)
    try:
        spec = importlib.util.spec_from_file_location(f"bench_{name}",
                                                      os.path.join(_BENCH, f"{name}.py"))
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    finally:
        sys.path.remove(_BENCH)
    return mod
