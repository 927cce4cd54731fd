"""Small helpers shared by the world builders: number formatting and the MJCF <option> block.

Solver settings come from the ``sim`` config section and are written into the MJCF, so MJX
(``mjx.put_model``) and CPU MuJoCo read the very same values.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np

from armhand_jax.errors import ConfigError

SOLVERS = ("newton", "cg")
# config name -> MJCF keyword
_MJCF_WORD = {"newton": "Newton", "cg": "CG", "euler": "Euler", "implicitfast": "implicitfast",
              "rk4": "RK4", "pyramidal": "pyramidal", "elliptic": "elliptic"}
INTEGRATORS = ("euler", "implicitfast", "rk4")
CONES = ("pyramidal", "elliptic")

# The solver-related keys a world builder reads from the sim section, with their defaults.
SIM_KEYS = {
    "timestep": 0.001,
    "integrator": "euler",
    "solver": "newton",
    "iterations": 8,
    "ls_iterations": 16,
    "tolerance": 1e-8,
    "cone": "elliptic",
    "eulerdamp": True,
}


def fmt(x) -> str:
    """Space-separated numbers for MJCF attributes (17 significant digits, so nothing is lost)."""
    arr = np.atleast_1d(np.asarray(x, dtype=float))
    return " ".join(f"{v:.17g}" for v in arr)


def contact_friction(sliding: float, torsional: float = 0.005, rolling: float = 1e-4) -> list:
    """The five friction coefficients of a ``<pair>`` (sliding twice, torsional, rolling
    twice), each at least ``mujoco.mjMINMU`` (1e-5). MuJoCo C raises smaller ones to that
    bound when it builds the constraints; MJX takes them as they are, and its elliptic cone
    with a zero coefficient steps differently from MuJoCo C (the planar ellipse world with
    friction 0: joint positions 1.8 apart after 10 steps, 1.4e-7 with 1e-5). So a
    frictionless pair (``friction: 0``) steps alike in both engines."""
    import mujoco

    lo = float(mujoco.mjMINMU)
    return [max(float(v), lo) for v in (sliding, sliding, torsional, rolling, rolling)]


def sim_settings(sim: Mapping | None) -> dict:
    """The solver settings of a sim section, defaults filled in and values checked."""
    sim = dict(sim or {})
    out = {k: sim.get(k, v) for k, v in SIM_KEYS.items()}
    if out["solver"] not in SOLVERS:
        raise ConfigError(f"sim.solver: {out['solver']!r} is not a solver; valid: "
                          + ", ".join(repr(s) for s in SOLVERS))
    if out["integrator"] not in INTEGRATORS:
        raise ConfigError(f"sim.integrator: {out['integrator']!r} is not an integrator; valid: "
                          + ", ".join(repr(s) for s in INTEGRATORS))
    if out["cone"] not in CONES:
        raise ConfigError(f"sim.cone: {out['cone']!r} is not a friction cone; valid: "
                          + ", ".join(repr(s) for s in CONES))
    if not float(out["timestep"]) > 0:
        raise ConfigError(f"sim.timestep must be positive, got {out['timestep']!r}")
    for k in ("iterations", "ls_iterations"):
        if int(out[k]) < 1:
            raise ConfigError(f"sim.{k} must be at least 1, got {out[k]!r}")
    return out


def option_block(sim: Mapping | None, gravity: Iterable[float]) -> str:
    """The MJCF ``<option>`` element (with its ``<flag>``) for the given sim settings."""
    s = sim_settings(sim)
    w = _MJCF_WORD
    flag = "" if s["eulerdamp"] else '\n    <flag eulerdamp="disable"/>'
    return (
        f'<option timestep="{fmt(s["timestep"])}" integrator="{w[s["integrator"]]}" '
        f'solver="{w[s["solver"]]}" iterations="{int(s["iterations"])}" '
        f'ls_iterations="{int(s["ls_iterations"])}" tolerance="{fmt(s["tolerance"])}" '
        f'cone="{s["cone"]}" gravity="{fmt(gravity)}">{flag}\n  </option>'
    )


def keyframe_block(qpos, ctrl, name: str = "grasp") -> str:
    """A ``<keyframe>`` element holding one key (the initial state of a world)."""
    return (f'  <keyframe>\n    <key name="{name}" qpos="{fmt(qpos)}" ctrl="{fmt(ctrl)}"/>\n'
            f"  </keyframe>\n")
