"""Smooth surrogates of the chapter 3 planner's switches, for gradient tuning (issue 8).

The planner of 3.1 switches in five places: the supervisor's removal and reinsertion tests
(3.12), (3.16) and its choice of the task to remove (3.14) (relaxed in
:mod:`armhand_jax.planner.supervisor` at ``SupervisorParams.temperature`` > 0), the activation
dead zones of the symmetric-grasp and manipulability tasks (3.38), (3.42), and the support of the
constraint costs, joint limits (3.44) and finger collision (3.46), whose first (3.46) or second
(3.44) derivative jumps where a constraint starts to act. Here:

- :func:`soft_dead_zone`, :func:`soft_joint_limit_cost`, :func:`soft_collision_cost`: the
  surrogates, each with a transition ``width`` in the units of its argument; each is the hard
  function of :mod:`armhand_jax.planner.tasks` where ``width`` is 0 and tends to it as the width
  goes to 0;
- :func:`relaxed_ch3_model`: the case study's :class:`~armhand_jax.planner.PlannerModel` with
  those surrogates in its tasks and costs, their widths ``temperature x`` :class:`RelaxScales`;
- :func:`with_temperature`: one temperature into every place a relaxed planner reads it (the
  supervisor's params, the task and cost parameter dicts), for planner params or a controller's
  params that hold them in a ``planner`` field.

The rate mu of (3.17)-(3.19) needs no surrogate: the smooth gains follow the exact step of
``rho_dot + mu rho = mu a`` (:func:`~armhand_jax.planner.supervisor.rho_step`), differentiable in
mu and in the (relaxed, fractional) membership a. Validation always uses the hard logic: build the
model with :func:`~armhand_jax.planner.case_study.ch3_problem` and keep the temperature at 0.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from armhand_jax.errors import ConfigError
from armhand_jax.planner.plan import PlannerModel, PlannerParams
from armhand_jax.planner.tasks import (
    all_pairs,
    collision_cost,
    dead_zone,
    finger_distances,
    joint_limit_cost,
    manipulability_index_sets,
    simplified_manipulability,
)

Array = jax.Array


def _safe(width: Array) -> Array:
    return jnp.where(width > 0, width, 1.0)


def _soft_relu(x: Array, width: Array) -> Array:
    """``width softplus(x / width)``: max(x, 0) smoothed over ``width`` (within width ln 2)."""
    w = _safe(width)
    return w * jax.nn.softplus(x / w)


def soft_dead_zone(x: Array, threshold: Array | float, width: Array | float) -> Array:
    """:func:`~armhand_jax.planner.tasks.dead_zone` of (3.38), (3.42) relaxed:
    ``a sigmoid((a - threshold) / width)`` with ``a = sqrt(x^2 + width^2) - width`` a smooth
    ``|x|``; the hard dead zone where ``width <= 0``. Differentiable in ``x`` and in the
    threshold, which the hard one is not (its gradient w.r.t. the threshold is 0)."""
    width = jnp.asarray(width)
    w = _safe(width)
    a = jnp.sqrt(x * x + w * w) - w
    soft = a * jax.nn.sigmoid((a - threshold) / w)
    return jnp.where(width > 0, soft, dead_zone(x, threshold))


def soft_joint_limit_cost(q: Array, q_low: Array, q_high: Array, k: Array | float,
                          delta: Array | float, width: Array | float) -> Array:
    """Joint-limit cost (3.44) (the continuous form of
    :func:`~armhand_jax.planner.tasks.joint_limit_cost`) with the violations ``q_low - q`` and
    ``q - q_high`` taken through a softplus of ``width`` (rad) instead of max(., 0):
    ``sum_j k (exp(delta v_j^2) - 1)`` over both sides; hard where ``width <= 0``."""
    width = jnp.asarray(width)
    lo, hi = _soft_relu(q_low - q, width), _soft_relu(q - q_high, width)
    soft = jnp.sum(k * (jnp.exp(delta * lo * lo) - 1.0) + k * (jnp.exp(delta * hi * hi) - 1.0))
    return jnp.where(width > 0, soft, joint_limit_cost(q, q_low, q_high, k, delta))


def soft_collision_cost(p: Array, d_s: Array | float, k: Array | float = 1.0,
                        pairs: np.ndarray | None = None, width: Array | float = 0.0,
                        d_min: float = 1e-6) -> Array:
    """Finger-collision cost (3.45)-(3.46) with ``(d_s - d)`` for ``d <= d_s`` replaced by a
    softplus of ``width`` (m): ``sum k softplus_w(d_s - d) / max(d, d_min)^2``; the hard
    :func:`~armhand_jax.planner.tasks.collision_cost` where ``width <= 0``."""
    if pairs is None:
        pairs = all_pairs(p.shape[0])
    width = jnp.asarray(width)
    d = finger_distances(p, pairs)
    d_safe = jnp.maximum(d, d_min)
    soft = jnp.sum(k * _soft_relu(d_s - d, width) / (d_safe * d_safe))
    return jnp.where(width > 0, soft, collision_cost(p, d_s, k, pairs, d_min))


class RelaxScales(NamedTuple):
    """Transition widths at temperature 1, in the units of each switched quantity."""

    xi: float = 0.01    # m: symmetric-grasp dead zone (3.38) on |xi_d - xi|
    w: float = 0.05     # manipulability dead zone (3.42) on |w_d - w| (w of (3.41) is 0 to 2)
    q: float = 0.05     # rad: joint-limit violation (3.44)
    d: float = 0.005    # m: collision-distance violation (3.46), d_s = 50 mm in 3.2


def _temperature(p) -> Array:
    return jnp.asarray(p.get("temperature", 0.0)) if isinstance(p, dict) else jnp.asarray(0.0)


def relaxed_ch3_model(problem, system, scales: RelaxScales = RelaxScales()) -> PlannerModel:
    """The case study's model (``problem`` from :func:`~armhand_jax.planner.case_study.
    ch3_problem` on ``system``) with the dead zones of tasks t2 (3.38) and t3 (3.42) and the
    costs (3.44), (3.46) replaced by their surrogates. Each reads the temperature from its
    parameter dict (``"temperature"``, set by :func:`with_temperature`; absent or 0: the hard
    function), so at temperature 0 it plans exactly as ``problem.model`` does (with the
    continuous joint-limit form; the model must not have been built with
    ``printed_joint_cost=True``)."""
    hard = problem.model
    if len(hard.tasks) != 3:
        raise ConfigError(f"relaxed_ch3_model expects the case study's three tasks, got "
                          f"{len(hard.tasks)}")
    sym_index = np.asarray(problem.xi_index)[2:]
    if np.any(sym_index < 0):
        raise ConfigError("relaxed_ch3_model: fingers 3 and 4 must slide (symmetric grasp)")
    sets = manipulability_index_sets(system)
    n = int(system.n)
    finger_points = problem.finger_points

    def t2(q, p):
        T = _temperature(p)
        return soft_dead_zone(p["xi_d"] - q[sym_index], p["xi_bar"], T * scales.xi)

    def t3(q, p):
        T = _temperature(p)
        return soft_dead_zone(p["w_d"] - simplified_manipulability(q, sets), p["w_bar"],
                              T * scales.w)

    def costs(q_tilde, p):
        T = _temperature(p)
        q = q_tilde[:n]
        c_jl = soft_joint_limit_cost(q, -p["q_limit"], p["q_limit"], p["k_jl"], p["delta"],
                                     T * scales.q)
        c_ca = soft_collision_cost(finger_points(q), p["d_s"], p["k_ca"], width=T * scales.d)
        return jnp.stack([c_jl, c_ca])

    return PlannerModel(main=hard.main, tasks=(hard.tasks[0], t2, t3), costs=costs,
                        weights=hard.weights)


def _planner_with_temperature(pp: PlannerParams, T) -> PlannerParams:
    T = jnp.asarray(T, dtype=jnp.asarray(pp.supervisor.cost_high).dtype)
    tp = tuple({**p, "temperature": T} if isinstance(p, dict) else p for p in pp.task_params)
    cp = {**pp.cost_params, "temperature": T} if isinstance(pp.cost_params, dict) else (
        pp.cost_params)
    return pp._replace(task_params=tp, cost_params=cp,
                       supervisor=pp.supervisor._replace(temperature=T))


def with_temperature(params: Any, temperature) -> Any:
    """``params`` with every relaxation reading ``temperature`` (>= 0; 0: hard): planner params
    (:class:`~armhand_jax.planner.PlannerParams`) or a controller's params with a ``planner``
    field holding them (the chapter 3 ``parallel_force`` controller)."""
    if isinstance(params, PlannerParams):
        return _planner_with_temperature(params, temperature)
    if hasattr(params, "_fields") and "planner" in params._fields and isinstance(
            params.planner, PlannerParams):
        return params._replace(planner=_planner_with_temperature(params.planner, temperature))
    raise ConfigError(f"a temperature needs planner params (PlannerParams, or a controller's "
                      f"params with a 'planner' field); got {type(params).__name__}")
