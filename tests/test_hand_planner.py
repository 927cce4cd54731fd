"""Tests of the chapter 5 hand internal-force planner (5.1) and its normal projection (5.8).

References: the matrix exponential of the closed loop's linear model (planner + a spring
contact), scipy's ODE solver for the nonlinear rotational spring, grasp matrices built here from
their definition (2.66), and finite differences.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

from armhand_jax import grasp
from armhand_jax.control import hand_planner as hp
from armhand_jax.errors import InputError
from armhand_jax.spatial import axis_angle_to_quat, quat_to_mat, skew


def _rot(axis, angle):
    return np.asarray(quat_to_mat(axis_angle_to_quat(jnp.asarray(axis) * angle)))


def _grasp_matrix(p, center):
    """(6, 3N) grasp matrix of point contacts with forces in world axes, from (2.66)."""
    return np.concatenate(
        [np.vstack([np.eye(3), np.asarray(skew(jnp.asarray(pi - center)))]) for pi in p], axis=1)


# ---------------------------------------------------------------------------------------------
# Normal planner against the exact solution of its linear closed loop
# ---------------------------------------------------------------------------------------------
def _normal_closed_loop(gains, k_env, f_nd, dt, steps):
    """Planner + frictionless spring contacts f_n = k_env dx (reference tracked exactly)."""

    def body(st, _):
        f_n = k_env * st.dx
        st, _ = hp.normal_planner_step(gains, st, f_nd, f_n, dt)
        return st, (st.dx, k_env * st.dx)

    st0 = hp.normal_planner_init(f_nd.shape[0])
    _, (dx, f) = jax.lax.scan(body, st0, None, length=steps)
    return dx, f


_normal_closed_loop_jit = jax.jit(_normal_closed_loop, static_argnums=(3, 4))

GAINS_N = hp.PlannerGains(M=jnp.array(1.0), K_d=jnp.array(40.0), K_p=jnp.array(400.0),
                          C_f=jnp.array(2e-4), C_I=jnp.array(4e-3))
K_ENV = jnp.array([2000.0, 2000.0, 3000.0])
F_ND = jnp.array([5.0, 5.0, 10.0])


def _normal_exact(k_e, f_d, t):
    """x = [dx, nu, z]: nu' = (K_p (C_f (f_d - k_e dx) + C_I z) - K_d nu - K_p dx)/M, z' = e."""
    g = {k: float(v) for k, v in GAINS_N._asdict().items()}
    A = np.array([
        [0.0, 1.0, 0.0],
        [(-g["K_p"] * g["C_f"] * k_e - g["K_p"]) / g["M"], -g["K_d"] / g["M"],
         g["K_p"] * g["C_I"] / g["M"]],
        [-k_e, 0.0, 0.0]])
    b = np.array([0.0, g["K_p"] * g["C_f"] * f_d / g["M"], f_d])
    Aug = np.zeros((4, 4))
    Aug[:3, :3], Aug[:3, 3] = A, b
    return np.array([(scipy.linalg.expm(Aug * ti) @ np.array([0, 0, 0, 1.0]))[0] for ti in t])


def test_normal_planner_closed_loop_follows_the_exact_linear_response():
    dt, steps = 2e-4, 5000  # 1 s
    dx, _ = _normal_closed_loop_jit(GAINS_N, K_ENV, F_ND, dt, steps)
    t = dt * np.arange(1, steps + 1)
    for j in range(3):
        ref = _normal_exact(float(K_ENV[j]), float(F_ND[j]), t[::250])
        err = np.max(np.abs(np.asarray(dx[::250, j]) - ref))
        assert err < 2e-3 * np.max(np.abs(ref)), (j, err)


def test_normal_planner_at_100hz_drives_the_force_error_to_zero():
    dx, f = _normal_closed_loop_jit(GAINS_N, K_ENV, F_ND, 0.01, 400)  # 4 s at 100 Hz
    np.testing.assert_allclose(np.asarray(f[-1]), np.asarray(F_ND), atol=1e-3)
    np.testing.assert_allclose(np.asarray(dx[-1]), np.asarray(F_ND / K_ENV), rtol=1e-4)


def test_normal_planner_gradient_matches_finite_differences():
    def loss(c_i):
        g = GAINS_N._replace(C_I=c_i)
        _, f = _normal_closed_loop(g, K_ENV, F_ND, 0.01, 60)
        return jnp.sum((f - F_ND) ** 2)

    c = jnp.array(4e-3)
    grad = jax.grad(loss)(c)
    eps = 1e-7
    fd = (loss(c + eps) - loss(c - eps)) / (2 * eps)
    assert np.isfinite(float(grad))
    np.testing.assert_allclose(float(grad), float(fd), rtol=1e-5)


# ---------------------------------------------------------------------------------------------
# 6-D planner in the contact frame
# ---------------------------------------------------------------------------------------------
GAINS_6 = hp.PlannerGains(
    M=jnp.full(6, 1.0), K_d=jnp.array([40.0, 50, 40, 2, 2, 2]),
    K_p=jnp.array([400.0, 500, 400, 10, 10, 10]), C_f=jnp.full(6, 2e-4), C_I=jnp.full(6, 4e-3))


def test_contact_frame_planner_settles_on_the_force_set_point_of_an_anisotropic_contact():
    # Contact frame rotated w.r.t. the palm; an anisotropic spring environment in palm axes.
    R_s = _rot(np.array([0.3, -0.5, 0.81]) / np.linalg.norm([0.3, -0.5, 0.81]), 0.9)
    A = np.array([[3.0, 0.5, 0.2], [0.5, 2.0, 0.1], [0.2, 0.1, 2.5]]) * 1000.0
    K_c = R_s.T @ A @ R_s  # stiffness in contact-frame coordinates
    f_d = np.array([0.5, -0.7, 5.0])
    h_Id = jnp.concatenate([jnp.asarray(f_d), jnp.zeros(3)])
    r_s = jnp.array([0.05, 0.01, 0.08])
    dt, steps = 2e-4, 5000

    def body(st, _):
        ref = hp.planner_reference(st, jnp.zeros(6), r_s, jnp.asarray(R_s))
        f_palm = jnp.asarray(A) @ (ref.r - r_s)
        h_I = jnp.concatenate([jnp.asarray(R_s).T @ f_palm, jnp.zeros(3)])
        st, _ = hp.planner_step(GAINS_6, st, h_Id, h_I, dt)
        return st, st.dr

    st, dr = jax.jit(lambda: jax.lax.scan(body, hp.planner_init(), None, length=steps))()
    # Exact linear response: x = [dr, v, z], v' = (Kp (Cf (f_d - K dr) + CI z) - Kd v - Kp dr)/M.
    Kp, Kd = np.diag(GAINS_6.K_p[:3]), np.diag(GAINS_6.K_d[:3])
    Cf, CI, M = np.diag(GAINS_6.C_f[:3]), np.diag(GAINS_6.C_I[:3]), np.diag(GAINS_6.M[:3])
    Mi = np.linalg.inv(M)
    Aa = np.zeros((10, 10))
    Aa[0:3, 3:6] = np.eye(3)
    Aa[3:6, 0:3] = -Mi @ (Kp @ Cf @ K_c + Kp)
    Aa[3:6, 3:6] = -Mi @ Kd
    Aa[3:6, 6:9] = Mi @ Kp @ CI
    Aa[6:9, 0:3] = -K_c
    Aa[3:6, 9] = Mi @ Kp @ Cf @ f_d
    Aa[6:9, 9] = f_d
    x0 = np.zeros(10)
    x0[9] = 1.0
    # Semi-implicit Euler is first order: 0.27 % of the response at dt = 0.2 ms (0.13 % at 0.1).
    for k in (499, 1999, 4999):
        ref = (scipy.linalg.expm(Aa * dt * (k + 1)) @ x0)[:3]
        np.testing.assert_allclose(np.asarray(dr[k]), ref, atol=5e-3 * np.abs(ref).max())
    # At rest the contact force (in contact axes) equals the set point.
    np.testing.assert_allclose(K_c @ np.asarray(st.dr), f_d, atol=2e-3)
    # The reference sits at r_s + R_s dr in the palm frame, and orientation stays at rest.
    ref = hp.planner_reference(st, jnp.zeros(6), r_s, jnp.asarray(R_s))
    np.testing.assert_allclose(np.asarray(ref.r), np.asarray(r_s) + R_s @ np.asarray(st.dr))
    np.testing.assert_allclose(np.asarray(ref.R), R_s, atol=1e-12)


def test_contact_frame_planner_rotational_spring_follows_the_pendulum_ode():
    # With no moment error the reference orientation returns to rest as
    # M th'' + K_d th' + K_p sin(th/2) = 0 about a fixed axis (deps = sin(th/2) a).
    axis = np.array([0.0, 0.6, 0.8])
    th0 = 0.8
    st = hp.planner_init()._replace(dquat=axis_angle_to_quat(jnp.asarray(axis * th0)))
    dt, steps = 1e-4, 20000
    zero = jnp.zeros(6)

    def body(s, _):
        s, _ = hp.planner_step(GAINS_6, s, zero, zero, dt)
        return s, s.dquat

    _, dq = jax.jit(lambda s: jax.lax.scan(body, s, None, length=steps))(st)
    dq = np.asarray(dq)
    th = 2 * np.arctan2(dq[:, 1:] @ axis, dq[:, 0])
    # The rotation axis is preserved.
    perp = dq[:, 1:] - np.outer(dq[:, 1:] @ axis, axis)
    assert np.max(np.abs(perp)) < 1e-10
    m, kd, kp = 1.0, 2.0, 10.0
    sol = scipy.integrate.solve_ivp(
        lambda t, y: [y[1], (-kd * y[1] - kp * np.sin(y[0] / 2)) / m], (0, 2.0), [th0, 0.0],
        t_eval=dt * np.arange(1, steps + 1)[::500], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(th[::500], sol.y[0], atol=2e-3 * th0)
    assert abs(th[-1]) < 0.2 * th0


# ---------------------------------------------------------------------------------------------
# Self-balancing desired internal forces
# ---------------------------------------------------------------------------------------------
def _barrett_grasp(a=0.04, b=0.025):
    """Fingertips symmetric about the object's centre: fingers 1, 2 on one side, thumb opposite;
    outward normals of the object faces they touch."""
    p = np.array([[a, b, 0.0], [a, -b, 0.0], [-a, 0.0, 0.0]])
    n = np.array([[1.0, 0, 0], [1.0, 0, 0], [-1.0, 0, 0]])
    return p, n


def test_thesis_normal_force_set_point_is_self_balancing_through_the_grasp_matrix():
    p, n = _barrett_grasp()
    f = (np.array([5.0, 5.0, 10.0])[:, None] * -n).reshape(-1)  # fingers push along -n
    G = _grasp_matrix(p, np.zeros(3))
    np.testing.assert_allclose(G @ f, np.zeros(6), atol=1e-12)
    f_n, f_I = hp.self_balancing_forces(jnp.asarray(p), jnp.asarray(n),
                                        jnp.array([5.0, 5.0, 10.0]))
    np.testing.assert_allclose(np.asarray(f_n), [5.0, 5.0, 10.0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(f_I).reshape(-1), f, atol=1e-6)


def test_unbalanced_normal_forces_are_projected_to_the_nearest_internal_set():
    p, n = _barrett_grasp()
    f_n, f_I = hp.self_balancing_forces(jnp.asarray(p), jnp.asarray(n),
                                        jnp.array([5.0, 5.0, 7.0]))
    # Net force -3 N along x, spread least-norm over the three contacts: (4, 4, 8) N.
    np.testing.assert_allclose(np.asarray(f_n), [4.0, 4.0, 8.0], atol=1e-6)
    G = _grasp_matrix(p, np.zeros(3))
    np.testing.assert_allclose(G @ np.asarray(f_I).reshape(-1), 0.0, atol=1e-6)


def test_self_balancing_set_point_survives_a_slightly_asymmetric_grasp():
    # Perturbed contacts (0.1 mm, 10 mrad normals): frictionless internal forces vanish, the
    # hard-finger projection keeps the squeeze within 0.5 % and balances it exactly.
    rng = np.random.default_rng(5)
    p, n = _barrett_grasp()
    p = p + 1e-4 * rng.normal(size=p.shape)
    n = n + 1e-2 * rng.normal(size=n.shape)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    f_n, f_I = hp.self_balancing_forces(jnp.asarray(p), jnp.asarray(n),
                                        jnp.array([5.0, 5.0, 10.0]))
    np.testing.assert_allclose(np.asarray(f_n), [5.0, 5.0, 10.0], rtol=5e-3)
    G = _grasp_matrix(p, np.zeros(3))
    np.testing.assert_allclose(G @ np.asarray(f_I).reshape(-1), 0.0, atol=1e-6)
    Gn = np.stack([np.concatenate([-ni, np.cross(pi, -ni)])
                   for pi, ni in zip(p, n, strict=True)], axis=1)
    assert np.linalg.matrix_rank(Gn, tol=1e-8) == 3  # no frictionless internal force here


def test_projection_of_random_grasps_has_zero_net_wrench_and_is_idempotent():
    rng = np.random.default_rng(3)
    for _ in range(5):
        N = 7
        n = rng.normal(size=(N, 3))
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        p = 0.05 * n + 0.03 * rng.normal(size=(N, 3))
        f_n, f_I = hp.self_balancing_forces(jnp.asarray(p), jnp.asarray(n),
                                            jnp.asarray(rng.uniform(1, 9, N)))
        G = _grasp_matrix(p, np.zeros(3))
        f_I = np.asarray(f_I)
        np.testing.assert_allclose(G @ f_I.reshape(-1), 0.0, atol=1e-6)
        np.testing.assert_allclose(np.asarray(f_n), -np.sum(n * f_I, axis=1), atol=1e-12)
        # the internal forces are a fixed point of the projection
        G_h = np.asarray(grasp.grasp_matrix(jnp.asarray(p), jnp.asarray(n), "hard_finger"))
        again = np.asarray(grasp.null_space_projector(jnp.asarray(G_h))) @ f_I.reshape(-1)
        np.testing.assert_allclose(again, f_I.reshape(-1), atol=1e-6)


def test_self_balancing_projection_has_a_finite_gradient_for_a_degenerate_grasp():
    # All contacts at one point along one line: G has rank 3.
    n = jnp.array([[1.0, 0, 0], [-1.0, 0, 0], [1.0, 0, 0]])

    def f(pp):
        return jnp.sum(hp.self_balancing_forces(pp, n, jnp.array([5.0, 5.0, 10.0]))[0])

    g = jax.grad(f)(jnp.zeros((3, 3)))
    assert np.all(np.isfinite(np.asarray(g)))


def test_check_normal_setpoint_rejects_non_positive_forces():
    with pytest.raises(InputError, match="positive"):
        hp.check_normal_setpoint([5.0, -1.0, 10.0])
    np.testing.assert_array_equal(hp.check_normal_setpoint([5, 5, 10]), [5.0, 5.0, 10.0])


# ---------------------------------------------------------------------------------------------
# Normal-projected Jacobian (5.8)
# ---------------------------------------------------------------------------------------------
def test_normal_jacobian_maps_finger_rates_to_squeezing_rates():
    rng = np.random.default_rng(0)
    N, m = 3, 2
    J = rng.normal(size=(N, 3, m))
    n = rng.normal(size=(N, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    Jn = np.asarray(hp.normal_jacobian(jnp.asarray(J), jnp.asarray(n)))
    assert Jn.shape == (N, N * m)
    qd = rng.normal(size=N * m)
    tip_v = np.stack([J[j] @ qd[j * m:(j + 1) * m] for j in range(N)])
    np.testing.assert_allclose(Jn @ qd, np.sum(-n * tip_v, axis=1), atol=1e-12)  # into object
    # Block-diagonal: finger j's rate does not move finger k's normal.
    for j in range(N):
        for k in range(N):
            if j != k:
                assert np.all(Jn[j, k * m:(k + 1) * m] == 0)


def test_normal_jacobian_rejects_mismatched_shapes():
    with pytest.raises(InputError, match=r"\(N, 3, m\)"):
        hp.normal_jacobian(jnp.zeros((3, 3, 1)), jnp.zeros((2, 3)))


def test_normal_reference_moves_into_the_object():
    dx = np.array([0.001, 0.002, -0.001])
    st = hp.NormalPlannerState(dx=jnp.asarray(dx), nu=jnp.array([0.1, 0, 0]),
                               integral=jnp.zeros(3))
    p, n = _barrett_grasp()
    r, v, a = hp.normal_reference(st, jnp.array([1.0, 2.0, 3.0]), jnp.asarray(p), jnp.asarray(n))
    np.testing.assert_allclose(np.asarray(r), p - dx[:, None] * n)
    np.testing.assert_allclose(np.asarray(v), -np.array([0.1, 0, 0])[:, None] * n)
    np.testing.assert_allclose(np.asarray(a), -np.array([1.0, 2.0, 3.0])[:, None] * n)
    # The squeeze is consistent with the normal Jacobian: J_n qd = nu for a unit tip Jacobian.
    J = np.repeat(np.eye(3)[None], 3, axis=0)  # tip velocity = qd (m = 3)
    Jn = np.asarray(hp.normal_jacobian(jnp.asarray(J), jnp.asarray(n)))
    np.testing.assert_allclose(Jn @ np.asarray(v).reshape(-1), [0.1, 0, 0], atol=1e-15)
