"""The complete chapter 3 motion planner: CLIK (3.6)/(3.3) + task priority (3.20) + supervisor.

A :class:`PlannerModel` holds the problem's static callables (the whole-system extended-finger
kinematics, the task functions, the constraint costs) and the weight diagonal W; a
:class:`PlannerParams` pytree holds every gain and threshold (a later tuning issue differentiates
with respect to it). :func:`planner_step` advances the planned configuration q~_d one sample;
:func:`plan` runs it in ``lax.scan``.

The planner is a reference generator: it integrates its own q~_d = [q_d; eta_d] and never reads
the plant (the thesis's scheme has no object feedback).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from armhand_jax.errors import InputError
from armhand_jax.planner.clik import clik_reference, planned_velocity
from armhand_jax.planner.supervisor import (
    SupervisorInfo,
    SupervisorParams,
    SupervisorState,
    supervisor_init,
    supervisor_update,
)
from armhand_jax.planner.tasks import constraint_cost, task_jacobian

Array = jax.Array


class MainTask(NamedTuple):
    """The main (object) task at q~_d: quantities of (3.2)-(3.6) for the N extended fingers."""

    J: Array  # (d, n~) J~ of (3.2)
    G: Array  # (d, d) G~ of (3.2)
    error: Array  # (d,) stacked object pose errors e~_o (3.4) (quaternion form (3.6) or minimal)
    xdot_d: Array  # (d,) stacked desired object velocities
    Gamma: Array | None = None  # (d, d) Gamma~ of (3.5) for the minimal form (3.3); None: (3.6)


class PlannerModel(NamedTuple):
    """Static callables of a planning problem.

    main: ``(q~, t) -> MainTask``.
    tasks: tuple of ``(q~, task_params_h) -> sigma_h`` (m_h,), in priority order; desired
      values are ``PlannerParams.task_desired``.
    costs: ``(q~, cost_params) -> (S,)`` the constraint costs C_s of (3.9).
    weights: (n~,) diagonal of W (3.2.4).
    """

    main: Callable[[Array, Array], MainTask]
    tasks: tuple[Callable[[Array, Any], Array], ...]
    costs: Callable[[Array, Any], Array]
    weights: np.ndarray


class PlannerParams(NamedTuple):
    """Every gain and threshold of the planner (all positive unless noted)."""

    K_o: Array  # (d,) or () object pose gain (3.3)/(3.6)
    task_gains: tuple[Array, ...]  # per task (m_h,) or () diagonal K_th (3.7)
    task_desired: tuple[Array, ...]  # per task (m_h,) desired sigma_thd (any sign)
    task_params: tuple[Any, ...]  # per task: the task's own parameters (thresholds, targets)
    cost_params: Any  # parameters of the constraint costs (limits, delta, d_s, ...)
    gammas: Array  # (S,) weights of (3.9)
    k_grad: Array  # () gain of the constraint term (3.10)
    damping: Array  # () damping of J~^+ (0: the thesis's pseudo-inverse)
    task_damping: Array  # () damping of the task pseudo-inverses and augmented projectors
    supervisor: SupervisorParams


class PlannerState(NamedTuple):
    q: Array  # (n~,) planned q~_d
    supervisor: SupervisorState


class PlannerOutput(NamedTuple):
    """Per-step record of :func:`planner_step` (at time kT, before the update)."""

    q: Array  # (n~,) q~_d(k)
    qdot: Array  # (n~,) qdot~_d(k) of (3.20)
    main_residual: Array  # (d,) J~ qdot~_d - G~^T xdot_c: 0 when the main task is exact
    error: Array  # (d,) object pose errors
    sigmas: tuple[Array, ...]  # per task sigma_h
    costs: Array  # (S,) C_s
    cost: Array  # () C_Sigma
    active: Array  # (m,) stack membership used at this step
    rho: Array  # (m,) smooth gains used at this step
    supervisor: SupervisorInfo


def cost_sigma(model: PlannerModel, params: PlannerParams, q: Array) -> Array:
    """C_Sigma(q~) of (3.9) with the model's costs and the params' weights."""
    return constraint_cost(model.costs(q, params.cost_params), params.gammas)


def planner_init(
    model: PlannerModel, q0: Array, active: Array | None = None, rho: Array | None = None
) -> PlannerState:
    """State at t = 0: q~_d = q0 and the given tasks in the stack (all by default) with smooth
    gains ``rho`` (default: fully on; 0 fades the tasks in as (3.17) with tau = 0)."""
    q0 = jnp.asarray(q0)
    if q0.shape != np.shape(model.weights):
        raise InputError(
            f"q0 has shape {q0.shape}; the model's weights say q~ has {np.shape(model.weights)}"
        )
    return PlannerState(q0, supervisor_init(len(model.tasks), active, rho))


def planner_step(
    model: PlannerModel,
    params: PlannerParams,
    state: PlannerState,
    t: Array,
    dt: float,
) -> tuple[PlannerState, PlannerOutput]:
    """Advance q~_d by one sample: law (3.20) with the current rho, then the supervisor."""
    q = state.q
    main = model.main(q, t)
    xdot_c = clik_reference(main.xdot_d, main.error, params.K_o, main.Gamma)
    sig_jac = [
        task_jacobian(fn, q, p) for fn, p in zip(model.tasks, params.task_params, strict=True)
    ]
    sigmas = tuple(s for s, _ in sig_jac)
    jacs = [J for _, J in sig_jac]
    errors = [jnp.asarray(sd) - s for sd, s in zip(params.task_desired, sigmas, strict=True)]
    vels = [k * e for k, e in zip(params.task_gains, errors, strict=True)]
    cost_fn = lambda x: cost_sigma(model, params, x)
    costs = model.costs(q, params.cost_params)
    grad_c = jax.grad(cost_fn)(q)
    sup = state.supervisor
    pv = planned_velocity(
        main.J, main.G, xdot_c, jacs, vels, sup.rho, grad_c, params.k_grad,
        jnp.asarray(model.weights), params.damping, params.task_damping,
    )
    sup_next, info = supervisor_update(
        params.supervisor, sup, t, dt, cost_fn, q, pv.qdot, grad_c,
        pv.projection.task_pinvs, errors,
    )
    out = PlannerOutput(
        q=q,
        qdot=pv.qdot,
        main_residual=main.J @ pv.qdot - main.G.T @ xdot_c,
        error=main.error,
        sigmas=sigmas,
        costs=costs,
        cost=constraint_cost(costs, params.gammas),
        active=sup.active,
        rho=sup.rho,
        supervisor=info,
    )
    return PlannerState(q + dt * pv.qdot, sup_next), out


def plan(
    model: PlannerModel,
    params: PlannerParams,
    state: PlannerState,
    dt: float,
    steps: int,
    t0: float = 0.0,
    remat: bool = False,
) -> tuple[PlannerState, PlannerOutput]:
    """Run :func:`planner_step` ``steps`` times in ``lax.scan``; outputs stacked over time.
    ``remat``: recompute each step in the backward pass (``jax.checkpoint``) instead of storing
    its intermediates, so the gradient of a long plan fits in memory."""

    def body(s, k):
        return planner_step(model, params, s, t0 + k * dt, dt)

    if remat:
        body = jax.checkpoint(body)

    return jax.lax.scan(body, state, jnp.arange(steps))
