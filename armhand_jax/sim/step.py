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

import functools
import importlib.metadata
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx
from mujoco.mjx._src import collision_driver, constraint, passive, sensor, smooth, solver, support
from mujoco.mjx._src import forward as mjx_forward
from mujoco.mjx._src.types import (
    ConeType,
    DataJAX,
    DisableBit,
    IntegratorType,
    OptionJAX,
    SolverType,
)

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
# Linesearch and constraint solver with a fixed iteration count
# ----------------------------------------------------------------------------------------------
def _elliptic_middle_zone(dm, mu, n, t, tsqr, v0, uv, vv, alpha, middle_zone):
    """Cost and its first and second derivative along the search direction of the contacts in
    the middle zone of the elliptic cone (MJX's ``_LSPoint.create``, CGEval in MuJoCo C),
    summed over contacts. All arguments are per contact, shape ``(n_contacts,)``, except the
    scalar step ``alpha``: ``n``, ``t`` and ``tsqr`` the normal component, the tangential norm
    and its square of the cone-scaled constraint force at ``alpha``; ``v0``, ``uv``, ``vv``
    the search-direction terms; ``dm`` the cone's diagonal weights.

    CHANGED from MJX: the tangential norm divides only in the middle zone. MJX divides by
    ``t`` and ``tsqr`` in every contact (with ``mjMINVAL`` only where they are exactly zero)
    and multiplies the result by a zero weight outside the zone. The value is the same, but
    where ``tsqr`` is tiny and positive (a tangential force that rounding leaves at 1e-13, not
    0) the reverse pass of ``1 / tsqr`` overflows, and the zero weight's cotangent times
    infinity is NaN. Outside the zone ``t`` and ``tsqr`` are replaced by 1 before dividing
    (the double-``where`` trick). Inside it the forward values are MJX's bit for bit."""
    t_div = jnp.where(middle_zone, t, 1.0)
    tsqr_div = jnp.where(middle_zone, tsqr, 1.0)
    n1 = v0
    t1 = (uv + alpha * vv) / t_div
    t2 = vv / t_div - (uv + alpha * vv) * t1 / tsqr_div
    dm = dm * middle_zone
    nmt = n - mu * t
    cost = 0.5 * jnp.sum(dm * jnp.square(nmt))
    deriv_0 = jnp.sum(dm * nmt * (n1 - mu * t1))
    deriv_1 = jnp.sum(dm * (jnp.square(n1 - mu * t1) - nmt * mu * t2))
    return cost, deriv_0, deriv_1


def _ls_point(
        m: mjx.Model,
        d: mjx.Data,
        ctx: solver.Context,
        alpha: jax.Array,
        jv: jax.Array,
        quad: jax.Array,
        quad_gauss: jax.Array,
        uu: jax.Array,
        v0: jax.Array,
        uv: jax.Array,
        vv: jax.Array,
) -> solver._LSPoint:
    """MJX's ``solver._LSPoint.create`` (mujoco-mjx 3.17.0), ported with two changes marked
    CHANGED: the tangential force norm of the elliptic cone is gradient-safe at zero, and its
    middle-zone terms divide by it only in that zone (:func:`_elliptic_middle_zone`)."""
    # roughly corresponds to CGEval in mujoco/src/engine/engine_solver.c
    if not isinstance(m._impl, mjx_forward.ModelJAX) or not isinstance(d._impl, DataJAX):
        raise ValueError('LSPoint requires JAX backend implementation.')

    cost, deriv_0, deriv_1 = 0.0, 0.0, 0.0
    quad_total = quad_gauss
    x = ctx.Jaref + alpha * jv
    active = (x < 0).at[: d._impl.ne + d._impl.nf].set(True)

    dof_fl, ten_fl = m._impl.dof_hasfrictionloss, m._impl.tendon_hasfrictionloss
    if (dof_fl.any() or ten_fl.any()) and not (
            m.opt.disableflags & DisableBit.FRICTIONLOSS
    ):
        f = d._impl.efc_frictionloss
        r = 1.0 / (d._impl.efc_D + (d._impl.efc_D == 0.0) * mujoco.mjMINVAL)
        rf, z = r * f, jnp.zeros_like(f)
        linear_neg = (x <= -rf)[:, None]
        linear_pos = (x >= rf)[:, None]
        qf = linear_neg * jnp.array([f * (-0.5 * rf - ctx.Jaref), -f * jv, z]).T
        qf += linear_pos * jnp.array([f * (-0.5 * rf + ctx.Jaref), f * jv, z]).T
        quad = jnp.where((linear_neg | linear_pos) & (f[:, None] > 0), qf, quad)

    if m.opt.cone == ConeType.ELLIPTIC:
        mu, u0 = ctx.fri[:, 0], ctx.u[:, 0]
        n = u0 + alpha * v0
        tsqr = uu + alpha * (2 * uv + alpha * vv)
        # CHANGED from MJX: sqrt has an infinite derivative at 0 (no tangential force), which
        # the reverse pass turns into NaN; the double where keeps value and gradient finite.
        pos = tsqr > 0
        t = jnp.where(pos, jnp.sqrt(jnp.where(pos, tsqr, 1.0)), 0.0)  # tangential force

        bottom_zone = ((tsqr <= 0) & (n < 0)) | ((tsqr > 0) & ((mu * n + t) <= 0))
        middle_zone = (tsqr > 0) & (n < (mu * t)) & ((mu * n + t) > 0)

        # quadratic cost for equality, friction, limits, frictionless contacts
        dim1 = d._impl.contact.efc_address[d._impl.contact.dim == 1]
        nefl = d._impl.ne + d._impl.nf + d._impl.nl
        active = active.at[nefl:].set(False).at[dim1].set(active[dim1])
        quad_efld = jax.vmap(jnp.multiply)(quad, active)
        quad_total += jnp.sum(quad_efld, axis=0)
        # elliptic bottom zone: quadratic cost
        efc_elliptic = d._impl.contact.efc_address[d._impl.contact.dim > 1]
        quad_c = jax.vmap(jnp.multiply)(quad[efc_elliptic], bottom_zone)
        quad_total += jnp.sum(quad_c, axis=0)
        # elliptic middle zone
        cost, deriv_0, deriv_1 = _elliptic_middle_zone(ctx.dm, mu, n, t, tsqr, v0, uv, vv,
                                                       alpha, middle_zone)
    elif m.opt.cone == ConeType.PYRAMIDAL:
        quad = jax.vmap(jnp.multiply)(quad, active)  # only active
        quad_total += jnp.sum(quad, axis=0)
    else:
        raise NotImplementedError(f'unsupported cone type: {m.opt.cone}')

    alpha_sq = alpha * alpha
    cost += alpha_sq * quad_total[2] + alpha * quad_total[1] + quad_total[0]
    deriv_0 += 2 * alpha * quad_total[2] + quad_total[1]
    deriv_1 += 2 * quad_total[2] + (quad_total[2] == 0) * mujoco.mjMINVAL

    return solver._LSPoint(alpha=alpha, cost=cost, deriv_0=deriv_0, deriv_1=deriv_1)


def _linesearch(m: mjx.Model, d: mjx.Data, ctx: solver.Context) -> solver.Context:
    """MJX's zoom linesearch (``solver._linesearch`` of mujoco-mjx 3.17.0), ported with one
    change marked CHANGED below: its acceptance tolerance is excluded from differentiation.

    Args:
        m: model defining search options and other needed terms
        d: data with inertia matrix and other needed terms
        ctx: current solver context

    Returns:
        updated context with new qacc, Ma, Jaref
    """
    if (
            not isinstance(m._impl, mjx_forward.ModelJAX)
            or not isinstance(d._impl, DataJAX)
            or not isinstance(m.opt._impl, OptionJAX)
    ):
        raise ValueError('_lineasearch requires JAX backend implementation.')

    smag = solver.math.norm(ctx.search) * solver._trace_m(m, d)
    gtol = m.opt.tolerance * m.opt.ls_tolerance * smag

    # compute Mv, Jv
    mv = support.mul_m(m, d, ctx.search)
    jv = d._impl.efc_J @ ctx.search

    # prepare quadratics
    quad_gauss = jnp.stack((
            ctx.gauss,
            jnp.dot(ctx.search, ctx.Ma) - jnp.dot(ctx.search, d.qfrc_smooth),
            0.5 * jnp.dot(ctx.search, mv),
    ))
    quad = jnp.stack((0.5 * ctx.Jaref * ctx.Jaref, jv * ctx.Jaref, 0.5 * jv * jv))
    quad = (quad * d._impl.efc_D).T
    uu, v0, uv, vv = 0.0, 0.0, 0.0, 0.0
    if m.opt.cone == ConeType.ELLIPTIC:
        mask = d._impl.contact.dim > 1
        # complete vector quadratic (for bottom zone)
        efc_con, efc_fri = [], []
        for condim, addr in zip(
                d._impl.contact.dim[mask], d._impl.contact.efc_address[mask], strict=True
        ):
            efc_con.extend([addr] * (condim - 1))
            efc_fri.extend(range(addr + 1, addr + condim))
        quad = quad.at[jnp.array(efc_con)].add(quad[jnp.array(efc_fri)])

        # rescale to make primal cone circular
        # to prevent out of range append zeros to jv
        jv_fn = jax.vmap(
                lambda x: jax.lax.dynamic_slice(
                        jnp.concatenate((jv, jnp.zeros(3))), (x,), (6,)
                )
        )
        efc_elliptic = d._impl.contact.efc_address[mask]
        v = jv_fn(efc_elliptic) * ctx.fri
        uu = jnp.sum(ctx.u[:, 1:] * ctx.u[:, 1:], axis=1)
        v0 = v[:, 0]
        uv = jnp.sum(ctx.u[:, 1:] * v[:, 1:], axis=1)
        vv = jnp.sum(v[:, 1:] * v[:, 1:], axis=1)

    point_fn = lambda a: _ls_point(m, d, ctx, a, jv, quad, quad_gauss, uu, v0, uv, vv)
    # initialize interval
    p0 = point_fn(jnp.array(0.0))

    # set acceptance tolerance to avoid exceeding gtol in f32: Cauchy-Schwarz
    # bound on the derivative magnitude of the active constraint rows at alpha = 0
    # CHANGED from MJX: the acceptance tolerance is a threshold, not a quantity to
    # differentiate; with no active constraint row rows_0 * rows_2 = 0 and the reverse pass
    # of MJX's sqrt sends 0 * inf = NaN into every gradient (planar world at its keyframe).
    sg = jax.lax.stop_gradient
    rows_0 = sg(jnp.maximum(p0.cost - quad_gauss[0], 0.0))
    rows_2 = sg(jnp.maximum(0.5 * p0.deriv_1 - quad_gauss[2], 0.0))
    dmag = 2.0 * jnp.sqrt(rows_0 * rows_2) + jnp.abs(sg(quad_gauss[1]))
    gtol_accept = sg(jnp.maximum(gtol, 8 * jnp.finfo(dmag.dtype).eps * dmag))

    def cond(ctx: solver._LSContext) -> jax.Array:
        done = ctx.ls_iter >= m.opt.ls_iterations
        done |= ~ctx.swap  # if we did not adjust the interval
        done |= (jnp.abs(ctx.lo.deriv_0) < gtol_accept) & (ctx.lo.cost < p0.cost)
        done |= (jnp.abs(ctx.hi.deriv_0) < gtol_accept) & (ctx.hi.cost < p0.cost)

        return ~done

    def body(ctx: solver._LSContext) -> solver._LSContext:
        # always compute new bracket boundaries and a midpoint
        lo, hi = ctx.lo, ctx.hi
        lo_next = point_fn(lo.alpha - lo.deriv_0 / lo.deriv_1)
        hi_next = point_fn(hi.alpha - hi.deriv_0 / hi.deriv_1)
        mid = point_fn(0.5 * (lo.alpha + hi.alpha))

        # swap lo/hi if the derivative points to a narrower bracket width
        in_bracket = lambda x, y: ((x < y) & (y < 0) | (x > y) & (y > 0))
        swap_lo_next = in_bracket(lo.deriv_0, lo_next.deriv_0)
        lo = jax.tree_util.tree_map(
                lambda x, y: jnp.where(swap_lo_next, y, x), lo, lo_next
        )
        swap_lo_mid = in_bracket(lo.deriv_0, mid.deriv_0)
        lo = jax.tree_util.tree_map(
                lambda x, y: jnp.where(swap_lo_mid, y, x), lo, mid
        )
        swap_lo_hi_next = in_bracket(lo.deriv_0, hi_next.deriv_0)
        lo = jax.tree_util.tree_map(
                lambda x, y: jnp.where(swap_lo_hi_next, y, x), lo, hi_next
        )
        # also accept a Newton step that crosses the minimizer from an undershooting
        # hi, turning the one-sided search into an opposite-sign bracket
        swap_hi_next = in_bracket(hi.deriv_0, hi_next.deriv_0) | (
                (hi.deriv_0 < 0) & (hi_next.deriv_0 > 0)
        )
        hi = jax.tree_util.tree_map(
                lambda x, y: jnp.where(swap_hi_next, y, x), hi, hi_next
        )
        swap_hi_mid = in_bracket(hi.deriv_0, mid.deriv_0)
        hi = jax.tree_util.tree_map(
                lambda x, y: jnp.where(swap_hi_mid, y, x), hi, mid
        )
        swap_hi_lo_next = in_bracket(hi.deriv_0, lo_next.deriv_0)
        hi = jax.tree_util.tree_map(
                lambda x, y: jnp.where(swap_hi_lo_next, y, x), hi, lo_next
        )
        swap = swap_lo_next | swap_lo_mid | swap_lo_hi_next
        swap = swap | swap_hi_next | swap_hi_mid | swap_hi_lo_next

        # accept the lowest-cost converged candidate regardless of derivative sign
        cand = jax.tree_util.tree_map(lambda *x: jnp.stack(x), lo_next, hi_next, mid)
        converged = (jnp.abs(cand.deriv_0) < gtol_accept) & (cand.cost < p0.cost)
        best = jnp.argmin(jnp.where(converged, cand.cost, jnp.inf))
        best = jax.tree_util.tree_map(lambda x: x[best], cand)
        done = converged.any()
        lo = jax.tree_util.tree_map(lambda x, y: jnp.where(done, y, x), lo, best)
        hi = jax.tree_util.tree_map(lambda x, y: jnp.where(done, y, x), hi, best)
        swap = swap & ~done

        ctx = ctx.replace(lo=lo, hi=hi, swap=swap, ls_iter=ctx.ls_iter + 1)

        return ctx

    lo = point_fn(p0.alpha - p0.deriv_0 / p0.deriv_1)
    lesser_fn = lambda x, y: jnp.where(lo.deriv_0 < p0.deriv_0, x, y)
    hi = jax.tree_util.tree_map(lesser_fn, p0, lo)
    lo = jax.tree_util.tree_map(lesser_fn, lo, p0)
    ls_ctx = solver._LSContext(lo=lo, hi=hi, swap=jnp.array(True), ls_iter=0)
    ls_ctx = solver._while_loop_scan(cond, body, ls_ctx, m.opt.ls_iterations)

    # move to new solution if improved
    lo, hi = ls_ctx.lo, ls_ctx.hi
    improved = (lo.cost < p0.cost) | (hi.cost < p0.cost)
    alpha = jnp.where(lo.cost < hi.cost, lo.alpha, hi.alpha)
    qacc = ctx.qacc + improved * ctx.search * alpha
    ma = ctx.Ma + improved * mv * alpha
    jaref = ctx.Jaref + improved * jv * alpha

    ctx = ctx.replace(qacc=qacc, Ma=ma, Jaref=jaref)

    return ctx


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
        ctx = _linesearch(m, d, ctx)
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
_INTERNALS = (solver.Context, solver._LSPoint, solver._LSContext, solver._trace_m,
              solver.math, solver._update_constraint,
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


@functools.partial(jax.custom_vjp, nondiff_argnums=(1,))
def decay_gradient(x: jax.Array, gamma: float) -> jax.Array:
    """The identity on ``x`` in the forward pass; in reverse mode its cotangent is multiplied
    by ``gamma`` (a static float in [0, 1]).

    Placed on the carried state at each control period of a rollout
    (``SimConfig.gradient_decay``), the sensitivity of a later loss to an earlier state, and so
    to the params through it, decays as ``gamma**k`` over ``k`` periods: the temporal gradient
    decay (soft truncation of backpropagation through time) used against the exploding
    gradients of long contact-rich horizons. ``gamma = 1`` is the exact gradient, ``0`` the
    one-period truncated one. The value is never changed, bit for bit."""
    return x


def _decay_fwd(x, gamma):
    return x, None


def _decay_bwd(gamma, _, ct):
    return (ct * jnp.asarray(gamma, ct.dtype),)


decay_gradient.defvjp(_decay_fwd, _decay_bwd)


def decay_tree_gradient(tree, gamma: float):
    """:func:`decay_gradient` on every inexact (floating) leaf of ``tree``; integer and bool
    leaves (keys, counters, flags) pass untouched."""
    def one(x):
        if isinstance(x, jax.Array | np.ndarray) and jnp.issubdtype(x.dtype, jnp.inexact):
            return decay_gradient(x, float(gamma))
        return x
    return jax.tree_util.tree_map(one, tree)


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
