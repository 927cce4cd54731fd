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
import numpy as np

from armhand_jax import grasp
from armhand_jax.control import clik2
from armhand_jax.control import hand_planner as hp
from armhand_jax.control.object_impedance import elastic_wrench
from armhand_jax.errors import ConfigError, InputError, unknown_name
from armhand_jax.spatial import (
    axis_angle_to_quat,
    block_rotation,
    mat_to_quat,
    quat_angle,
    quat_conj,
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



# ----------------------------------------------------------------------------------------------
# The chapter 5 controller (Fig. 5.1): hand planner 100 Hz, impedance + CLIK 500 Hz
# ----------------------------------------------------------------------------------------------
#: Default gains (SI units). Hand: the normal planner (5.1)/(5.8) per finger; arm: the filter
#: (5.2), critically damped per axis; CLIK (5.7): K_v = 2 sqrt(K); arm joints tracked by inverse
#: dynamics (K_p in 1/s^2, K_d in 1/s), finger joints by a PD in N m/rad, N m s/rad.
DEFAULT_GAINS = {
    "hand": {"M": 1.0, "K_d": 40.0, "K_p": 400.0, "C_f": 2e-4, "C_I": 4e-3},
    "impedance": {"M_d": [5.0, 5.0, 5.0, 0.5, 0.5, 0.5],
                  "K_d": [100.0, 100.0, 100.0, 6.3, 6.3, 6.3],
                  "K_p": [500.0, 500.0, 500.0], "K_o": [20.0, 20.0, 20.0]},
    "clik": {"K": 400.0, "K_v": 40.0, "k_s": 5.0},
    "joint": {"kp_arm": 2500.0, "kd_arm": 100.0, "kp_finger": 10.0, "kd_finger": 0.1},
}
#: The experiment of 5.2 is not compliant along/about the base y axis.
DEFAULT_MASK = (1.0, 0.0, 1.0, 1.0, 0.0, 1.0)


class HandOut(NamedTuple):
    """Held output of the hand stage, per finger (N,): reference squeeze dx (m, into the
    object along the normal), its rate nu and acceleration nudot; the desired forces f_nd."""

    dx: Array
    nu: Array
    nudot: Array
    f_nd: Array


class HandState(NamedTuple):
    """Hand stage state: the normal planners and the (self-balanced) desired forces (N,)."""

    planner: hp.NormalPlannerState
    f_nd: Array


class ArmOut(NamedTuple):
    """Held output of the arm stage: joint references q_r, qd_r, qdd_r, each (n,), the
    outward contact normals n_palm (N, 3) in palm coordinates, and the planned object pose
    p_od (3,), quat_od (4,) [w, x, y, z] (world frame): the object rigid in the planned wrist
    pose (p_d, Q_d) as it sat in the palm at init."""

    q_r: Array
    qd_r: Array
    qdd_r: Array
    n_palm: Array
    p_od: Array
    quat_od: Array


class ArmState(NamedTuple):
    """Arm stage state.

    ref: the impedance filter's wrist reference; clik: CLIK state in reduced coordinates
    (arm joints, then one coordinate per coupled finger or its joints); q_init: (n,) joints at
    init; r_s, n_palm: (N, 3) rest contact points and outward normals in palm coordinates;
    seg_p0, seg_q0, seg_p1, seg_q1: (S, 3)/(S, 4) start and end poses of the S trajectory
    segments; vdot_r: (6,) the last reference acceleration of the wrist; r_o (3,), quat_o
    (4,): the measured object pose at init relative to the palm (palm coordinates,
    Q_a^-1 Q_o), which places the planned object pose on the planned wrist pose.
    """

    ref: WristReference
    clik: clik2.ClikState
    q_init: Array
    r_s: Array
    n_palm: Array
    seg_p0: Array
    seg_q0: Array
    seg_p1: Array
    seg_q1: Array
    vdot_r: Array
    r_o: Array
    quat_o: Array


class ArmParams(NamedTuple):
    """Raw (softplus) arm-stage gains: the filter's and the CLIK's (K_v, K (6 + N,), k_s ())."""

    impedance: ImpedanceGains
    K_v: Array
    K: Array
    k_s: Array


class JointParams(NamedTuple):
    """Raw (softplus) joint PD gains, (n,) each."""

    kp: Array
    kd: Array


def _vec(x, size: int, name: str) -> np.ndarray:
    v = np.broadcast_to(np.asarray(x, dtype=float), (size,)) if np.ndim(x) <= 1 else None
    if v is None or v.shape != (size,):
        raise ConfigError(f"controller.wrist_impedance.{name}: give a scalar or {size} values, "
                          f"got {np.shape(x)}")
    if np.any(v <= 0):
        raise ConfigError(f"controller.wrist_impedance.{name}: gains must be positive, got {v}")
    return v.copy()


def _rotation_between(a: Array, b: Array) -> Array:
    """Rotation vector of the shortest rotation taking unit vector a onto unit vector b."""
    c = jnp.cross(a, b)
    sn = safe_norm(c)
    ang = jnp.arctan2(sn, jnp.dot(a, b))
    return jnp.where(sn > 1e-12, ang / jnp.where(sn > 1e-12, sn, 1.0), 0.0) * c


def wrist_impedance_controller(system, world=None, *, arm=0, arm_period: float = 0.002,
                               hand_period: float = 0.01, f_desired=(5.0, 5.0, 10.0),
                               normals=None, gains=None, mask=DEFAULT_MASK,
                               trajectory=(), compensation: str = "static",
                               object_mass=None, finger_coupling=None,
                               sensor_site: str | None = None, clik_damping: float = 1e-3,
                               force_feedforward: bool = True):
    """The chapter 5 controller of Fig. 5.1 as a multi-rate :class:`Controller`.

    * hand stage, every ``hand_period`` (100 Hz): the normal-projected internal-force planner
      (5.1)/(5.8) of each finger, driven by the measured (40 Hz, held) normal forces toward
      self-balancing set points (``f_desired`` projected on the internal forces of the initial
      grasp); outputs the contact-point references (squeeze along each normal).
    * arm stage, every ``arm_period`` (500 Hz): the planned wrist trajectory (fifth-order
      segments), the interaction wrench S (h_comp - h_a) from the wrist F/T sensor
      (h_a = -obs.wrist_wrench) and h_comp of (5.3) (``compensation="static"``: hand weight and
      the contact forces (5.5) of the object's weight; ``"dynamic"``: (2.52) with measured
      velocities and reference accelerations and (5.4)), the impedance filter (5.2), and the
      redundant second-order CLIK (5.7) on Jbar = blockdiag(J_a, J_f^n) giving joint references.
    * every arm period: joint-space tracking of the references, by inverse dynamics of the
      nominal model for the arm, tau = B (qdd_r + K_d (qd_r - qd) + K_p (q_r - q)) + C qd + g,
      and a stiff PD (plus the static torque of the desired squeeze) for the fingers.

    Args:
      system: the controller's nominal system (one arm's joints and fingers are controlled;
        other joints are held at their initial values).
      world: optional built world (its ``meta`` may give contact normals and the object mass).
      arm: the controlled arm (name or index).
      f_desired: (N,) desired normal forces (5.2: 5, 5, 10 N, thumb last).
      normals: (N, 3) outward contact normals in the palm frame; default: from
        ``world.meta["contacts"]["normal_object"]`` and the measured object pose at init, else
        the directions from the object origin to the fingertips.
      gains: nested dict overriding :data:`DEFAULT_GAINS`.
      mask: (6,) axes of the base frame whose interaction wrench enters the filter.
      trajectory: sequence of segments ``{"start": s, "duration": s, "dp": [x, y, z] (world),
        "rotvec": [...] (world) or "align_object_x": true}``, chained from the initial wrist pose.
      compensation: ``"static"`` (5.3) or ``"dynamic"`` (2.52).
      object_mass: nominal object mass for (5.4)/(5.5) (default: the nominal system's object
        body mass; 0 when it has none).
      finger_coupling: optional {finger name: [ratio per joint]} of an underactuated finger,
        q_f = q_f0 + ratios * theta (default: ``world.meta["couplings"]``); a ratio 0 holds
        that joint (e.g. a fixed spread). The CLIK then moves theta. With a world whose
        actuators drive the q joints (:func:`armhand_jax.control.actuation_matrix`) the
        command goes to the motors (``ctrl``), otherwise as joint torques (``tau``).
      sensor_site: the site of the wrist force/torque sensor, whose moment is moved to the palm
        origin; default: the site of a force sensor between the arm's last joint and its palm
        (none found: the moment is taken about the palm origin).
      clik_damping: damping of the CLIK's pseudo-inverse.
      force_feedforward: add the static finger torques J^T f of the desired squeeze to the
        fingers' position loop (as the initial grasp's holding torques do); the planner (5.1)
        then regulates the remaining force error through the position references.

    Returns:
      ``(controller, params)``: params ``{"hand": PlannerGains, "arm": ArmParams, "joint":
      JointParams}`` of raw gains, each gain = ``softplus(raw)`` (:func:`~armhand_jax.control.
      base.positive`).

    Info: the stages' own under ``"hand"`` (100 Hz; zeros between its updates) and ``"arm"``,
    and every base period ``joint_error`` (n,) = q_r - q, ``f_nd`` (N,) the self-balancing
    set points of the normal forces, ``p_od`` (3,), ``quat_od`` (4,) the planned object pose
    (the object rigid in the planned wrist pose (p_d, Q_d) as it sat in the palm at init;
    world frame), ``object_position_error`` (3,) = p_od - p_o and
    ``object_orientation_error`` () the angle (rad) of Q_od Q_o^-1, the object pose error of
    (5.9) against the measured object pose.
    """
    from armhand_jax import dynamics, kinematics
    from armhand_jax.control import base

    a = kinematics._arm(system, arm)
    ia = system.arms.index(a)
    fingers = a.fingers
    N = len(fingers)
    n = system.n
    if N == 0:
        raise ConfigError(f"controller.wrist_impedance: arm {a.name!r} has no fingers")
    f_des = hp.check_normal_setpoint(np.broadcast_to(np.asarray(f_desired, float), (N,)))
    if compensation not in ("static", "dynamic"):
        raise ConfigError(f"controller.wrist_impedance.compensation: {compensation!r}; valid: "
                          "'static', 'dynamic'")
    g = {k: dict(v) for k, v in DEFAULT_GAINS.items()}
    for k, v in (gains or {}).items():
        if k not in g:
            raise ConfigError(f"controller.wrist_impedance.gains.{k}: unknown; valid: "
                              f"{', '.join(g)}")
        for kk in v:
            if kk not in g[k]:
                raise ConfigError(f"controller.wrist_impedance.gains.{k}.{kk}: unknown; valid: "
                                  f"{', '.join(g[k])}")
        g[k].update(v)
    mask_v = np.asarray(mask, float)
    if mask_v.shape != (6,):
        raise ConfigError(f"controller.wrist_impedance.mask: 6 values, got {mask_v.shape}")

    # --- reduced CLIK coordinates: T maps them to q (arm joints, then finger coordinates)
    meta = getattr(world, "meta", None) or {}
    if finger_coupling is None and "couplings" in meta:  # (distal, proximal, ratio), q indices
        finger_coupling = {}
        for dist, prox, r in meta["couplings"]:
            for f in fingers:
                qi = list(f.q_index)
                if int(dist) in qi and int(prox) in qi:
                    c = finger_coupling.setdefault(f.name, [0.0] * len(qi))
                    c[qi.index(int(prox))] = 1.0
                    c[qi.index(int(dist))] = float(r)
    coupling = dict(finger_coupling or {})
    for name in coupling:
        if name not in [f.name for f in fingers]:
            raise ConfigError(f"controller.wrist_impedance.finger_coupling.{name}: not a finger "
                              f"of arm {a.name!r}; valid: {', '.join(f.name for f in fingers)}")
    cols = [np.eye(n)[:, j] for j in a.q_index]
    for f in fingers:
        if f.name in coupling:
            c = np.asarray(coupling[f.name], float)
            if c.shape != (len(f.joints),):
                raise ConfigError(f"controller.wrist_impedance.finger_coupling.{f.name}: one "
                                  f"ratio per joint ({len(f.joints)}), got {c.shape}")
            col = np.zeros(n)
            col[f.q_index] = c
            cols.append(col)
        else:
            cols.extend(np.eye(n)[:, j] for j in f.q_index)
    T = np.stack(cols, axis=1)  # (n, n_red)
    # With a world whose actuators drive the q joints, the torques go through its motors
    # (a coupled finger's distal torque reaches its proximal motor by virtual work).
    from armhand_jax import control as _control

    A_act = _control.actuation_matrix(system, world) if world is not None else None
    n_red = T.shape[1]
    m_task = 6 + N
    idx = np.asarray([system.fingers.index(f) for f in fingers])  # this arm's fingers
    finger_mask = np.zeros((N, n))
    for j, f in enumerate(fingers):
        finger_mask[j, f.q_index] = 1.0
    is_arm = np.zeros(n, bool)
    is_arm[a.q_index] = True

    # --- wrist sensor site
    import mujoco

    mjm = system.mj_model
    site_id = -1
    if sensor_site is not None:
        site_id = mujoco.mj_name2id(mjm, mujoco.mjtObj.mjOBJ_SITE, sensor_site)
        if site_id < 0:
            names = [mujoco.mj_id2name(mjm, mujoco.mjtObj.mjOBJ_SITE, i) or ""
                     for i in range(mjm.nsite)]
            raise unknown_name("site", sensor_site, names, "controller.wrist_impedance")
    else:
        chain = set()
        b = a.palm_body_id
        while b > 0 and b != int(mjm.jnt_bodyid[a.joint_ids[-1]]):
            chain.add(b)
            b = int(mjm.body_parentid[b])
        chain.add(b)
        for i in range(mjm.nsensor):
            if (int(mjm.sensor_type[i]) == int(mujoco.mjtSensor.mjSENS_FORCE)
                    and int(mjm.sensor_objtype[i]) == int(mujoco.mjtObj.mjOBJ_SITE)
                    and int(mjm.site_bodyid[int(mjm.sensor_objid[i])]) in chain):
                site_id = int(mjm.sensor_objid[i])
                break

    # --- object mass (nominal) and normals
    ob = system.object_body_id  # nominal object mass and inertia: the MJX model's leaves
    if object_mass is None:
        object_mass = system.model.body_mass[ob] if ob >= 0 else 0.0
    object_inertia = system.model.body_inertia[ob] if ob >= 0 else jnp.zeros(3)
    normals_obj = None
    if normals is None and "contacts" in meta and "normal_object" in meta["contacts"]:
        normals_obj = np.asarray(meta["contacts"]["normal_object"], float)
        if normals_obj.shape != (N, 3):
            normals_obj = None
    if normals is not None:
        normals = np.asarray(normals, float)
        if normals.shape != (N, 3):
            raise ConfigError(f"controller.wrist_impedance.normals: ({N}, 3), got "
                              f"{normals.shape}")

    # --- trajectory segments (host)
    segs = []
    for k, sg in enumerate(trajectory or ()):
        sg = dict(sg)
        bad = set(sg) - {"start", "duration", "dp", "rotvec", "align_object_x"}
        if bad:
            raise ConfigError(f"controller.wrist_impedance.trajectory[{k}]: unknown keys "
                              f"{sorted(bad)}; valid: start, duration, dp, rotvec, "
                              "align_object_x")
        if float(sg.get("duration", 0.0)) <= 0:
            raise ConfigError(f"controller.wrist_impedance.trajectory[{k}].duration must be > 0")
        segs.append((float(sg.get("start", 0.0)), float(sg["duration"]),
                     np.asarray(sg.get("dp", (0.0, 0.0, 0.0)), float),
                     np.asarray(sg.get("rotvec", (0.0, 0.0, 0.0)), float),
                     bool(sg.get("align_object_x", False))))
    dt_arm = float(arm_period)
    dt_hand = float(hand_period)
    mask_j = jnp.asarray(mask_v)

    def geometry(obs):
        kin = kinematics.forward_kinematics(system, obs.q)
        p_a, R_a = kin.palm_pos[ia], kin.palm_rot[ia]
        tips = kin.tip_pos[idx]
        if normals is not None:
            n_w = jnp.asarray(normals, p_a.dtype) @ R_a.T
        elif normals_obj is not None:
            n_w = jnp.asarray(normals_obj, p_a.dtype) @ quat_to_mat(obs.object_quat).T
        else:
            n_w = jax.vmap(lambda v: v / safe_norm(v))(tips - obs.object_pos)
        return kin, p_a, R_a, tips, n_w

    # --- hand stage -----------------------------------------------------------------------
    def hand_init(params, obs):
        _, _, _, tips, n_w = geometry(obs)
        f_nd, _ = hp.self_balancing_forces(tips - obs.object_pos, n_w,
                                           jnp.asarray(f_des, tips.dtype))
        z = jnp.zeros(N, tips.dtype)
        return HandState(planner=hp.normal_planner_init(N, tips.dtype), f_nd=f_nd), \
            HandOut(dx=z, nu=z, nudot=z, f_nd=f_nd)

    def hand_step(params, state, obs, t, held):
        gains_h = jax.tree_util.tree_map(base.positive, params)
        f_n = obs.normal_force[idx]
        planner, nudot = hp.normal_planner_step(gains_h, state.planner, state.f_nd, f_n,
                                                dt_hand)
        out = HandOut(dx=planner.dx, nu=planner.nu, nudot=nudot, f_nd=state.f_nd)
        return state._replace(planner=planner), out, {
            "force_error": state.f_nd - f_n, "f_nd": state.f_nd}

    # --- arm stage ------------------------------------------------------------------------
    def task_kinematics(q, n_palm, r_s):
        """Jbar (m, n_red), palm pose and squeeze coordinates of the fingertips at q."""
        kin = kinematics.forward_kinematics(system, q)
        p_a, R_a = kin.palm_pos[ia], kin.palm_rot[ia]
        tips = kin.tip_pos[idx]
        n_in = -(n_palm @ R_a.T)  # inward normals, world
        J_arm = kin.palm_jac[ia] * jnp.asarray(is_arm, q.dtype)
        J_fn = jnp.einsum("ji,jik->jk", n_in, kin.tip_jac[idx][:, :3, :]) * finger_mask
        J = jnp.concatenate([J_arm, J_fn], axis=0) @ jnp.asarray(T, q.dtype)
        squeeze = -jnp.einsum("ji,ji->j", n_palm, (tips - p_a) @ R_a - r_s)
        return J, p_a, R_a, squeeze

    def trajectory_target(state, t):
        p0, q0 = state.seg_p0[0], state.seg_q0[0]
        tg = WristTarget(p=p0, quat=q0, v=jnp.zeros(6, p0.dtype), vdot=jnp.zeros(6, p0.dtype))
        for k, (t0, dur, _, _, _) in enumerate(segs):
            tk = quintic_pose(t, t0, dur, state.seg_p0[k], state.seg_q0[k], state.seg_p1[k],
                              state.seg_q1[k])
            tg = jax.tree_util.tree_map(lambda x, y, t0=t0: jnp.where(t >= t0, x, y), tk, tg)
        return tg

    def arm_init(params, obs):
        kin, p_a, R_a, tips, n_w = geometry(obs)
        dtype = p_a.dtype
        quat_a = mat_to_quat(R_a)
        R_o = quat_to_mat(obs.object_quat)
        p0s, q0s, p1s, q1s = [], [], [], []
        p, qt = p_a, quat_a
        for _, _, dp, rotvec, align in segs:
            p1 = p + jnp.asarray(dp, dtype)
            if align:
                R_cur = quat_to_mat(qt) @ R_a.T @ R_o  # object orientation at segment start
                rv = _rotation_between(R_cur[:, 0], jnp.array([1.0, 0.0, 0.0], dtype))
            else:
                rv = jnp.asarray(rotvec, dtype)
            q1 = quat_mul(axis_angle_to_quat(rv), qt)
            p0s.append(p), q0s.append(qt), p1s.append(p1), q1s.append(q1)
            p, qt = p1, q1
        if not segs:
            p0s, q0s, p1s, q1s = [p_a], [quat_a], [p_a], [quat_a]
        z6 = jnp.zeros(6, dtype)
        target0 = WristTarget(p=p_a, quat=quat_a, v=z6, vdot=z6)
        state = ArmState(
            ref=reference_from_target(target0),
            clik=clik2.ClikState(q=jnp.zeros(n_red, dtype), qd=jnp.zeros(n_red, dtype)),
            q_init=obs.q, r_s=(tips - p_a) @ R_a, n_palm=n_w @ R_a,
            seg_p0=jnp.stack(p0s), seg_q0=jnp.stack(q0s), seg_p1=jnp.stack(p1s),
            seg_q1=jnp.stack(q1s), vdot_r=z6, r_o=(obs.object_pos - p_a) @ R_a,
            quat_o=quat_mul(quat_conj(quat_a), obs.object_quat))
        zn = jnp.zeros(n, dtype)
        return state, ArmOut(q_r=obs.q, qd_r=zn, qdd_r=zn, n_palm=state.n_palm,
                             p_od=obs.object_pos, quat_od=obs.object_quat)

    def arm_step(params, state, obs, t, held):
        imp = ImpedanceGains(*(base.positive(x) for x in params.impedance))
        K_v, K, k_s = base.positive(params.K_v), base.positive(params.K), base.positive(params.k_s)
        target = trajectory_target(state, t)
        # interaction wrench at the wrist
        kin = kinematics.forward_kinematics(system, obs.q)
        p_a, R_a = kin.palm_pos[ia], kin.palm_rot[ia]
        tips = kin.tip_pos[idx]
        h_a = -obs.wrist_wrench[ia]  # the sensor reads the arm's wrench on the hand
        if site_id >= 0:
            h_a = shift_wrench(h_a, kin.data.site_xpos[site_id], p_a)
        n_w = state.n_palm @ R_a.T
        g_vec = jnp.asarray(system.model.opt.gravity, p_a.dtype)
        g_o = jnp.concatenate([-object_mass * g_vec, jnp.zeros(3, p_a.dtype)])
        if compensation == "static":  # (5.3) with the contact forces of (5.5)
            f_c = contact_force_estimate(tips - obs.object_pos, n_w, g_o)
            h_comp = wrist_compensation(system, ia, obs.q, tips, f_c)
        else:  # (2.52) with (5.4): the object moves rigidly with the wrist reference
            v_a = kin.palm_jac[ia] @ obs.qd
            a_a = state.vdot_r
            w, r_o = v_a[3:], obs.object_pos - p_a
            a_o = a_a[:3] + jnp.cross(a_a[3:], r_o) + jnp.cross(w, jnp.cross(w, r_o))
            B_o, c_o, g_o2 = dynamics.object_dynamics(
                jnp.asarray(object_mass, p_a.dtype), object_inertia,
                quat_to_mat(obs.object_quat), obs.object_vel, g_vec)
            w_o = B_o @ jnp.concatenate([a_o, a_a[3:]]) + c_o + g_o2
            f_c = contact_force_estimate(tips - obs.object_pos, n_w, w_o)
            h_comp = wrist_compensation(system, ia, obs.q, tips, f_c, obs.qd,
                                        held["arm"].qdd_r, v_a, a_a)
        h = interaction_wrench(h_a, h_comp, mask_j)
        # A force/torque sensor is an acceleration-stage quantity: the engines report zero
        # before the first physics step, so the filter ignores the wrench at t = 0.
        h = jnp.where(jnp.asarray(t) < 0.5 * dt_arm, jnp.zeros_like(h), h)
        ref, vdot_r = impedance_step(imp, target, state.ref, h, dt_arm)
        # second-order CLIK (5.7) on the arm wrist and the finger squeezes
        Tj = jnp.asarray(T, p_a.dtype)
        q_r = state.q_init + Tj @ state.clik.q
        qd_r = Tj @ state.clik.qd
        fun = lambda q: task_kinematics(q, state.n_palm, state.r_s)
        (J, p_e, R_e, sq), (J_dot, _, _, _) = jax.jvp(fun, (q_r,), (qd_r,))
        hand = held["hand"]
        e_p = jnp.concatenate([clik2.pose_error(ref.p, ref.quat, p_e, mat_to_quat(R_e)),
                               hand.dx - sq])
        v_r = jnp.concatenate([ref.v, hand.nu])
        a_r = jnp.concatenate([vdot_r, hand.nudot])
        xi_dd = clik2.clik2_redundant_accel(J, J_dot, state.clik.qd, v_r, a_r, e_p, K_v, K, k_s,
                                            clik_damping)
        xi = clik2.clik_integrate(state.clik, xi_dd, dt_arm)
        # the planned object pose: the object rigid in the planned wrist pose, as at init
        out = ArmOut(q_r=state.q_init + Tj @ xi.q, qd_r=Tj @ xi.qd, qdd_r=Tj @ xi_dd,
                     n_palm=state.n_palm,
                     p_od=target.p + quat_to_mat(target.quat) @ state.r_o,
                     quat_od=quat_mul(target.quat, state.quat_o))
        # q_e: the joints whose kinematics e_p compares with this period's reference; q_r:
        # the commanded joints, one integration step on (the case evaluator's Fig. 5.6)
        # grasp firmness: the measured object pose in the measured wrist frame against the
        # pose it had there at init -- position (3,) m, wrist frame, and the angle () of
        # Q_o,init^-1 Q_a^-1 Q_o -- which compliant motion of the wrist leaves unchanged
        quat_a = mat_to_quat(R_a)
        dq_s = quat_mul(quat_conj(state.quat_o), quat_mul(quat_conj(quat_a), obs.object_quat))
        info = {"clik_error": e_p, "h": h, "h_a": h_a, "h_comp": h_comp,
                "p_d": target.p, "quat_d": target.quat, "p_r": ref.p, "quat_r": ref.quat,
                "p_a": p_a, "quat_a": quat_a, "f_cE": f_c, "q_r": out.q_r,
                "q_e": q_r, "object_slip": (obs.object_pos - p_a) @ R_a - state.r_o,
                "object_slip_angle": quat_angle(dq_s)}
        return state._replace(ref=ref, clik=xi, vdot_r=vdot_r), out, info

    # --- joint tracking -------------------------------------------------------------------
    def combine(params, held, obs, t):
        # Arm joints: inverse-dynamics tracking of the CLIK references on the nominal model,
        # tau = B (qdd_r + K_d (qd_r - qd) + K_p (q_r - q)) + C qd + g (K_p in 1/s^2, K_d 1/s).
        # Finger joints: the hand's position loop, a PD in torque units (the finger must be
        # stiff against its pads for (5.1)'s position references to set the force), plus the
        # static torque J^T f of the desired squeeze when ``force_feedforward``.
        kp, kd = base.positive(params["joint"].kp), base.positive(params["joint"].kd)
        out = held["arm"]
        # every base period (the stage infos of the 100 Hz hand are zeros between its
        # updates): the set points f_nd (N,) and the object pose error (5.9) against the
        # planned object pose, world frame -- position p_od - p_o (3,) and the angle () of
        # Q_od Q_o^-1 -- for logs and tuning losses (armhand_jax.tune.task)
        dq = quat_mul(out.quat_od, quat_conj(obs.object_quat))
        track = {"f_nd": held["hand"].f_nd, "p_od": out.p_od, "quat_od": out.quat_od,
                 "object_position_error": out.p_od - obs.object_pos,
                 "object_orientation_error": quat_angle(dq)}
        arm_j = jnp.asarray(is_arm, obs.q.dtype)
        e, ed = out.q_r - obs.q, out.qd_r - obs.qd
        jd = dynamics.joint_dynamics(system, obs.q, obs.qd)
        acc = out.qdd_r + arm_j * (kd * ed + kp * e)
        tau = jd.mass @ acc + jd.bias + (1 - arm_j) * (kp * e + kd * ed)
        if force_feedforward:
            kin = kinematics.forward_kinematics(system, obs.q)
            n_in = -(out.n_palm @ kin.palm_rot[ia].T)
            f = held["hand"].f_nd[:, None] * n_in  # force of each finger on the object
            fingers_j = jnp.asarray(finger_mask.sum(0), obs.q.dtype)
            tau = tau + fingers_j * jnp.einsum("jkn,jk->n", kin.tip_jac[idx][:, :3, :], f)
        if A_act is not None:
            return base.command(system, ctrl=jnp.asarray(A_act, tau.dtype) @ tau,
                                dtype=tau.dtype), {"joint_error": e, **track}
        return base.command(system, tau=tau), {"joint_error": e, **track}

    stages = [base.Stage("hand", dt_hand, hand_init, hand_step),
              base.Stage("arm", dt_arm, arm_init, arm_step)]
    ctrl = base.multirate(stages, dt_arm, combine, name="wrist_impedance")

    gh = g["hand"]
    hand_params = hp.PlannerGains(*(base.raw_positive(_vec(gh[k], N, f"gains.hand.{k}"))
                                    for k in ("M", "K_d", "K_p", "C_f", "C_I")))
    gi = g["impedance"]
    imp_params = ImpedanceGains(
        M_d=base.raw_positive(_vec(gi["M_d"], 6, "gains.impedance.M_d")),
        K_d=base.raw_positive(_vec(gi["K_d"], 6, "gains.impedance.K_d")),
        K_p=base.raw_positive(_vec(gi["K_p"], 3, "gains.impedance.K_p")),
        K_o=base.raw_positive(_vec(gi["K_o"], 3, "gains.impedance.K_o")))
    gc = g["clik"]
    arm_params = ArmParams(impedance=imp_params,
                           K_v=base.raw_positive(_vec(gc["K_v"], m_task, "gains.clik.K_v")),
                           K=base.raw_positive(_vec(gc["K"], m_task, "gains.clik.K")),
                           k_s=base.raw_positive(_vec(gc["k_s"], 1, "gains.clik.k_s"))[0])
    gj = g["joint"]
    kp = np.where(is_arm, gj["kp_arm"], gj["kp_finger"])
    kd = np.where(is_arm, gj["kd_arm"], gj["kd_finger"])
    joint_params = JointParams(kp=base.raw_positive(_vec(kp, n, "gains.joint.kp")),
                               kd=base.raw_positive(_vec(kd, n, "gains.joint.kd")))
    return ctrl, {"hand": hand_params, "arm": arm_params, "joint": joint_params}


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
    "wrist_impedance_controller",
]


def _register() -> None:
    """Register :func:`wrist_impedance_controller` as controller ``"wrist_impedance"``."""
    from armhand_jax import control

    def make(system, world, cfg, period=None):
        valid = control.options_of(wrist_impedance_controller, skip=2)
        control.check_options(cfg, valid, "controller.wrist_impedance")
        cfg = dict(cfg)
        if period is not None and "arm_period" not in cfg:
            cfg["arm_period"] = period  # the engine's control period is the arm's (500 Hz)
        return wrist_impedance_controller(system, world, **cfg)

    control.register("wrist_impedance", make, replace=True)


_register()
