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
from armhand_jax.spatial import mat_to_quat, skew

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


def chart_contacts(chart: surfaces.Chart, xi: Array, R_o: Array) -> tuple[Array, Array, Array]:
    """Contacts on an object surface chart, world frame: (r (N, 3), n (N, 3), dn_dr (N, 3, 3)).

    r_j = R_o c(xi_j) (the chart's origin is taken at the object's CoG), n_j = R_o n(xi_j) the
    outward normal and dn_dr_j = R_o E S E^T R_o^T the Weingarten map (E: the orthonormal tangent
    basis of the Gauss frame, S: the chart's shape operator), the derivative of the normal along
    the surface that the surface gradient (4.4) needs. xi: (N, dim) chart coordinates.
    """
    if len(_shape(xi)) != 2 or _shape(xi)[1] != chart.dim:
        raise InputError(f"xi must have shape (N, {chart.dim}) for {chart!r}, got {_shape(xi)}")

    def one(x):
        E = chart.gauss_frame(x)[:, : chart.dim]
        W = E @ chart.curvature(x) @ E.T
        return R_o @ chart.point(x), R_o @ chart.normal(x), R_o @ W @ R_o.T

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
    error of order lambda^2).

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
    if damping < 0:
        raise InputError(f"damping must be >= 0, got {damping}")

    pdot = J_p @ qdot
    a = (K_pf * p_f - K_d * pdot) / M_d - Jdot_qdot  # task acceleration, (m,)
    if m == n and damping == 0.0:
        return jnp.linalg.solve(J_p, a)
    J_pinv = damped_pinv(J_p, damping)
    y = J_pinv @ a
    if K_q0 is not None:
        null = jnp.eye(n, dtype=J_p.dtype) - J_pinv @ J_p
        y = y - null @ (K_q0 * qdot)
    return y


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
) -> tuple[Array, dict[str, Array]]:
    """Joint torques (n,) of the chapter 4 controller, (4.1)-(4.7), and its intermediate values.

    (4.1) gives the desired external forces f_cEd, 4.2.1 the internal ones f_cId
    (:func:`desired_contact_forces`); their sum f_cd is tracked along the normals by the direct
    force law (4.5)-(4.6) (its redundant form (4.7) when J_p has more columns than rows),
    together with the virtual forces f_nabla. The object level is computed in 6-D; ``planar``
    (static) then keeps each fingertip's (x, z) rows, the planar gain shapes of :class:`Gains`
    apply. ``damping`` (static) is the lambda of :func:`direct_force_acceleration`,
    ``grasp_damping`` that of the grasp pseudo-inverse.

    Returns (tau, info) with info: h_delta (6,), wrench (6,), f_cEd, f_cId, f_cd (3N,), p_fc,
    p_fnabla (N d,), y (n,).
    """
    N = _shape(contacts.r)[0]
    K_v, K_p, K_o = impedance_matrices(gains, planar)
    obj_level = desired_contact_forces(obj, target, contacts.r, contacts.normals, K_v, K_p, K_o,
                                       gains.f_o, damping=grasp_damping)
    f_cd = obj_level["f_cEd"] + obj_level["f_cId"]

    dims = PLANAR_POINT if planar else np.arange(3)
    rows = (3 * np.arange(N)[:, None] + dims[None, :]).reshape(-1)
    normals = contacts.normals[:, dims]
    f_c = jnp.reshape(contacts.f_c, (-1,))[rows]
    p_fc = force_error_term(normals, f_cd[rows], f_c, gains.k_fc)
    p_fnabla = virtual_force_term(contacts.f_nabla[:, dims], gains.k_fnabla)

    J_p = fingers.J_p[rows]
    m, n = _shape(J_p)
    per_coord = lambda g: jnp.repeat(g, len(dims))  # noqa: E731  (N,) -> (N d,)
    y = direct_force_acceleration(
        J_p, fingers.Jdot_qdot[rows], fingers.qdot, p_fc + p_fnabla,
        per_coord(gains.M_d), per_coord(gains.K_d), per_coord(gains.K_pf),
        K_q0=gains.K_q0 if m < n else None, damping=damping,
    )
    tau = direct_force_torques(fingers.B, fingers.c, fingers.g, y, fingers.J_c[rows], f_c)
    info = dict(h_delta=obj_level["h_delta"], wrench=obj_level["wrench"],
                f_cEd=obj_level["f_cEd"], f_cId=obj_level["f_cId"], f_cd=f_cd, p_fc=p_fc,
                p_fnabla=p_fnabla, y=y)
    return tau, info
