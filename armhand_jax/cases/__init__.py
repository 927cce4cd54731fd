"""Case-study evaluations: the metrics and plots of one thesis case study, keyed by the
config's ``task.case``.

``armhand simulate`` writes the generic per-world metrics (drift, normal forces, divergence)
for every config; when ``task.case`` names a registered case, its evaluator adds the quantities
the thesis reports for that case (grasp cost, force errors, tracking errors, ...) and its plots
mirror the thesis's figures.

An evaluator is a module exposing

``evaluate(cfg, traj, setup) -> {"worlds": [dict, ...], "summary": dict}``
    ``traj`` is the dict written to ``trajectory.npz``: plant truth with worlds first (``t``
    (T,), ``q`` (W, T, n), ``object_pos`` (W, T, 3), ``object_quat`` (W, T, 4), ``normal_force``
    (W, T, N), ``tau``, ``ctrl``, ``diverged``) and the controller's logged info as
    ``info.<key>`` (W, T, ...); ``setup`` is :class:`armhand_jax.sim.setup.Setup`. ``worlds``
    (one dict per world) is merged into the per-world metrics, ``summary`` into the summary.
``plots(out, cfg, traj, setup) -> list[str]``
    writes PNG files under ``out`` and returns their paths.

Register one in code with :func:`register`, or add it to ``CASES``.
"""

from __future__ import annotations

import importlib
from typing import Any

from armhand_jax.errors import unknown_name

# task.case -> module path of its evaluator
CASES: dict[str, str] = {"dual_arm_box": "armhand_jax.cases.ch3"}
CASES["arm_hand"] = "armhand_jax.cases.ch5"  # chapter 5, thesis 5.2
CASES.update(dict.fromkeys(("regrasp", "object_motion", "environment"), "armhand_jax.cases.ch4"))


def register(case: str, module: str) -> None:
    """Register the evaluator module ``module`` (import path) for ``task.case == case``."""
    CASES[str(case)] = str(module)


def case_of(cfg) -> str | None:
    """The config's ``task.case`` or ``None``."""
    task = getattr(cfg, "task", None)
    if task is None:
        return None
    case = task.get("case") if hasattr(task, "get") else getattr(task, "case", None)
    return None if case is None else str(case)


def evaluator(cfg) -> Any | None:
    """The evaluator module of the config's case; ``None`` when the config names no case or a
    case without one (generic metrics only)."""
    case = case_of(cfg)
    if case is None or case not in CASES:
        return None
    return importlib.import_module(CASES[case])


def get(case: str) -> Any:
    """The evaluator module of ``case``; an unknown case lists the registered ones."""
    if case not in CASES:
        raise unknown_name("case", case, sorted(CASES))
    return importlib.import_module(CASES[case])
