"""Wrist impedance filter of chapter 5, (5.2), with the compensation h_comp, (2.52)/(5.3).

The arm is made compliant by an impedance *filter*: it turns the planned wrist trajectory
(p_d, Q_d, v_d, vdot_d) and the interaction wrench into a reference trajectory
(p_r, Q_r, v_r, vdot_r) that a motion controller (here the second-order CLIK (5.6) and a
joint-space tracking law) follows::

    (5.2)  M_d dvdot + K_d dv + h_dp = h,      dv = v_d - v_r,  dvdot = vdot_d - vdot_r

with the elastic wrench ``h_dp = [[K'_p, 0], [K'_po, K'_o]] [dp_dr; deps_dr]`` of
position and quaternion orientation stiffness (dp_dr = p_d - p_r, deps_dr the vector part of
the quaternion of R_d R_r^T; the blocks K'_p, K'_po, K'_o as printed, shared with the object
impedance (4.1): :func:`armhand_jax.control.object_impedance.elastic_wrench`).

The right-hand side ``h`` is the measured wrist wrench minus its model prediction h_comp
(the hand's own dynamics (2.52), or its statics (5.3), and the contact forces of the object's
own motion), with per-axis selection of the components allowed to act (5.2: the experiment
kept y stiff, :func:`select_axes`).

Sign conventions (printed equations leave one choice open):

* h_a and h_comp follow (2.59)-(2.64) and :func:`armhand_jax.dynamics.wrist_wrench`: the wrench
  the hand exerts on the arm at the wrist. A MuJoCo force/torque sensor on the hand side of
  the wrist reports the opposite (the arm on the hand): ``h_a = -obs.wrist_wrench``.
* With that h_a, ``h_a - h_comp`` is the wrench the *environment* exerts on the held object
  (referred to the wrist), and (5.2) read literally with dp = desired - reference moves the
  wrist *into* a push. The impedance of (5.2) is that of Siciliano and Villani, whose
  right-hand side is the wrench the manipulator exerts on the environment; we drive the filter
  with ``h = S (h_comp - h_a)`` (:func:`interaction_wrench`), so that a steady push F on the
  object displaces the reference by K^-1 F along F (reference - desired), as compliance must.

Contact forces when they are not measured, Remark 3: f_cE = G^+ (B_o vdot_o + C v_o + g_o)
(5.4) or G^+ g_o (5.5) (:func:`contact_force_estimate`), with G the hard-finger grasp matrix;
internal forces do not load the wrist, so these suffice for h_comp.

Every function is written for one world (no batch axis); ``vmap`` them.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from armhand_jax import grasp
from armhand_jax.control.object_impedance import elastic_wrench
from armhand_jax.errors import InputError
from armhand_jax.spatial import (
    axis_angle_to_quat,
    block_rotation,
    quat_mul,
    quat_to_mat,
    safe_norm,
)

Array = jax.Array


class ImpedanceGains(NamedTuple):
    """Diagonal gains of (5.2), positive.

    M_d: (6,) apparent mass/inertia and K_d: (6,) damping, diagonal in the base frame (constant
    matrices, as printed); K_p: (3,) translational and K_o: (3,) rotational stiffness, diagonal
    in the wrist frame (they enter as R K_p R^T, R K_o R^T through K'_p, K'_po, K'_o of (5.2)).
    """

    M_d: Array
    K_d: Array
    K_p: Array
    K_o: Array


class WristTarget(NamedTuple):
    """A sample of the planned wrist trajectory (world frame): p (3,), quat (4,) [w, x, y, z],
    v (6,) twist [linear; angular], vdot (6,) its derivative."""

    p: Array
    quat: Array
    v: Array
    vdot: Array


class WristReference(NamedTuple):
    """The filter's state, the compliant reference of the wrist: p (3,), quat (4,), v (6,)."""

    p: Array
    quat: Array
    v: Array


def reference_from_target(target: WristTarget) -> WristReference:
    """The reference on the planned trajectory (the filter at rest, no interaction)."""
    return WristReference(p=target.p, quat=target.quat, v=target.v)


def stiffness_wrench(gains: ImpedanceGains, target: WristTarget, ref: WristReference) -> Array:
    """(6,) elastic wrench h_dp of (5.2), world frame, from desired and reference poses."""
    return elastic_wrench(ref.p, quat_to_mat(ref.quat), target.p, quat_to_mat(target.quat),
                          jnp.diag(gains.K_p), jnp.diag(gains.K_o))


def impedance_acceleration(gains: ImpedanceGains, target: WristTarget, ref: WristReference,
                           h: Array) -> Array:
    """(6,) reference acceleration vdot_r solving (5.2) for the interaction wrench ``h`` (6,)
    (the wrench the held system exerts on the environment, :func:`interaction_wrench`)."""
    dv = target.v - ref.v
    dvdot = (h - gains.K_d * dv - stiffness_wrench(gains, target, ref)) / gains.M_d
    return target.vdot - dvdot


def impedance_step(gains: ImpedanceGains, target: WristTarget, ref: WristReference, h: Array,
                   dt: float) -> tuple[WristReference, Array]:
    """One period ``dt`` of the impedance filter (5.2) (semi-implicit Euler).

    Returns ``(new reference, vdot_r)``; the orientation is integrated on the unit sphere with
    the world-frame angular velocity (Q <- exp(w dt) * Q).
    """
    vdot = impedance_acceleration(gains, target, ref, h)
    v = ref.v + dt * vdot
    p = ref.p + dt * v[:3]
    quat = quat_mul(axis_angle_to_quat(dt * v[3:]), ref.quat)
    return WristReference(p=p, quat=quat / jnp.linalg.norm(quat), v=v), vdot


# ----------------------------------------------------------------------------------------------
# Right-hand side: interaction wrench with per-axis selection
# ----------------------------------------------------------------------------------------------
def select_axes(h: Array, mask: Array, R: Array | None = None) -> Array:
    """Per-axis selection of the wrench components fed to the filter: R_b S R_b^T h.

    h: (6,) world-frame wrench; mask: (6,) weights (1 keeps, 0 drops) of the axes
    [f_x, f_y, f_z, m_x, m_y, m_z] of the frame ``R`` (3, 3) (default: the base frame). The
    experiment of 5.2 drops the force and moment along/about base y: ``[1, 0, 1, 1, 0, 1]``.
    """
    mask = jnp.asarray(mask)
    if mask.shape != (6,):
        raise InputError(f"the axis mask must have shape (6,) [fx, fy, fz, mx, my, mz], got "
                         f"{mask.shape}")
    if R is None:
        return mask * h
    Rb = block_rotation(R)
    return Rb @ (mask * (Rb.T @ h))


def interaction_wrench(h_a: Array, h_comp: Array, mask: Array | None = None,
                       R: Array | None = None) -> Array:
    """The filter's right-hand side S (h_comp - h_a), (6,), world frame.

    ``h_a``: measured wrist wrench, ``h_comp``: its model prediction, both the wrench the hand
    exerts on the arm as in (2.64) (moments about the same point); the result is the wrench the
    held system exerts on its environment (see the module notes on the sign), masked per axis
    by :func:`select_axes` when ``mask`` is given.
    """
    h = h_comp - h_a
    return h if mask is None else select_axes(h, mask, R)


def shift_wrench(h: Array, p_from: Array, p_to: Array) -> Array:
    """The wrench [f; m about p_from] expressed about p_to: [f; m + (p_from - p_to) x f]
    (e.g. a force/torque sensor's site to the palm origin)."""
    return jnp.concatenate([h[:3], h[3:] + jnp.cross(p_from - p_to, h[:3])])


# ----------------------------------------------------------------------------------------------
# Contact forces of the object's own motion, Remark 3 (5.4)-(5.5)
# ----------------------------------------------------------------------------------------------
def contact_force_estimate(r: Array, n: Array, object_wrench: Array,
                           weights: Array | None = None) -> Array:
    """Contact forces (N, 3) that carry the object's own dynamics, (5.4) / (5.5).

    f_cE = G^+ w with G the hard-finger grasp matrix of the contacts and G^+ its (weighted,
    damped) right pseudo-inverse; ``object_wrench`` w is B_o vdot_o + C(v_o) v_o + g_o for
    (5.4) or g_o alone for (5.5) (:func:`armhand_jax.dynamics.object_dynamics`).

    Args:
      r: (N, 3) contact points relative to the object's centre, world axes.
      n: (N, 3) outward unit normals (grasp conventions; they fix nothing for hard fingers).
      object_wrench: (6,) about the object's centre.
      weights: optional (3N,) positive diagonal weights of G^+.

    Returns:
      (N, 3) forces the fingers exert on the object (world frame); the moments are zero.
    """
    G = grasp.grasp_matrix(r, n, "hard_finger")
    return grasp.external_forces(G, object_wrench, weights).reshape(-1, 3)


def contact_wrenches(f: Array) -> Array:
    """(N, 3) contact forces -> (N, 6) contact wrenches [f; 0] (point contacts, h_cE of
    Remark 3), the ``contact_wrench`` argument of the dynamics' wrist wrench."""
    return jnp.concatenate([f, jnp.zeros_like(f)], axis=-1)


# ----------------------------------------------------------------------------------------------
# Planned wrist trajectory: rest-to-rest fifth-order polynomial (5.2)
# ----------------------------------------------------------------------------------------------
def quintic(s: Array) -> tuple[Array, Array, Array]:
    """Rest-to-rest fifth-order time law on s in [0, 1]: (sigma, dsigma/ds, d2sigma/ds2),
    sigma = 10 s^3 - 15 s^4 + 6 s^5 (zero velocity and acceleration at both ends)."""
    s = jnp.clip(s, 0.0, 1.0)
    return (10 * s**3 - 15 * s**4 + 6 * s**5, 30 * s**2 - 60 * s**3 + 30 * s**4,
            60 * s - 180 * s**2 + 120 * s**3)


def quintic_pose(t: Array, t0: float, duration: float, p0: Array, quat0: Array, p1: Array,
                 quat1: Array) -> WristTarget:
    """Wrist target at time ``t`` along a fifth-order polynomial from (p0, quat0) at ``t0`` to
    (p1, quat1) at ``t0 + duration``: positions on a straight line, orientation about the fixed
    axis of R1 R0^T (world frame), both with the time law :func:`quintic`; at rest outside.
    """
    s = (t - t0) / duration
    sig, ds, dds = quintic(s)  # the clip holds sigma at 0 / 1 (ds = dds = 0) outside
    ds, dds = ds / duration, dds / duration**2
    dp = p1 - p0
    # rotation vector of R1 R0^T (world frame), gradient-safe at zero rotation
    dq = quat_mul(quat1, quat0 * jnp.array([1.0, -1, -1, -1]))
    dq = dq * jnp.where(dq[0] < 0, -1.0, 1.0)
    sin_half = safe_norm(dq[1:])
    angle = 2 * jnp.arctan2(sin_half, dq[0])
    axis = dq[1:] / jnp.where(sin_half > 1e-12, sin_half, 1.0)
    rotvec = angle * axis
    quat = quat_mul(axis_angle_to_quat(sig * rotvec), quat0)
    return WristTarget(
        p=p0 + sig * dp,
        quat=quat,
        v=jnp.concatenate([ds * dp, ds * rotvec]),
        vdot=jnp.concatenate([dds * dp, dds * rotvec]),
    )



# ----------------------------------------------------------------------------------------------
# Static compensation with the estimated contact forces, (5.3) + (5.5) / dynamic (2.52) + (5.4)
# ----------------------------------------------------------------------------------------------
def wrist_compensation(system, arm, q: Array, contact_points: Array, contact_forces: Array,
                       qd: Array | None = None, qdd: Array | None = None,
                       palm_twist: Array | None = None, palm_accel: Array | None = None,
                       qpos_ref: Array | None = None) -> Array:
    """h_comp (6,): the wrist wrench the hand's model predicts, (2.64) sign (hand on arm).

    Static form (5.3) when ``qd``, ``qdd``, ``palm_twist``, ``palm_accel`` are all None: the
    hand's weight and the contact forces; otherwise the dynamic form through the floating-base
    hand model (2.52) (:func:`armhand_jax.dynamics.wrist_wrench`, (L_a L_a^T)^-1 L_a H_7 xi_x
    evaluated in twist coordinates).

    Args:
      system: the controller's nominal system; arm: name or index.
      q: (n,) joints (the arm's fix the palm orientation, the fingers' the hand shape).
      contact_points: (N_a, 3) world contact points of the arm's fingers.
      contact_forces: (N_a, 3) forces the fingers exert on the object (e.g.
        :func:`contact_force_estimate`, Remark 3), world frame.
      qd, qdd: (n,) joint velocities/accelerations (finger entries used), dynamic form only.
      palm_twist, palm_accel: (6,) wrist twist and its derivative, world frame, dynamic form.

    Returns:
      (6,) [force; moment about the palm origin], world frame.
    """
    from armhand_jax import dynamics

    h_c = contact_wrenches(contact_forces)
    dyn = (qd, qdd, palm_twist, palm_accel)
    if all(x is None for x in dyn):
        return dynamics.wrist_wrench_static(system, arm, q, h_c, contact_points, qpos_ref)
    if any(x is None for x in dyn):
        raise InputError("the dynamic h_comp needs qd, qdd, palm_twist and palm_accel; pass "
                         "none of them for the static form (5.3)")
    return dynamics.wrist_wrench(system, arm, q, qd, qdd, palm_twist, palm_accel, h_c,
                                 contact_points, qpos_ref)


__all__ = [
    "ImpedanceGains",
    "WristReference",
    "WristTarget",
    "contact_force_estimate",
    "contact_wrenches",
    "impedance_acceleration",
    "impedance_step",
    "interaction_wrench",
    "quintic",
    "quintic_pose",
    "reference_from_target",
    "select_axes",
    "shift_wrench",
    "stiffness_wrench",
    "wrist_compensation",
]
