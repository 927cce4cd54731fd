"""The figure writers select Agg only where pyplot is not in use yet (a notebook keeps its
backend): each case in a fresh interpreter, since a backend is process state."""

import subprocess
import sys


def _backend_after(setup: str) -> str:
    code = (f"{setup}\nfrom armhand_jax.plotting import pyplot\nplt = pyplot()\n"
            "print(plt.get_backend().lower())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, env={"PATH": "", "MPLBACKEND": ""})
    return out.stdout.strip().splitlines()[-1]


def test_headless_gets_agg():
    assert _backend_after("") == "agg"


def test_existing_pyplot_keeps_its_backend():
    setup = "import matplotlib\nmatplotlib.use('svg')\nimport matplotlib.pyplot"
    assert _backend_after(setup) == "svg"
