"""Dynamics of arm/hand trees (thesis 2.4), the floating-base hand (2.5) and the object (2.65).

Joint-space terms are pure functions of ``(system, q, qd, ...)`` for one world, built on MJX
(``mjx.crb``/``mjx.full_m`` for the inertia matrix, ``mjx.com_vel``/``mjx.rne`` for the bias
forces) so that controller and simulator share one model; batch them with ``jax.vmap``.

Scope and conventions:

- ``q``, ``qd``, ``qdd`` are the system joints (length n, the thesis's order). The degrees of
  freedom of the MJCF outside q (the object's free joint, passive pad joints, the environment)
  are held at ``qpos_ref`` (default ``qpos0``) with zero velocity and acceleration: their
  dynamic coupling with q is ignored, i.e. the terms below are the q-rows and q-columns of
  MuJoCo's equations of motion with those dofs locked.
- B(q) is the q-block of MuJoCo's joint-space inertia matrix, so it includes each joint's
  ``armature`` (reflected rotor inertia) on its diagonal; a controller that must not know the
  armature uses a nominal model with ``dof_armature`` set to zero.
- Passive joint forces (springs, damping, friction loss), actuators and constraints are not
  part of these terms.
- Twists and wrenches are ``[linear; angular]``, world frame; a wrench's moment is about the
  point named in the docstring.
- Outputs take the floating dtype of ``q``.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from armhand_jax.errors import InputError
from armhand_jax.kinematics import (
    _ancestor_mask,
    _arm,
    _as_vector,
    _cached,
    _check_q,
    _q_joint_ids,
    make_data,
    mjx_kinematics,
)
from armhand_jax.spatial import skew, wrench_transfer
from armhand_jax.system import System

Array = jax.Array

__all__ = [
    "JointDynamics",
    "bias_forces",
    "coriolis_matrix",
    "gravity_forces",
    "hand_body_ids",
    "inverse_dynamics",
    "joint_dynamics",
    "mass_matrix",
    "mass_matrix_derivative",
    "object_dynamics",
    "wrist_wrench",
    "wrist_wrench_static",
]


class JointDynamics(NamedTuple):
    """Joint-space dynamic terms of (2.36)/(2.39) from one MJX pass."""

    mass: Array     # (n, n) B(q), (2.27)-(2.29), armature included
    bias: Array     # (n,) C(q, qd) qd + g(q)
    gravity: Array  # (n,) g(q), (2.38)


def _mass_from_data(system: System, d: mjx.Data) -> Array:
    d = mjx.crb(system.model, d)
    M = mjx.full_m(system.model, d)
    idx = jnp.asarray(system.dof_adr)
    return M[idx][:, idx], d


def _rne_bias(system: System, d: mjx.Data) -> Array:
    d = mjx.com_vel(system.model, d)
    return mjx.rne(system.model, d).qfrc_bias[jnp.asarray(system.dof_adr)], d


def joint_dynamics(system: System, q: Array, qd: Array, qpos_ref: Array | None = None
                   ) -> JointDynamics:
    """B(q), C(q, qd) qd + g(q) and g(q) of (2.36) in one kinematics pass.

    Args:
      system: the system.
      q: (n,) joints; qd: (n,) joint velocities.
      qpos_ref: (nq,) MuJoCo qpos for the coordinates outside q (default ``qpos0``).
    """
    q, qpos_ref = _check_q(system, q, qpos_ref)
    qd = _as_vector(system, qd, "qd").astype(q.dtype)
    return _joint_terms(system, q, qd, qpos_ref)


@jax.jit
def _joint_terms(system: System, q: Array, qd: Array, qpos_ref: Array | None) -> JointDynamics:
    # jitted once per system structure and signature: the single-purpose functions below
    # share this trace, and eager calls run compiled code.
    d = mjx_kinematics(system, q, qpos_ref, qd=qd)
    dt = d.qpos.dtype
    B, d = _mass_from_data(system, d)
    bias, d = _rne_bias(system, d)
    d0 = d.replace(cvel=jnp.zeros_like(d.cvel), cdof_dot=jnp.zeros_like(d.cdof_dot))
    grav = mjx.rne(system.model, d0).qfrc_bias[jnp.asarray(system.dof_adr)]
    return JointDynamics(B.astype(dt), bias.astype(dt), grav.astype(dt))


def _structure(system: System):
    """Static tree structure for :func:`mass_matrix_derivative` (host numpy)."""
    return _cached(system, "structure", lambda: _build_structure(system))


def _build_structure(system: System):
    m = system.mj_model
    jid = _q_joint_ids(system)
    jbody = m.jnt_bodyid[jid]
    bodies = np.array([b for b in range(1, m.nbody) if _ancestor_mask(system, b).any()])
    A = np.stack([_ancestor_mask(system, b) for b in bodies])  # (nb, n): joint k moves body b
    n = jid.size
    P = np.zeros((n, n), dtype=bool)  # P[j, k]: joint j moves joint k's axis and anchor
    for j in range(n):
        for k in range(n):
            if j == k:
                continue
            same = jbody[j] == jbody[k]
            P[j, k] = (jid[j] < jid[k]) if same else bool(A[bodies == jbody[k]][0, j])
    hinge = m.jnt_type[jid] == 3  # mjJNT_HINGE
    return jid, bodies, A, P, hinge


def mass_matrix_derivative(system: System, q: Array, qpos_ref: Array | None = None
                           ) -> tuple[Array, Array]:
    """B(q) and its partial derivatives dB[i, j, k] = d b_ij / d q_k, (2.29) differentiated.

    B is written as the sum over bodies of (2.29), ``B = sum_b J_b^T diag(m_b I, M_b) J_b +
    diag(armature)``, with CoM Jacobians J_b (world frame) from one ``mjx.kinematics`` pass (the
    same matrix as :func:`mass_matrix`, to roundoff). Its derivatives are exact and in closed
    form: a hinge j that moves joint k rotates J_b's column k by ``a_j x``; a joint j that moves
    body b but not joint k moves the CoM c_b, changing the column ``a_k x (c_b - p_k)`` by
    ``a_k x dc_b``; a hinge j rotates the world inertia, ``dM_b = S(a_j) M_b - M_b S(a_j)``.

    Returns:
      ``(B (n, n), dB (n, n, n))``.
    """
    q, qpos_ref = _check_q(system, q, qpos_ref)
    return _mass_matrix_derivative(system, q, qpos_ref)


@jax.jit
def _mass_matrix_derivative(system: System, q: Array, qpos_ref: Array | None
                            ) -> tuple[Array, Array]:
    d = mjx_kinematics(system, q, qpos_ref, com=False)
    dt = d.qpos.dtype
    jid, bodies, A, P, hinge = _structure(system)
    Af = jnp.asarray(A, dt)[..., None]                         # (nb, n, 1)
    h = jnp.asarray(hinge)[:, None]                            # (n, 1)
    a, p = d.xaxis[jid], d.xanchor[jid]                         # (n, 3)
    bj = jnp.asarray(bodies)
    c = d.xipos[bj]                                            # (nb, 3)
    R = d.ximat[bj]
    mass = system.model.body_mass[bj].astype(dt)
    Iw = jnp.einsum("bij,bj,bkj->bik", R, system.model.body_inertia[bj].astype(dt), R)
    lin = jnp.where(h[None], jnp.cross(a[None], c[:, None] - p[None]), a[None]) * Af
    ang = jnp.where(h[None], a[None], 0.0) * Af                # (nb, n, 3)
    # dc[b, j] = d c_b / d q_j
    dc = jnp.where(h[None], jnp.cross(a[None], c[:, None] - p[None]), a[None]) * Af
    Pj = jnp.asarray(P & hinge[:, None], dt)                   # hinge j moves joint k
    notP = jnp.asarray(~P, dt)
    # dlin[b, j, k], dang[b, j, k]: derivative of column k of J_b w.r.t. q_j
    rot_lin = jnp.cross(a[None, :, None], lin[:, None, :])     # a_j x lin_bk
    rot_ang = jnp.cross(a[None, :, None], ang[:, None, :])
    move_c = jnp.where(h[None, None], jnp.cross(a[None, None, :], dc[:, :, None]), 0.0)
    mask_bk = Af[:, None, :, :]                                # (nb, 1, n, 1)
    dlin = (Pj[None, :, :, None] * rot_lin
            + notP[None, :, :, None] * Af[:, :, None, :] * move_c) * mask_bk
    dang = Pj[None, :, :, None] * rot_ang * mask_bk
    Sa = jax.vmap(skew)(a)                                     # (n, 3, 3)
    dIw = (jnp.einsum("jik,bkl->bjil", Sa, Iw) - jnp.einsum("bik,jkl->bjil", Iw, Sa))
    dIw = dIw * (Af[..., None] * jnp.asarray(hinge, dt)[None, :, None, None])
    arm = jnp.diag(system.model.dof_armature[jnp.asarray(system.dof_adr)].astype(dt))
    B = (jnp.einsum("b,bni,bmi->nm", mass, lin, lin)
         + jnp.einsum("bni,bij,bmj->nm", ang, Iw, ang) + arm)
    t_lin = jnp.einsum("b,bjni,bmi->nmj", mass, dlin, lin)
    t_ang = jnp.einsum("bjni,bil,bml->nmj", dang, Iw, ang)
    dB = (t_lin + t_lin.transpose(1, 0, 2) + t_ang + t_ang.transpose(1, 0, 2)
          + jnp.einsum("bni,bjil,bml->nmj", ang, dIw, ang))
    return B.astype(dt), dB.astype(dt)


def mass_matrix(system: System, q: Array, qpos_ref: Array | None = None) -> Array:
    """(n, n) joint-space inertia matrix B(q), (2.27)-(2.29): symmetric positive definite.

    The q-block of MuJoCo's mass matrix (composite rigid body algorithm, ``mjx.crb``),
    armature included; dofs outside q are locked (their coupling ignored).
    """
    q, qpos_ref = _check_q(system, q, qpos_ref)
    return _joint_terms(system, q, jnp.zeros_like(q), qpos_ref).mass


def bias_forces(system: System, q: Array, qd: Array, qpos_ref: Array | None = None) -> Array:
    """(n,) bias forces C(q, qd) qd + g(q) of (2.36), by recursive Newton-Euler (``mjx.rne``).

    Equal to the q entries of MuJoCo's ``qfrc_bias`` with the dofs outside q at rest.
    """
    q, qpos_ref = _check_q(system, q, qpos_ref)
    qd = _as_vector(system, qd, "qd").astype(q.dtype)
    return _joint_terms(system, q, qd, qpos_ref).bias


def gravity_forces(system: System, q: Array, qpos_ref: Array | None = None) -> Array:
    """(n,) gravity term g(q) = (dT/dq)^T of (2.38) (the bias forces at rest)."""
    q, qpos_ref = _check_q(system, q, qpos_ref)
    return _joint_terms(system, q, jnp.zeros_like(q), qpos_ref).gravity


def coriolis_matrix(system: System, q: Array, qd: Array, qpos_ref: Array | None = None
                    ) -> Array:
    """(n, n) Coriolis/centrifugal matrix C(q, qd) from the Christoffel symbols of B, (2.37):

        c_ij = sum_k 1/2 (db_ij/dq_k + db_ik/dq_j - db_jk/dq_i) qd_k,

    with the partial derivatives dB of :func:`mass_matrix_derivative` (closed form, exact):
    ``C = (dB/dt + K - K^T) / 2`` with ``dB/dt = sum_k dB/dq_k qd_k`` and
    ``K_ij = sum_k db_ik/dq_j qd_k``. With
    this choice ``dB/dt - 2C = K^T - K`` is skew-symmetric (the property used in 3.1.3), and
    ``C qd + g`` equals :func:`bias_forces`.
    """
    q, qpos_ref = _check_q(system, q, qpos_ref)
    qd = _as_vector(system, qd, "qd").astype(q.dtype)
    _, dB = mass_matrix_derivative(system, q, qpos_ref)  # dB[i, j, k] = db_ij/dq_k
    Bdot = dB @ qd
    K = jnp.einsum("ikj,k->ij", dB, qd)
    return 0.5 * (Bdot + K - K.T)


def _contact_args(system: System, contact_jac, contact_wrench):
    if contact_jac is None and contact_wrench is None:
        return None
    if contact_jac is None or contact_wrench is None:
        raise InputError("contact_jac and contact_wrench go together: give both or neither")
    Jc = jnp.asarray(contact_jac)
    h = jnp.asarray(contact_wrench)
    if Jc.ndim < 2 or Jc.shape[-1] != system.n:
        raise InputError(f"contact_jac must have shape (m, {system.n}) or (N, 6, {system.n}), "
                         f"got {tuple(Jc.shape)}")
    Jc = Jc.reshape(-1, system.n)
    h = h.reshape(-1)
    if h.shape[0] != Jc.shape[0]:
        raise InputError(f"contact_wrench has {h.shape[0]} entries but contact_jac has "
                         f"{Jc.shape[0]} rows; stack wrenches as the Jacobian stacks twists")
    return Jc, h


def inverse_dynamics(system: System, q: Array, qd: Array, qdd: Array,
                     contact_jac: Array | None = None, contact_wrench: Array | None = None,
                     qpos_ref: Array | None = None) -> Array:
    """(n,) joint torques of the matrix form (2.39): ``tau = B q'' + C q' + g + J_c^T h``.

    Sign convention: ``h`` is the wrench the robot exerts on its environment at the contacts
    (fingertip on object, [force; moment], world frame, moment about the point whose
    twist ``contact_jac`` maps), so the environment's reaction ``-h`` acts on the robot, as in
    ``B q'' + C q' + g = tau - J_c^T h``.

    Args:
      q, qd, qdd: (n,) joints, velocities, accelerations.
      contact_jac: (m, n) or (N, 6, n), e.g. :func:`~armhand_jax.kinematics.fingertip_jacobians`.
      contact_wrench: (m,) or (N, 6), stacked like the Jacobian's rows.
    """
    q, qpos_ref = _check_q(system, q, qpos_ref)
    qd = _as_vector(system, qd, "qd")
    qdd = _as_vector(system, qdd, "qdd")
    contact = _contact_args(system, contact_jac, contact_wrench)
    jd = _joint_terms(system, q, qd.astype(q.dtype), qpos_ref)
    dt = jd.mass.dtype
    tau = jd.mass @ qdd.astype(dt) + jd.bias
    if contact is not None:
        Jc, h = contact
        tau = tau + Jc.T.astype(dt) @ h.astype(dt)
    return tau.astype(dt)


# ----- floating-base hand (2.5) ------------------------------------------------------------

def hand_body_ids(system: System, arm) -> np.ndarray:
    """MuJoCo ids of the bodies of an arm's hand: its palm body and every body below it."""
    a = _arm(system, arm)
    m = system.mj_model
    return _cached(system, ("hand", a.palm_body_id), lambda: np.asarray(
        [b for b in range(m.nbody) if _descends(m, b, a.palm_body_id)], dtype=np.int32))


def _descends(m, b: int, root: int) -> bool:
    while b > 0:
        if b == root:
            return True
        b = int(m.body_parentid[b])
    return b == root


def _check_contacts(a, contact_wrench, contact_points):
    nf = len(a.fingers)
    if contact_wrench is None:
        if contact_points is not None:
            raise InputError("contact_points given without contact_wrench")
        return
    if jnp.shape(contact_wrench) != (nf, 6):
        raise InputError(f"contact_wrench must have shape ({nf}, 6) for arm {a.name!r} "
                         f"({nf} fingers), got {tuple(jnp.shape(contact_wrench))}")
    if contact_points is not None and jnp.shape(contact_points) != (nf, 3):
        raise InputError(f"contact_points must have shape ({nf}, 3), "
                         f"got {tuple(jnp.shape(contact_points))}")


def _contact_wrench_at_palm(tips, p_a, contact_wrench, contact_points, dtype):
    """G_a(r_a) h_c: the contact wrenches moved to the palm origin (2.60)."""
    if contact_wrench is None:
        return jnp.zeros(6, dtype)
    h = jnp.asarray(contact_wrench, dtype)
    r = tips if contact_points is None else jnp.asarray(contact_points, dtype)
    G = jax.vmap(wrench_transfer)((r - p_a).astype(dtype))  # (nf, 6, 6), blocks of G_a(r_a)
    return jnp.einsum("fij,fj->i", G, h)


def wrist_wrench(system: System, arm, q: Array, qd: Array, qdd: Array, palm_twist: Array,
                 palm_accel: Array, contact_wrench: Array | None = None,
                 contact_points: Array | None = None, qpos_ref: Array | None = None) -> Array:
    """Wrist wrench h_a of the floating-base hand, (2.59)-(2.64) (h_comp of 5.1.2).

    The hand of ``arm`` (its palm body and every body below it) is treated as a free body
    system whose wrist moves with the given twist and acceleration while its finger joints move
    with the finger entries of ``qd``, ``qdd``, and whose fingertips exert ``contact_wrench``
    on the object. Returns

        h_a = -(G_a(r_a) h_c + w_hand),
        w_hand = sum_i W(c_i - o_a) [m_i (a_i - g); M_i dw_i + w_i x M_i w_i]

    (sum over the hand's bodies i: mass m_i, CoM c_i with acceleration a_i, world inertia M_i,
    angular velocity w_i and acceleration dw_i; W(r) moves a wrench from c_i to o_a)

    the thesis's h_a: the wrench the hand exerts on the arm at the wrist (what a wrist
    force/torque sensor reads in Chapter 5); the arm exerts ``-h_a`` on the hand. ``w_hand`` is
    the wrist rows of ``B(x) x'' + C x' + gamma`` of (2.57) in twist coordinates, where
    ``(L_a L_a^T)^{-1} L_a H_7`` of (5.2) reduces to the identity; it is evaluated as
    Newton-Euler over the hand's bodies, whose velocities and accelerations are propagated from
    the wrist through the finger joints (spatial vectors from one ``mjx.kinematics`` pass).
    ``h_a`` minus this prediction is the wrench from interactions not modelled (h_a - h_comp
    in (5.2)).

    Args:
      system: the system; pass ``system.with_model(nominal)`` to evaluate a controller's
        nominal model (masses, inertias, lengths).
      arm: arm name or index.
      q: (n,) joints: the arm's entries fix the palm orientation R_a (gravity direction), its
        fingers' entries the finger configuration q_f; the rest is unused.
      qd, qdd: (n,) joint velocities/accelerations; only the arm's finger entries are used.
      palm_twist: (6,) v_a = [dp_a/dt; omega_a], world frame, linear part of the palm origin.
      palm_accel: (6,) [d2p_a/dt2; d omega_a/dt], world frame.
      contact_wrench: (N_a, 6) h_c, wrench each of the arm's fingertips exerts on the object,
        [force; moment about its contact point], world frame, fingers in spec order.
      contact_points: (N_a, 3) contact points, world frame (default: the fingertip sites).
      qpos_ref: (nq,) MuJoCo qpos for the coordinates outside q (pads are held there).

    Returns:
      (6,) h_a = [force; moment about the palm origin o_a], world frame. Gravity is the
      model's ``opt.gravity``.
    """
    a = _arm(system, arm)
    q, qpos_ref = _check_q(system, q, qpos_ref)
    qd = _as_vector(system, qd, "qd").astype(q.dtype)
    qdd = _as_vector(system, qdd, "qdd").astype(q.dtype)
    v_a = _as_vector(system, palm_twist, "palm_twist", 6).astype(q.dtype)
    a_a = _as_vector(system, palm_accel, "palm_accel", 6).astype(q.dtype)
    _check_contacts(a, contact_wrench, contact_points)
    return _wrist_wrench(system, system.arms.index(a), q, qd, qdd, v_a, a_a, contact_wrench,
                         contact_points, qpos_ref)


@functools.partial(jax.jit, static_argnums=1)
def _wrist_wrench(system, arm_index, q, qd, qdd, v_a, a_a, contact_wrench, contact_points,
                  qpos_ref):
    a = system.arms[arm_index]
    dt = q.dtype
    hand_q = np.concatenate([f.q_index for f in a.fingers]).astype(int)
    jid_all, bodies_all, A_all, P_all, hinge_all = _structure(system)
    keep = np.isin(bodies_all, hand_body_ids(system, a))
    bodies, A = bodies_all[keep], A_all[keep][:, hand_q]          # (nb,), (nb, nh)
    P, hinge = P_all[np.ix_(hand_q, hand_q)], hinge_all[hand_q]
    jid = jid_all[hand_q]
    model = system.model

    d = mjx.kinematics(model, make_data(system, dt).replace(qpos=system.qpos(q, qpos_ref)))
    o_a = d.xpos[a.palm_body_id]
    # Motion subspaces S_k = [a_k; p_k x a_k] (hinge) or [0; a_k] (slide): spatial vectors,
    # angular first, world frame, linear part at the world origin.
    ax, an = d.xaxis[jid], d.xanchor[jid]
    h = jnp.asarray(hinge)[:, None]
    S = jnp.concatenate([jnp.where(h, ax, 0.0), jnp.where(h, jnp.cross(an, ax), ax)], axis=1)
    qdh, qddh = qd[hand_q], qdd[hand_q]
    w_a, al_a = v_a[3:], a_a[3:]
    V_a = jnp.concatenate([w_a, v_a[:3] - jnp.cross(w_a, o_a)])
    A_a = jnp.concatenate([al_a, a_a[:3] - jnp.cross(al_a, o_a) - jnp.cross(w_a, v_a[:3])])

    def mcross(V, X):  # motion cross product V x X
        return jnp.concatenate([jnp.cross(V[:3], X[:3]), jnp.cross(V[:3], X[3:])
                                + jnp.cross(V[3:], X[:3])])

    Pf = jnp.asarray(P, dt)
    Af = jnp.asarray(A, dt)
    V_before = V_a[None] + Pf.T @ (S * qdh[:, None])           # frame carrying each joint
    S_dot = jax.vmap(mcross)(V_before, S)
    V_b = V_a[None] + Af @ (S * qdh[:, None])                  # (nb, 6)
    A_b = A_a[None] + Af @ (S * qddh[:, None] + S_dot * qdh[:, None])
    bj = jnp.asarray(bodies)
    c = d.xipos[bj]
    w_b, al_b = V_b[:, :3], A_b[:, :3]
    cdot = V_b[:, 3:] + jnp.cross(w_b, c)
    cddot = A_b[:, 3:] + jnp.cross(al_b, c) + jnp.cross(w_b, cdot)

    m = model.body_mass[bj].astype(dt)
    R = d.ximat[bj]
    M = jnp.einsum("bij,bj,bkj->bik", R, model.body_inertia[bj].astype(dt), R)  # about CoM
    g = model.opt.gravity.astype(dt)
    F = m[:, None] * (cddot - g)
    N = jnp.einsum("bij,bj->bi", M, al_b) + jnp.cross(w_b, jnp.einsum("bij,bj->bi", M, w_b))
    N = N + jnp.cross(c - o_a, F)
    w_hand = jnp.concatenate([F.sum(0), N.sum(0)])
    tips = d.site_xpos[jnp.asarray([f.tip_site_id for f in a.fingers], dtype=jnp.int32)]
    w_c = _contact_wrench_at_palm(tips, o_a, contact_wrench, contact_points, dt)
    return (-(w_c + w_hand)).astype(dt)


def wrist_wrench_static(system: System, arm, q: Array, contact_wrench: Array | None = None,
                        contact_points: Array | None = None, qpos_ref: Array | None = None
                        ) -> Array:
    """Static part of the wrist wrench, h_comp of (5.3): ``-(G_a(r_a) h_c + gravity part)``.

    The hand at rest: only its weight and the contact wrenches load the wrist. Same
    conventions, arguments and result as :func:`wrist_wrench` (h_a, the wrench the hand exerts
    on the arm, [force; moment about the palm origin], world frame); needs no hand dynamics
    beyond its masses and centres of mass. With zero twist, accelerations and velocities it
    equals :func:`wrist_wrench`.
    """
    a = _arm(system, arm)
    q, qpos_ref = _check_q(system, q, qpos_ref)
    _check_contacts(a, contact_wrench, contact_points)
    return _wrist_wrench_static(system, system.arms.index(a), q, contact_wrench,
                                contact_points, qpos_ref)


@functools.partial(jax.jit, static_argnums=1)
def _wrist_wrench_static(system, arm_index, q, contact_wrench, contact_points, qpos_ref):
    a = system.arms[arm_index]
    model = system.model
    d = mjx.kinematics(model, make_data(system, q.dtype).replace(qpos=system.qpos(q, qpos_ref)))
    bodies = jnp.asarray(hand_body_ids(system, a))
    p_a = d.xpos[a.palm_body_id]
    m = model.body_mass[bodies].astype(q.dtype)
    g = model.opt.gravity.astype(q.dtype)
    F = -m[:, None] * g[None, :]
    N = jnp.cross(d.xipos[bodies] - p_a, F)
    w_hand = jnp.concatenate([F.sum(0), N.sum(0)])
    tips = d.site_xpos[jnp.asarray([f.tip_site_id for f in a.fingers], dtype=jnp.int32)]
    w_c = _contact_wrench_at_palm(tips, p_a, contact_wrench, contact_points, q.dtype)
    return (-(w_c + w_hand)).astype(q.dtype)


# ----- object (2.65) -----------------------------------------------------------------------

def object_dynamics(mass: Array, inertia_body: Array, R: Array, v_o: Array,
                    gravity: Array | None = None) -> tuple[Array, Array, Array]:
    """Object dynamics terms of (2.65): ``B_o dv_o/dt + C(v_o) v_o + g_o = G_c h_c - h_e``.

    Args:
      mass: () object mass m_o.
      inertia_body: (3,) principal moments or (3, 3) inertia tensor about the CoM, in the
        frame whose rotation is ``R`` (MuJoCo: ``body_inertia`` with ``ximat``).
      R: (3, 3) rotation of that frame (world from body).
      v_o: (6,) object twist [do_o/dt; omega_o] of the CoM frame, world frame.
      gravity: (3,) gravity acceleration (default [0, 0, -9.81]).

    Returns:
      ``B_o`` (6, 6) = diag(m_o I_3, M_o) with M_o = R I_body R^T (world frame);
      ``c`` (6,) = C(v_o) v_o = [0; omega x M_o omega] (C = diag(O_3, S(omega) M_o));
      ``g_o`` (6,) = [-m_o g; 0], the gravity generalized force on the left-hand side.
    """
    mass = jnp.asarray(mass)
    R = jnp.asarray(R)
    v_o = jnp.asarray(v_o)
    dt = jnp.result_type(mass, R, v_o, float)
    Ib = jnp.asarray(inertia_body, dt)
    if Ib.shape == (3,):
        Ib = jnp.diag(Ib)
    if Ib.shape != (3, 3) or R.shape != (3, 3) or v_o.shape != (6,) or mass.shape != ():
        raise InputError("object_dynamics takes mass (), inertia_body (3,) or (3, 3), "
                         f"R (3, 3), v_o (6,); got {mass.shape}, {Ib.shape}, {R.shape}, "
                         f"{v_o.shape}")
    g = jnp.asarray([0.0, 0.0, -9.81] if gravity is None else gravity, dt)
    M_o = R @ Ib @ R.T
    z3 = jnp.zeros((3, 3), dt)
    B_o = jnp.block([[mass * jnp.eye(3, dtype=dt), z3], [z3, M_o]])
    w = v_o[3:]
    c = jnp.concatenate([jnp.zeros(3, dt), jnp.cross(w, M_o @ w)])
    g_o = jnp.concatenate([-mass * g, jnp.zeros(3, dt)])
    return B_o.astype(dt), c.astype(dt), g_o.astype(dt)
