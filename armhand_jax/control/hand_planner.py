"""Hand internal-force dynamic planner of chapter 5, (5.1) and its normal projection (5.8).

Each finger j has its own planner, written in its contact frame Sigma_cj (5.1)::

    M_df nudot + K_df nu + K_pf dx = K_pf x_f
    x_f = C_f (h_Id - h_I) + C_I int_0^t (h_Id - h_I) ds

``nu`` is the reference twist of the contact point relative to the wrist, ``dx = [dr; deps]``
the displacement of the reference contact frame from its rest frame (position, and the vector
part of the relative quaternion), ``h_Id`` / ``h_I`` the desired / measured internal wrench of
the contact, ``[f; 0]``. The planner is a mass-spring-damper driven by a PI action on the
internal-force error; its output (reference pose, twist and acceleration of each contact point,
relative to the wrist) feeds the second-order CLIK (5.6) of :mod:`armhand_jax.control.clik2`.
At rest ``dx = x_f``, and since ``x_f`` can only be constant when the integral is, the force
error is driven to zero.

Two readings of (5.1), stated here because the printed equation admits others:

- its right-hand side is written ``K_p x_f``; we read that gain as ``K_pf`` (the reference
  settles where ``dx = x_f``). A separate gain there would only rescale ``C_f`` and ``C_I``.
- the orientation part is the vector part of ``Q_{a,d} * Q_{a,s}^{-1}`` (reference relative to
  rest). The printed ``Q_{a,s} * Q_{a,d}^{-1}`` has the opposite sign from the position part
  ``r_d - r_s`` and would turn the rotational spring into a destabilising one.

Sign convention: internal forces are those the finger applies to the object; a positive force
error (too little squeeze) moves the reference into the object, along the contact normal.

For an underactuated hand that measures only normal contact forces (the BarrettHand of 5.2),
(5.1) is projected on the contact normal: one scalar planner per finger
(:func:`normal_planner_step`), whose reference moves along the normal into the object; the
CLIK then uses the normal-projected finger Jacobian ``J_f^n = diag(n_j^T J_fj^p)`` of (5.8)
(:func:`normal_jacobian`). Normals are the outward unit normals of the object surface, as in
:mod:`armhand_jax.grasp`; the planners' normal coordinate counts positive into the object.

Every function is written for one world (and, where it says so, one finger); ``vmap`` them.
Gains are diagonal: vectors of the diagonal entries, positive.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from armhand_jax import grasp
from armhand_jax.errors import InputError
from armhand_jax.spatial import (
    axis_angle_to_quat,
    block_rotation,
    quat_mul,
    quat_to_mat,
)

Array = jax.Array


# ----------------------------------------------------------------------------------------------
# 6-D planner of one finger in its contact frame, (5.1)
# ----------------------------------------------------------------------------------------------
class PlannerGains(NamedTuple):
    """Diagonal gains of (5.1) for one finger (each (6,), or a scalar broadcast), positive.

    ``M``: M_df, ``K_d``: K_df, ``K_p``: K_pf, ``C_f``: C_f (compliance, m/N), ``C_I``: C_I.
    """

    M: Array
    K_d: Array
    K_p: Array
    C_f: Array
    C_I: Array


class PlannerState(NamedTuple):
    """State of one finger's planner, contact-frame coordinates.

    dr: (3,) reference position minus rest position, Sigma_c coordinates.
    dquat: (4,) rotation of the reference contact frame relative to the rest one, [w, x, y, z],
      expressed in the rest contact frame (R_{a,d} = R_{a,s} R(dquat)).
    nu: (6,) reference twist [v; w] of the contact relative to the wrist, Sigma_c coordinates.
    integral: (6,) integral of the internal-wrench error h_Id - h_I.
    """

    dr: Array
    dquat: Array
    nu: Array
    integral: Array


def planner_init(dtype=None) -> PlannerState:
    """The planner at rest: reference on the rest frame, zero twist, zero integral."""
    dtype = dtype or jnp.zeros(()).dtype
    return PlannerState(
        dr=jnp.zeros(3, dtype),
        dquat=jnp.array([1.0, 0.0, 0.0, 0.0], dtype),
        nu=jnp.zeros(6, dtype),
        integral=jnp.zeros(6, dtype),
    )


def planner_displacement(state: PlannerState) -> Array:
    """(6,) dx = [dr; deps], deps = vector part of dquat with its scalar part made >= 0."""
    sign = jnp.where(state.dquat[0] < 0, -1.0, 1.0)
    return jnp.concatenate([state.dr, sign * state.dquat[1:]])


def planner_acceleration(gains: PlannerGains, state: PlannerState, h_err: Array,
                         integral: Array) -> Array:
    """(6,) reference acceleration nudot of (5.1), contact frame, for the error ``h_err`` (6,)
    and the error ``integral`` (6,)."""
    x_f = gains.C_f * h_err + gains.C_I * integral
    dx = planner_displacement(state)
    return (gains.K_p * x_f - gains.K_d * state.nu - gains.K_p * dx) / gains.M


def planner_step(gains: PlannerGains, state: PlannerState, h_Id: Array, h_I: Array,
                 dt: float) -> tuple[PlannerState, Array]:
    """One period ``dt`` of the planner (5.1) of one finger (semi-implicit Euler).

    Args:
      gains: :class:`PlannerGains`.
      state: :class:`PlannerState`.
      h_Id: (6,) desired internal wrench [f; 0] of the contact, Sigma_c coordinates.
      h_I: (6,) measured internal wrench, Sigma_c coordinates.
      dt: the hand's control period (s).

    Returns:
      (new state, nudot (6,)) with nudot the reference acceleration used for the update.
    """
    h_err = h_Id - h_I
    integral = state.integral + dt * h_err
    nudot = planner_acceleration(gains, state, h_err, integral)
    nu = state.nu + dt * nudot
    dr = state.dr + dt * nu[:3]
    # dquat is expressed in the rest frame and nu's angular part in the contact frame, whose
    # rest orientation is that frame: left-multiply by the incremental rotation.
    dquat = quat_mul(axis_angle_to_quat(dt * nu[3:]), state.dquat)
    dquat = dquat / jnp.linalg.norm(dquat)
    return PlannerState(dr=dr, dquat=dquat, nu=nu, integral=integral), nudot


class ContactReference(NamedTuple):
    """Reference of a contact point relative to the wrist frame Sigma_a (palm coordinates).

    r: (3,) position; R: (3, 3) orientation of the reference contact frame; nu: (6,) twist;
    nudot: (6,) acceleration.
    """

    r: Array
    R: Array
    nu: Array
    nudot: Array


def planner_reference(state: PlannerState, nudot: Array, r_s: Array,
                      R_s: Array) -> ContactReference:
    """Contact-point reference in palm coordinates from a planner state, (5.1).

    Args:
      state: the finger's :class:`PlannerState` (contact-frame coordinates).
      nudot: (6,) its reference acceleration, contact frame.
      r_s: (3,) rest position of the contact point relative to Sigma_a, palm coordinates.
      R_s: (3, 3) rest orientation of the contact frame relative to Sigma_a.
    """
    T = block_rotation(R_s)
    return ContactReference(
        r=r_s + R_s @ state.dr,
        R=R_s @ quat_to_mat(state.dquat),
        nu=T @ state.nu,
        nudot=T @ nudot,
    )


# ----------------------------------------------------------------------------------------------
# Normal projection for an underactuated hand with normal-force feedback only (5.2, (5.8))
# ----------------------------------------------------------------------------------------------
class NormalPlannerState(NamedTuple):
    """Normal-projected planners of all N fingers (one world).

    dx: (N,) reference displacement from rest along each contact normal (m).
    nu: (N,) its rate; integral: (N,) integral of the normal-force error (N s).
    """

    dx: Array
    nu: Array
    integral: Array


def normal_planner_init(n_fingers: int, dtype=None) -> NormalPlannerState:
    """All N normal planners at rest."""
    dtype = dtype or jnp.zeros(()).dtype
    z = jnp.zeros(n_fingers, dtype)
    return NormalPlannerState(dx=z, nu=z, integral=z)


def normal_planner_step(gains: PlannerGains, state: NormalPlannerState, f_nd: Array,
                        f_n: Array, dt: float) -> tuple[NormalPlannerState, Array]:
    """One period of (5.1) projected on the contact normals, for all N fingers.

    Args:
      gains: :class:`PlannerGains` whose leaves are scalars or (N,) (one entry per finger:
        the normal-direction entries of M_df, K_df, K_pf, C_f, C_I).
      state: :class:`NormalPlannerState`.
      f_nd: (N,) desired normal (internal) forces, positive when squeezing.
      f_n: (N,) measured normal forces.
      dt: the hand's control period (s).

    Returns:
      (new state, nudot (N,)).
    """
    err = f_nd - f_n
    integral = state.integral + dt * err
    x_f = gains.C_f * err + gains.C_I * integral
    nudot = (gains.K_p * x_f - gains.K_d * state.nu - gains.K_p * state.dx) / gains.M
    nu = state.nu + dt * nudot
    dx = state.dx + dt * nu
    return NormalPlannerState(dx=dx, nu=nu, integral=integral), nudot


def normal_reference(state: NormalPlannerState, nudot: Array, r_s: Array,
                     normals: Array) -> tuple[Array, Array, Array]:
    """Contact-point references along the normals: (r_d, nu_d, nudot_d), each (N, 3).

    The scalar planners measure displacement into the object (squeezing positive), so the
    references move along ``-normals``.

    Args:
      r_s: (N, 3) rest contact positions; normals: (N, 3) outward unit normals of the object
        surface (the project's grasp convention); both in the same frame (that of the result).
    """
    n_in = -normals
    return r_s + state.dx[:, None] * n_in, state.nu[:, None] * n_in, nudot[:, None] * n_in


def normal_jacobian(J_p: Array, normals: Array) -> Array:
    """Normal-projected hand Jacobian of (5.8): diag(n_1^T J_f1^p, ..., n_N^T J_fN^p), with n_j
    the direction into the object (minus the outward normal), so that its rows give the rate
    of the normal planner's coordinate (:func:`normal_reference`).

    Args:
      J_p: (N, 3, m) positional Jacobian of each fingertip with respect to its own m actuated
        coordinates (m = 1 for the BarrettHand's one motor per finger).
      normals: (N, 3) outward unit normals of the object, in the frame of J_p's rows.

    Returns:
      (N, N*m) block-diagonal Jacobian mapping the actuated finger rates to the rates of
      squeezing along the normals.
    """
    J_p = jnp.asarray(J_p)
    normals = jnp.asarray(normals)
    if J_p.ndim != 3 or J_p.shape[1] != 3 or normals.shape != (J_p.shape[0], 3):
        raise InputError(f"normal_jacobian needs J_p (N, 3, m) and normals (N, 3); got "
                         f"{J_p.shape} and {normals.shape}")
    N, _, m = J_p.shape
    rows = -jnp.einsum("ni,nim->nm", normals, J_p)  # (N, m), inward normals
    eye = jnp.eye(N, dtype=rows.dtype)
    return (eye[:, :, None] * rows[:, None, :]).reshape(N, N * m)


# ----------------------------------------------------------------------------------------------
# Self-balancing desired internal forces
# ----------------------------------------------------------------------------------------------
def self_balancing_forces(r: Array, normals: Array, f_nd: Array,
                          damping: float = grasp.DEFAULT_DAMPING) -> tuple[Array, Array]:
    """Nearest self-balancing (internal) contact forces to the desired normal forces ``f_nd``.

    The desired forces of (5.1) must be internal forces: zero net wrench on the object. The
    squeeze ``f_j = f_nd_j (-n_j)`` is projected on the null space of the hard-finger grasp
    matrix G of the contacts (:func:`armhand_jax.grasp.grasp_matrix`,
    :func:`armhand_jax.grasp.null_space_projector`, least-norm correction): f_I = N(G) f. With
    friction the internal forces of three or more contacts always span at least three
    dimensions, so the projection is robust to a grasp that is slightly off symmetric (a
    frictionless set of three normals has internal forces only in special configurations, such
    as the symmetric grasp of 5.2). For a set that already balances (5, 5, 10 N on the
    symmetric grasp) f_I = f exactly.

    Args:
      r: (N, 3) contact points relative to the object centre; normals: (N, 3) outward unit
        normals of the object; f_nd: (N,) desired compressive normal forces.

    Returns:
      (f_n (N,), f_I (N, 3)): the compressive normal components -n_j . f_I_j of the internal
      forces (the set points of the normal planner) and the internal forces themselves.
    """
    G = grasp.grasp_matrix(r, normals, "hard_finger")
    f = (-f_nd[:, None] * normals).reshape(-1)
    f_I = (grasp.null_space_projector(G, damping=damping) @ f).reshape(-1, 3)
    return -jnp.einsum("ji,ji->j", normals, f_I), f_I


def check_normal_setpoint(f_nd) -> np.ndarray:
    """Host check of desired normal forces: finite and positive (a finger that does not squeeze
    cannot hold an internal force); returns them as numpy."""
    f = np.asarray(f_nd, dtype=float)
    if f.ndim != 1 or not np.all(np.isfinite(f)) or np.any(f <= 0):
        raise InputError(f"desired normal forces must be a finite positive (N,) vector, got {f}")
    return f


__all__ = [
    "ContactReference",
    "NormalPlannerState",
    "PlannerGains",
    "PlannerState",
    "check_normal_setpoint",
    "normal_jacobian",
    "normal_planner_init",
    "normal_planner_step",
    "normal_reference",
    "planner_acceleration",
    "planner_displacement",
    "planner_init",
    "planner_reference",
    "planner_step",
    "self_balancing_forces",
]
