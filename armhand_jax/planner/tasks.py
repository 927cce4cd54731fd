"""Secondary tasks and constraint costs of the chapter 3 case study (thesis 3.2.3, (3.35)-(3.46)).

Task functions return the task variable sigma (its desired value is zero for all tasks here, so
the task error is ``e = -sigma``); their Jacobians are taken by automatic differentiation
(:func:`task_jacobian`), which reproduces the hand-derived expressions (3.36)-(3.37), (3.39) and
(3.43) (checked in the tests). Constraint costs are scalars combined by (3.9).

Inputs are plain arrays: contact coordinates ``xi`` (N, k) taken from q~ by an index array
(:func:`contact_coordinates`), a contact map ``contact_fn(xi) -> (c (N, 3), n (N, 3))`` giving the
contact points and outward unit normals in the object frame (a surface chart, 2.3.1), joint
positions ``q`` and fingertip positions ``p`` (N, 3).

The activation switches of (3.38) and (3.42) are :func:`dead_zone`, the single place a smooth
relaxation can replace them.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from armhand_jax.errors import InputError
from armhand_jax.grasp import frictionless_residuals
from armhand_jax.spatial import safe_norm

Array = jax.Array


# ----- helpers ----------------------------------------------------------------------------------
def contact_coordinates(q_tilde: Array, xi_index: np.ndarray) -> Array:
    """(N, k) contact coordinates ``xi`` gathered from q~ = [q; eta] by static indices (N, k)."""
    return q_tilde[np.asarray(xi_index)]


def task_jacobian(task_fn: Callable[..., Array], q_tilde: Array, *args) -> tuple[Array, Array]:
    """``(sigma, J)`` of a task ``sigma = task_fn(q~, *args)``: values (m_h,) and the (m_h, n~)
    Jacobian by forward-mode autodiff (the thesis's (3.36), (3.37), (3.39), (3.43))."""
    fn = lambda q: jnp.atleast_1d(task_fn(q, *args))
    sigma, jvp_fn = jax.linearize(fn, q_tilde)
    J = jax.vmap(jvp_fn, out_axes=1)(jnp.eye(q_tilde.shape[0], dtype=q_tilde.dtype))
    return sigma, J


def dead_zone(x: Array, threshold: Array | float) -> Array:
    """``|x|`` where ``|x| > threshold`` else 0: the activation of (3.38) and (3.42).

    The gradient is ``sign(x)`` inside the active region, 0 outside (and at x = 0).
    """
    ax = jnp.abs(x)
    return jnp.where(ax > threshold, ax, 0.0)


# ----- unit frictionless equilibrium (3.35)-(3.37) ---------------------------------------------
def force_residual_task(q_tilde: Array, contact_fn: Callable, xi_index: np.ndarray) -> Array:
    """(1,) task ``sigma = eps_f(xi(q~))`` of (3.35) (:func:`armhand_jax.grasp.
    frictionless_residuals`); its Jacobian is (3.36)."""
    c, n = contact_fn(contact_coordinates(q_tilde, xi_index))
    return frictionless_residuals(c, n)[0][None]


def moment_residual_task(q_tilde: Array, contact_fn: Callable, xi_index: np.ndarray) -> Array:
    """(1,) task ``sigma = eps_m(xi(q~))`` of (3.35); its Jacobian is (3.37)."""
    c, n = contact_fn(contact_coordinates(q_tilde, xi_index))
    return frictionless_residuals(c, n)[1][None]


# ----- symmetric grasp (3.38)-(3.39) -----------------------------------------------------------
def symmetric_grasp_task(
    q_tilde: Array, xi_index: np.ndarray, xi_d: Array, xi_bar: Array | float = 0.0
) -> Array:
    """(k,) ``sigma_s,i = |xi_d,i - xi_i|`` if above ``xi_bar`` else 0 (3.38); Jacobian (3.39).

    ``xi_index``: (k,) positions in q~ of the scalar contact coordinates that should reach
    ``xi_d`` (k,) (fingers 3 and 4 of the case study).
    """
    xi = q_tilde[np.asarray(xi_index)]
    return dead_zone(xi_d - xi, xi_bar)


# ----- manipulability (3.40)-(3.43) ------------------------------------------------------------
def manipulability(J_F: Array, eps: float = 1e-18) -> Array:
    """``w = sqrt(det(J_F J_F^T))`` of an (r, n_j) finger Jacobian (3.40), gradient-safe at
    singular configurations (where w = 0 and the gradient is 0)."""
    d = jnp.linalg.det(J_F @ J_F.T)
    pos = d > eps
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, d, 1.0)), 0.0)


def simplified_manipulability(q: Array, index_sets: Sequence[Sequence[int]]) -> Array:
    """(N,) ``w_i = 0.5 sum_(a in S_i) sin(q_a)^2`` (3.41), one index set S_i per finger.

    For the case study, S_1 = {2, 3, 4, 5}, S_2 = {2, 6, 7}, S_3 = {9, ..., 12}, S_4 = {9, 13, 14}
    (1-based thesis joint numbers): see :func:`manipulability_index_sets`.
    """
    return jnp.stack([0.5 * jnp.sum(jnp.sin(q[np.asarray(S)]) ** 2) for S in index_sets])


def manipulability_index_sets(system) -> tuple[tuple[int, ...], ...]:
    """Index sets of (3.41) from a System: per finger, its arm's joints except the first (base)
    joint, then the finger's joints (0-based positions in q). Reproduces the thesis's sets for
    the planar dual-arm world (2-joint arms)."""
    sets = []
    for f in system.fingers:
        arm = system.arms[f.arm]
        sets.append(tuple(int(i) for i in np.asarray(arm.q_index)[1:]) + tuple(
            int(i) for i in np.asarray(f.q_index)))
    return tuple(sets)


def manipulability_task(w: Array, w_d: Array, w_bar: Array | float = 0.0) -> Array:
    """(N,) ``sigma_w,i = |w_d,i - w_i|`` if above ``w_bar`` else 0 (3.42); Jacobian (3.43)."""
    return dead_zone(w_d - w, w_bar)


def simplified_manipulability_task(
    q_tilde: Array,
    index_sets: Sequence[Sequence[int]],
    w_d: Array,
    w_bar: Array | float = 0.0,
) -> Array:
    """(N,) task (3.42) on the simplified index (3.41) of the active joints q = q~[:n]."""
    return manipulability_task(simplified_manipulability(q_tilde, index_sets), w_d, w_bar)


# ----- constraints (3.9), (3.44)-(3.46) --------------------------------------------------------
def joint_limit_cost(
    q: Array,
    q_low: Array,
    q_high: Array,
    k: Array | float,
    delta: Array | float,
    printed: bool = False,
) -> Array:
    """Joint-limit cost ``C_JL = sum_j c_j(q_j)`` (3.44); zero inside ``[q_low, q_high]``.

    Outside, ``c_j = k (exp(delta (q_j - q_lim)^2) - 1)``, which is continuous at the safety
    threshold and has the printed formula's gradient. ``printed=True`` gives the formula exactly as
    printed, ``k exp(delta (q_j - q_lim)^2) - 1``, which jumps by ``k - 1`` at the threshold
    (1 for the case study's k = 2).
    """
    below = q <= q_low
    above = q > q_high
    dq = jnp.where(below, q - q_low, jnp.where(above, q - q_high, 0.0))
    e = jnp.exp(delta * dq * dq)
    c = k * e - 1.0 if printed else k * (e - 1.0)
    return jnp.sum(jnp.where(below | above, c, 0.0))


def finger_distances(p: Array, pairs: np.ndarray) -> Array:
    """(P,) distances ``d_ii'`` between fingertip points ``p`` (N, 3) for index ``pairs`` (P, 2)."""
    pairs = np.asarray(pairs)
    return safe_norm(p[pairs[:, 0]] - p[pairs[:, 1]])


def all_pairs(N: int) -> np.ndarray:
    """(N (N - 1) / 2, 2) all couples of fingers i < i' (the sum of (3.45))."""
    return np.array([(i, j) for i in range(N) for j in range(i + 1, N)], dtype=int).reshape(-1, 2)


def collision_cost(
    p: Array,
    d_s: Array | float,
    k: Array | float = 1.0,
    pairs: np.ndarray | None = None,
    d_min: float = 1e-6,
) -> Array:
    """Finger collision cost ``C_CA = sum k (d_s - d) / d^2`` over pairs with ``d <= d_s``
    (3.45)-(3.46); ``p``: (N, 3) fingertip positions, ``k`` scalar or (P,) per pair.

    Distances below ``d_min`` are clamped (double-``where``) so the cost and its gradient stay
    finite when two tips coincide.
    """
    if pairs is None:
        pairs = all_pairs(p.shape[0])
    d = finger_distances(p, pairs)
    near = d <= d_s
    d_safe = jnp.maximum(jnp.where(near, d, d_s), d_min)
    c = k * (d_s - d_safe) / (d_safe * d_safe)
    return jnp.sum(jnp.where(near, c, 0.0))


def constraint_cost(costs: Array, gammas: Array) -> Array:
    """Overall constraint cost ``C_Sigma = sum_s gamma_s C_s`` (3.9), (S,) inputs."""
    if np.shape(costs) != np.shape(gammas):
        raise InputError(
            f"{np.shape(costs)} constraint costs but {np.shape(gammas)} weights gamma_s (3.9)"
        )
    return jnp.dot(gammas, costs)
