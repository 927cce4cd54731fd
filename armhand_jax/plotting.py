"""pyplot for the package's figure writers, without taking a notebook's backend away.

The command line and the batch scripts run headless, so the figure writers want the
non-interactive Agg backend; but a notebook that has already imported pyplot (inline or widget
backend) must keep its own, or figures drawn after a call into the package stop showing.
"""

from __future__ import annotations

import sys


def pyplot():
    """``matplotlib.pyplot``, with the Agg backend selected only if pyplot is not yet imported
    (a session that already uses pyplot keeps its backend; savefig works on any of them)."""
    import matplotlib

    if "matplotlib.pyplot" not in sys.modules:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
