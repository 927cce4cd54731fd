"""Object impedance with virtual forces and direct force control, thesis chapter 4 (4.1)-(4.9).

The controller regulates the contact forces of a grasp in three layers:

* object level, (4.1): the desired external contact forces f_cEd = G^dagger (C v_o + g_o +
  B_o vdot_od + K_v dv_o + h_Delta), which impose the six-DOF impedance (4.2) on the object,
  with the elastic wrench h_Delta of :func:`elastic_wrench`; and the desired internal forces
  f_cId = f_o N(G) n of section 4.2.1 (:func:`internal_forces`);
* grasp quality, (4.3)-(4.4), (4.8): the cost U of the frictionless residuals (3.35) and the
  virtual forces f_nabla = -nabla_r U, tangent to the object surface (:func:`virtual_forces`);
* finger level, (4.5)-(4.7): the direct force controller with dynamic compensation
  (:func:`direct_force_acceleration`, :func:`direct_force_torques`).

Every function is written for one world (no batch axis) and is pure, so ``jit``, ``vmap`` and
``grad`` apply. Conventions: twists and wrenches are ``[linear; angular]`` in the world frame;
contact forces are the forces the fingers exert on the object (the h_c of (2.39) and (2.65));
stacked fingertip quantities (p, pdot, f_c, ...) are ``(N * d,)`` vectors, finger after finger,
with ``d = 3`` in space or ``d = 2`` for a planar system (coordinates x, z). A planar system
works in the 3-D functions with its motion in the x-z plane (the object level stays 6-D, its
out-of-plane rows decouple); :func:`control_law` then keeps the fingertips' (x, z) rows.

Sign conventions that the printed equations leave open (see each docstring):

* ``normals`` are *outward* unit normals of the object surface (2.6). The internal forces of
  4.2.1 squeeze the object, so f_cId = -f_o N(G) n with outward n (= f_o N(G) n with the
  inward normals, the direction a fingertip pushes).
* In (4.6) the virtual-force term is taken as p_fnabla = k_fnabla f_nabla = -k_fnabla nabla U,
  the sign of the closed loop (B.9) in the proof of Theorem 2, so the fingers slide *down* U.
  Read literally with f_nabla of (4.3), the printed p_fnabla = -k_fnabla f_nabla would climb U.

Choices of the :func:`object_impedance` Controller beyond the printed equations (each off or
neutral by default unless stated): the finger-level gains k_fc, k_fnabla are read with positions
in millimetres (``length_unit=1e-3``, on by default, see its docstring); an optional posture
spring on the internal motions (``null_stiffness``, per joint or for all) and a joint-limit
cost (3.44) in the null space (``joint_limit_gain``); optional contact-model weights of the grasp
pseudo-inverse (2.70) (``tangential_weight``); a damped fingertip pseudo-inverse (``damping``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from armhand_jax import grasp, surfaces
from armhand_jax.control.base import log_positive, raw_log_positive
from armhand_jax.control.clik2 import damped_pinv, jacobian_and_rate
from armhand_jax.errors import InputError
from armhand_jax.spatial import mat_to_quat, safe_norm, skew

Array = jax.Array

#: Rows of a 6-D twist/wrench ``[v; w]`` kept by a planar system moving in the x-z plane
#: (rotations about y): x, z, theta_y.
PLANAR_WRENCH = np.array([0, 2, 4])
#: Coordinates of a point kept by a planar system: x, z.
PLANAR_POINT = np.array([0, 2])


class ObjectTerms(NamedTuple):
    """Measured object state and the controller's nominal object model (world frame).

    p_o (3,) CoG, R_o (3, 3), v_o (6,) [v; w]; B_o (6, 6), c_o = C(v_o) v_o (6,), g_o (6,) of
    (2.65) (:func:`armhand_jax.dynamics.object_dynamics`).
    """

    p_o: Array
    R_o: Array
    v_o: Array
    B_o: Array
    c_o: Array
    g_o: Array


class ObjectTarget(NamedTuple):
    """Desired object trajectory now: p_od (3,), R_od (3, 3), v_od (6,), vdot_od (6,)."""

    p_od: Array
    R_od: Array
    v_od: Array
    vdot_od: Array


class ContactTerms(NamedTuple):
    """Contacts, world frame: r (N, 3) contact points minus the object's CoG; normals (N, 3)
    outward unit normals; f_c (N, 3) measured contact forces (fingers on the object); f_nabla
    (N, 3) virtual forces (:func:`virtual_forces`)."""

    r: Array
    normals: Array
    f_c: Array
    f_nabla: Array


class FingerTerms(NamedTuple):
    """Joint state and the nominal manipulator model: qdot (n,); J_p (3N, n) stacked fingertip
    position Jacobian; Jdot_qdot (3N,) (:func:`jacobian_rate_term`); B (n, n), c = C qdot (n,),
    g (n,) of (2.39); J_c (3N, n) contact Jacobian (J_p for fingertip contacts)."""

    qdot: Array
    J_p: Array
    Jdot_qdot: Array
    B: Array
    c: Array
    g: Array
    J_c: Array


# --------------------------------------------------------------------------------------------
# host-side checks
# --------------------------------------------------------------------------------------------


def _shape(x) -> tuple[int, ...]:
    return tuple(np.shape(x))


def _require(name: str, x, shape: tuple[int, ...], what: str = "") -> None:
    if _shape(x) != tuple(shape):
        extra = f" ({what})" if what else ""
        raise InputError(f"{name} must have shape {tuple(shape)}{extra}, got {_shape(x)}")


def _require_diag(name: str, x, m: int) -> None:
    """A positive diagonal gain: a scalar or an ``(m,)`` vector of its diagonal."""
    if _shape(x) not in ((), (m,)):
        raise InputError(
            f"{name} is a diagonal gain: give a scalar or the ({m},) vector of its diagonal, "
            f"got shape {_shape(x)}"
        )


# --------------------------------------------------------------------------------------------
# object level: elastic wrench, impedance wrench, external and internal forces (4.1), 4.2.1
# --------------------------------------------------------------------------------------------


def orientation_error(R_o: Array, R_od: Array) -> tuple[Array, Array]:
    """Orientation error quaternion of (4.1): (Delta eta (), Delta eps (3,) world frame).

    Delta Q_o = {Delta eta, Delta eps_o} is the unit quaternion of the mutual orientation
    R_o^T R_od (object frame, scalar part >= 0: the short way round); the vector part is returned
    in the world frame, Delta eps = R_o Delta eps_o, the frame of the world-frame stiffness
    matrices K'_o of (4.1). R_o, R_od: (3, 3) object-to-world rotations (actual, desired).
    """
    q = mat_to_quat(R_o.T @ R_od)
    return q[0], R_o @ q[1:]


def elastic_stiffness(
    p_o: Array, R_o: Array, p_od: Array, R_od: Array, K_p: Array, K_o: Array
) -> tuple[Array, Array, Array]:
    """The stiffness blocks (K'_p, K'_po, K'_o), each (3, 3), of h_Delta in (4.1), as printed.

    K'_p = 1/2 R_od K_p R_od^T + 1/2 R_o K_p R_o^T,  K'_po = 1/2 S(Delta p_o) R_od K_p R_od^T,
    K'_o = 2 (Delta eta I_3 - S(Delta eps)) R_o K_o R_o^T, with Delta p_o = p_od - p_o (world) and
    {Delta eta, Delta eps} of :func:`orientation_error`. K_p, K_o: (3, 3) positive definite, in
    the object frame.
    """
    dp = p_od - p_o
    eta, eps = orientation_error(R_o, R_od)
    Kd = R_od @ K_p @ R_od.T
    K_pp = 0.5 * Kd + 0.5 * (R_o @ K_p @ R_o.T)
    K_po = 0.5 * skew(dp) @ Kd
    K_oo = 2.0 * (eta * jnp.eye(3, dtype=eps.dtype) - skew(eps)) @ (R_o @ K_o @ R_o.T)
    return K_pp, K_po, K_oo


def elastic_wrench(
    p_o: Array, R_o: Array, p_od: Array, R_od: Array, K_p: Array, K_o: Array
) -> Array:
    """Elastic wrench h_Delta (6,) of (4.1), world frame: [K'_p dp; K'_po dp + K'_o Delta eps].

    p_o, p_od: (3,) actual and desired object positions (world); R_o, R_od: (3, 3) rotations;
    K_p, K_o: (3, 3) translational and rotational stiffness. With an isotropic K_o = k_o I the
    moment is 2 k_o Delta eta Delta eps = k_o sin(theta) a for a rotation error theta about a.
    """
    _require("p_o", p_o, (3,))
    _require("p_od", p_od, (3,))
    _require("R_o", R_o, (3, 3))
    _require("R_od", R_od, (3, 3))
    _require("K_p", K_p, (3, 3))
    _require("K_o", K_o, (3, 3))
    K_pp, K_po, K_oo = elastic_stiffness(p_o, R_o, p_od, R_od, K_p, K_o)
    dp = p_od - p_o
    _, eps = orientation_error(R_o, R_od)
    return jnp.concatenate([K_pp @ dp, K_po @ dp + K_oo @ eps])


def impedance_wrench(
    B_o: Array,
    c_o: Array,
    g_o: Array,
    vdot_od: Array,
    dv_o: Array,
    h_delta: Array,
    K_v: Array,
) -> Array:
    """The object wrench in the brackets of (4.1): C(v_o) v_o + g_o + B_o vdot_od + K_v dv_o +
    h_Delta, shape (k,) (k = 6, or 3 for a planar system).

    B_o: (k, k) object inertia; c_o = C(v_o) v_o: (k,); g_o: (k,) gravity wrench of (2.65)
    (on the left-hand side, so +m g e_z for gravity along -z); vdot_od: (k,) desired
    acceleration; dv_o = v_od - v_o: (k,); h_delta: (k,); K_v: (k, k) damping.
    """
    k = _shape(c_o)[0] if _shape(c_o) else 0
    _require("B_o", B_o, (k, k))
    for name, x in (("g_o", g_o), ("vdot_od", vdot_od), ("dv_o", dv_o), ("h_delta", h_delta)):
        _require(name, x, (k,), "same length as c_o")
    _require("K_v", K_v, (k, k))
    return c_o + g_o + B_o @ vdot_od + K_v @ dv_o + h_delta


def internal_forces(
    G: Array, normals: Array, f_o: Array | float, weights: Array | None = None,
    damping: float = grasp.DEFAULT_DAMPING,
) -> Array:
    """Desired internal contact forces of 4.2.1, f_cId = -f_o N(G) n, shape (3N,).

    N(G) = I - G^dagger_W G is the null projector of the (6, 3N) hard-finger grasp matrix
    (:func:`armhand_jax.grasp.null_space_projector`); ``normals`` (N, 3) are the outward unit
    normals, so -n points into the object and a positive f_o squeezes (the thesis writes f_o N(G)
    n with the opposite sign convention of the normal). G f_cId = 0: no net wrench on the object;
    at a unit frictionless equilibrium (sum n_i = 0, sum r_i x n_i = 0) f_cId = -f_o n exactly.
    """
    m = _shape(G)[1] if len(_shape(G)) == 2 else -1
    if len(_shape(normals)) != 2 or _shape(normals)[1] != 3 or 3 * _shape(normals)[0] != m:
        raise InputError(
            f"normals must have shape (N, 3) with 3N = {m} (the columns of G), "
            f"got {_shape(normals)}"
        )
    n_in = -jnp.reshape(normals, (-1,))
    return f_o * (grasp.null_space_projector(G, weights, damping) @ n_in)


def contact_weights(normals: Array, tangential_weight: Array | float) -> Array:
    """(3N, 3N) weights W = blockdiag(n_j n_j^T + w_t (I - n_j n_j^T)) of the weighted
    pseudo-inverse G_W^dagger (2.70), "chosen according to the contact model": w_t > 1 makes
    tangential contact forces expensive, so the external forces (4.1) lean on the normal
    components, the only ones the direct force law (4.6) tracks (w_t = 1: W = I, (4.1) as
    printed). normals: (N, 3) unit normals."""
    N = _shape(normals)[0]
    eye = jnp.eye(3, dtype=normals.dtype)
    nn = jnp.einsum("ni,nj->nij", normals, normals)
    blocks = nn + tangential_weight * (eye - nn)
    return jnp.einsum("ab,aij->aibj", jnp.eye(N, dtype=normals.dtype), blocks).reshape(3 * N,
                                                                                        3 * N)


def desired_contact_forces(
    obj: ObjectTerms,
    target: ObjectTarget,
    r: Array,
    normals: Array,
    K_v: Array,
    K_p: Array,
    K_o: Array,
    f_o: Array | float,
    weights: Array | None = None,
    damping: float = grasp.DEFAULT_DAMPING,
) -> dict[str, Array]:
    """Object level of the controller: (4.1) and the internal forces of 4.2.1.

    f_cEd = G^dagger_W (C(v_o) v_o + g_o + B_o vdot_od + K_v dv_o + h_Delta) with the hard-finger
    grasp matrix G(r) (6, 3N) of (2.67) and its (weighted, Tikhonov-``damping``-ed) right
    pseudo-inverse (:func:`armhand_jax.grasp.external_forces`); f_cId of :func:`internal_forces`.
    With the exact object model and exact force tracking, (2.65) then gives the impedance (4.2)
    B_o dvdot_o + K_v dv_o + h_Delta = h_e.

    r: (N, 3) contact points minus the object's CoG, normals: (N, 3) outward, world frame;
    K_v (6, 6), K_p, K_o (3, 3) in the frames of :func:`elastic_wrench`.
    Returns dict(h_delta (6,), wrench (6,), G (6, 3N), f_cEd (3N,), f_cId (3N,)).
    """
    h_delta = elastic_wrench(obj.p_o, obj.R_o, target.p_od, target.R_od, K_p, K_o)
    wrench = impedance_wrench(obj.B_o, obj.c_o, obj.g_o, target.vdot_od,
                              target.v_od - obj.v_o, h_delta, K_v)
    G = grasp.grasp_matrix(r, normals, "hard_finger")
    f_cEd = grasp.external_forces(G, wrench, weights, damping)
    f_cId = internal_forces(G, normals, f_o, weights, damping)
    return dict(h_delta=h_delta, wrench=wrench, G=G, f_cEd=f_cEd, f_cId=f_cId)


def chart_contacts(chart: surfaces.Chart, xi: Array, R_o: Array, cog: Array | None = None
                   ) -> tuple[Array, Array, Array]:
    """Contacts on an object surface chart, world frame: (r (N, 3), n (N, 3), dn_dr (N, 3, 3)).

    r_j = R_o (c(xi_j) - cog) relative to the object's CoG (``cog`` (3,): its position in the
    chart's frame, the object body frame; default the origin), n_j = R_o n(xi_j) the
    outward normal and dn_dr_j = R_o E S E^T R_o^T the Weingarten map (E: the orthonormal tangent
    basis of the Gauss frame, S: the chart's shape operator), the derivative of the normal along
    the surface that the surface gradient (4.4) needs. xi: (N, dim) chart coordinates.
    """
    if len(_shape(xi)) != 2 or _shape(xi)[1] != chart.dim:
        raise InputError(f"xi must have shape (N, {chart.dim}) for {chart!r}, got {_shape(xi)}")

    c0 = jnp.zeros(3, R_o.dtype) if cog is None else cog

    def one(x):
        E = chart.gauss_frame(x)[:, : chart.dim]
        W = E @ chart.curvature(x) @ E.T
        return R_o @ (chart.point(x) - c0), R_o @ chart.normal(x), R_o @ W @ R_o.T

    return jax.vmap(one)(xi)


def virtual_forces(chart: surfaces.Chart, xi: Array, R_o: Array) -> tuple[Array, Array]:
    """Virtual forces f_nabla = -nabla_r U (4.3)-(4.4) on a chart, world frame, and U (4.8).

    The surface gradient of the grasp cost U (:func:`armhand_jax.grasp.grasp_cost`, with the
    residuals of (3.35)) at the contacts xi (N, dim) of ``chart`` on the object rotated by R_o;
    computed by :func:`armhand_jax.grasp.virtual_forces` with the Weingarten map of
    :func:`chart_contacts`. It lies in the tangent planes, and for every chart direction
    dU/dxi_j = (dr_j/dxi_j)^T nabla_r U_j; for an orthogonal chart it is (4.4) as printed,
    (1/h_u) dU/du u_hat + (1/h_v) dU/dv v_hat. Returns (f_nabla (N, 3), U ()).
    """
    r, n, dn_dr = chart_contacts(chart, xi, R_o)
    return grasp.virtual_forces(r, n, dn_dr), grasp.grasp_cost(r, n)


# --------------------------------------------------------------------------------------------
# finger level: direct force control with dynamic compensation (4.5)-(4.7)
# --------------------------------------------------------------------------------------------


def normal_projector(normals: Array) -> Array:
    """P_n = blockdiag(n_1 n_1^T, ..., n_N n_N^T) of (4.6), shape (N d, N d); normals (N, d)."""
    if len(_shape(normals)) != 2:
        raise InputError(f"normals must have shape (N, d), got {_shape(normals)}")
    N, d = _shape(normals)
    outer = jnp.einsum("ni,nj->nij", normals, normals)
    eye = jnp.eye(N, dtype=normals.dtype)
    return jnp.einsum("ab,aij->aibj", eye, outer).reshape(N * d, N * d)


def force_error_term(normals: Array, f_cd: Array, f_c: Array, k_fc: Array | float) -> Array:
    """p_fc = k_fc P_n (f_cd - f_c) of (4.6), shape (N d,): the normal part of the force error.

    normals: (N, d) unit normals; f_cd, f_c: (N d,) desired and measured contact forces (fingers
    on the object); k_fc: scalar gain.
    """
    m = int(np.prod(_shape(normals)))
    _require("f_cd", f_cd, (m,), "stacked contact forces, N*d")
    _require("f_c", f_c, (m,), "stacked contact forces, N*d")
    return k_fc * (normal_projector(normals) @ (f_cd - f_c))


def virtual_force_term(f_nabla: Array, k_fnabla: Array | float) -> Array:
    """p_fnabla of (4.6) with the sign of (B.9): k_fnabla f_nabla = -k_fnabla nabla U, (N d,).

    f_nabla: (N, d) or (N d,) virtual forces of :func:`virtual_forces` in the world frame (d = 2
    for the planar x, z components).
    """
    return k_fnabla * jnp.reshape(f_nabla, (-1,))


def jacobian_rate_term(jac: Callable[[Array], Array], q: Array, qdot: Array) -> Array:
    """Jdot_p(q, qdot) qdot (m,) of (4.6): the jvp of q -> J_p(q) along qdot
    (:func:`~armhand_jax.control.clik2.jacobian_and_rate`), applied to qdot. jac(q) -> (m, n);
    no finite differences (exact to rounding)."""
    _, Jdot = jacobian_and_rate(jac, q, qdot)
    return Jdot @ qdot


def direct_force_acceleration(
    J_p: Array,
    Jdot_qdot: Array,
    qdot: Array,
    p_f: Array,
    M_d: Array,
    K_d: Array,
    K_pf: Array,
    K_q0: Array | float | None = None,
    damping: float = 0.0,
    null_acc: Array | None = None,
    pdot_ref: Array | None = None,
    acc_ref: Array | None = None,
) -> Array:
    """Joint acceleration command y (n,) of the direct force controller, (4.6) or (4.7).

    y = J_p^-1 M_d^-1 (K_pf p_f - K_d pdot - M_d Jdot_p qdot) for a square J_p (4.6), and for a
    redundant one (m < n) y = J_p^dagger M_d^-1 (...) - N(J_p) K_q0 qdot (4.7) with the right
    pseudo-inverse J_p^dagger = J_p^T (J_p J_p^T + lambda^2 I)^-1 and N(J_p) = I - J_p^dagger J_p.

    J_p: (m, n) stacked fingertip position Jacobian; Jdot_qdot: (m,) (:func:`jacobian_rate_term`);
    qdot: (n,); p_f = p_fc + p_fnabla: (m,) (:func:`force_error_term`,
    :func:`virtual_force_term`); M_d, K_d, K_pf: positive diagonal gains, scalars or (m,)
    diagonals; K_q0: null-space damping, scalar or (n,) diagonal (redundant case only, default
    0); damping: static lambda >= 0 of the damped pseudo-inverse (0: exact inverse or exact right
    pseudo-inverse; > 0 keeps y and its gradient finite at singular J_p, at the price of a task
    error of order lambda^2); null_acc: optional (n,) extra internal-motion acceleration a_0,
    projected as + N(J_p) a_0 (not in the thesis; e.g. a posture spring, see
    :func:`object_impedance`); pdot_ref, acc_ref: optional (m,) reference velocity and
    acceleration of the fingertips (not in the thesis, which damps the absolute fingertip
    velocity): the law becomes M_d (pddot - acc_ref) + K_d (pdot - pdot_ref) = K_pf p_f, e.g.
    with the velocity and acceleration of the object's material points at the contacts, so
    that the fingers follow a moving object instead of braking against it.

    With the exact model the closed loop is M_d pddot + K_d pdot = K_pf p_f, (B.8).
    """
    if len(_shape(J_p)) != 2:
        raise InputError(f"J_p must have shape (m, n), got {_shape(J_p)}")
    m, n = _shape(J_p)
    if m > n:
        raise InputError(
            f"J_p has more task rows ({m}) than joints ({n}); the direct force law needs "
            "J_p square (4.6) or redundant (4.7)"
        )
    _require("Jdot_qdot", Jdot_qdot, (m,))
    _require("qdot", qdot, (n,))
    _require("p_f", p_f, (m,))
    for name, g in (("M_d", M_d), ("K_d", K_d), ("K_pf", K_pf)):
        _require_diag(name, g, m)
    if K_q0 is not None and m == n:
        raise InputError("K_q0 (null-space damping, (4.7)) needs a redundant J_p (m < n)")
    if K_q0 is not None:
        _require_diag("K_q0", K_q0, n)
    if null_acc is not None and m == n:
        raise InputError("null_acc (internal motion) needs a redundant J_p (m < n)")
    if null_acc is not None:
        _require("null_acc", null_acc, (n,))
    if damping < 0:
        raise InputError(f"damping must be >= 0, got {damping}")

    pdot = J_p @ qdot
    if pdot_ref is not None:
        _require("pdot_ref", pdot_ref, (m,))
        pdot = pdot - pdot_ref
    a = (K_pf * p_f - K_d * pdot) / M_d - Jdot_qdot  # task acceleration, (m,)
    if acc_ref is not None:
        _require("acc_ref", acc_ref, (m,))
        a = a + acc_ref
    if m == n and damping == 0.0:
        return jnp.linalg.solve(J_p, a)
    J_pinv = damped_pinv(J_p, damping)
    y = J_pinv @ a
    if K_q0 is not None or null_acc is not None:
        a0 = jnp.zeros((n,), J_p.dtype) if null_acc is None else null_acc
        if K_q0 is not None:
            a0 = a0 - K_q0 * qdot
        null = jnp.eye(n, dtype=J_p.dtype) - J_pinv @ J_p
        y = y + null @ a0
    return y


def null_space_acceleration(
    q: Array,
    q_ref: Array,
    stiffness: Array | float,
    limit_gain: Array | float = 0.0,
    q_low: Array | float = -1.6,
    q_high: Array | float = 1.6,
    limit_k: Array | float = 2.0,
    limit_delta: Array | float = 2.2,
) -> Array:
    """Internal-motion acceleration a_0 (n,) for the ``null_acc`` of
    :func:`direct_force_acceleration`: the negative gradient of a posture and joint-limit cost,

        a_0 = -nabla_q C(q),  C = 1/2 (q - q_ref)^T K_qp (q - q_ref) + k_nabla C_JL(q),

    with K_qp = diag(``stiffness``) (1/s^2; a scalar or the (n,) diagonal, per joint) and C_JL the
    joint-limit cost (3.44) (:func:`armhand_jax.planner.tasks.joint_limit_cost`, zero inside the
    safety thresholds [q_low, q_high], rad; k_j = ``limit_k``, delta = ``limit_delta``; defaults
    the case study of 3.2.4: +-1.6 rad, k_j = 2, delta = 2.2), weighted by k_nabla =
    ``limit_gain`` (1/s^2). Projected by N(J_p) it is the fictitious force of (3.10) moved to the
    acceleration level of (4.7): it changes only the internal motions, never the fingertips.
    Not in chapter 4. A per-joint K_qp chooses where the internal motions settle: at rest
    N(J_p) K_qp (q - q_ref) = 0, i.e. q minimises the weighted distance to q_ref among the joint
    vectors with the same fingertips, so joints with a large K_qp stay near q_ref and those with
    a small one (e.g. the arms) carry the motion. Smooth in q (the cost (3.44) in its continuous
    form has a continuous gradient), so ``grad`` through it is finite.

    q, q_ref: (n,); q_low, q_high, limit_k, limit_delta: scalars or (n,).
    """
    from armhand_jax.planner.tasks import joint_limit_cost

    n = _shape(q)[0] if _shape(q) else 0
    _require("q", q, (n,))
    _require("q_ref", q_ref, (n,), "same length as q")
    _require_diag("stiffness", stiffness, n)
    a0 = -jnp.asarray(stiffness, q.dtype) * (q - q_ref)
    if isinstance(limit_gain, (int, float)) and limit_gain == 0:
        return a0
    grad_jl = jax.grad(joint_limit_cost)(q, jnp.asarray(q_low, q.dtype),
                                         jnp.asarray(q_high, q.dtype), limit_k, limit_delta)
    return a0 - limit_gain * grad_jl


def direct_force_torques(
    B: Array, c: Array, g: Array, y: Array, J_c: Array, h_c: Array
) -> Array:
    """Joint torques of the direct force controller with dynamic compensation, (4.5), (n,).

    tau = B(q) y + C(q, qdot) qdot + g(q) + J_c^T h_c, for the plant (2.39)
    B qddot + C qdot + g = tau - J_c^T h_c. B: (n, n) nominal inertia; c = C qdot: (n,); g: (n,);
    y: (n,) from :func:`direct_force_acceleration`; J_c: (m, n) contact Jacobian; h_c: (m,)
    measured contact forces (fingers on the object).
    """
    n = _shape(y)[0]
    _require("B", B, (n, n))
    _require("c", c, (n,))
    _require("g", g, (n,))
    if len(_shape(J_c)) != 2 or _shape(J_c)[1] != n:
        raise InputError(f"J_c must have shape (m, {n}), got {_shape(J_c)}")
    _require("h_c", h_c, (_shape(J_c)[0],), "one entry per row of J_c")
    return B @ y + c + g + J_c.T @ h_c


# --------------------------------------------------------------------------------------------
# the whole law (4.1)-(4.7) on arrays, and its gains
# --------------------------------------------------------------------------------------------


class Gains(NamedTuple):
    """Gains of the chapter 4 controller (all positive; diagonals as vectors).

    Spatial shapes (planar in brackets): M_d, K_d, K_pf: (N,) one per fingertip, applied to its
    d coordinates (the thesis's I_4 for 4 fingers); k_fc, k_fnabla, f_o: (); K_v: (6,) [(3,)]
    diagonal on [v; w] [(x, z, theta_y)]; K_p: (3,) [(2,)] diagonal translational stiffness
    [(x, z)]; K_o: (3,) [(1,)] diagonal rotational stiffness [(theta_y)], object frame; K_q0: ()
    null-space joint damping of (4.7) (not used when J_p is square).
    """

    M_d: Array
    K_d: Array
    K_pf: Array
    k_fc: Array
    k_fnabla: Array
    K_v: Array
    K_p: Array
    K_o: Array
    f_o: Array
    K_q0: Array


def default_gains(n_fingers: int = 4, planar: bool = True, K_q0: float = 10.0,
                  dtype=None) -> Gains:
    """The gains of the case studies of 4.2: M_d = I, K_d = 900 I, K_pf = 800 I,
    k_fc = k_fnabla = 30, K_v = diag(120, 120, 4), K_p = 3e3 I_2, k_o = 12, f_o = 10 N.

    The thesis gives no null-space damping K_q0 for (4.7); ``K_q0`` (1/s) is this package's
    choice. Spatial (``planar=False``) defaults repeat the planar values per axis.
    """
    dt = dtype or jnp.result_type(float)
    arr = lambda x: jnp.asarray(x, dtype=dt)  # noqa: E731
    f = jnp.ones((n_fingers,), dtype=dt)
    if planar:
        K_v, K_p, K_o = arr([120.0, 120.0, 4.0]), arr([3e3, 3e3]), arr([12.0])
    else:
        K_v, K_p, K_o = arr([120.0] * 3 + [4.0] * 3), arr([3e3] * 3), arr([12.0] * 3)
    return Gains(M_d=f, K_d=900.0 * f, K_pf=800.0 * f, k_fc=arr(30.0), k_fnabla=arr(30.0),
                 K_v=K_v, K_p=K_p, K_o=K_o, f_o=arr(10.0), K_q0=arr(K_q0))


def gains_to_params(gains: Gains) -> Gains:
    """Unconstrained parameters of the gains for gradient tuning: params = log(gains).

    The positivity transform is gains = exp(params) (:func:`params_to_gains`, the
    :func:`~armhand_jax.control.base.log_positive` transform): a gradient step on params is a
    relative change of every gain (they span 4 to 3000), and no step makes a gain non-positive.
    """
    return jax.tree.map(raw_log_positive, gains)


def params_to_gains(params: Gains) -> Gains:
    """Gains from unconstrained parameters: gains = exp(params), see :func:`gains_to_params`."""
    return jax.tree.map(log_positive, params)


def _diag_embed(values: Array, idx: np.ndarray, size: int) -> Array:
    """A (size,) diagonal with ``values`` at ``idx`` and ones elsewhere (out-of-plane entries of
    a planar gain: they meet only zero errors and rows the planar reduction drops)."""
    return jnp.ones((size,), dtype=values.dtype).at[idx].set(values)


def impedance_matrices(gains: Gains, planar: bool) -> tuple[Array, Array, Array]:
    """(K_v (6, 6), K_p (3, 3), K_o (3, 3)) of (4.1) from the diagonal gains; a planar system's
    (x, z, theta_y) gains are embedded in the 6-D matrices (unit out-of-plane entries)."""
    if planar:
        return (jnp.diag(_diag_embed(gains.K_v, PLANAR_WRENCH, 6)),
                jnp.diag(_diag_embed(gains.K_p, PLANAR_POINT, 3)),
                jnp.diag(_diag_embed(gains.K_o, np.array([1]), 3)))
    return jnp.diag(gains.K_v), jnp.diag(gains.K_p), jnp.diag(gains.K_o)


def control_law(
    gains: Gains,
    obj: ObjectTerms,
    target: ObjectTarget,
    contacts: ContactTerms,
    fingers: FingerTerms,
    planar: bool = False,
    damping: float = 0.0,
    grasp_damping: float = grasp.DEFAULT_DAMPING,
    length_unit: float = 1.0,
    null_acc: Array | None = None,
    tangential_weight: float = 1.0,
    follow_object: bool | str = False,
) -> tuple[Array, dict[str, Array]]:
    """Joint torques (n,) of the chapter 4 controller, (4.1)-(4.7), and its intermediate values.

    (4.1) gives the desired external forces f_cEd, 4.2.1 the internal ones f_cId
    (:func:`desired_contact_forces`); their sum f_cd is tracked along the normals by the direct
    force law (4.5)-(4.6) (its redundant form (4.7) when J_p has more columns than rows),
    together with the virtual forces f_nabla. The object level is computed in 6-D; ``planar``
    (static) then keeps each fingertip's (x, z) rows, the planar gain shapes of :class:`Gains`
    apply. ``damping`` (static) is the lambda of :func:`direct_force_acceleration`,
    ``grasp_damping`` that of the grasp pseudo-inverse. ``length_unit`` (static, metres) is the
    unit of the displacements p_fc, p_fnabla of (4.6): k_fc and k_fnabla map newtons (and the
    virtual force, 1/m) to that unit, so p_fc = length_unit k_fc P_n (f_cd - f_c) in metres
    (1e-3 reads the thesis's gains with millimetres, see :func:`object_impedance`).
    ``null_acc`` (n,): optional internal-motion acceleration of :func:`direct_force_acceleration`.
    ``tangential_weight`` (static): w_t of :func:`contact_weights` for the weighted
    pseudo-inverse of G (1: the plain pseudo-inverse of (4.1)).
    ``follow_object`` (static; not in the thesis): damp the fingertips' velocity relative to
    the object's material points at the contacts, v_o + w_o x r_j (measured twist; True or
    ``"measured"``) or v_od + w_od x r_j (the planned twist of (4.1); ``"planned"``), and feed
    forward their desired acceleration vdot_od + wdot_od x r_j, instead of damping the
    absolute fingertip velocity as (4.6) does (``pdot_ref``/``acc_ref`` of
    :func:`direct_force_acceleration`). ``"planned"`` is a pure feedforward of the planned
    motion: the fingertips are still damped against any deviation of the object from it.

    Returns (tau, info) with info: h_delta (6,), wrench (6,), f_cEd, f_cId, f_cd (3N,), p_fc,
    p_fnabla (N d,), y (n,).
    """
    N = _shape(contacts.r)[0]
    K_v, K_p, K_o = impedance_matrices(gains, planar)
    W = None if tangential_weight == 1.0 else contact_weights(contacts.normals,
                                                              tangential_weight)
    obj_level = desired_contact_forces(obj, target, contacts.r, contacts.normals, K_v, K_p, K_o,
                                       gains.f_o, weights=W, damping=grasp_damping)
    f_cd = obj_level["f_cEd"] + obj_level["f_cId"]

    dims = PLANAR_POINT if planar else np.arange(3)
    rows = (3 * np.arange(N)[:, None] + dims[None, :]).reshape(-1)
    normals = contacts.normals[:, dims]
    f_c = jnp.reshape(contacts.f_c, (-1,))[rows]
    p_fc = force_error_term(normals, f_cd[rows], f_c, length_unit * gains.k_fc)
    p_fnabla = virtual_force_term(contacts.f_nabla[:, dims], length_unit * gains.k_fnabla)

    J_p = fingers.J_p[rows]
    m, n = _shape(J_p)
    per_coord = lambda g: jnp.repeat(g, len(dims))  # noqa: E731  (N,) -> (N d,)
    pdot_ref = acc_ref = None
    if follow_object not in (False, True, "measured", "planned"):
        raise InputError(f"follow_object must be False, True, 'measured' or 'planned', got "
                         f"{follow_object!r}")
    if follow_object:
        v_ref = target.v_od if follow_object == "planned" else obj.v_o
        v_pts = v_ref[None, :3] + jnp.cross(v_ref[None, 3:], contacts.r)
        a_pts = target.vdot_od[None, :3] + jnp.cross(target.vdot_od[None, 3:], contacts.r)
        pdot_ref = jnp.reshape(v_pts, (-1,))[rows]
        acc_ref = jnp.reshape(a_pts, (-1,))[rows]
    y = direct_force_acceleration(
        J_p, fingers.Jdot_qdot[rows], fingers.qdot, p_fc + p_fnabla,
        per_coord(gains.M_d), per_coord(gains.K_d), per_coord(gains.K_pf),
        K_q0=gains.K_q0 if m < n else None, damping=damping,
        null_acc=null_acc if m < n else None, pdot_ref=pdot_ref, acc_ref=acc_ref,
    )
    tau = direct_force_torques(fingers.B, fingers.c, fingers.g, y, fingers.J_c[rows], f_c)
    info = dict(h_delta=obj_level["h_delta"], wrench=obj_level["wrench"],
                f_cEd=obj_level["f_cEd"], f_cId=obj_level["f_cId"], f_cd=f_cd, p_fc=p_fc,
                p_fnabla=p_fnabla, y=y)
    return tau, info


# --------------------------------------------------------------------------------------------
# contact points from the fingertips: projection onto the object's surface chart
# --------------------------------------------------------------------------------------------


def _projection_newton(chart: surfaces.Chart, s: Array, xi: Array) -> Array:
    """One Newton step on f(xi) = 1/2 |c(xi) - s|^2 (foot of the normal from s), (dim,).

    The Hessian T^T T + sum_k (c - s) . c_kl is positive for a point outside a convex surface;
    where it is not (far inside, or beyond the evolute), the Gauss-Newton matrix T^T T is used.
    """
    def f(x):
        d = chart.point(x) - s
        return 0.5 * jnp.dot(d, d)

    g = jax.grad(f)(xi)
    H = jax.hessian(f)(xi)
    T = chart.tangents(xi)
    gn = T.T @ T
    lam = jnp.linalg.eigvalsh(H)[0]
    ok = lam > 1e-3 * jnp.trace(gn) / chart.dim
    H = jnp.where(ok, H, gn)
    return xi - jnp.linalg.solve(H, g)


def project_to_surface(chart: surfaces.Chart, s: Array, xi: Array, iterations: int = 3) -> Array:
    """Chart coordinates (N, dim) of the feet of the normals from points s (N, 3) onto the
    surface (object frame), by ``iterations`` (static) Newton steps from ``xi`` (N, dim).

    For a pad sphere touching a convex object the foot of the normal from its centre is the
    contact point. Differentiable (a fixed number of steps, no loop on convergence).
    """
    def one(si, x):
        return jax.lax.fori_loop(0, iterations, lambda _, y: _projection_newton(chart, si, y), x)

    return jax.vmap(one)(s, xi)


def initial_contacts(chart: surfaces.Chart, s: Array, iterations: int = 10,
                     samples: int = 48) -> Array:
    """Chart coordinates (N, dim) of the points of the surface nearest to s (N, 3), object
    frame, from scratch: the best of a grid of samples (1-D charts: angle in [-pi, pi); 2-D:
    latitude in (-1.4, 1.4) x longitude in [-pi, pi)), then Newton (:func:`project_to_surface`).
    For periodic charts (planar ellipse, sphere, ellipsoid, cylinder angle)."""
    lon = jnp.linspace(-jnp.pi, jnp.pi, samples, endpoint=False)
    if chart.dim == 1:
        grid = lon[:, None]
    else:
        lat = jnp.linspace(-1.4, 1.4, max(samples // 4, 3))
        grid = jnp.stack(jnp.meshgrid(lat, lon, indexing="ij"), -1).reshape(-1, 2)
    pts = jax.vmap(chart.point)(grid.astype(s.dtype))  # (G, 3)
    d2 = jnp.sum((s[:, None, :] - pts[None]) ** 2, axis=-1)
    xi0 = grid.astype(s.dtype)[jnp.argmin(d2, axis=1)]
    return project_to_surface(chart, s, xi0, iterations)


# --------------------------------------------------------------------------------------------
# desired object trajectory: a rest-to-rest quintic
# --------------------------------------------------------------------------------------------


class ObjectTrajectory(NamedTuple):
    """A smooth rest-to-rest object motion (4.2.2): from the pose at ``start`` s, a world-frame
    ``displacement`` (3,) m and ``rotation`` (3,) rotation vector, rad, applied along the quintic
    s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5, tau = (t - start) / duration in [0, 1]."""

    displacement: np.ndarray = np.zeros(3)
    rotation: np.ndarray = np.zeros(3)
    start: float = 0.0
    duration: float = 1.0


def _quintic(t: Array, start: float, duration: float) -> tuple[Array, Array, Array]:
    tau = jnp.clip((t - start) / duration, 0.0, 1.0)
    inside = (t > start) & (t < start + duration)
    s = tau**3 * (10 - 15 * tau + 6 * tau**2)
    sd = jnp.where(inside, 30 * tau**2 * (1 - tau) ** 2 / duration, 0.0)
    sdd = jnp.where(inside, 60 * tau * (1 - tau) * (1 - 2 * tau) / duration**2, 0.0)
    return s, sd, sdd


def object_target(traj: ObjectTrajectory, p0: Array, R0: Array, t: Array) -> ObjectTarget:
    """The desired object pose, twist and acceleration at time t (world frame) of a trajectory
    starting at the pose (p0 (3,), R0 (3, 3))."""
    from armhand_jax.spatial import axis_angle_to_quat, quat_to_mat

    s, sd, sdd = _quintic(jnp.asarray(t, p0.dtype), traj.start, traj.duration)
    dp = jnp.asarray(traj.displacement, p0.dtype)
    rv = jnp.asarray(traj.rotation, p0.dtype)
    R = quat_to_mat(axis_angle_to_quat(s * rv)) @ R0
    return ObjectTarget(p_od=p0 + s * dp, R_od=R, v_od=jnp.concatenate([sd * dp, sd * rv]),
                        vdot_od=jnp.concatenate([sdd * dp, sdd * rv]))


# --------------------------------------------------------------------------------------------
# the Controller
# --------------------------------------------------------------------------------------------


class ObjectImpedanceState(NamedTuple):
    """State of the chapter 4 controller: xi (N, dim) the contacts' chart coordinates (the warm
    start of the projection); p0 (3,), R0 (3, 3) the object pose the trajectory starts from;
    q_ref (n,) the joints measured at init (the posture of the optional null-space spring);
    obj_pos (3,), obj_quat (4,) the low-pass filtered object pose (``object_filter``; the raw
    measurement when the filter is off)."""

    xi: Array
    p0: Array
    R0: Array
    q_ref: Array
    obj_pos: Array
    obj_quat: Array


def lowpass_pose(pos_f: Array, quat_f: Array, pos: Array, quat: Array,
                 alpha: Array | float) -> tuple[Array, Array]:
    """One step of the first-order low-pass filter on a measured pose (``object_filter`` of
    :func:`object_impedance`): pos_f + alpha (pos - pos_f), and the same on the quaternion
    (its sign chosen on the filter's side of the double cover), renormalised. pos_f, pos: (3,);
    quat_f, quat: (4,) [w, x, y, z]; alpha = dt / (T_f + dt) in (0, 1]."""
    p = pos_f + alpha * (pos - pos_f)
    qm = quat * jnp.where(jnp.dot(quat, quat_f) < 0, -1.0, 1.0)
    q = quat_f + alpha * (qm - quat_f)
    return p, q / safe_norm(q)


def _pad_geometry(system) -> tuple[np.ndarray, np.ndarray]:
    """Per finger, in its tip-site frame: the pad sphere's centre at zero compression (N, 3) and
    the unit slide direction from the tip towards the sphere (N, 3); zeros without a pad."""
    import mujoco

    from armhand_jax.sim.sensors import pad_sphere_geom

    m = system.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    centres, axes = [], []
    for f in system.fingers:
        R_s = d.site_xmat[f.tip_site_id].reshape(3, 3)
        p_s = d.site_xpos[f.tip_site_id]
        if f.pad_joint_id < 0:
            centres.append(np.zeros(3))
            axes.append(np.zeros(3))
            continue
        sphere = pad_sphere_geom(m, f.pad_joint_id)
        if sphere < 0:
            raise InputError(f"finger {f.name!r}: its pad body has no sphere geom to take the "
                             "contact point from")
        c0 = R_s.T @ (d.geom_xpos[sphere] - p_s)
        a = R_s.T @ d.xaxis[f.pad_joint_id]
        a = a * (1.0 if a @ c0 >= 0 else -1.0)
        centres.append(c0)
        axes.append(a / np.linalg.norm(a))
    return np.array(centres), np.array(axes)


def _planar_system(system) -> bool:
    """Whether every system joint turns or slides in the world x-z plane (hinge axes +-y)."""
    import mujoco

    m = system.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    ids = [j for a in system.arms for j in a.joint_ids] + [
        j for f in system.fingers for j in f.joint_ids]
    for j in ids:
        ax = d.xaxis[j]
        hinge = m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE
        if (hinge and abs(abs(ax[1]) - 1) > 1e-9) or (not hinge and abs(ax[1]) > 1e-9):
            return False
    return True


def _positive_vector(x, size: int, name: str) -> np.ndarray:
    v = np.asarray(x, dtype=float)
    try:
        v = np.broadcast_to(v, (size,)).copy()
    except ValueError:
        raise InputError(f"object_impedance: {name} must be a scalar or ({size},), got shape "
                         f"{v.shape}") from None
    if not np.all(np.isfinite(v)) or np.any(v <= 0):
        raise InputError(f"object_impedance: {name} must be positive, got {x}")
    return v


def object_impedance(
    system,
    chart: surfaces.Chart,
    *,
    M_d=1.0,
    K_d=900.0,
    K_pf=800.0,
    k_fc=30.0,
    k_fnabla=30.0,
    K_v=None,
    K_p=3e3,
    K_o=12.0,
    f_o=10.0,
    K_q0=10.0,
    trajectory: ObjectTrajectory | None = None,
    object_start=None,
    planar: bool | None = None,
    period: float | None = None,
    damping: float = 1e-3,
    grasp_damping: float = grasp.DEFAULT_DAMPING,
    projection_iterations: int = 3,
    length_unit: float = 1e-3,
    null_stiffness=0.0,
    joint_limit_gain: float = 0.0,
    joint_limit_range=1.6,
    tangential_weight: float = 1.0,
    contact_points: str = "kinematic",
    object_filter: float = 0.0,
    follow_object: bool | str = False,
):
    """The chapter 4 controller (4.1)-(4.7) as a :class:`~armhand_jax.control.base.Controller`;
    returns ``(controller, params)``.

    Every period, from the measurements only: the nominal fingertip kinematics and its rate
    (one jvp along qdot), the contact points (the feet of the normals from the pad spheres'
    centres onto ``chart``, warm-started Newton, :func:`project_to_surface`; the pads' compression
    is the measured normal force over the nominal pad stiffness), the measured contact forces
    f_c = -f_n n, the nominal object model ((2.65), :func:`armhand_jax.dynamics.object_dynamics`)
    and manipulator model ((2.39), :func:`armhand_jax.dynamics.joint_dynamics`), the virtual
    forces of U (:func:`virtual_forces`), then :func:`control_law`.

    Args:
      system: the controller's nominal :class:`~armhand_jax.system.System` (never the plant).
      chart: the object's surface chart (object body frame), e.g. ``surfaces.PlanarEllipse``.
      M_d, K_d, K_pf: scalars or (N,) per fingertip; k_fc, k_fnabla, f_o: scalars; K_v: (6,)
        [planar (3,)] (default diag(120, 120, 4) planar, 120/4 per axis in space); K_p: scalar
        or (3,) [(2,)]; K_o: scalar or (3,) [(1,)]; K_q0: scalar null-space damping of (4.7).
        Thesis defaults (4.2); K_q0 is not in the thesis.
      trajectory: the desired object motion (default: hold the initial pose, 4.2.1).
      object_start: (3,) start position of the trajectory (default: the CoG measured at init).
      planar: reduce to the x-z plane (default: detected from the joint axes).
      period: control period in seconds (default: the model timestep).
      damping: lambda of the fingertip pseudo-inverse (4.7), static; grasp_damping that of G.
      projection_iterations: Newton steps of the contact projection per period.
      length_unit: unit (m) of the finger-level displacements p_fc, p_fnabla of (4.6), in which
        k_fc, k_fnabla are given. Default 1e-3: the thesis's chapter 4 gains read with
        millimetres (it measures positions in mm, (4.10)); read in metres, k_fc = 30 with the
        1000 N/m pads of 3.2.4 would close the force loop at about 27 000 1/s, far beyond a 1 kHz
        control rate, while in millimetres it is 27 1/s. The object-level gains K_p, K_v are SI
        (K_p = 3000 N/m, K_v = 120 N s/m: a near critically damped 1 kg object).
      null_stiffness: K_qp (1/s^2) of an optional posture spring on the internal motions,
        y += N(J_p) (-K_qp (q - q_ref)) with q_ref the joints at init. Not in the thesis (0,
        the default, is (4.7) as printed): with only the damping K_q0 the internal motions
        integrate every unmodelled torque (friction, the 90 % link masses) into a drift.
        A scalar, or the (n,) per-joint diagonal of K_qp: the internal motions then settle
        where the K_qp-weighted distance to q_ref is least (:func:`null_space_acceleration`),
        so stiff joints (e.g. the fingers) stay near their initial posture and soft ones (the
        arms) carry the motion.
      joint_limit_gain: k_nabla (1/s^2) of the joint-limit cost (3.44) in the null space,
        y += -k_nabla N(J_p) nabla C_JL, the constraint term (3.10) of chapter 3 at the
        acceleration level (:func:`null_space_acceleration`, k_j = 2, delta = 2.2 as in
        3.2.4). 0 (default): off.
      joint_limit_range: the safety thresholds of (3.44), rad: a scalar r (thresholds +-r,
        default 1.6 as in 3.2.4) or a pair (q_low, q_high) of scalars or (n,) vectors.
      tangential_weight: w_t of :func:`contact_weights`: the weighted pseudo-inverse (2.70) of
        G in (4.1) and 4.2.1 (1, the default: the plain pseudo-inverse as printed).
      contact_points: where the pad sphere centres, and so the contact points and normals, come
        from: ``"kinematic"`` (default) the nominal forward kinematics and the measured pad
        compression; ``"measured"`` the sensed pad positions ``obs.pad_pos`` (tactile channel,
        :mod:`armhand_jax.sim.sensors`). With the link-length mismatch of 4.2 (links 3 and 7
        at 95 % and 105 %) the kinematic estimate is off by about 3 mm, which near the ends of
        the minor axis of the 4.2 ellipse (curvature a / b^2 = 89 1/m) turns the normals by up
        to 15 degrees.
      object_filter: time constant T_f (s) of a first-order low-pass filter on the measured
        object pose (position and orientation quaternion, renormalised), x_f += (dt / (T_f +
        dt)) (x - x_f); 0 (default) is off. Not in the thesis: with its 0.01 rad orientation
        noise the contact normals, computed in the measured object frame, jitter by several
        degrees every period, and so do the desired forces.
      follow_object: the finger law damps the fingertips' velocity relative to the object's
        contact points and feeds forward the planned object acceleration (``follow_object``
        of :func:`control_law`): True or ``"measured"`` relative to the measured object twist,
        ``"planned"`` relative to the planned one (a feedforward of the trajectory of (4.1)).
        False (default) is (4.6) as printed, which damps the absolute fingertip velocity: to
        move at v the fingers need the force error K_d v / (K_pf k_fc), about 3 N per finger at
        the 84 mm/s peak of the 4.2.2 motion with the thesis's gains, so the fingers brake
        against the object and the object lags its plan by several millimetres.

    Returns:
      ``(controller, params)``; ``params`` is a :class:`Gains` of raw log-gains
      (gains = exp(params), :func:`params_to_gains`). The step's info holds the values of
      :func:`control_law` and grasp_cost U (), f_nabla (N, 3), xi (N, dim), contact_points,
      normals (N, 3), normal_force_desired / normal_force_error (N,) (desired minus measured),
      p_od (3,) and quat_od (4,) (the desired CoG and orientation, [w, x, y, z]),
      object_position_error (3,), object_orientation_error () and tau (n,).
    """
    from armhand_jax.control.base import Command, Controller
    from armhand_jax.dynamics import joint_dynamics, object_dynamics
    from armhand_jax.kinematics import forward_kinematics
    from armhand_jax.spatial import quat_to_mat

    if not isinstance(chart, surfaces.Chart):
        raise InputError(f"object_impedance: chart must be a surfaces.Chart, got {chart!r}")
    if system.object_body_id < 0:
        raise InputError("object_impedance: the system spec names no object body")
    N, n = len(system.fingers), system.n
    planar = _planar_system(system) if planar is None else bool(planar)
    if K_v is None:
        K_v = [120.0, 120.0, 4.0] if planar else [120.0] * 3 + [4.0] * 3
    k = (2, 3, 1) if planar else (3, 6, 3)
    gains = Gains(
        M_d=_positive_vector(M_d, N, "M_d"), K_d=_positive_vector(K_d, N, "K_d"),
        K_pf=_positive_vector(K_pf, N, "K_pf"), k_fc=_positive_vector(k_fc, 1, "k_fc")[0],
        k_fnabla=_positive_vector(k_fnabla, 1, "k_fnabla")[0],
        K_v=_positive_vector(K_v, k[1], "K_v"), K_p=_positive_vector(K_p, k[0], "K_p"),
        K_o=_positive_vector(K_o, k[2], "K_o"), f_o=_positive_vector(f_o, 1, "f_o")[0],
        K_q0=_positive_vector(K_q0, 1, "K_q0")[0])
    params = gains_to_params(jax.tree.map(jnp.asarray, gains))
    traj = ObjectTrajectory() if trajectory is None else trajectory
    if traj.duration <= 0:
        raise InputError(f"object_impedance: trajectory duration must be > 0, got "
                         f"{traj.duration}")
    dt = float(system.mj_model.opt.timestep) if period is None else float(period)
    if dt <= 0:
        raise InputError(f"object_impedance: period must be positive, got {period}")
    null_stiffness = np.asarray(null_stiffness, dtype=float)
    if null_stiffness.shape not in ((), (n,)):
        raise InputError(f"object_impedance: null_stiffness must be a scalar or ({n},) (one per "
                         f"joint), got shape {null_stiffness.shape}")
    if not np.all(null_stiffness >= 0):
        raise InputError(f"object_impedance: null_stiffness must be >= 0, got {null_stiffness}")
    joint_limit_gain = float(joint_limit_gain)
    if not joint_limit_gain >= 0:
        raise InputError(f"object_impedance: joint_limit_gain must be >= 0, got "
                         f"{joint_limit_gain}")
    try:
        r = abs(float(joint_limit_range))
    except (TypeError, ValueError):
        r = None
    if r is not None:
        q_low, q_high = -r * np.ones(n), r * np.ones(n)
    else:
        try:
            q_low, q_high = (np.broadcast_to(np.asarray(v, float), (n,)).copy()
                             for v in joint_limit_range)
        except (TypeError, ValueError):
            raise InputError(f"object_impedance: joint_limit_range must be a scalar or a pair "
                             f"(q_low, q_high) of scalars or ({n},), got {joint_limit_range}"
                             ) from None
    if not np.all(q_low < q_high):
        raise InputError(f"object_impedance: joint_limit_range needs q_low < q_high, got "
                         f"{joint_limit_range}")
    use_null = bool(np.any(null_stiffness > 0) or joint_limit_gain > 0)
    tangential_weight = float(tangential_weight)
    if not tangential_weight > 0:
        raise InputError(f"object_impedance: tangential_weight must be > 0, got "
                         f"{tangential_weight}")
    object_filter = float(object_filter)
    if not object_filter >= 0:
        raise InputError(f"object_impedance: object_filter must be >= 0, got {object_filter}")
    alpha = 1.0 if object_filter == 0 else dt / (object_filter + dt)
    follow_mode = follow_object if isinstance(follow_object, str) else bool(follow_object)
    if follow_mode not in (False, True, "measured", "planned"):
        raise InputError(f"object_impedance: follow_object must be false, true, 'measured' or "
                         f"'planned', got {follow_object!r}")
    if contact_points not in ("kinematic", "measured"):
        raise InputError(f"object_impedance: contact_points must be 'kinematic' or 'measured', "
                         f"got {contact_points!r}")
    start = None if object_start is None else np.asarray(object_start, dtype=float)
    if start is not None and start.shape != (3,):
        raise InputError(f"object_impedance: object_start must have shape (3,), got "
                         f"{start.shape}")

    m = system.mj_model
    ob = int(system.object_body_id)
    pad_c0, pad_axis = _pad_geometry(system)
    pad_ids = [f.pad_joint_id for f in system.fingers]
    has_pad = np.array([j >= 0 for j in pad_ids])
    pad_jnt = np.array([max(j, 0) for j in pad_ids])
    obj_ipos = np.asarray(m.body_ipos[ob], dtype=float)
    nu = m.nu

    def kin(q):
        kk = forward_kinematics(system, q)
        return kk.tip_pos, kk.tip_rot, kk.tip_jac[:, :3, :].reshape(3 * N, n)

    def object_model(obs):
        mx = system.model
        R_o = quat_to_mat(obs.object_quat)
        cog = obs.object_pos + R_o @ jnp.asarray(obj_ipos, R_o.dtype)
        w = obs.object_vel[3:]
        v_cog = jnp.concatenate([obs.object_vel[:3] + jnp.cross(w, cog - obs.object_pos), w])
        R_i = quat_to_mat(mx.body_iquat[ob].astype(R_o.dtype))
        B_o, c_o, g_o = object_dynamics(mx.body_mass[ob], mx.body_inertia[ob], R_o @ R_i, v_cog,
                                        mx.opt.gravity)
        return ObjectTerms(p_o=cog, R_o=R_o, v_o=v_cog, B_o=B_o, c_o=c_o, g_o=g_o)

    def sphere_centres(obs, tip_pos, tip_rot):
        """(N, 3) pad sphere centres, object body frame."""
        R_o = quat_to_mat(obs.object_quat)
        if contact_points == "measured":
            if obs.pad_pos is None:
                raise InputError("object_impedance: contact_points='measured' needs obs.pad_pos "
                                 "(the tactile channel of armhand_jax.sim.sensors)")
            return (obs.pad_pos - obs.object_pos) @ R_o
        mx = system.model
        k_pad = jnp.where(jnp.asarray(has_pad), mx.jnt_stiffness[jnp.asarray(pad_jnt)], 1.0)
        dl = jnp.where(jnp.asarray(has_pad), obs.normal_force / k_pad, 0.0)
        local = jnp.asarray(pad_c0, tip_pos.dtype) - dl[:, None] * jnp.asarray(pad_axis,
                                                                               tip_pos.dtype)
        s_world = tip_pos + jnp.einsum("nij,nj->ni", tip_rot, local)
        return (s_world - obs.object_pos) @ R_o

    def init(params, obs) -> ObjectImpedanceState:
        tip_pos, tip_rot, _ = kin(obs.q)
        xi = initial_contacts(chart, sphere_centres(obs, tip_pos, tip_rot))
        o = object_model(obs)
        p0 = o.p_o if start is None else jnp.asarray(start, o.p_o.dtype)
        return ObjectImpedanceState(xi=xi, p0=p0, R0=o.R_o, q_ref=obs.q,
                                    obj_pos=obs.object_pos, obj_quat=obs.object_quat)

    def filtered(state, obs):
        """obs with the object pose low-pass filtered (``object_filter``), and the new filter
        state (position, quaternion)."""
        if alpha == 1.0:
            return obs, obs.object_pos, obs.object_quat
        pos, quat = lowpass_pose(state.obj_pos, state.obj_quat, obs.object_pos,
                                 obs.object_quat, alpha)
        return obs._replace(object_pos=pos, object_quat=quat), pos, quat

    def step(params, state: ObjectImpedanceState, obs, t):
        g = params_to_gains(params)
        obs, f_pos, f_quat = filtered(state, obs)
        (tip_pos, tip_rot, J_p), (_, _, J_dot) = jax.jvp(kin, (obs.q,), (obs.qd,))
        obj = object_model(obs)
        xi = project_to_surface(chart, sphere_centres(obs, tip_pos, tip_rot), state.xi,
                                projection_iterations)
        cog_local = jnp.asarray(obj_ipos, obj.R_o.dtype)
        r, normals, dn_dr = chart_contacts(chart, xi, obj.R_o, cog_local)
        f_nabla = grasp.virtual_forces(r, normals, dn_dr)
        U = grasp.grasp_cost(r, normals)
        f_c = -obs.normal_force[:, None] * normals
        jd = joint_dynamics(system, obs.q, obs.qd)
        fingers = FingerTerms(qdot=obs.qd, J_p=J_p, Jdot_qdot=J_dot @ obs.qd, B=jd.mass,
                              c=jd.bias - jd.gravity, g=jd.gravity, J_c=J_p)
        target = object_target(traj, state.p0, state.R0, t)
        null_acc = None if not use_null else null_space_acceleration(
            obs.q, state.q_ref, null_stiffness, joint_limit_gain, q_low, q_high)
        tau, info = control_law(g, obj, target, ContactTerms(r, normals, f_c, f_nabla), fingers,
                                planar=planar, damping=damping, grasp_damping=grasp_damping,
                                length_unit=length_unit, null_acc=null_acc,
                                tangential_weight=tangential_weight,
                                follow_object=follow_mode)
        f_nd = -jnp.sum(info["f_cd"].reshape(N, 3) * normals, axis=1)
        eta, eps = orientation_error(obj.R_o, target.R_od)
        info = dict(info, grasp_cost=U, f_nabla=f_nabla, xi=xi, contact_points=r + obj.p_o,
                    normals=normals, normal_force_desired=f_nd,
                    normal_force_error=f_nd - obs.normal_force, p_od=target.p_od,
                    quat_od=mat_to_quat(target.R_od),
                    object_position_error=target.p_od - obj.p_o,
                    object_orientation_error=2.0 * jnp.arctan2(safe_norm(eps), jnp.abs(eta)),
                    tau=tau)
        new = state._replace(xi=xi, obj_pos=f_pos, obj_quat=f_quat)
        return new, Command(tau=tau, ctrl=jnp.zeros((nu,), tau.dtype)), info

    return Controller(init=init, step=step, period=dt, name="object_impedance"), params


# --------------------------------------------------------------------------------------------
# registry: controller "object_impedance" built from a config
# --------------------------------------------------------------------------------------------

#: Config spellings accepted for the gains (the YAML files write k_fgrad for k_f-nabla and k_o
#: for the planar rotational stiffness).
_ALIASES = {"k_fgrad": "k_fnabla", "k_o": "K_o"}


def chart_from_config(spec, world=None) -> surfaces.Chart:
    """The object's surface chart: a :class:`~armhand_jax.surfaces.Chart`, a mapping
    ``{shape: ellipse, semi_axes: [a, b]}`` (also ``sphere`` with ``radius``, ``ellipsoid`` with
    ``semi_axes``), or None for the one the world's metadata describes (``meta["object"]``)."""
    from collections.abc import Mapping

    from armhand_jax.errors import ConfigError

    if isinstance(spec, surfaces.Chart):
        return spec
    if spec is None:
        meta = getattr(world, "meta", None) or {}
        spec = meta.get("object")
        if spec is None:
            raise ConfigError("controller.object_impedance.chart: no chart given and the world "
                              "has no object metadata")
    if not isinstance(spec, Mapping):
        raise ConfigError(f"controller.object_impedance.chart: expected a mapping, got {spec!r}")
    shape = spec.get("shape")
    makers = {
        "ellipse": lambda s: surfaces.PlanarEllipse(jnp.asarray(s["semi_axes"], float)),
        "sphere": lambda s: surfaces.Sphere(jnp.asarray(s["radius"], float)),
        "ellipsoid": lambda s: surfaces.Ellipsoid(jnp.asarray(s["semi_axes"], float)),
    }
    if shape not in makers:
        from armhand_jax.errors import closest_first

        opts = ", ".join(repr(v) for v in closest_first(str(shape), makers))
        raise ConfigError(f"controller.object_impedance.chart.shape: {shape!r} has no smooth "
                          f"chart for the virtual forces (4.4); valid shapes: {opts}")
    try:
        return makers[shape](spec)
    except KeyError as e:
        raise ConfigError(f"controller.object_impedance.chart: shape {shape!r} needs {e}") from None


def trajectory_from_config(spec, planar: bool) -> ObjectTrajectory | None:
    """An :class:`ObjectTrajectory` from ``{displacement, rotation, start | t_start, duration |
    t_end}``; a planar ``displacement`` of 3 numbers is (dx, dz, dtheta_y) as the case-study
    configs write it."""
    if spec is None:
        return None
    from armhand_jax.errors import ConfigError

    spec = dict(spec)
    disp = np.asarray(spec.pop("displacement", np.zeros(3)), float)
    rot = np.asarray(spec.pop("rotation", np.zeros(3)), float)
    if planar and disp.shape == (3,) and "rotation" not in spec:
        disp, rot = np.array([disp[0], 0.0, disp[1]]), np.array([0.0, disp[2], 0.0])
    t0 = float(spec.pop("t_start", spec.pop("start_time", 0.0)))
    if "t_end" in spec:
        duration = float(spec.pop("t_end")) - t0
    else:
        duration = float(spec.pop("duration", 1.0))
    spec.pop("start", None)  # the start pose is the one measured at init
    if spec:
        raise ConfigError(f"controller.object_impedance.trajectory: unknown keys {sorted(spec)}; "
                          "valid: displacement, rotation, t_start, t_end, duration, start")
    if disp.shape != (3,) or rot.shape != (3,) or not duration > 0:
        raise ConfigError("controller.object_impedance.trajectory: displacement and rotation "
                          "need 3 entries and the duration must be > 0")
    return ObjectTrajectory(displacement=disp, rotation=rot, start=t0, duration=duration)


def make_from_config(system, world=None, cfg=None):
    """Factory of the registry: ``(system, world, cfg) -> (controller, params)``.

    ``cfg`` holds the keyword options of :func:`object_impedance` (the gains and the rest),
    plus ``chart`` (see :func:`chart_from_config`; default from the world's metadata) and
    ``trajectory`` (:func:`trajectory_from_config`); ``k_fgrad`` and ``k_o`` are accepted for
    ``k_fnabla`` and ``K_o``. ``planar`` defaults to the world's ``meta["plane"] == "xz"``.
    """
    from armhand_jax import control

    cfg = {_ALIASES.get(k, k): v for k, v in dict(cfg or {}).items()}
    chart = chart_from_config(cfg.pop("chart", None), world)
    meta = getattr(world, "meta", None) or {}
    if "planar" not in cfg and "plane" in meta:
        cfg["planar"] = meta["plane"] == "xz"
    planar = cfg.get("planar")
    planar = _planar_system(system) if planar is None else bool(planar)
    traj = trajectory_from_config(cfg.pop("trajectory", None), planar)
    valid = control.options_of(object_impedance, skip=2)
    control.check_options(cfg, [v for v in valid if v != "trajectory"],
                          "controller.object_impedance")
    return object_impedance(system, chart, trajectory=traj, **cfg)


def _register() -> None:
    from armhand_jax import control

    control.register("object_impedance", make_from_config, replace=True)


_register()
