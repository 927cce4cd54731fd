"""Task-sequencing supervisor with smooth task gains (thesis 3.1.1, (3.11)-(3.19)).

The supervisor is pure state carried through ``lax.scan``: which secondary tasks are in the
stack (a float 0/1 mask, so a later relaxation can make it fractional), their smooth gains rho
and the times they last entered or left the stack. Every threshold and rate is a leaf of
:class:`SupervisorParams`.

Each hard decision lives in one small function so that a temperature-controlled relaxation can
replace it for gradient-based tuning: :func:`at_or_above` (removal test (3.12)),
:func:`at_or_below` (reinsertion test (3.16)) and :func:`select_max` (choice of the task with the
largest compatibility metric (3.14)). Their surrogates (:func:`soft_at_or_above`,
:func:`soft_at_or_below`, :func:`soft_select_max`, combined in :func:`relaxed_decisions`) are
used where ``SupervisorParams.temperature`` > 0; at the default 0 the supervisor is the hard one
of the thesis, bit for bit (validation always runs it so).

Order of one supervisor step at time kT, given the planned velocity ``qdot~_d(k)`` of (3.20)
computed with the current rho:

1. lower layer: predict ``q^(k+1) = q~_d(k) + T qdot~_d(k)`` (3.11); if
   ``C_Sigma(q^) >= C_high`` (3.12), remove the active task with the largest
   ``M_h = ||grad C_Sigma J_th^+||`` (3.14); a task whose metric is (numerically) zero is
   annihilating with the constraints (3.13) and is kept, since removing it frees nothing
   (in the thesis's Fig. 3.4 the task that never affects the constraints is never removed);
2. upper layer (only in steps where nothing was removed): every task out of the stack with
   ``C_Sigma(q~_d + s J_th^+ e_th) <= C_low`` (3.15)-(3.16) is pushed back, keeping its priority
   (s = 1 as printed; ``reinsert_step`` scales it);
3. rho follows ``rho_dot + mu rho = mu a`` with a the new membership, integrated exactly over
   the step (3.17)-(3.18); starting from 0 or 1 this is the closed form (3.19), and unlike
   (3.19) it stays continuous when a task is switched again before rho has settled.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp

from armhand_jax.errors import InputError
from armhand_jax.spatial import safe_norm

Array = jax.Array


class SupervisorParams(NamedTuple):
    """Thresholds and rates of the supervisor; all positive, ``cost_low < cost_high``."""

    cost_high: Array  # C-bar of (3.12): remove a task when the predicted C_Sigma reaches it
    cost_low: Array  # C-underbar of (3.16): reinsert when the predicted C_Sigma is at most this
    mu: Array  # 1/time constant of the smooth gains (3.17)-(3.18), 1/s
    reinsert_step: Array  # scale s of J_th^+ e_th in the reinsertion prediction (3.15); 1 printed
    metric_min: Array  # tasks with M_h <= metric_min (annihilating, (3.13)) are never removed
    # relaxation for gradient tuning (0: the thesis's hard switches, the default): the width of
    # the removal / reinsertion sigmoids relative to C-bar / C-underbar and of the softmax of
    # (3.14) relative to the largest metric; see :func:`relaxed_decisions`
    temperature: Array | float = 0.0


class SupervisorState(NamedTuple):
    """Supervisor state for m secondary tasks."""

    active: Array  # (m,) 1.0 if the task is in the stack, 0.0 if removed
    rho: Array  # (m,) smooth gains of (3.17)-(3.19), in [0, 1]
    t_switch: Array  # (m,) time of the last insertion (tau) or removal (tau'), s


class SupervisorInfo(NamedTuple):
    """What the supervisor saw and did in one step."""

    cost_predicted: Array  # () C_Sigma(q^(k+1)) of (3.11)-(3.12)
    remove: Array  # () 1.0 if (3.12) held
    metrics: Array  # (m,) compatibility metrics M_h (3.14)
    removed: Array  # (m,) one-hot of the task removed this step (zeros if none)
    cost_reinsert: Array  # (m,) C_Sigma(q^_th(k+1)) of (3.15)
    reinserted: Array  # (m,) tasks pushed back this step


def supervisor_params(
    cost_high: float,
    cost_low: float,
    mu: float,
    reinsert_step: float = 1.0,
    metric_min: float = 1e-9,
    temperature: float = 0.0,
) -> SupervisorParams:
    """Build :class:`SupervisorParams` from numbers, checking ``0 <= cost_low < cost_high``
    (``temperature`` > 0 relaxes the switches, :func:`relaxed_decisions`; 0 keeps them hard)."""
    if not (cost_low < cost_high):
        raise InputError(
            f"the reinsertion threshold cost_low ({cost_low}) must be below the removal "
            f"threshold cost_high ({cost_high}), as (3.16) requires (C-underbar < C-bar)"
        )
    if mu <= 0 or reinsert_step <= 0:
        raise InputError(f"mu ({mu}) and reinsert_step ({reinsert_step}) must be positive")
    if temperature < 0:
        raise InputError(f"temperature ({temperature}) must be >= 0 (0: hard switches)")
    f = lambda x: jnp.asarray(x, dtype=float)
    return SupervisorParams(f(cost_high), f(cost_low), f(mu), f(reinsert_step), f(metric_min),
                            f(temperature) if temperature else 0.0)


def supervisor_init(
    m: int, active: Sequence[bool] | Array | None = None, rho: Array | float | None = None
) -> SupervisorState:
    """Initial state: the given tasks in the stack (all if ``active`` is None) with smooth gains
    ``rho`` (default: equal to the membership, i.e. fully on). ``rho = 0`` with the tasks in the
    stack is the reactivation of (3.17) at tau = 0: the tasks fade in from the start."""
    a = jnp.ones((m,)) if active is None else jnp.asarray(active, dtype=float)
    if a.shape != (m,):
        raise InputError(f"active has shape {a.shape}; expected ({m},), one flag per task")
    r = a if rho is None else jnp.broadcast_to(jnp.asarray(rho, dtype=float), (m,))
    return SupervisorState(a, r, jnp.zeros((m,)))


# ----- the hard switches (one place each, to be relaxed later) --------------------------------
def at_or_above(x: Array, threshold: Array) -> Array:
    """1.0 where ``x >= threshold`` else 0.0: the removal test of (3.12)."""
    return jnp.where(x >= threshold, 1.0, 0.0)


def at_or_below(x: Array, threshold: Array) -> Array:
    """1.0 where ``x <= threshold`` else 0.0: the reinsertion test of (3.16)."""
    return jnp.where(x <= threshold, 1.0, 0.0)


def select_max(metrics: Array, eligible: Array) -> Array:
    """(m,) one-hot of the eligible entry with the largest metric (3.14); zeros if none is."""
    if metrics.shape[0] == 0:
        return metrics
    masked = jnp.where(eligible > 0.5, metrics, -jnp.inf)
    onehot = jax.nn.one_hot(jnp.argmax(masked), metrics.shape[0], dtype=metrics.dtype)
    return onehot * jnp.where(jnp.any(eligible > 0.5), 1.0, 0.0)


# ----- their smooth surrogates (issue 8: gradient tuning of the thresholds) --------------------
def _safe_width(width: Array) -> Array:
    return jnp.where(width > 0, width, 1.0)


def soft_at_or_above(x: Array, threshold: Array, width: Array) -> Array:
    """``sigmoid((x - threshold) / width)``: :func:`at_or_above` with a transition ``width``
    (in the units of ``x``); the hard test where ``width <= 0``."""
    w = _safe_width(width)
    return jnp.where(width > 0, jax.nn.sigmoid((x - threshold) / w), at_or_above(x, threshold))


def soft_at_or_below(x: Array, threshold: Array, width: Array) -> Array:
    """``sigmoid((threshold - x) / width)``: :func:`at_or_below` relaxed (hard at width 0)."""
    w = _safe_width(width)
    return jnp.where(width > 0, jax.nn.sigmoid((threshold - x) / w), at_or_below(x, threshold))


def soft_select_max(metrics: Array, eligible: Array, temperature: Array) -> Array:
    """(m,) :func:`select_max` relaxed: weights ``e_h exp(M_h / (T M_max)) / sum_j e_j
    exp(M_j / (T M_max))`` over eligibilities ``e`` in [0, 1] (a fractional stack membership),
    times ``max_h e_h`` (nothing is removed when no task is eligible). ``T`` is relative to the
    largest eligible metric ``M_max``, so the weights do not depend on the metrics' units; as
    ``T -> 0`` with 0/1 eligibilities they tend to the one-hot of (3.14); hard at ``T <= 0``."""
    if metrics.shape[0] == 0:
        return metrics
    hard = select_max(metrics, eligible)
    on = eligible > 0
    scale = jnp.max(jnp.where(on, jnp.abs(metrics), 0.0))
    scale = jnp.where(scale > 0, scale, 1.0)
    z = metrics / (scale * _safe_width(temperature))
    z = jnp.where(on, z - jnp.max(jnp.where(on, z, -jnp.inf)), 0.0)
    e = jnp.where(on, eligible * jnp.exp(z), 0.0)
    total = jnp.sum(e)
    soft = jnp.where(total > 0, e / jnp.where(total > 0, total, 1.0), 0.0) * jnp.max(eligible)
    return jnp.where(temperature > 0, soft, hard)


def relaxed_decisions(params: SupervisorParams, c_pred: Array, metrics: Array,
                      active: Array, c_re: Array) -> tuple[Array, Array, Array]:
    """``(remove, removed, reinserted)`` of one supervisor step with the switches of (3.12),
    (3.14) and (3.16) replaced by sigmoids and a softmax at ``params.temperature`` T:

    remove = sigmoid((C_pred - C-bar) / (T C-bar)),
    removed = remove * softmax-select (:func:`soft_select_max`) over the eligible tasks,
    reinserted_h = (1 - a_h) sigmoid((C-underbar - C_h) / (T C-underbar)) (1 - remove).

    The stack membership ``a`` becomes fractional, in [0, 1], and drives rho through (3.17)-
    (3.18) as before (:func:`rho_step` is smooth in ``a`` and in mu, so the rate needs no
    surrogate). Each tends to the hard decision as T -> 0 (away from ties at a threshold). The
    annihilation guard of (3.13) (``metric_min``) stays a hard test: it is a numerical zero, not
    a tuned threshold."""
    T = jnp.asarray(params.temperature)
    remove = soft_at_or_above(c_pred, params.cost_high, T * params.cost_high)
    eligible = active * (1.0 - at_or_below(metrics, params.metric_min))
    removed = remove * soft_select_max(metrics, eligible, T)
    reinserted = (1.0 - active) * soft_at_or_below(c_re, params.cost_low,
                                                   T * params.cost_low) * (1.0 - remove)
    return remove, removed, reinserted


# ----- the equations ----------------------------------------------------------------------------
def predict_configuration(q_d: Array, qdot_d: Array, dt: Array | float) -> Array:
    """(n~,) one-step prediction ``q~_d(k) + T qdot~_d(k)`` (3.11)."""
    return q_d + dt * qdot_d


def compatibility_metrics(grad_cost: Array, task_pinvs: Sequence[Array]) -> Array:
    """(m,) ``M_h = ||grad_q~ C_Sigma J_th^+||`` (3.14): 0 when task h and the constraints are
    annihilating (3.13), large when the task pushes against them."""
    if not task_pinvs:
        return jnp.zeros((0,), dtype=grad_cost.dtype)
    return jnp.stack([safe_norm(grad_cost @ P) for P in task_pinvs])


def reinsertion_configurations(
    q_d: Array, task_pinvs: Sequence[Array], task_errors: Sequence[Array], step: Array | float = 1.0
) -> Array:
    """(m, n~) predictions ``q~_d(k) + s J_th^+ e_th(k)`` of (3.15), one per task."""
    if not task_pinvs:
        return jnp.zeros((0, q_d.shape[0]), dtype=q_d.dtype)
    return jnp.stack([q_d + step * (P @ e) for P, e in zip(task_pinvs, task_errors, strict=True)])


def rho_step(rho: Array, active: Array, mu: Array | float, dt: Array | float) -> Array:
    """(m,) smooth gains after one step of ``rho_dot + mu rho = mu a`` (3.17)-(3.18), exact for a
    membership a held constant over the step: ``a + (rho - a) exp(-mu T)``."""
    return active + (rho - active) * jnp.exp(-mu * dt)


def _is_zero(x) -> bool:
    """A temperature known to be 0 when traced (a Python number): the hard path alone."""
    return isinstance(x, int | float) and x == 0


def supervisor_update(
    params: SupervisorParams,
    state: SupervisorState,
    t: Array | float,
    dt: Array | float,
    cost_fn: Callable[[Array], Array],
    q_d: Array,
    qdot_d: Array,
    grad_cost: Array,
    task_pinvs: Sequence[Array],
    task_errors: Sequence[Array],
) -> tuple[SupervisorState, SupervisorInfo]:
    """One supervisor step (3.11)-(3.19); returns the state for time (k+1)T.

    ``cost_fn``: q~ -> C_Sigma (3.9); ``q_d``, ``qdot_d``: (n~,) planned configuration and the
    velocity of (3.20) at kT; ``grad_cost``: (n~,) gradient of C_Sigma at ``q_d``;
    ``task_pinvs[h]``: (n~, m_h) J_th^+; ``task_errors[h]``: (m_h,) e_th = sigma_d - sigma.
    """
    m = state.active.shape[0]
    if len(task_pinvs) != m or len(task_errors) != m:
        raise InputError(
            f"supervisor state has {m} tasks but got {len(task_pinvs)} pseudo-inverses and "
            f"{len(task_errors)} task errors"
        )
    # lower layer: removal (3.11)-(3.14)
    c_pred = cost_fn(predict_configuration(q_d, qdot_d, dt))
    remove = at_or_above(c_pred, params.cost_high)
    metrics = compatibility_metrics(grad_cost, task_pinvs)
    eligible = state.active * (1.0 - at_or_below(metrics, params.metric_min))
    removed = remove * select_max(metrics, eligible)
    # upper layer: reinsertion (3.15)-(3.16), only where nothing was removed this step
    q_hat = reinsertion_configurations(q_d, task_pinvs, task_errors, params.reinsert_step)
    c_re = jax.vmap(cost_fn)(q_hat) if m else jnp.zeros((0,), dtype=q_d.dtype)
    reinserted = (1.0 - state.active) * at_or_below(c_re, params.cost_low) * (1.0 - remove)
    if not _is_zero(params.temperature):  # relaxed switches where temperature > 0
        soft = relaxed_decisions(params, c_pred, metrics, state.active, c_re)
        on = jnp.asarray(params.temperature) > 0
        remove, removed, reinserted = (jnp.where(on, s_, h_) for s_, h_ in
                                       zip(soft, (remove, removed, reinserted), strict=True))
    active = state.active * (1.0 - removed) + reinserted
    switched = jnp.abs(active - state.active) > 0.5
    t_switch = jnp.where(switched, jnp.asarray(t, dtype=state.t_switch.dtype), state.t_switch)
    rho = rho_step(state.rho, active, params.mu, dt)
    info = SupervisorInfo(c_pred, remove, metrics, removed, c_re, reinserted)
    return SupervisorState(active, rho, t_switch), info
