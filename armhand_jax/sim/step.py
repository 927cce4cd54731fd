"""The differentiable physics step: MJX's pipeline with a fixed-iteration constraint solver.

THIS MODULE LEANS ON MJX INTERNALS (``mujoco.mjx._src``). It was written against
mujoco-mjx 3.17.x and refuses to import against another minor version: on an MJX upgrade,
re-read ``mujoco/mjx/_src/solver.py`` and ``forward.py``, port the changes, and rerun
``tests/test_sim_step.py`` (which checks this step against plain ``mjx.step``).

Why it exists (DESIGN.md section 5): MJX's constraint solver iterates in a ``lax.while_loop``,
which has no reverse-mode derivative, and its 1-iteration shortcut diverges on the grasp worlds.
:func:`solve` below is MJX's ``solver.solve`` with the ``while_loop`` replaced by a
fixed-length ``lax.scan`` whose body becomes a no-op once MJX's own stopping test is met
(MJX's ``_while_loop_scan``, already used by its line search). The forward pass is therefore
the same computation as ``mjx.step`` (same iterates, same early stop), and reverse mode works.

The step is split as MuJoCo C splits ``mj_step`` into ``mj_step1`` / ``mj_step2``:

* :func:`step1` -- position- and velocity-dependent stages (kinematics, collision, constraint
  rows, passive forces, bias forces, position/velocity sensors), i.e. everything a sensor
  reads at the current state;
* :func:`step2` -- actuation, smooth acceleration, constraint solve, acceleration sensors and
  integration (Euler or implicitfast), i.e. everything that depends on the control.

``step2(m, step1(m, d))`` performs exactly the operations of ``mjx.step(m, d)``. The rollout
uses the split so that sensors see the state at the control instant and the controller's
command enters the same step, as in ``mj_step1``/``mj_step2`` in the MuJoCo validation path.

:func:`guarded` wraps a function of one world in a custom VJP that zeroes every input
cotangent of a world whose output is flagged as diverged (the gradient-side half of the
double-``where`` trick: a diverged world's NaNs never reach the gradient, even in the step in
which it first diverges).
"""

from __future__ import annotations

import importlib.metadata
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx
from mujoco.mjx._src import collision_driver, constraint, passive, sensor, smooth, solver, support
from mujoco.mjx._src import forward as mjx_forward
from mujoco.mjx._src.types import DataJAX, DisableBit, IntegratorType, OptionJAX, SolverType

from armhand_jax.errors import InputError

MJX_VERSION_WRITTEN_FOR = "3.17"


def _check_mjx_version() -> str:
    try:
        version = importlib.metadata.version("mujoco-mjx")
    except importlib.metadata.PackageNotFoundError:  # pragma: no cover - source installs
        version = getattr(mjx, "__version__", "unknown")
    want = MJX_VERSION_WRITTEN_FOR
    if not (version == want or version.startswith(want + ".")):
        raise ImportError(
            f"armhand_jax.sim.step was written for mujoco-mjx {MJX_VERSION_WRITTEN_FOR}.x and "
            f"uses its internals; found mujoco-mjx {version}. Port sim/step.py to this version "
            "(compare mujoco/mjx/_src/solver.py and forward.py) and rerun tests/test_sim_step.py.")
    return version


MJX_VERSION = _check_mjx_version()


# ----------------------------------------------------------------------------------------------
# Constraint solver with a fixed iteration count
# ----------------------------------------------------------------------------------------------
def solve(m: mjx.Model, d: mjx.Data, iterations: int | None = None) -> mjx.Data:
    """MJX's primal Newton/CG constraint solve with at most ``iterations`` iterations run as a
    fixed-length ``lax.scan`` (reverse-differentiable). Same iterates and stopping test as
    ``mujoco.mjx._src.solver.solve``; ``iterations`` defaults to ``m.opt.iterations``.

    Port of ``solver.solve`` from mujoco-mjx 3.17.0; only the loop construct differs.
    """
    _check_solver(m)
    iters = int(m.opt.iterations if iterations is None else iterations)
    if iters < 1:
        raise InputError(f"solver iterations must be >= 1, got {iters}")

    def cond(ctx: solver.Context) -> jax.Array:
        improvement = solver._rescale(m, d, ctx.prev_cost - ctx.cost)
        gradient = solver._rescale(m, d, solver.math.norm(ctx.grad))
        done = ctx.solver_niter >= iters
        done |= improvement < m.opt.tolerance
        done |= gradient < m.opt.tolerance
        return ~done

    def body(ctx: solver.Context) -> solver.Context:
        ctx = solver._linesearch(m, d, ctx)
        ctx = solver._update_constraint(m, d, ctx)
        ctx = solver._update_gradient(m, d, ctx)
        # Newton only (CG rejected above): search along the preconditioned gradient.
        return ctx.replace(search=-ctx.Mgrad, solver_niter=ctx.solver_niter + 1)

    qacc = d.qacc_smooth
    if not m.opt.disableflags & DisableBit.WARMSTART:
        warm = solver.Context.create(m, d.replace(qacc=d.qacc_warmstart), grad=False)
        smth = solver.Context.create(m, d.replace(qacc=d.qacc_smooth), grad=False)
        qacc = jnp.where(warm.cost < smth.cost, d.qacc_warmstart, d.qacc_smooth)
    d = d.replace(qacc=qacc)

    ctx = solver.Context.create(m, d)
    if iters == 1:
        ctx = body(ctx)  # as MJX: one unconditional iteration
    else:
        ctx = solver._while_loop_scan(cond, body, ctx, iters)

    return d.tree_replace({
        "qfrc_constraint": ctx.qfrc_constraint,
        "qacc": ctx.qacc,
        "_impl.efc_force": ctx.efc_force,
    })


# ----------------------------------------------------------------------------------------------
# The step, split as mj_step1 / mj_step2
# ----------------------------------------------------------------------------------------------
def _check_solver(m: mjx.Model) -> None:
    if not isinstance(m.opt._impl, OptionJAX):
        raise InputError("the differentiable step needs an MJX model with impl='jax'")
    if m.opt.solver == SolverType.CG:
        raise InputError("the CG solver is not supported by the differentiable step (its "
                         "Polak-Ribiere update is not ported); use the Newton solver "
                         "(<option solver=\"Newton\"/>)")


def _check_model(m: mjx.Model, d: mjx.Data) -> None:
    if not isinstance(m._impl, mjx_forward.ModelJAX) or not isinstance(d._impl, DataJAX):
        raise InputError("the differentiable step needs MJX model and data with impl='jax' "
                         "(mjx.put_model(m, impl='jax'))")
    _check_solver(m)
    if m.opt.integrator not in (IntegratorType.EULER, IntegratorType.IMPLICITFAST):
        raise InputError(f"integrator {IntegratorType(m.opt.integrator).name} is not supported "
                         "by the split step; use Euler or implicitfast (RK4 cannot be split "
                         "into step1/step2, as in MuJoCo C)")


def step1(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """Position- and velocity-dependent stages at the current state (``mj_step1``):
    kinematics, inertia, collision, constraint rows, transmission, position sensors, passive
    and bias forces, velocity sensors. Same calls as the first half of ``mjx.forward``."""
    _check_model(m, d)
    d = mjx_forward.fwd_position(m, d)
    d = sensor.sensor_pos(m, d)
    d = mjx_forward.fwd_velocity(m, d)
    d = sensor.sensor_vel(m, d)
    return d


def step2(m: mjx.Model, d: mjx.Data, iterations: int | None = None) -> mjx.Data:
    """Control-dependent stages and integration (``mj_step2``): actuation, smooth
    acceleration, fixed-iteration constraint solve (:func:`solve`), acceleration sensors, then
    the Euler or implicitfast update. ``d`` must come from :func:`step1`."""
    _check_model(m, d)
    d = mjx_forward.fwd_actuation(m, d)
    d = mjx_forward.fwd_acceleration(m, d)
    if d._impl.efc_J.size == 0:
        d = d.replace(qacc=d.qacc_smooth)
    else:
        d = solve(m, d, iterations)
        d = sensor.sensor_acc(m, d)
    if m.opt.integrator == IntegratorType.EULER:
        return mjx_forward.euler(m, d)
    return mjx_forward.implicit(m, d)


def forward(m: mjx.Model, d: mjx.Data, iterations: int | None = None) -> mjx.Data:
    """``mjx.forward`` with the fixed-iteration solver (no integration)."""
    d = step1(m, d)
    d = mjx_forward.fwd_actuation(m, d)
    d = mjx_forward.fwd_acceleration(m, d)
    if d._impl.efc_J.size == 0:
        return d.replace(qacc=d.qacc_smooth)
    d = solve(m, d, iterations)
    return sensor.sensor_acc(m, d)


def step(m: mjx.Model, d: mjx.Data, iterations: int | None = None) -> mjx.Data:
    """Drop-in, reverse-differentiable ``mjx.step``: ``step2(m, step1(m, d))``."""
    return step2(m, step1(m, d), iterations)


# Names of the MJX internals this module calls (checked to exist at import time so that an
# MJX upgrade that moves them fails loudly here, not deep inside a trace).
_INTERNALS = (solver.Context, solver._linesearch, solver._update_constraint,
              solver._update_gradient, solver._rescale, solver._while_loop_scan,
              mjx_forward.fwd_position, mjx_forward.fwd_velocity, mjx_forward.fwd_actuation,
              mjx_forward.fwd_acceleration, mjx_forward.euler, mjx_forward.implicit,
              sensor.sensor_pos, sensor.sensor_vel, sensor.sensor_acc, smooth, support,
              collision_driver, constraint, passive)


# ----------------------------------------------------------------------------------------------
# Divergence detection and the gradient guard
# ----------------------------------------------------------------------------------------------
class DivergenceLimits(NamedTuple):
    """A world counts as diverged when any entry of its state is non-finite or exceeds these
    magnitudes (SI units: m or rad, m/s or rad/s, m/s^2 or rad/s^2). Chosen far beyond any
    physical motion of the case-study worlds, and far below float32 overflow."""

    qpos: float = 1e3
    qvel: float = 1e4
    qacc: float = 1e8


def is_diverged(d: mjx.Data, limits: DivergenceLimits = DivergenceLimits()) -> jax.Array:
    """() bool: any of qpos, qvel, qacc non-finite or beyond ``limits`` (one world)."""
    def bad(x, lim):
        return ~jnp.all(jnp.isfinite(x)) | jnp.any(jnp.abs(x) > lim)
    return bad(d.qpos, limits.qpos) | bad(d.qvel, limits.qvel) | bad(d.qacc, limits.qacc)


def _select_zero(flag: jax.Array, c):
    """``where(flag, 0, c)`` for a cotangent leaf (float0 leaves of integer inputs pass)."""
    if getattr(c, "dtype", None) == jax.dtypes.float0:
        return c
    return jnp.where(flag, jnp.zeros_like(c), c)


def guarded(fn: Callable[..., tuple[Any, jax.Array]]) -> Callable[..., tuple[Any, jax.Array]]:
    """Wrap ``fn(*args) -> (out, flag)`` (one world; ``flag`` a () bool) in a custom VJP whose
    backward pass returns exactly zero cotangents for every argument when ``flag`` is true.

    The forward pass is ``fn`` unchanged. In reverse mode a world whose computation produced
    non-finite intermediates would otherwise send ``0 * inf = NaN`` back through every op even
    when its output is masked away with ``where``; the guard replaces those cotangents with
    zeros by selection (``where``), which never propagates a NaN. Under ``vmap`` ``flag`` is
    per world, so only the diverged worlds' gradients are cut.
    """

    @jax.custom_vjp
    def wrapped(*args):
        return fn(*args)

    def fwd(*args):
        out, vjp_fn, flag = jax.vjp(lambda *a: fn(*a), *args, has_aux=True)
        return (out, flag), (vjp_fn, flag)

    def bwd(res, cts):
        vjp_fn, flag = res
        ct_out, _ = cts
        ct_out = jax.tree_util.tree_map(lambda c: _select_zero(flag, c), ct_out)
        ct_in = vjp_fn(ct_out)
        return jax.tree_util.tree_map(lambda c: _select_zero(flag, c), ct_in)

    wrapped.defvjp(fwd, bwd)
    return wrapped


def iterations_of(m: mujoco.MjModel | mjx.Model) -> int:
    """The model's solver iteration count (the fixed count the differentiable step uses)."""
    return int(m.opt.iterations)
