"""Tests of the second-order CLIK (5.6) and its redundant form with null-space damping (5.7).

References: small analytic arms built here (a planar 3R arm with a closed-form Jacobian, a
spatial 7R chain), the closed-form response of e'' + K_v e' + K e = 0, the exponential decay of
internal motions of Appendix C, and finite differences.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from armhand_jax.control import clik2
from armhand_jax.errors import InputError
from armhand_jax.spatial import axis_angle_to_quat, mat_to_quat, quat_to_mat

L = jnp.array([0.5, 0.4, 0.3])


def planar_fk(q):
    """Planar 3R arm: (x, y, phi) of the tip."""
    phi = jnp.cumsum(q)
    return jnp.array([jnp.sum(L * jnp.cos(phi)), jnp.sum(L * jnp.sin(phi)), phi[-1]])


def planar_jac(q):
    """Closed-form Jacobian of planar_fk (rows x, y, phi)."""
    phi = jnp.cumsum(q)
    sx = jnp.cumsum((L * jnp.sin(phi))[::-1])[::-1]  # sum_{k >= i} l_k sin(phi_k)
    cx = jnp.cumsum((L * jnp.cos(phi))[::-1])[::-1]
    return jnp.stack([-sx, cx, jnp.ones(3)])


def _msd_response(k, kv, e0, ed0, t):
    """Closed-form solution of e'' + kv e' + k e = 0 (matrix exponential of the 2-state system)."""
    A = np.array([[0.0, 1.0], [-k, -kv]])
    return np.array([(scipy.linalg.expm(A * ti) @ np.array([e0, ed0]))[0] for ti in t])


def _ref_traj(t):
    """Planar reference: a circle for the tip and a sinusoid for phi; (x, v, a) each (3,)."""
    w = 2.0
    c, rho = jnp.array([0.6, 0.3]), 0.1
    p = c + rho * jnp.array([jnp.cos(w * t), jnp.sin(w * t)])
    v = rho * w * jnp.array([-jnp.sin(w * t), jnp.cos(w * t)])
    a = -rho * w * w * jnp.array([jnp.cos(w * t), jnp.sin(w * t)])
    ph, phd, phdd = 0.4 + 0.3 * jnp.sin(t), 0.3 * jnp.cos(t), -0.3 * jnp.sin(t)
    return (jnp.concatenate([p, ph[None]]), jnp.concatenate([v, phd[None]]),
            jnp.concatenate([a, phdd[None]]))


def _planar_run(q0, qd0, K_v, K, k_s, rows, redundant, dt, steps):
    """Integrate the planar CLIK on the task rows ``rows`` (static tuple)."""
    rows = np.asarray(rows)

    def body(st, k):
        t = k * dt
        x_r, v_r, a_r = (z[rows] for z in _ref_traj(t))
        J, J_dot = clik2.jacobian_and_rate(lambda q: planar_jac(q)[rows], st.q, st.qd)
        e_p = x_r - planar_fk(st.q)[rows]
        if redundant:
            qdd = clik2.clik2_redundant_accel(J, J_dot, st.qd, v_r, a_r, e_p, K_v, K, k_s)
            N, _ = clik2.null_projector_and_rate(J, J_dot)
            qd0n = jnp.linalg.norm(N @ st.qd)
        else:
            qdd = clik2.clik2_accel(J, J_dot, st.qd, v_r, a_r, e_p, K_v, K)
            qd0n = jnp.zeros(())
        e_v = v_r - J @ st.qd
        return clik2.clik_integrate(st, qdd, dt), (e_p, e_v, qd0n)

    st0 = clik2.ClikState(q=q0, qd=qd0)
    return jax.lax.scan(body, st0, jnp.arange(steps))


_planar_run_jit = jax.jit(_planar_run, static_argnums=(5, 6, 7, 8))

Q0 = jnp.array([0.3, 0.9, -0.6])


def test_jacobian_rate_by_forward_mode_matches_finite_differences():
    qd = jnp.array([0.4, -1.1, 0.7])
    J, J_dot = clik2.jacobian_and_rate(planar_jac, Q0, qd)
    np.testing.assert_allclose(np.asarray(J), np.asarray(jax.jacfwd(planar_fk)(Q0)), atol=1e-14)
    h = 1e-6
    fd = (planar_jac(Q0 + h * qd) - planar_jac(Q0 - h * qd)) / (2 * h)
    np.testing.assert_allclose(np.asarray(J_dot), np.asarray(fd), atol=1e-8)


def test_square_clik_error_follows_the_second_order_closed_form():
    K_v, K = jnp.array([20.0, 14.0, 10.0]), jnp.array([100.0, 200.0, 60.0])
    dt, steps = 1e-4, 10000
    x_r0, v_r0, _ = _ref_traj(0.0)
    qd0 = jnp.array([0.2, -0.1, 0.3])
    _, (e_p, e_v, _) = _planar_run_jit(Q0, qd0, K_v, K, 0.0, (0, 1, 2), False, dt, steps)
    e0 = np.asarray(x_r0 - planar_fk(Q0))
    ed0 = np.asarray(v_r0 - planar_jac(Q0) @ qd0)
    assert np.min(np.abs(e0)) > 0.05  # a real initial error on every axis
    t = dt * np.arange(steps)
    for i in range(3):
        ref = _msd_response(float(K[i]), float(K_v[i]), e0[i], ed0[i], t[::500])
        np.testing.assert_allclose(np.asarray(e_p[::500, i]), ref, atol=2e-3 * abs(e0[i]))
    # The velocity error is the derivative of the pose error.
    np.testing.assert_allclose(np.asarray(e_v[:, 0]), np.gradient(np.asarray(e_p[:, 0]), dt),
                               atol=5e-3 * abs(ed0[0]) + 1e-3)
    assert np.max(np.abs(np.asarray(e_p[-1]))) < 1e-2 * np.max(np.abs(e0))


def test_redundant_clik_converges_and_damps_internal_motion_as_appendix_c():
    K_v, K, k_s = jnp.array([20.0, 20.0]), jnp.array([100.0, 100.0]), 3.0
    dt, steps = 1e-4, 10000
    qd0 = jnp.array([0.8, -0.5, 0.6])  # with a component in the null space
    _, (e_p, _, qd0n) = _planar_run_jit(Q0, qd0, K_v, K, k_s, (0, 1), True, dt, steps)
    x_r0, v_r0, _ = _ref_traj(0.0)
    e0 = np.asarray(x_r0[:2] - planar_fk(Q0)[:2])
    ed0 = np.asarray(v_r0[:2] - planar_jac(Q0)[:2] @ qd0)
    t = dt * np.arange(steps)
    for i in range(2):
        ref = _msd_response(100.0, 20.0, e0[i], ed0[i], t[::500])
        np.testing.assert_allclose(np.asarray(e_p[::500, i]), ref, atol=2e-3 * abs(e0[i]))
    # |N qd| = |N qd|(0) exp(-k_s t), (C.3); semi-implicit Euler is first order in dt
    # (largest deviation 0.66 % at dt = 0.1 ms, 1.3 % at 0.2 ms).
    qd0n = np.asarray(qd0n)
    assert qd0n[0] > 0.2
    np.testing.assert_allclose(qd0n[::500], qd0n[0] * np.exp(-k_s * t[::500]), rtol=1e-2)
    assert qd0n[-1] < 0.06 * qd0n[0]


def test_without_null_space_damping_internal_motion_is_not_damped():
    # k_s = 0 leaves only beta = -N_dot qd: V_0 = |N qd|^2 / 2 is then constant (C.3 with k_s=0),
    # so the decay above is the k_s term's doing.
    _, (_, _, qd0n) = _planar_run_jit(Q0, jnp.array([0.8, -0.5, 0.6]), jnp.array([20.0, 20.0]),
                                      jnp.array([100.0, 100.0]), 0.0, (0, 1), True, 1e-4, 10000)
    qd0n = np.asarray(qd0n)
    np.testing.assert_allclose(qd0n, qd0n[0], rtol=1e-2)  # Euler drift: 0.61 % at dt = 0.1 ms


# ---------------------------------------------------------------------------------------------
# A spatial redundant 7R chain with quaternion orientation error
# ---------------------------------------------------------------------------------------------
AXES = jnp.array([[0, 0, 1.0], [0, 1, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 1, 0], [1, 0, 0]])
OFFS = jnp.array([[0, 0, 0.3], [0, 0, 0.0], [0.3, 0, 0], [0, 0, 0.0], [0.25, 0, 0],
                  [0, 0, 0.0], [0.1, 0, 0]])


def spatial_fk(q):
    """(p (3,), R (3,3), world axes (7,3), joint origins (7,3)) of a 7R chain."""
    R, p = jnp.eye(3), jnp.zeros(3)
    axes, origins = [], []
    for i in range(7):
        p = p + R @ OFFS[i]
        axes.append(R @ AXES[i])
        origins.append(p)
        R = R @ quat_to_mat(axis_angle_to_quat(AXES[i] * q[i]))
    p = p + R @ jnp.array([0.08, 0.0, 0.0])
    return p, R, jnp.stack(axes), jnp.stack(origins)


def spatial_jac(q):
    """(6, 7) geometric Jacobian [z_i x (p - o_i); z_i] of spatial_fk."""
    p, _, z, o = spatial_fk(q)
    return jnp.concatenate([jnp.cross(z, p - o).T, z.T], axis=0)


def test_spatial_jacobian_is_the_derivative_of_the_forward_kinematics():
    q = jnp.array([0.1, 0.5, -0.3, 0.8, 0.2, -0.4, 0.3])
    Jp = jax.jacfwd(lambda q: spatial_fk(q)[0])(q)
    np.testing.assert_allclose(np.asarray(spatial_jac(q)[:3]), np.asarray(Jp), atol=1e-12)
    qd = jnp.arange(1.0, 8.0) / 7
    h = 1e-6
    R_dot = (spatial_fk(q + h * qd)[1] - spatial_fk(q - h * qd)[1]) / (2 * h)
    W = R_dot @ spatial_fk(q)[1].T  # S(omega)
    omega = np.array([W[2, 1], W[0, 2], W[1, 0]])
    np.testing.assert_allclose(np.asarray(spatial_jac(q)[3:] @ qd), omega, atol=1e-8)


def test_spatial_redundant_clik_reaches_a_pose_with_quaternion_error_and_damps_internal_motion():
    q0 = jnp.array([0.1, 0.5, -0.3, 0.8, 0.2, -0.4, 0.3])
    p0, R0, _, _ = spatial_fk(q0)
    p_r = p0 + jnp.array([0.05, -0.04, 0.03])
    quat_r = mat_to_quat(quat_to_mat(axis_angle_to_quat(jnp.array([0.2, -0.3, 0.25]))) @ R0)
    K_v, K, k_s, dt, steps = 20.0, 100.0, 2.0, 1e-3, 3000
    qd_init = jnp.array([0.3, -0.2, 0.4, 0.1, -0.3, 0.2, 0.5])
    zero6 = jnp.zeros(6)

    def body(st, _):
        J, J_dot = clik2.jacobian_and_rate(spatial_jac, st.q, st.qd)
        p, R, _, _ = spatial_fk(st.q)
        e_p = clik2.pose_error(p_r, quat_r, p, mat_to_quat(R))
        qdd = clik2.clik2_redundant_accel(J, J_dot, st.qd, zero6, zero6, e_p, K_v, K, k_s,
                                          damping=1e-6)
        N, _ = clik2.null_projector_and_rate(J, J_dot, 1e-6)
        return clik2.clik_integrate(st, qdd, dt), (jnp.linalg.norm(e_p), jnp.linalg.norm(N @ st.qd))

    _, (err, n0) = jax.jit(lambda s: jax.lax.scan(body, s, None, length=steps))(
        clik2.ClikState(q=q0, qd=qd_init))
    err, n0 = np.asarray(err), np.asarray(n0)
    # The orientation error obeys e'' + K_v e' + (K / 2) e ~ 0 near the goal (e = sin(th/2) a
    # while e_v = -omega), slowest root -2.9 /s: 1.5e-4 of the initial error after 3 s.
    assert err[0] > 0.1 and err[-1] < 1e-3 * err[0]
    t = dt * np.arange(steps)
    # Internal motion decays at the rate k_s; the discrete (Euler) rate agrees to 0.5 %.
    rate = -np.polyfit(t[100:2000], np.log(n0[100:2000]), 1)[0]
    np.testing.assert_allclose(rate, k_s, rtol=5e-3)


# ---------------------------------------------------------------------------------------------
# Pseudo-inverse derivatives, gradients, input checks
# ---------------------------------------------------------------------------------------------
def test_pinv_and_null_projector_rates_match_finite_differences():
    q = jnp.array([0.1, 0.5, -0.3, 0.8, 0.2, -0.4, 0.3])
    qd = jnp.array([0.3, -0.2, 0.4, 0.1, -0.3, 0.2, 0.5])
    for lam in (0.0, 0.05):
        J, J_dot = clik2.jacobian_and_rate(spatial_jac, q, qd)
        Ji, Ji_dot = clik2.pinv_and_rate(J, J_dot, lam)
        N, N_dot = clik2.null_projector_and_rate(J, J_dot, lam)
        h = 1e-6
        Jp, Jm = spatial_jac(q + h * qd), spatial_jac(q - h * qd)
        fd = (clik2.damped_pinv(Jp, lam) - clik2.damped_pinv(Jm, lam)) / (2 * h)
        np.testing.assert_allclose(np.asarray(Ji_dot), np.asarray(fd), atol=1e-7)
        np.testing.assert_allclose(np.asarray(Ji), np.asarray(clik2.damped_pinv(J, lam)))
        fdN = -(clik2.damped_pinv(Jp, lam) @ Jp - clik2.damped_pinv(Jm, lam) @ Jm) / (2 * h)
        np.testing.assert_allclose(np.asarray(N_dot), np.asarray(fdN), atol=1e-7)
        if lam == 0.0:
            np.testing.assert_allclose(np.asarray(Ji), np.linalg.pinv(np.asarray(J)), atol=1e-10)
            np.testing.assert_allclose(np.asarray(N @ N), np.asarray(N), atol=1e-12)


def test_redundant_clik_gradient_is_finite_at_a_singular_configuration():
    q_sing = jnp.zeros(3)  # stretched planar arm: the (x, y) Jacobian loses rank

    def f(q):
        J, J_dot = clik2.jacobian_and_rate(lambda q: planar_jac(q)[:2], q, jnp.ones(3))
        qdd = clik2.clik2_redundant_accel(J, J_dot, jnp.ones(3), jnp.ones(2), jnp.zeros(2),
                                          jnp.array([0.1, 0.0]), 10.0, 100.0, 1.0, damping=1e-2)
        return jnp.sum(qdd**2)

    g = jax.grad(f)(q_sing)
    assert np.all(np.isfinite(np.asarray(g))) and np.all(np.isfinite(float(f(q_sing))))
    h = 1e-6
    fd = [(f(q_sing.at[i].add(h)) - f(q_sing.at[i].add(-h))) / (2 * h) for i in range(3)]
    np.testing.assert_allclose(np.asarray(g), np.asarray(fd), rtol=1e-4, atol=1e-6)


def test_clik_jacobian_is_block_diagonal():
    Ja, Jf = jnp.ones((6, 7)), 2 * jnp.ones((3, 3))
    Jb = np.asarray(clik2.clik_jacobian(Ja, Jf))
    assert Jb.shape == (9, 10)
    assert np.all(Jb[:6, :7] == 1) and np.all(Jb[6:, 7:] == 2)
    assert np.all(Jb[:6, 7:] == 0) and np.all(Jb[6:, :7] == 0)


def test_clik_rejects_mismatched_shapes_and_non_square_jacobian_in_5_6():
    J = jnp.ones((2, 3))
    with pytest.raises(InputError, match="square"):
        clik2.clik2_accel(J, J, jnp.zeros(3), jnp.zeros(2), jnp.zeros(2), jnp.zeros(2), 1.0, 1.0)
    with pytest.raises(InputError, match=r"e_p must have shape \(2,\)"):
        clik2.clik2_redundant_accel(J, J, jnp.zeros(3), jnp.zeros(2), jnp.zeros(2),
                                    jnp.zeros(3), 1.0, 1.0, 1.0)
    with pytest.raises(InputError, match="m <= n"):
        clik2.clik2_redundant_accel(J.T, J.T, jnp.zeros(2), jnp.zeros(3), jnp.zeros(3),
                                    jnp.zeros(3), 1.0, 1.0, 1.0)
