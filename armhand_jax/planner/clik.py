"""Closed-loop inverse kinematics on extended fingers with task priority (thesis 3.1.1).

Pure functions of plain arrays for one world (``vmap`` them for many):

- weighted, damped pseudo-inverses and null projectors (W of 3.2.4);
- the CLIK of (3.3) (minimal orientation, with Gamma) and of (3.6) (quaternion error);
- the augmented projection method for m prioritized tasks (3.7)-(3.8);
- the constraint-gradient term (3.10) and the complete law (3.20).

Shapes: ``J_tilde`` is the (d, n~) whole-system extended-finger Jacobian of (3.2) (d = 6 N in 3D,
3 N for planar worlds), ``G_tilde`` the (d, d) block-diagonal grasp matrix, so that
``J_tilde @ qdot_tilde = G_tilde.T @ v_tilde``; ``w`` is the diagonal of the weight W (n~,).

Weighted pseudo-inverse (3.2.4): ``J^+ = W^-1 J^T (J W^-1 J^T + lambda^2 I)^-1``; lambda = 0 gives
the thesis's formula, lambda > 0 damps it so that it and its gradient stay finite at singular
configurations. Everything is computed in the scaled coordinates ``q' = W^(1/2) q``, where the
weighted projectors become orthogonal ones; the null projectors of stacked Jacobians are built
recursively, which keeps ``J_tilde N = 0`` exact for every lower-priority term whatever the
damping of the secondary tasks.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from armhand_jax.errors import InputError
from armhand_jax.spatial import mat_to_quat, quat_error

Array = jax.Array


# ----- pseudo-inverses and projectors ---------------------------------------------------------
def _scale(n: int, w: Array | None, dtype) -> Array:
    """(n,) column scale W^(-1/2)."""
    if w is None:
        return jnp.ones((n,), dtype=dtype)
    return 1.0 / jnp.sqrt(jnp.asarray(w, dtype=dtype))


def _check_weights(J: Array, w: Array | None) -> None:
    if J.ndim != 2:
        raise InputError(f"expected a (rows, n) Jacobian, got shape {J.shape}")
    if w is not None and np.shape(w) != (J.shape[1],):
        raise InputError(
            f"weight diagonal w has shape {np.shape(w)}; expected ({J.shape[1]},), one weight per "
            "column of the Jacobian (joint of q~)"
        )


def _damped_right_pinv(A: Array, damping: Array | float) -> Array:
    """(n, m) A^T (A A^T + lambda^2 I)^-1 of an (m, n) matrix (unweighted).

    A floor of 16 machine epsilons times the mean eigenvalue of A A^T is added to lambda^2, so
    a rank-deficient A gives a finite result in float32 and float64 alike (its effect on a
    well-conditioned A is at round-off level).
    """
    m = A.shape[0]
    gram = A @ A.T
    floor = 16 * jnp.finfo(A.dtype).eps * (jnp.trace(gram) / m + jnp.finfo(A.dtype).tiny)
    lam2 = jnp.asarray(damping, dtype=A.dtype) ** 2 + floor
    return jnp.linalg.solve(gram + lam2 * jnp.eye(m, dtype=A.dtype), A).T


def weighted_pinv(J: Array, w: Array | None = None, damping: Array | float = 0.0) -> Array:
    """(n, m) weighted, damped right pseudo-inverse of an (m, n) Jacobian (3.2.4).

    ``J^+ = W^-1 J^T (J W^-1 J^T + damping^2 I)^-1`` with ``W = diag(w)`` (identity if ``w`` is
    None). With ``damping = 0`` this is the thesis's weighted pseudo-inverse (J full row rank);
    ``damping > 0`` gives a finite value and gradient at and near singular configurations.
    """
    _check_weights(J, w)
    s = _scale(J.shape[1], w, J.dtype)
    return s[:, None] * _damped_right_pinv(J * s[None, :], damping)


def null_projector(J: Array, w: Array | None = None, damping: Array | float = 0.0) -> Array:
    """(n, n) null projector ``N = I - J^+ J`` with the weighted pseudo-inverse (3.3)."""
    return jnp.eye(J.shape[1], dtype=J.dtype) - weighted_pinv(J, w, damping) @ J


def whole_system_weights(system, n_eta: int, arm_weight: float = 4.0) -> np.ndarray:
    """(n + n_eta,) diagonal of W for q~ = [q; eta] (3.2.4): ``arm_weight`` on the arm joints,
    1 on finger joints and passive contact variables.

    The thesis weights the arms 4 so that the planner moves fingers rather than arms.
    """
    if n_eta < 0:
        raise InputError(f"n_eta must be >= 0, got {n_eta}")
    w = np.ones(system.n + n_eta)
    for arm in system.arms:
        w[np.asarray(arm.q_index, dtype=int)] = arm_weight
    return w


# ----- CLIK (3.3), (3.6) ----------------------------------------------------------------------
def object_pose_error(p_d: Array, R_d: Array, p: Array, R: Array) -> Array:
    """(6,) object pose error ``[p_d - p; eps]`` of the quaternion CLIK (3.6), base frame.

    ``eps`` is the vector part of ``Q_d Q^-1``: it equals ``-R_d eps~`` where ``eps~`` is the
    vector part of the quaternion of ``R~ = R_d^T R`` named in the thesis; the sign is chosen so
    that ``K_o e`` is a restoring velocity (with the printed sign the loop would diverge). For
    finger j pass the object pose seen through extended finger j's kinematics (3.4).
    """
    return jnp.concatenate([p_d - p, quat_error(mat_to_quat(R_d), mat_to_quat(R))])


def euler_zyx_gamma(phi: Array) -> Array:
    """(6, 6) ``Gamma(x) = diag(I, T(phi))`` mapping ``[p_dot; phi_dot]`` to the twist (3.3).

    ``phi = [psi, theta, varphi]`` are ZYX Euler angles (R = Rz(psi) Ry(theta) Rx(varphi)),
    ``omega = T(phi) phi_dot``. For planar worlds with one angle about a fixed axis Gamma = I.
    """
    psi, th = phi[0], phi[1]
    cps, sps, cth, sth = jnp.cos(psi), jnp.sin(psi), jnp.cos(th), jnp.sin(th)
    z = jnp.zeros_like(psi)
    o = jnp.ones_like(psi)
    T = jnp.stack(
        [jnp.stack([z, -sps, cps * cth]), jnp.stack([z, cps, sps * cth]), jnp.stack([o, z, -sth])]
    )
    eye = jnp.eye(3, dtype=T.dtype)
    zero = jnp.zeros((3, 3), dtype=T.dtype)
    return jnp.block([[eye, zero], [zero, T]])


def clik_reference(
    xdot_d: Array, error: Array, K_o: Array, Gamma: Array | None = None
) -> Array:
    """(d,) ``xdot_c``: ``Gamma (xdot_d + K_o e)`` of (3.3), or ``xdot_d + K_o e`` of (3.6).

    ``xdot_d``, ``error``: (d,) stacked desired object velocities and pose errors of the N
    extended fingers (3.4); ``K_o``: (d,) diagonal gain (or a scalar); ``Gamma``: (d, d)
    block-diagonal Gamma~ (3.5), or None for the quaternion form (3.6).
    """
    v = xdot_d + K_o * error
    return v if Gamma is None else Gamma @ v


def clik_velocity(
    J_tilde: Array,
    G_tilde: Array,
    xdot_c: Array,
    sigma: Array | None = None,
    w: Array | None = None,
    damping: Array | float = 0.0,
) -> Array:
    """(n~,) ``qdot~_d = J~^+ G~^T xdot_c + N_o sigma`` of (3.3)/(3.6).

    ``J_tilde``: (d, n~); ``G_tilde``: (d, d) with ``J~ qdot~ = G~^T v~`` (3.2); ``xdot_c``: (d,)
    from :func:`clik_reference`; ``sigma``: optional (n~,) velocity projected onto the null
    space of ``J~`` by ``N_o = I - J~^+ J~``.
    """
    if G_tilde.shape != (J_tilde.shape[0], J_tilde.shape[0]):
        raise InputError(
            f"G_tilde has shape {G_tilde.shape}; expected ({J_tilde.shape[0]}, "
            f"{J_tilde.shape[0]}) to match the {J_tilde.shape[0]} rows of J_tilde"
        )
    Jp = weighted_pinv(J_tilde, w, damping)
    qdot = Jp @ (G_tilde.T @ xdot_c)
    if sigma is not None:
        qdot = qdot + sigma - Jp @ (J_tilde @ sigma)
    return qdot


# ----- augmented projection (3.7)-(3.8), constraint term (3.10), complete law (3.20) -----------
class Projection(NamedTuple):
    """Result of :func:`augmented_projection` for m tasks on n~ joints."""

    projectors: Array  # (m + 1, n~, n~): N(J^A_h), h = 1..m+1 (3.8); [0] is N(J~)
    task_pinvs: tuple[Array, ...]  # m arrays (n~, m_h): weighted pseudo-inverses J_th^+


def augmented_projection(
    J_tilde: Array,
    task_jacobians: Sequence[Array],
    stack_weights: Array | None = None,
    w: Array | None = None,
    damping: Array | float = 0.0,
    task_damping: Array | float = 1e-6,
) -> Projection:
    """Null projectors ``N(J^A_h)`` of the augmented Jacobians (3.8) and the task pseudo-inverses.

    ``J^A_h = [J~; J_t1; ...; J_t(h-1)]`` for h = 1..m+1; ``N(J^A_1) = N(J~) = N_o``. The
    projectors are computed recursively in the W-scaled coordinates,
    ``P_h = P_(h-1) - r_h P J'^T (J' P J'^T + task_damping^2 I)^-1 J' P`` with ``J' = J'_th`` and
    ``P = P_(h-1)``. With ``r_h = 1``, ``task_damping = 0`` and an exact ``N_o`` (``damping = 0``)
    this is the projector of the stacked matrix (independent rows), and ``J~ N(J^A_h) = 0``
    exactly for every h, so lower terms never disturb the main task; with damping the leak is
    of the order of the damping. Rank-deficient stacks (conflicting or redundant tasks) need
    ``task_damping > 0``.

    ``stack_weights`` r (m,) in [0, 1] say how much each task takes part in the lower tasks'
    augmented Jacobians: 1 (or None) is the thesis's stack, 0 a task out of the stack, values in
    between blend the two projectors linearly. The complete law passes the smooth gains rho
    (3.17)-(3.19), so a task leaving the stack hands its degrees of freedom to the tasks below it
    (and to the constraint term) as continuously as its own term fades; a 0/1 membership would
    make ``qdot~_d`` jump at every removal.
    """
    _check_weights(J_tilde, w)
    n = J_tilde.shape[1]
    m = len(task_jacobians)
    for h, Jh in enumerate(task_jacobians):
        if Jh.ndim != 2 or Jh.shape[1] != n:
            raise InputError(f"task Jacobian {h} has shape {Jh.shape}; expected (m_{h}, {n})")
    if stack_weights is None:
        stack_weights = jnp.ones((m,), dtype=J_tilde.dtype)
    s = _scale(n, w, J_tilde.dtype)
    Js = J_tilde * s[None, :]
    P = jnp.eye(n, dtype=J_tilde.dtype) - _damped_right_pinv(Js, damping) @ Js
    Ps = [P]
    pinvs = []
    for h, Jh in enumerate(task_jacobians):
        Jhs = Jh * s[None, :]
        pinvs.append(s[:, None] * _damped_right_pinv(Jhs, task_damping))
        # P - P J^T (J P J^T + l^2 I)^-1 J P: J_h P_h ~ 0 even when P is not exactly idempotent
        # (a damped main projector), unlike P - A^+ A with A = J P, whose error is amplified
        # through near-singular directions of A.
        PJt = P @ Jhs.T
        gram = Jhs @ PJt
        m_h = gram.shape[0]
        floor = 16 * jnp.finfo(P.dtype).eps * (jnp.trace(gram) / m_h + jnp.finfo(P.dtype).tiny)
        lam2 = jnp.asarray(task_damping, dtype=P.dtype) ** 2 + floor
        K = jnp.linalg.solve(0.5 * (gram + gram.T) + lam2 * jnp.eye(m_h, dtype=P.dtype), PJt.T)
        P = P - stack_weights[h] * (PJt @ K)
        P = 0.5 * (P + P.T)
        Ps.append(P)
    Ps = jnp.stack(Ps)
    # Back to q~ coordinates: N = W^(-1/2) P W^(1/2).
    projectors = s[None, :, None] * Ps / s[None, None, :]
    return Projection(projectors, tuple(pinvs))


class PlannedVelocity(NamedTuple):
    """Terms of the complete law (3.20); ``qdot = main + tasks.sum(0) + constraint``."""

    qdot: Array  # (n~,)
    main: Array  # (n~,) J~^+ G~^T xdot_c
    tasks: Array  # (m, n~) rho_h N(J^A_h) J_th^+ K_th e_th
    constraint: Array  # (n~,) -k_grad N(J^A_(m+1)) grad C_Sigma
    projection: Projection


def constraint_term(N_last: Array, grad_cost: Array, k_grad: Array | float) -> Array:
    """(n~,) constraint term (3.10): ``-k_grad N(J^A_(m+1)) grad_q~ C_Sigma^T``."""
    return -k_grad * (N_last @ grad_cost)


def planned_velocity(
    J_tilde: Array,
    G_tilde: Array,
    xdot_c: Array,
    task_jacobians: Sequence[Array],
    task_velocities: Sequence[Array],
    rho: Array,
    grad_cost: Array,
    k_grad: Array | float,
    w: Array | None = None,
    damping: Array | float = 0.0,
    task_damping: Array | float = 1e-6,
) -> PlannedVelocity:
    """Complete task-priority law (3.20) for one world.

    ``qdot~_d = J~^+ G~^T xdot_c + sum_h rho_h N(J^A_h) J_th^+ K_th e_th
    - k_grad N(J^A_(m+1)) grad C_Sigma``.

    ``task_jacobians[h]``: (m_h, n~); ``task_velocities[h]``: (m_h,) ``K_th e_th``;
    ``rho``: (m,) smooth gains, also used as the tasks' weights in the augmented Jacobians (see
    :func:`augmented_projection`); ``grad_cost``: (n~,) gradient of C_Sigma (3.9) at q~_d.
    """
    if len(task_jacobians) != len(task_velocities):
        raise InputError(
            f"{len(task_jacobians)} task Jacobians but {len(task_velocities)} task velocities"
        )
    if np.shape(rho) != (len(task_jacobians),):
        raise InputError(f"rho has shape {np.shape(rho)}; expected ({len(task_jacobians)},)")
    proj = augmented_projection(J_tilde, task_jacobians, rho, w, damping, task_damping)
    main = clik_velocity(J_tilde, G_tilde, xdot_c, None, w, damping)
    n = J_tilde.shape[1]
    if task_jacobians:
        terms = jnp.stack(
            [
                rho[h] * (proj.projectors[h] @ (proj.task_pinvs[h] @ task_velocities[h]))
                for h in range(len(task_jacobians))
            ]
        )
    else:
        terms = jnp.zeros((0, n), dtype=J_tilde.dtype)
    cons = constraint_term(proj.projectors[-1], grad_cost, k_grad)
    qdot = main + terms.sum(0) + cons
    return PlannedVelocity(qdot, main, terms, cons, proj)
