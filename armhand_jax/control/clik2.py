"""Second-order closed-loop inverse kinematics of chapter 5: (5.6) and its redundant form (5.7).

The wrist reference of the impedance filter (5.2) and the contact-point references of the hand
planner (5.1) are Cartesian; the CLIK turns them into joint references for a joint-space
tracking controller (Fig. 5.1)::

    (5.6)  qdd_r = Jbar^-1 x_c,   x_c = vdot_r + K_v e_v + K e_p - Jbar_dot qd_r
    (5.7)  qdd_r = Jbar^+ a_c + N (beta - k_s qd_r),   a_c = x_c,   beta = -N_dot qd_r

with ``e_v = v_r - Jbar qd_r`` and ``e_p`` the pose error of the reference against the forward
kinematics of ``q_r`` (position difference, vector part of ``Q_r * Q_e^-1``). For positions the
error obeys ``e_p'' + K_v e_p' + K e_p = 0`` exactly; in the null space of Jbar the joint velocity
``qd_0 = N qd_r`` obeys ``d/dt |qd_0|^2 = -2 k_s |qd_0|^2`` (Appendix C, (C.1)-(C.3)), so
internal motions decay as ``exp(-k_s t)``. For orientation the error is ``sin(theta/2) a``
while ``e_v`` holds the angular velocity itself, so near the goal the angle sees a stiffness
``K / 2``.

``Jbar = blockdiag(J_a, J_f)`` stacks the wrist Jacobian of the arm and the hand Jacobian of the
contact points relative to the wrist (:func:`clik_jacobian`); for the underactuated hand of 5.2
``J_f`` is the normal-projected ``J_f^n`` of (5.8). The functions take these matrices as arrays
(one world, no batch axis): ``Jbar_dot`` is the time derivative along ``qd_r``, which
:func:`jacobian_and_rate` gets by forward-mode differentiation of any Jacobian function.

The pseudo-inverse is damped (``J^T (J J^T + lambda^2 I)^-1``) so that the law and its gradient
stay finite at singular configurations; with ``damping = 0`` it is the exact right inverse and
the properties above hold to rounding.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg

from armhand_jax.errors import InputError
from armhand_jax.spatial import quat_error

Array = jax.Array


def _check_task(J: Array, *vecs: tuple[str, Array, int]) -> None:
    if J.ndim != 2:
        raise InputError(f"the CLIK Jacobian must be a matrix (m, n), got shape {J.shape}")
    for name, v, size in vecs:
        if v.shape != (size,):
            raise InputError(f"{name} must have shape ({size},) to match the Jacobian "
                             f"{J.shape}; got {v.shape}")


def clik_jacobian(J_a: Array, J_f: Array) -> Array:
    """Jbar = [[J_a, 0], [0, J_f]] of (5.6): arm wrist Jacobian (6, n_a) and hand Jacobian of
    the contact points relative to the wrist (m_f, l) -> (6 + m_f, n_a + l)."""
    return jax.scipy.linalg.block_diag(J_a, J_f)


def jacobian_and_rate(jac_fn: Callable[[Array], Array], q: Array,
                      qd: Array) -> tuple[Array, Array]:
    """(J(q), J_dot) with J_dot = dJ/dq . qd, by one forward-mode pass through ``jac_fn``."""
    return jax.jvp(jac_fn, (q,), (qd,))


def damped_pinv(J: Array, damping: float | Array = 0.0) -> Array:
    """(n, m) right pseudo-inverse J^T (J J^T + damping^2 I)^-1 of a wide (m, n) Jacobian."""
    A = J @ J.T + damping**2 * jnp.eye(J.shape[0], dtype=J.dtype)
    return jnp.linalg.solve(A, J).T


def pinv_and_rate(J: Array, J_dot: Array, damping: float | Array = 0.0) -> tuple[Array, Array]:
    """(J^+, d/dt J^+) of :func:`damped_pinv`, given J_dot (the derivative in closed form:
    d(J^T A^-1) = J_dot^T A^-1 - J^T A^-1 (J_dot J^T + J J_dot^T) A^-1, A = J J^T + lambda^2 I)."""
    eye = jnp.eye(J.shape[0], dtype=J.dtype)
    A_inv = jnp.linalg.solve(J @ J.T + damping**2 * eye, eye)
    Ji = J.T @ A_inv
    A_dot = J_dot @ J.T + J @ J_dot.T
    return Ji, J_dot.T @ A_inv - Ji @ A_dot @ A_inv


def null_projector_and_rate(J: Array, J_dot: Array,
                            damping: float | Array = 0.0) -> tuple[Array, Array]:
    """(N, N_dot): N = I - J^+ J, the null-space projector of (5.7), and its time derivative
    N_dot = -(d/dt J^+) J - J^+ J_dot."""
    Ji, Ji_dot = pinv_and_rate(J, J_dot, damping)
    n = J.shape[1]
    return jnp.eye(n, dtype=J.dtype) - Ji @ J, -(Ji_dot @ J + Ji @ J_dot)


def pose_error(p_r: Array, quat_r: Array, p_e: Array, quat_e: Array) -> Array:
    """(6,) e_p of (5.6): [p_r - p_e; vector part of Q_r * Q_e^-1] (world frame)."""
    return jnp.concatenate([p_r - p_e, quat_error(quat_r, quat_e)])


def clik2_command(J: Array, J_dot: Array, qd: Array, v_r: Array, vdot_r: Array, e_p: Array,
                  K_v: Array, K: Array) -> Array:
    """(m,) x_c = vdot_r + K_v e_v + K e_p - Jbar_dot qd_r, e_v = v_r - Jbar qd_r, of (5.6).

    ``K_v``, ``K``: diagonal gains, (m,) or scalars, positive.
    """
    e_v = v_r - J @ qd
    return vdot_r + K_v * e_v + K * e_p - J_dot @ qd


def clik2_accel(J: Array, J_dot: Array, qd: Array, v_r: Array, vdot_r: Array, e_p: Array,
                K_v: Array, K: Array) -> Array:
    """Joint reference acceleration qdd_r (n,) of the second-order CLIK (5.6), square Jbar.

    Args:
      J: (n, n) Jbar at q_r; J_dot: (n, n) its time derivative along qd_r.
      qd: (n,) qd_r; v_r, vdot_r: (n,) reference twist and acceleration; e_p: (n,) pose error.
      K_v, K: diagonal gains, (n,) or scalars.
    """
    J, J_dot, qd = jnp.asarray(J), jnp.asarray(J_dot), jnp.asarray(qd)
    _check_task(J, ("qd", qd, J.shape[1]), ("v_r", v_r, J.shape[0]),
                ("vdot_r", vdot_r, J.shape[0]), ("e_p", e_p, J.shape[0]))
    if J.shape[0] != J.shape[1]:
        raise InputError(f"(5.6) inverts a square Jbar, got {J.shape}; use clik2_redundant_accel "
                         "(5.7) when the arm/hand system is redundant")
    return jnp.linalg.solve(J, clik2_command(J, J_dot, qd, v_r, vdot_r, e_p, K_v, K))


def clik2_redundant_accel(J: Array, J_dot: Array, qd: Array, v_r: Array, vdot_r: Array,
                          e_p: Array, K_v: Array, K: Array, k_s: Array,
                          damping: float | Array = 0.0) -> Array:
    """Joint reference acceleration of the redundant second-order CLIK (5.7).

    qdd_r = Jbar^+ a_c + N (beta - k_s qd_r), beta = -N_dot qd_r: the task error converges as in
    (5.6) and the internal motion N qd_r decays as exp(-k_s t) (Appendix C).

    Args:
      J: (m, n) Jbar, m <= n; J_dot: (m, n) its time derivative along qd_r.
      qd: (n,) qd_r; v_r, vdot_r, e_p: (m,); K_v, K: (m,) or scalars; k_s: scalar > 0.
      damping: lambda of the damped pseudo-inverse (0: exact right inverse).
    """
    J, J_dot, qd = jnp.asarray(J), jnp.asarray(J_dot), jnp.asarray(qd)
    _check_task(J, ("qd", qd, J.shape[1]), ("v_r", v_r, J.shape[0]),
                ("vdot_r", vdot_r, J.shape[0]), ("e_p", e_p, J.shape[0]))
    if J.shape[0] > J.shape[1]:
        raise InputError(f"(5.7) needs a wide or square Jbar (m <= n), got {J.shape}")
    a_c = clik2_command(J, J_dot, qd, v_r, vdot_r, e_p, K_v, K)
    Ji = damped_pinv(J, damping)
    N, N_dot = null_projector_and_rate(J, J_dot, damping)
    beta = -N_dot @ qd
    return Ji @ a_c + N @ (beta - k_s * qd)


class ClikState(NamedTuple):
    """Joint references integrated by the CLIK: q (n,) and qd (n,)."""

    q: Array
    qd: Array


def clik_integrate(state: ClikState, qdd: Array, dt: float) -> ClikState:
    """Semi-implicit Euler step of the joint references: qd += dt qdd, then q += dt qd."""
    qd = state.qd + dt * qdd
    return ClikState(q=state.q + dt * qd, qd=qd)


__all__ = [
    "ClikState",
    "clik2_accel",
    "clik2_command",
    "clik2_redundant_accel",
    "clik_integrate",
    "clik_jacobian",
    "damped_pinv",
    "jacobian_and_rate",
    "null_projector_and_rate",
    "pinv_and_rate",
    "pose_error",
]
