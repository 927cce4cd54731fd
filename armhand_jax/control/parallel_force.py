"""Parallel force/pose control of the fingers (thesis 3.1.2, (3.21)) and Theorem 1's sufficient
gain conditions (Appendix A, (A.19)-(A.30)).

Pure functions of plain arrays for one finger (``vmap`` over fingers and worlds):

- :func:`parallel_force_wrench`: the operational-space command of (3.21) without gravity,
  ``u = K_P dx - K_D xdot + f_d n + k_F df_n n + k_I (int df_n) n``;
- :func:`finger_torques`: ``tau = J^T u + g(q)`` (3.21)/(3.23);
- :func:`theorem1_conditions`: whether tuned gains satisfy (A.20) and (A.29), with margins;
- :func:`theorem1_sides`: the two sides of each condition, ``lhs > rhs``;
- :func:`theorem1_penalty`: a smooth penalty on the log-ratios of those sides, zero inside the
  proven set, for a tuning loss; :func:`theorem1_penalty_over_rho` with the proof's free
  constant rho chosen from candidates.

Conventions: the operational space has dimension d (6 in 3D, 3 for planar worlds); ``n`` is the
(d,) unit vector ``[n_hat; 0]`` of (3.28) along which the finger pushes on the object, and the
normal force ``f_n`` (measured by the pad, k dl) and its desired value ``f_d`` are signed scalars
along it, so ``df_n = f_d - f_n``. ``dx`` is the pose error of the fingertip with respect to the
palm frame, ``xdot`` its velocity, both expressed in the frame of ``J``.

Gravity: (3.21) adds the operational-space gravity g_j(x_j) inside ``J^T (...)``; here the
joint-space gravity ``g(q)`` is added after ``J^T``, which is the same for a square, invertible
finger Jacobian and the natural generalisation for fingers with fewer joints than d.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from armhand_jax.errors import InputError

Array = jax.Array


# ----- the law (3.21) -------------------------------------------------------------------------
def parallel_force_wrench(
    dx: Array,
    xdot: Array,
    n: Array,
    f_d: Array,
    f_n: Array,
    force_integral: Array,
    K_P: Array,
    K_D: Array,
    k_F: Array,
    k_I: Array,
) -> Array:
    """(d,) operational-space command of (3.21), gravity excluded.

    ``u = K_P dx - K_D xdot + f_d n + k_F (f_d - f_n) n + k_I force_integral n`` where
    ``force_integral`` is the running integral of ``f_d - f_n`` (see :func:`force_error`).
    ``K_P``, ``K_D``: (d,) diagonals, (d, d) matrices or scalars; ``k_F``, ``k_I``: scalars.
    """
    dx, xdot, n = jnp.asarray(dx), jnp.asarray(xdot), jnp.asarray(n)
    if dx.shape != xdot.shape or dx.shape != n.shape or dx.ndim != 1:
        raise InputError(
            f"dx {dx.shape}, xdot {xdot.shape} and n {n.shape} must all be (d,) vectors"
        )
    mul = lambda K, v: K @ v if jnp.ndim(K) == 2 else K * v
    df = force_error(f_d, f_n)
    return mul(K_P, dx) - mul(K_D, xdot) + (f_d + k_F * df + k_I * force_integral) * n


def force_error(f_d: Array, f_n: Array) -> Array:
    """Normal force error ``df_n = f_d - f_n`` of (3.21), (3.28)."""
    return f_d - f_n


def finger_torques(J: Array, u: Array, gravity: Array | None = None) -> Array:
    """(n_j,) joint torques ``tau = J^T u (+ g(q))`` of (3.21)/(3.23); ``J``: (d, n_j)."""
    if J.ndim != 2 or J.shape[0] != u.shape[0]:
        raise InputError(f"J has shape {J.shape}; expected ({u.shape[0]}, n_j) to match u")
    tau = J.T @ u
    return tau if gravity is None else tau + gravity


def joint_pd(q_d, qd_d, q, qd, K_p, K_d, gravity=None) -> Array:
    """Joint PD for the arms, ``K_p (q_d - q) + K_d (qdot_d - qdot) (+ g(q))`` (any joint
    motion control can drive the arms, 3.1.2)."""
    tau = K_p * (q_d - q) + K_d * (qd_d - qd)
    return tau if gravity is None else tau + gravity


# ----- Theorem 1 (A.19)-(A.30) ----------------------------------------------------------------
class Theorem1Gains(NamedTuple):
    """Gains of (3.21): K_P, K_D as scalars, (d,) diagonals or (d, d) matrices."""

    K_P: Array
    K_D: Array
    k_F: Array
    k_I: Array


class Theorem1Bounds(NamedTuple):
    """Model bounds of Appendix A and the free constant rho of the Lyapunov function (A.18)."""

    lambda_m: Array  # smallest eigenvalue of the operational-space inertia M over the domain
    lambda_M: Array  # largest eigenvalue of M
    k_c: Array  # ||C(x, xdot)|| <= k_c ||xdot|| (3.26)
    k_n: Array  # ||n_dot|| <= k_n ||p_f_dot|| (3.27), (A.16); 0 for flat faces
    Phi: Array  # radius of the domain D = {||z|| < Phi} (A.22)
    rho: Array  # positive constant of P (A.19), free to choose
    k: Array  # pad stiffness (Assumption 3)


class Theorem1Result(NamedTuple):
    """Conditions of Theorem 1; each ``*_margin`` is positive (or >= 0 for A.29) when it holds.

    ``holds`` is the thesis's statement: (A.20), (A.29) and the positivity of Q's second
    diagonal entry, which (A.29)-(A.30) take for granted (with it negative phi < 0 and (A.29)
    can hold while Q is indefinite). (A.20) as printed is not sufficient for P > 0: in one
    dimension P > 0 iff ``rho K_D + K_P > rho^2 M + k_I k / rho``, and the printed
    ``max{2 rho^2 lambda_M^2 / lambda_m, k_I k / rho}`` can be below that sum.
    ``p_sufficient`` is the corrected sufficient condition
    ``rho lambda_m(K_D) + lambda_m(K_P) > rho^2 lambda_M + k_I k / rho`` (from
    ``z^T P z = (z1 + rho z2)^T M (z1 + rho z2) + [z2; z3]^T P' [z2; z3]``) and
    ``holds_corrected`` uses it in place of (A.20).
    """

    a20: Array
    a20_margin: Array
    a29: Array
    a29_margin: Array
    q22_positive: Array
    q22: Array
    p_sufficient: Array
    p_margin: Array
    holds: Array
    holds_corrected: Array


def _check_rho(rho) -> None:
    if not isinstance(rho, jax.core.Tracer) and float(np.min(np.asarray(rho))) <= 0:
        raise InputError(f"rho must be positive, got {rho}")


def _lambda_min(K: Array) -> Array:
    K = jnp.asarray(K, dtype=float)
    if K.ndim == 2:
        return jnp.linalg.eigvalsh(0.5 * (K + K.T))[0]
    return jnp.min(K)


def _theorem1_scalars(gains: Theorem1Gains, bounds: Theorem1Bounds) -> tuple:
    """(lambda_m(K_P), lambda_m(K_D), k_F, k_I, rho, k) of Theorem 1, after checking rho."""
    _check_rho(bounds.rho)
    kF, kI = jnp.asarray(gains.k_F, float), jnp.asarray(gains.k_I, float)
    return (_lambda_min(gains.K_P), _lambda_min(gains.K_D), kF, kI,
            jnp.asarray(bounds.rho, float), jnp.asarray(bounds.k, float))


def theorem1_conditions(gains: Theorem1Gains, bounds: Theorem1Bounds,
                        q22_floor=None) -> Theorem1Result:
    """Check Theorem 1's sufficient conditions (A.20) and (A.29)-(A.30) for given gains.

    All inputs may be traced: the margins are differentiable, so a tuner can penalise them.
    ``q22_floor`` (None: off) evaluates phi of (A.30) with ``max(q22, q22_floor)``, which
    makes ``a29_margin`` continuous where q22 crosses 0 (phi = q12^2 / q22 jumps from being
    dropped to +inf there).
    """
    b = bounds
    kP, kD, kF, kI, rho, k = _theorem1_scalars(gains, bounds)
    # (A.20)
    lhs20 = rho * kD + kP
    rhs20 = jnp.maximum(2 * rho**2 * b.lambda_M**2 / b.lambda_m, kI * k / rho)
    a20_margin = lhs20 - rhs20
    # (A.28)-(A.30)
    q12x2 = k * (1 + kF) + 2 * kI * k / rho * b.k_n * b.Phi
    q22 = rho * kP - kI * k * (1 + b.Phi * b.k_n)
    # phi < 0 (q22 < 0) drops out of (A.29) through the max below; the double where keeps the
    # value and the gradient finite at q22 = 0 as well
    q22_phi = q22 if q22_floor is None else jnp.maximum(q22, q22_floor)
    q22_pos = q22_phi > 0
    phi = jnp.where(q22_pos, q12x2**2 / jnp.where(q22_pos, q22_phi, 1.0), 0.0)
    a29_margin = kD - (rho * b.lambda_M + rho * b.k_c * b.Phi + jnp.maximum(0.0, phi / 4))
    # corrected sufficient condition for P > 0
    p_margin = lhs20 - (rho**2 * b.lambda_M + kI * k / rho)
    a20, a29, q22p, ps = a20_margin > 0, a29_margin >= 0, q22 > 0, p_margin > 0
    return Theorem1Result(
        a20=a20, a20_margin=a20_margin, a29=a29, a29_margin=a29_margin,
        q22_positive=q22p, q22=q22, p_sufficient=ps, p_margin=p_margin,
        holds=a20 & a29 & q22p, holds_corrected=ps & a29 & q22p,
    )


THEOREM1_CONDITIONS = ("p_positive", "q22_positive", "a29")
"""Names of the three conditions of :func:`theorem1_sides`, in order: P > 0 (the corrected
(A.20) of :class:`Theorem1Result`), Q's second diagonal entry positive (A.28), and (A.29)."""

_LOG_FLOOR = 1e-30  # sides at or below this are clamped before the log (value and gradient finite)


def _safe_log(x: Array) -> Array:
    """``log(max(x, 1e-30))`` with a finite gradient (0 below the floor)."""
    return jnp.log(jnp.where(x > _LOG_FLOOR, x, _LOG_FLOOR))


def theorem1_sides(gains: Theorem1Gains, bounds: Theorem1Bounds, delta=0.05
                   ) -> tuple[Array, Array]:
    """``(lhs, rhs)``, each (3,), of the corrected conditions of Theorem 1 written as
    ``lhs_i > rhs_i`` with both sides positive (for positive gains and bounds), in the order
    of :data:`THEOREM1_CONDITIONS`:

    - P > 0 (A.19), corrected (A.20): ``rho lambda_m(K_D) + lambda_m(K_P)`` against
      ``rho^2 lambda_M + k_I k / rho``;
    - Q_22 > 0 (A.28): ``rho lambda_m(K_P)`` against ``k_I k (1 + Phi k_n)``;
    - (A.29): ``lambda_m(K_D)`` against ``rho lambda_M + rho k_c Phi + phi / 4`` with phi of
      (A.30) evaluated with Q_22 floored at ``rho lambda_m(K_P) max(delta / (1 + delta),
      1e-6)``: the floor is inactive wherever the Q_22 condition holds with ratio
      ``1 + delta`` (then ``Q_22 >= lhs_2 delta / (1 + delta)``), and it keeps phi finite and
      continuous where Q_22 crosses 0 (where (A.29) alone says nothing, see
      :class:`Theorem1Result`).

    ``lhs_i / rhs_i`` is the factor by which condition i holds (> 1) or fails (< 1). Inputs may
    be traced."""
    b = bounds
    kP, kD, kF, kI, rho, k = _theorem1_scalars(gains, bounds)
    lhs_p, rhs_p = rho * kD + kP, rho**2 * b.lambda_M + kI * k / rho
    lhs_q, rhs_q = rho * kP, kI * k * (1 + b.Phi * b.k_n)
    ratio = jnp.maximum(jnp.asarray(delta, float) / (1 + jnp.asarray(delta, float)), 1e-6)
    q22 = jnp.maximum(lhs_q - rhs_q, ratio * lhs_q)
    q22 = jnp.where(q22 > _LOG_FLOOR, q22, _LOG_FLOOR)  # lhs_q <= 0: phi stays finite
    q12x2 = k * (1 + kF) + 2 * kI * k / rho * b.k_n * b.Phi
    lhs_a, rhs_a = kD, rho * b.lambda_M + rho * b.k_c * b.Phi + q12x2**2 / (4 * q22)
    lhs = jnp.stack([jnp.asarray(x, float) for x in (lhs_p, lhs_q, lhs_a)])
    rhs = jnp.stack([jnp.asarray(x, float) for x in (rhs_p, rhs_q, rhs_a)])
    return lhs, rhs


def theorem1_penalty(gains: Theorem1Gains, bounds: Theorem1Bounds, delta=0.05) -> Array:
    """A penalty that keeps tuned gains inside the set where Theorem 1 is proven.

    With ``(lhs_i, rhs_i)`` the sides of the corrected conditions (:func:`theorem1_sides`: P > 0,
    Q_22 > 0, (A.29)) and ``v_i = log(rhs_i / lhs_i)`` the log-violation of condition i (> 0
    where it fails),

        ``penalty = sum_i max(0, log(1 + delta) + v_i)^2``,

    zero exactly where every condition holds with ratio ``lhs_i / rhs_i >= 1 + delta``. Being a
    function of log-ratios, it is bounded by the violation's order of magnitude rather than its
    size: ``penalty <= 3 max(0, log(1 + delta) + max_i v_i)^2``, so gains a factor 10 short of a
    condition cost about ``(log 10)^2 = 5.3`` however large the gains and the model bounds are
    (a margin divided by a gain is not: for the soft rotational rows of 3.2,
    lambda_m(K_D) = 0.2, and near-singular fingers make the (A.29) margin 1e6 N s/m). In
    log-gain coordinates its gradient is
    ``2 max(0, log(1 + delta) + v_i)`` times ``-d log(lhs_i / rhs_i)``: it grows linearly, not
    quadratically, with the log-violation and points into the set (it raises K_P, K_D and
    lowers k_F, k_I). Sides at or below 1e-30 (non-positive gains) are clamped before the log,
    so value and gradient stay finite. Scalar, dimensionless; inputs may be traced.
    """
    lhs, rhs = theorem1_sides(gains, bounds, delta)
    v = _safe_log(rhs) - _safe_log(lhs)
    return jnp.sum(jnp.square(jnp.maximum(jnp.log1p(jnp.asarray(delta, float)) + v, 0.0)))


def _candidate_rhos(rhos) -> Array:
    """Candidate values of rho as a (R,) array, checked positive where concrete (a jit may
    trace them)."""
    if not isinstance(rhos, jax.core.Tracer):
        r = np.asarray(rhos, dtype=float)
        if r.ndim != 1 or not bool(np.all(r > 0)):
            raise InputError("rhos must be a 1-D array of positive candidate values")
    return jnp.asarray(rhos, dtype=float)


def theorem1_penalty_over_rho(gains: Theorem1Gains, bounds: Theorem1Bounds, rhos,
                              delta=0.05) -> Array:
    """:func:`theorem1_penalty` minimised over candidate values ``rhos`` (R,) of the free
    constant rho of (A.18)-(A.19) (``bounds.rho`` is ignored): Theorem 1 holds for gains if
    some rho satisfies its conditions, so the penalty is zero when some candidate does with
    margin ``delta``. The gradient is that of the best candidate (a min is differentiable
    almost everywhere)."""
    rhos = _candidate_rhos(rhos)
    return jnp.min(jax.vmap(lambda r: theorem1_penalty(gains, bounds._replace(rho=r),
                                                       delta))(rhos))


def lyapunov_matrix(M: Array, K_P: Array, K_D: Array, k_I, k, rho, n: Array) -> Array:
    """(2d + 1, 2d + 1) matrix P of (A.19) for one configuration (M, n), for direct checks."""
    d = M.shape[0]
    KP = K_P if jnp.ndim(K_P) == 2 else jnp.diag(jnp.broadcast_to(K_P, (d,)))
    KD = K_D if jnp.ndim(K_D) == 2 else jnp.diag(jnp.broadcast_to(K_D, (d,)))
    z = jnp.zeros((d, 1))
    return jnp.block(
        [
            [M, rho * M, z],
            [rho * M, rho * KD + KP, -k_I * n[:, None]],
            [z.T, -k_I * n[None, :], jnp.full((1, 1), rho * k_I / k)],
        ]
    )


def q_matrix(gains: Theorem1Gains, bounds: Theorem1Bounds) -> Array:
    """(2, 2) matrix Q of (A.28): V_dot <= -[|z1| |z2|] Q [|z1| |z2|]^T in D."""
    b = bounds
    kP, kD = _lambda_min(gains.K_P), _lambda_min(gains.K_D)
    off = -0.5 * (b.k * (1 + gains.k_F) + 2 * gains.k_I * b.k / b.rho * b.k_n * b.Phi)
    q11 = kD - b.rho * b.lambda_M - b.rho * b.k_c * b.Phi
    q22 = b.rho * kP - gains.k_I * b.k * (1 + b.Phi * b.k_n)
    return jnp.array([[q11, off], [off, q22]])


def theorem1_rho_scan(gains: Theorem1Gains, bounds: Theorem1Bounds, rhos) -> Theorem1Result:
    """:func:`theorem1_conditions` for each candidate rho (R,) (``bounds.rho`` is ignored):
    rho is a free constant of the proof, so the gains satisfy Theorem 1 if any rho works."""
    rhos = _candidate_rhos(rhos)
    return jax.vmap(lambda r: theorem1_conditions(gains, bounds._replace(rho=r)))(rhos)


def operational_space_bounds(system, qs, finger: int, rows=(0, 1, 2, 3, 4, 5),
                             h: float = 1e-6) -> dict:
    """Model bounds of Theorem 1 for finger ``finger`` over the configurations ``qs`` (K, n),
    from MuJoCo C: the operational-space inertia of (3.22), ``M_x = (J B^-1 J^T)^-1`` with B
    the finger's block of the joint-space inertia (the palm held still) and J the rows ``rows``
    of the tip site's [linear; angular] Jacobian relative to the palm (world frame), and an
    estimate of k_c in ``||C(x, xdot)|| <= k_c ||xdot||`` (3.26).

    Use as many rows as the finger has joints (a planar 3-joint finger: x, z, theta_y =
    rows (0, 2, 4); a 2-joint finger: (0, 2)) so that M_x exists. k_c is estimated from
    ``C ~ dM_x/dt / 2`` by central differences along the joint velocity of each unit
    operational velocity: ``k_c ~ max_q sqrt(sum_k ||dM_x/dx_k||^2) / 2`` (a Frobenius bound;
    the exact constant needs the Christoffel symbols of M_x). Returns ``{"lambda_m",
    "lambda_M", "k_c", "cond_max"}`` over ``qs``.
    """
    import mujoco

    m = system.mj_model
    d = mujoco.MjData(m)
    f = system.fingers[finger]
    cols = np.asarray(system.dof_adr)[np.asarray(f.q_index)]
    rows = np.asarray(rows, dtype=int)
    if rows.size > cols.size:
        raise InputError(f"finger {finger} has {cols.size} joints; M_x needs at most that many "
                         f"operational rows, got {rows.size}")
    base = np.asarray(m.qpos0).copy()

    def at(q):
        d.qpos[:] = base
        d.qpos[system.qpos_adr] = q
        d.qvel[:] = 0.0
        mujoco.mj_forward(m, d)
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jp, jr, f.tip_site_id)
        J = np.vstack([jp, jr])[rows][:, cols]
        B = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, B)
        B = B[np.ix_(cols, cols)]
        return np.linalg.inv(J @ np.linalg.solve(B, J.T)), J

    lm, lM, kc, cond = np.inf, 0.0, 0.0, 0.0
    qidx = np.asarray(f.q_index)
    for q in np.asarray(qs, dtype=float):
        Mx, J = at(q)
        ev = np.linalg.eigvalsh(0.5 * (Mx + Mx.T))
        lm, lM, cond = min(lm, ev[0]), max(lM, ev[-1]), max(cond, ev[-1] / ev[0])
        Jp = np.linalg.pinv(J)
        tot = 0.0
        for k in range(rows.size):
            dq = np.zeros_like(q)
            dq[qidx] = Jp[:, k]
            dM = (at(q + h * dq)[0] - at(q - h * dq)[0]) / (2 * h)
            tot += np.linalg.norm(dM, 2) ** 2
        kc = max(kc, 0.5 * np.sqrt(tot))
    return {"lambda_m": float(lm), "lambda_M": float(lM), "k_c": float(kc),
            "cond_max": float(cond)}


# ----- the Controller (planner (3.20) + law (3.21) for the fingers + joint PD for the arms) -----
class ParallelForceGains(NamedTuple):
    """Controller gains as raw parameters, ``value = exp(raw)`` (:func:`~armhand_jax.control.
    base.log_positive`; the gains span 1 to 2e5): K_P, K_D (6,) operational-space diagonals of
    (3.21) in the palm frame (rows [x, y, z, rx, ry, rz]); k_F, k_I (N,) per finger; arm_kp,
    arm_kd (n_arm,) joint PD of the arm joints (in the order of ``arm_index``)."""

    K_P: Array
    K_D: Array
    k_F: Array
    k_I: Array
    arm_kp: Array
    arm_kd: Array


class ParallelForceParams(NamedTuple):
    """Params of :func:`parallel_force`: raw controller gains, the desired normal forces and the
    planner's params (plain values, see :class:`~armhand_jax.planner.PlannerParams`)."""

    gains: ParallelForceGains
    f_d: Array  # (N,) desired normal forces along n (compressive positive)
    planner: Any
    # A plan to play back in place of the one the controller was built with (the stacked
    # PlannerOutput of a run with its plan_dt, see :func:`replanner`), or None. Set from
    # ``planner`` before a rollout (as ``armhand tune`` does), it makes the closed loop a
    # differentiable function of the planner's params.
    plan: Any = None


class ParallelForceState(NamedTuple):
    planner: Any  # PlannerState: q~_d and the supervisor
    force_integral: Array  # (N,) integral of f_d - f_n
    step: Array  # () number of control steps taken


def parallel_force(
    system,
    planner_model,
    planner_params,
    eta0,
    push_directions: Callable[[Array], Array],
    f_d,
    K_P=2e5,
    K_D=150.0,
    k_F=12.5,
    k_I=10.0,
    arm_kp=20.0,
    arm_kd=0.5,
    period: float | None = None,
    gravity_compensation: bool = True,
    planner_active=None,
    planner_rho=None,
    plan_table=None,
    plan_dt: float | None = None,
):
    """Chapter 3 controller: planner (3.20) + parallel force/pose law (3.21) for the fingers,
    joint PD for the arms; returns ``(controller, params)``.

    Every control period the planner advances its references q~_d = [q_d; eta_d] (it never reads
    the plant: no object feedback, as in the thesis); the arm joints follow q_d, qdot_d with
    ``arm_kp (q_d - q) + arm_kd (qdot_d - qdot)``; finger j gets
    ``J_j^T (K_P dx_j - K_D xdot_j + (f_dj + k_Fj df_j + k_Ij int df_j) n_j)`` with dx_j the pose
    error of the fingertip relative to its palm between q_d and q, J_j the fingertip Jacobian
    relative to the palm and n_j the push direction, all in the palm frame; the nominal gravity
    g(q) is added on every joint (``gravity_compensation``).

    Args:
      system: the controller's nominal :class:`~armhand_jax.system.System`.
      planner_model, planner_params: the planning problem (:class:`~armhand_jax.planner.
        PlannerModel`) on q~ = [q; eta] and its params.
      eta0: (n_eta,) initial contact variables; q~_d(0) = [q measured at init; eta0].
      push_directions: ``q~_d -> (N, 3)`` world-frame unit vectors along which each finger
        pushes (the inward normals of the planned contacts).
      f_d: (N,) desired normal forces (the thesis's 2, -2, 0.2, -0.2 N are these magnitudes
        written along the world z axis).
      K_P, K_D: scalars or (6,); k_F, k_I: scalars or (N,); arm_kp, arm_kd: scalars or (n_arm,).
      period: control period (default: the model timestep); the planner's sample time T.
      planner_active: initial stack membership (default: all tasks in).
      planner_rho: initial smooth gains (default: equal to the membership; 0 fades the tasks in).
      plan_table, plan_dt: optional precomputed plan (:func:`precompute_plan`, the stacked
        :class:`~armhand_jax.planner.PlannerOutput` of a run with sample time ``plan_dt``). The
        planner never reads the plant, so playing its output back is the same reference as
        running it inside the loop, at a fraction of the cost per control period: q_d(t) =
        q_d(k) + (t - k T) qdot_d(k), exactly the planner's Euler integration between samples.
    """
    from armhand_jax.control.base import Command, Controller, log_positive, raw_log_positive
    from armhand_jax.planner import planner_init, planner_step
    from armhand_jax.spatial import block_rotation, rot_error

    n = system.n
    fingers = system.fingers
    N = len(fingers)
    arm_index = np.concatenate([np.asarray(a.q_index, dtype=int) for a in system.arms])
    eta0 = np.asarray(eta0, dtype=float)
    if np.shape(planner_model.weights) != (n + eta0.shape[0],):
        raise InputError(
            f"planner model has {np.shape(planner_model.weights)[0]} coordinates but the system "
            f"has {n} joints and eta0 {eta0.shape[0]} contact variables"
        )
    f_d = np.broadcast_to(np.asarray(f_d, dtype=float), (N,))
    dt = float(system.mj_model.opt.timestep) if period is None else float(period)
    if dt <= 0:
        raise InputError(f"period must be positive, got {period}")

    def vec(x, size, name):
        v = np.asarray(x, dtype=float)
        try:
            v = np.broadcast_to(v, (size,)).copy()
        except ValueError:
            raise InputError(f"{name} must be a scalar or ({size},), got shape {v.shape}") from None
        if np.any(v <= 0):
            raise InputError(f"{name} must be positive, got {x}")
        return raw_log_positive(v)

    gains = ParallelForceGains(
        K_P=vec(K_P, 6, "K_P"), K_D=vec(K_D, 6, "K_D"), k_F=vec(k_F, N, "k_F"),
        k_I=vec(k_I, N, "k_I"), arm_kp=vec(arm_kp, arm_index.size, "arm_kp"),
        arm_kd=vec(arm_kd, arm_index.size, "arm_kd"),
    )
    params = ParallelForceParams(gains, jnp.asarray(f_d), planner_params)
    nu = system.mj_model.nu

    def init(params: ParallelForceParams, obs) -> ParallelForceState:
        q_tilde = jnp.concatenate([obs.q, jnp.asarray(eta0, dtype=obs.q.dtype)])
        ps = planner_init(planner_model, q_tilde, planner_active, planner_rho)
        return ParallelForceState(ps, jnp.zeros((N,), obs.q.dtype), jnp.zeros((), jnp.int32))

    def step(params: ParallelForceParams, state: ParallelForceState, obs, t):
        from armhand_jax.kinematics import forward_kinematics

        g = jax.tree_util.tree_map(log_positive, params.gains)
        table = plan_table if params.plan is None else params.plan
        if table is not None and plan_dt is None:
            raise InputError("parallel_force: a plan in the params needs the controller's "
                             "plan_dt (its sample time)")
        if table is None:
            ps, out = planner_step(planner_model, params.planner, state.planner, t, dt)
            q_tilde_d = out.q
        else:
            ps = state.planner
            K = table.q.shape[0]
            k = jnp.clip(jnp.floor(t / plan_dt + 1e-9).astype(jnp.int32), 0, K - 1)
            out = jax.tree_util.tree_map(lambda x: x[k], table)
            # hold the last sample past the end of the table (no extrapolation)
            q_tilde_d = out.q + jnp.clip(t - k * plan_dt, 0.0, plan_dt) * out.qdot
        q_d, qd_d = q_tilde_d[:n], out.qdot[:n]
        kin = forward_kinematics(system, obs.q)
        kin_d = forward_kinematics(system, q_d)
        dirs = push_directions(q_tilde_d)
        tau = jnp.zeros((n,), obs.q.dtype)
        tau = tau.at[arm_index].set(
            joint_pd(q_d[arm_index], qd_d[arm_index], obs.q[arm_index], obs.qd[arm_index],
                     g.arm_kp, g.arm_kd)
        )
        f_n = obs.normal_force
        dxs = []
        for j, f in enumerate(fingers):
            a = f.arm
            R_a, R_ad = kin.palm_rot[a], kin_d.palm_rot[a]
            p_rel = R_a.T @ (kin.tip_pos[j] - kin.palm_pos[a])
            p_rel_d = R_ad.T @ (kin_d.tip_pos[j] - kin_d.palm_pos[a])
            e_rot = rot_error(R_ad.T @ kin_d.tip_rot[j], R_a.T @ kin.tip_rot[j])
            dx = jnp.concatenate([p_rel_d - p_rel, e_rot])
            J = block_rotation(R_a).T @ kin.tip_jac[j][:, np.asarray(f.q_index)]
            xdot = J @ obs.qd[np.asarray(f.q_index)]
            n6 = jnp.concatenate([R_a.T @ dirs[j], jnp.zeros(3, dirs.dtype)])
            u = parallel_force_wrench(dx, xdot, n6, params.f_d[j], f_n[j],
                                      state.force_integral[j], g.K_P, g.K_D, g.k_F[j], g.k_I[j])
            tau = tau.at[np.asarray(f.q_index)].set(J.T @ u)
            dxs.append(dx)
        if gravity_compensation:
            from armhand_jax.dynamics import gravity_forces

            tau = tau + gravity_forces(system, obs.q).astype(tau.dtype)
        integral = state.force_integral + dt * force_error(params.f_d, f_n)
        info = {
            "q_d": q_d, "qdot_d": qd_d, "eta_d": q_tilde_d[n:],
            "active": out.active, "rho": out.rho, "cost": out.cost, "costs": out.costs,
            "sigmas": jnp.concatenate([jnp.atleast_1d(s) for s in out.sigmas])
            if out.sigmas else jnp.zeros((0,)),
            "object_error": out.error, "main_residual": out.main_residual,
            "removed": out.supervisor.removed, "reinserted": out.supervisor.reinserted,
            "cost_predicted": out.supervisor.cost_predicted,
            "force_error": force_error(params.f_d, f_n), "finger_pose_error": jnp.stack(dxs),
            "tau": tau,
        }
        new = ParallelForceState(ps, integral, state.step + 1)
        return new, Command(tau=tau, ctrl=jnp.zeros((nu,), tau.dtype)), info

    return Controller(init=init, step=step, period=dt, name="parallel_force"), params


def precompute_plan(planner_model, planner_params, q_tilde0, dt: float, steps: int, rho0=None):
    """Run the planner alone for ``steps`` samples of ``dt`` (``lax.scan``, jitted) and return
    its stacked :class:`~armhand_jax.planner.PlannerOutput`, the ``plan_table`` of
    :func:`parallel_force`."""
    from armhand_jax.planner import plan, planner_init

    st = planner_init(planner_model, jnp.asarray(q_tilde0), None, rho0)
    run = jax.jit(lambda p, s: plan(planner_model, p, s, dt, steps)[1])
    return run(planner_params, st)


# ----- registry: the 3.2 case study on the planar world ----------------------------------------
_CASE_STUDY_KEYS = ("f_d", "K_P", "K_D", "k_F", "k_I", "arm_kp", "arm_kd", "period",
                    "gravity_compensation", "rho0", "planner", "plan_dt", "duration")


def _case_problem(system, world, cfg):
    """The planning problem of a ``from_world`` config: ``(ch3 problem, rho0, the other
    keys)``."""
    from armhand_jax.control import check_options
    from armhand_jax.planner.case_study import ch3_problem

    cfg = dict(cfg or {})
    check_options(cfg, list(_CASE_STUDY_KEYS), "controller.parallel_force")
    if world is None:
        raise InputError("parallel_force needs the planar box world (its contacts and charts)")
    f_d = cfg.pop("f_d", (2.0, 2.0, 0.2, 0.2))
    rho0 = cfg.pop("rho0", 0.0)
    prob = ch3_problem(system, world.meta, world.q0, f_d=f_d, **dict(cfg.pop("planner", {})))
    return prob, rho0, cfg


def replanner(system, world, cfg=None):
    """``plan_of(planner_params, duration) -> plan`` for the played-back plan of a
    ``from_world`` config (``plan_dt`` and ``duration`` set): the stacked
    :class:`~armhand_jax.planner.PlannerOutput` of ``ceil(duration / plan_dt) + 1`` samples
    from the config's initial state, a traced (differentiable) function of the planner's
    params. Put it into :attr:`ParallelForceParams.plan` before a rollout and the closed loop
    (3.21) follows that plan instead of the one built in: the gradient of a closed-loop loss
    then reaches the planner's gains and thresholds (3.12), (3.16), (3.17).

    The planner is the relaxed model of :func:`armhand_jax.planner.relax.relaxed_ch3_model`:
    at temperature 0 (no :func:`~armhand_jax.planner.relax.with_temperature`) it is the hard
    planner whose plan the controller plays back; a temperature in the params smooths its
    switches. Each step is recomputed in the backward pass (``remat``). The function carries
    ``weights`` (the planner's W of 3.2.4) and ``task_desired`` (the sigma_hd) for a loss on the
    plan itself (:func:`armhand_jax.tune.plan.plan_terms`)."""
    from armhand_jax.planner import plan, planner_init
    from armhand_jax.planner.relax import relaxed_ch3_model

    prob, rho0, rest = _case_problem(system, world, cfg)
    plan_dt = rest.get("plan_dt")
    if plan_dt is None or rest.get("duration") is None:
        raise InputError("replanner: the controller plays back no plan (set "
                         "controller.params.plan_dt and duration)")
    plan_dt = float(plan_dt)
    model = relaxed_ch3_model(prob, system)
    q_tilde0 = np.asarray(prob.q_tilde0)

    def plan_of(planner_params, duration: float):
        steps = int(np.ceil(float(duration) / plan_dt)) + 1
        st = planner_init(model, jnp.asarray(q_tilde0), None, rho0)
        return plan(model, planner_params, st, plan_dt, steps, remat=True)[1]

    # what a loss on the plan itself needs (armhand_jax.tune.plan.plan_terms)
    plan_of.weights = np.asarray(model.weights)
    plan_of.task_desired = prob.params.task_desired
    return plan_of


def from_world(system, world, cfg=None, period: float | None = None):
    """``(controller, params)`` of the 3.2 case study for a planar box world (the registry's
    ``parallel_force`` factory).

    ``cfg`` keys: ``f_d`` (default 2, 2, 0.2, 0.2 N), ``K_P``, ``K_D``, ``k_F``, ``k_I``,
    ``arm_kp``, ``arm_kd``, ``period``, ``gravity_compensation`` (see :func:`parallel_force`),
    ``rho0`` (initial smooth gains; the default 0 fades the tasks in as (3.17) with tau = 0,
    None starts them fully on) and
    ``planner``: keyword arguments of :func:`armhand_jax.planner.case_study.ch3_problem`
    (K_o, k_t, xi_d, w_d, q_limit, delta, k_jl, d_s, k_ca, cost_high, cost_low, mu, k_grad, ...).
    With ``plan_dt`` and ``duration`` (s) the plan is precomputed (:func:`precompute_plan`) and
    played back; otherwise the planner runs every control period with T = ``period``.
    """
    prob, rho0, cfg = _case_problem(system, world, cfg)
    if "period" not in cfg:  # the engine's control period, else the model timestep
        cfg["period"] = float(period if period is not None else world.mj_model.opt.timestep)
    cfg.setdefault("k_F", (12.5, 12.5, 1.25, 1.25))
    # The thesis's K_P = 2e5 I_3, K_D = 150 I_3 act on the planar pose (x, z, theta). On the
    # world's links (Table 4.1 inertias) the rotational rows at 2e5 N m/rad are unstable at any
    # affordable step (omega dt > 2 at 0.1 ms), so they default to 20 N m/rad, 0.2 N m s/rad;
    # the translational rows keep the thesis's values (stable at a 0.1 ms step, not at 0.2 ms).
    cfg.setdefault("K_P", (2e5, 2e5, 2e5, 20.0, 20.0, 20.0))
    cfg.setdefault("K_D", (150.0, 150.0, 150.0, 0.2, 0.2, 0.2))
    plan_dt, duration = cfg.pop("plan_dt", None), cfg.pop("duration", None)
    table = None
    if plan_dt is not None and duration is not None:
        steps = int(np.ceil(float(duration) / float(plan_dt))) + 1
        table = precompute_plan(prob.model, prob.params, prob.q_tilde0, float(plan_dt), steps,
                                rho0)
    return parallel_force(system, prob.model, prob.params, prob.eta0, prob.push_directions,
                          prob.f_d, planner_rho=rho0, plan_table=table, plan_dt=plan_dt, **cfg)


try:  # join the controller registry when the control package provides it
    from armhand_jax.control import register as _register

    _register("parallel_force", from_world, replace=True)
except ImportError:  # pragma: no cover - control/__init__ absent
    pass
