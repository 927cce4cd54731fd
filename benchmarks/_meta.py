"""What every benchmark's JSON records about the run: date, command, device, jax, host."""

from __future__ import annotations

import datetime
import os
import platform
import sys


def run_metadata(**extra) -> dict:
    """The run's date, command line, first device (and its kind), jax version and host, then
    ``extra``. Call after any ``jax.config`` update (x64, precision) the script makes."""
    import jax

    dev = jax.devices()[0]
    return {"date": datetime.datetime.now().isoformat(timespec="seconds"),
            "command": " ".join([os.path.basename(sys.executable), *sys.argv]),
            "device": str(dev), "device_kind": dev.device_kind, "jax": jax.__version__,
            "host": platform.node(), **extra}
