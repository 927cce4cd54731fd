"""CLIK (3.3)/(3.6), weighted pseudo-inverse (3.2.4), augmented projection (3.7)-(3.8),
constraint term (3.10) and the complete law (3.20), against independent computations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from armhand_jax.errors import InputError
from armhand_jax.planner import (
    augmented_projection,
    clik_reference,
    clik_velocity,
    euler_zyx_gamma,
    null_projector,
    object_pose_error,
    planned_velocity,
    weighted_pinv,
    whole_system_weights,
)


def _rng(seed=0):
    return np.random.default_rng(seed)


def _np_weighted_pinv(J, w):
    """Second formulation: SVD pseudo-inverse of the W^(-1/2)-scaled matrix."""
    s = 1.0 / np.sqrt(w)
    return s[:, None] * np.linalg.pinv(J * s[None, :])


def test_weighted_pinv_matches_svd_of_the_scaled_jacobian_and_is_the_min_w_norm_solution():
    rng = _rng(1)
    J = rng.normal(size=(4, 9))
    w = rng.uniform(0.5, 4.0, size=9)
    Jp = np.asarray(weighted_pinv(jnp.asarray(J), jnp.asarray(w)))
    np.testing.assert_allclose(Jp, _np_weighted_pinv(J, w), atol=1e-12)
    np.testing.assert_allclose(J @ Jp, np.eye(4), atol=1e-12)
    b = rng.normal(size=4)
    x = Jp @ b
    N = np.asarray(null_projector(jnp.asarray(J), jnp.asarray(w)))
    for _ in range(5):
        other = x + N @ rng.normal(size=9)  # another solution of J x = b
        np.testing.assert_allclose(J @ other, b, atol=1e-10)
        assert other @ (w * other) > x @ (w * x)


def test_null_projector_annihilates_the_jacobian_and_is_idempotent():
    rng = _rng(2)
    J = jnp.asarray(rng.normal(size=(3, 7)))
    w = jnp.asarray(rng.uniform(1.0, 4.0, size=7))
    N = null_projector(J, w)
    assert float(jnp.max(jnp.abs(J @ N))) < 1e-12
    assert float(jnp.max(jnp.abs(N @ N - N))) < 1e-12


def test_damped_pinv_has_a_finite_gradient_matching_finite_differences_at_a_singularity():
    # Rank-1 Jacobian (two parallel rows): the undamped inverse does not exist.
    J0 = jnp.array([[1.0, 0.5, 0.0], [2.0, 1.0, 0.0]])
    v = jnp.array([0.3, -0.7])
    f = jax.jit(lambda J: jnp.sum(weighted_pinv(J, jnp.array([4.0, 1.0, 1.0]), 0.05) @ v))
    g = jax.grad(f)(J0)
    assert bool(jnp.all(jnp.isfinite(g)))
    h = 1e-6
    fd = np.zeros((2, 3))
    for i in range(2):
        for j in range(3):
            E = jnp.zeros((2, 3)).at[i, j].set(h)
            fd[i, j] = (f(J0 + E) - f(J0 - E)) / (2 * h)
    np.testing.assert_allclose(np.asarray(g), fd, rtol=1e-6, atol=1e-7)


def test_whole_system_weights_put_four_on_arm_joints_and_one_elsewhere(two_arm):
    w = whole_system_weights(two_arm, n_eta=5)
    assert w.shape == (two_arm.n + 5,)
    arm_idx = np.concatenate([np.asarray(a.q_index) for a in two_arm.arms])
    assert np.all(w[arm_idx] == 4.0)
    assert np.sum(w == 4.0) == len(arm_idx) and np.all(w[two_arm.n :] == 1.0)


# ----- CLIK closed loops -------------------------------------------------------------------------
L = np.array([0.3, 0.25, 0.2])


def _planar_arm(q):
    """3-link arm in the x-z plane (hinges about world y): tip position and rotation."""
    a = jnp.cumsum(q)
    x = jnp.sum(L * jnp.cos(a))
    z = -jnp.sum(L * jnp.sin(a))  # rotation about +y by a sends x-axis to (cos a, 0, -sin a)
    th = a[-1]
    c, s = jnp.cos(th), jnp.sin(th)
    R = jnp.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return jnp.array([x, 0.0, z]), R


def _planar_arm_jacobian(q):
    """(6, 3) geometric Jacobian [v; omega] of the tip, by hand."""
    a = jnp.cumsum(q)
    cols = []
    for i in range(3):
        dx = -jnp.sum(L[i:] * jnp.sin(a[i:]))
        dz = -jnp.sum(L[i:] * jnp.cos(a[i:]))
        cols.append(jnp.array([dx, 0.0, dz, 0.0, 1.0, 0.0]))
    return jnp.stack(cols, axis=1)


def test_planar_arm_jacobian_of_the_test_matches_autodiff_of_its_kinematics():
    q = jnp.array([0.3, -0.4, 0.8])
    Jp = jax.jacfwd(lambda q: _planar_arm(q)[0])(q)
    np.testing.assert_allclose(np.asarray(_planar_arm_jacobian(q)[:3]), np.asarray(Jp), atol=1e-12)


def test_quaternion_clik_converges_along_the_closed_form_of_its_error_dynamics():
    """(3.6) on one extended finger holding the object at its tip (G = I): with the position
    block of the Jacobian full rank in the plane, the angle error obeys
    d(Delta)/dt = -K sin(Delta/2), i.e. tan(Delta/4) = tan(Delta0/4) exp(-K t / 2), and the
    position error decays as exp(-K t)."""
    rows = np.array([0, 2, 4])  # planar twist components x, z, omega_y
    K = 4.0
    q = jnp.array([0.3, 0.9, 0.6])  # target reachable without crossing a singularity
    p0, R0 = _planar_arm(q)
    th0 = float(jnp.sum(q))
    p_d = p0 + jnp.array([0.04, 0.0, -0.03])
    th_d = th0 - 0.6
    c, s = np.cos(th_d), np.sin(th_d)
    R_d = jnp.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    G = jnp.eye(3)

    @jax.jit
    def step(q, dt):
        p, R = _planar_arm(q)
        e = object_pose_error(p_d, R_d, p, R)[rows]
        xc = clik_reference(jnp.zeros(3), e, K)
        return q + dt * clik_velocity(_planar_arm_jacobian(q)[rows], G, xc)

    dt, T = 1e-4, 0.5
    for _ in range(int(T / dt)):
        q = step(q, dt)
    p, R = _planar_arm(q)
    delta = th_d - float(jnp.sum(q))
    delta_ref = 4 * np.arctan(np.tan(-0.6 / 4) * np.exp(-K * T / 2))
    assert abs(delta - delta_ref) < 1e-3 * 0.6
    # position: the orientation loop does not disturb it (decoupled rows of e and J)
    np.testing.assert_allclose(np.asarray(p_d - p), np.asarray(p_d - p0) * np.exp(-K * T),
                               atol=2e-4 * 0.05)


def _rot_zyx(phi):
    psi, th, ph = phi
    Rz = jnp.array([[jnp.cos(psi), -jnp.sin(psi), 0], [jnp.sin(psi), jnp.cos(psi), 0], [0, 0, 1]])
    Ry = jnp.array([[jnp.cos(th), 0, jnp.sin(th)], [0, 1, 0], [-jnp.sin(th), 0, jnp.cos(th)]])
    Rx = jnp.array([[1, 0, 0], [0, jnp.cos(ph), -jnp.sin(ph)], [0, jnp.sin(ph), jnp.cos(ph)]])
    return Rz @ Ry @ Rx


def test_euler_gamma_maps_angle_rates_to_the_angular_velocity_of_the_rotation():
    phi = jnp.array([0.4, -0.7, 1.1])
    phid = jnp.array([0.3, 0.5, -0.2])
    h = 1e-6
    Rdot = (_rot_zyx(phi + h * phid) - _rot_zyx(phi - h * phid)) / (2 * h)
    W = Rdot @ _rot_zyx(phi).T
    omega = np.array([W[2, 1], W[0, 2], W[1, 0]])
    v = euler_zyx_gamma(phi) @ jnp.concatenate([jnp.zeros(3), phid])
    np.testing.assert_allclose(np.asarray(v[3:]), omega, atol=1e-8)


def test_minimal_clik_with_gamma_decays_the_euler_error_exponentially():
    """(3.3): a free body with q = [p; phi] has twist J(q) qdot with J = Gamma(phi); the CLIK
    with Gamma~ then gives x_dot = xdot_d + K e, so e(t) = e0 exp(-K t)."""
    K = 3.0
    x_d = jnp.array([0.1, -0.2, 0.3, 0.5, 0.2, -0.4])
    q = jnp.array([0.0, 0.0, 0.0, 0.1, -0.3, 0.2])

    @jax.jit
    def step(q, dt):
        Gam = euler_zyx_gamma(q[3:])
        xc = clik_reference(jnp.zeros(6), x_d - q, K, Gam)
        return q + dt * clik_velocity(Gam, jnp.eye(6), xc)

    e0 = x_d - q
    dt, T = 1e-3, 0.4
    for _ in range(int(T / dt)):
        q = step(q, dt)
    # explicit Euler: e_k = (1 - K dt)^k e0
    np.testing.assert_allclose(np.asarray(x_d - q), np.asarray(e0) * (1 - K * dt) ** int(T / dt),
                               atol=1e-10)


def test_clik_null_space_velocity_does_not_change_the_object_velocity():
    rng = _rng(3)
    J = jnp.asarray(rng.normal(size=(3, 6)))
    G = jnp.asarray(rng.normal(size=(3, 3)))
    xc = jnp.asarray(rng.normal(size=3))
    sigma = jnp.asarray(rng.normal(size=6))
    w = jnp.asarray(rng.uniform(1, 4, size=6))
    a = clik_velocity(J, G, xc, None, w)
    b = clik_velocity(J, G, xc, sigma, w)
    np.testing.assert_allclose(np.asarray(J @ a), np.asarray(G.T @ xc), atol=1e-12)
    np.testing.assert_allclose(np.asarray(J @ b), np.asarray(G.T @ xc), atol=1e-12)
    assert float(jnp.linalg.norm(b - a)) > 1e-3


def test_clik_rejects_a_grasp_matrix_of_the_wrong_size():
    with pytest.raises(InputError, match="G_tilde"):
        clik_velocity(jnp.zeros((3, 5)), jnp.eye(6), jnp.zeros(3))


# ----- augmented projection and the complete law -------------------------------------------------
def _stack_problem(seed=4):
    rng = _rng(seed)
    n = 8
    J = jnp.asarray(rng.normal(size=(3, n)))
    J1 = jnp.asarray(rng.normal(size=(2, n)))
    J2 = jnp.asarray(rng.normal(size=(4, n)))  # 3 + 2 + 4 > 8: task 2 conflicts with the rest
    G = jnp.asarray(rng.normal(size=(3, 3)) + 3 * np.eye(3))
    xc = jnp.asarray(rng.normal(size=3))
    v1 = jnp.asarray(rng.normal(size=2))
    v2 = jnp.asarray(rng.normal(size=4))
    grad = jnp.asarray(rng.normal(size=n))
    w = jnp.asarray(rng.uniform(1.0, 4.0, size=n))
    return J, J1, J2, G, xc, v1, v2, grad, w


def test_augmented_projectors_equal_the_weighted_projectors_of_the_stacked_jacobians():
    J, J1, J2, _, _, _, _, _, w = _stack_problem()
    proj = augmented_projection(J, [J1, J2], None, w, 0.0, 1e-9)
    Wi = np.diag(1 / np.asarray(w))
    for h, A in enumerate([J, np.vstack([J, J1]), np.vstack([J, J1, J2])]):
        A = np.asarray(A)
        if A.shape[0] < A.shape[1]:
            N_ref = np.eye(8) - Wi @ A.T @ np.linalg.solve(A @ Wi @ A.T, A)
        else:  # 9 rows on 8 joints: nothing left
            N_ref = np.zeros((8, 8))
        np.testing.assert_allclose(np.asarray(proj.projectors[h]), N_ref, atol=1e-9)
    np.testing.assert_allclose(np.asarray(proj.task_pinvs[0]),
                               _np_weighted_pinv(np.asarray(J1), np.asarray(w)), atol=1e-12)


def test_augmented_projection_keeps_the_primary_task_exact_with_two_conflicting_tasks():
    J, J1, J2, G, xc, v1, v2, grad, w = _stack_problem()
    rho = jnp.ones(2)
    out = planned_velocity(J, G, xc, [J1, J2], [v1, v2], rho, grad, 2.0, w, 0.0, 1e-9)
    # primary (object) task exact, whatever the secondary tasks ask
    np.testing.assert_allclose(np.asarray(J @ out.qdot), np.asarray(G.T @ xc), atol=1e-10)
    # task 1 is not disturbed by task 2 nor by the constraint term (priority)
    np.testing.assert_allclose(np.asarray(J1 @ (out.tasks[1] + out.constraint)), 0.0, atol=1e-7)
    np.testing.assert_allclose(np.asarray(J @ (out.tasks.sum(0) + out.constraint)), 0.0,
                               atol=1e-10)
    # and the terms are those of (3.20) computed from their definitions
    Jp = _np_weighted_pinv(np.asarray(J), np.asarray(w))
    np.testing.assert_allclose(np.asarray(out.main), Jp @ np.asarray(G.T @ xc), atol=1e-12)
    np.testing.assert_allclose(np.asarray(out.qdot),
                               np.asarray(out.main + out.tasks.sum(0) + out.constraint), atol=1e-12)
    # the secondary tasks moved something (the test would notice dropped terms)
    assert float(jnp.linalg.norm(out.tasks[0])) > 1e-3


def test_primary_task_stays_exact_under_damped_secondary_projections():
    J, J1, J2, G, xc, v1, v2, grad, w = _stack_problem(5)
    out = planned_velocity(J, G, xc, [J1, J2], [v1, v2], jnp.array([0.3, 0.8]), grad, 2.0, w,
                           0.0, 0.1)
    np.testing.assert_allclose(np.asarray(J @ out.qdot), np.asarray(G.T @ xc), atol=1e-10)


def test_lower_tasks_do_not_leak_into_redundant_higher_tasks_under_a_damped_main_projector():
    """Regression: task 1's row lies in the span of task 2's rows (eps_m and the symmetric grasp
    of the case study), the main projector is damped (not idempotent); the lowest task must
    still leave tasks 1 and 2 undisturbed."""
    rng = _rng(8)
    n = 10
    J = jnp.asarray(rng.normal(size=(4, n)))
    J2 = jnp.zeros((2, n)).at[0, 7].set(1.0).at[1, 8].set(1.0)
    J1 = 0.006 * (J2[0:1] + J2[1:2])
    J3 = jnp.asarray(rng.normal(size=(3, n)))
    w = jnp.asarray(np.r_[np.full(7, 1.0), 100.0, 100.0, 1.0])
    v = [jnp.array([0.3]), jnp.array([0.2, -0.1]), jnp.asarray(rng.normal(size=3)) * 50]
    out = planned_velocity(J, jnp.eye(4), jnp.asarray(rng.normal(size=4)), [J1, J2, J3], v,
                           jnp.ones(3), jnp.zeros(n), 0.0, w, 1e-2, 1e-6)
    assert float(jnp.abs(J1 @ out.tasks[2]).max()) < 1e-9
    assert float(jnp.abs(J2 @ out.tasks[2]).max()) < 1e-7
    assert float(jnp.abs(J1 @ out.tasks[0]).max()) > 1e-4  # task 1 does move its variable


def test_fading_a_task_out_of_the_stack_tends_continuously_to_the_law_without_it():
    J, J1, J2, G, xc, v1, v2, grad, w = _stack_problem(6)
    without = planned_velocity(J, G, xc, [J2], [v2], jnp.ones(1), grad, 2.0, w, 0.0, 1e-6)
    prev = None
    for r in [1e-2, 1e-4, 1e-6, 1e-8]:
        faded = planned_velocity(J, G, xc, [J1, J2], [v1, v2], jnp.array([r, 1.0]), grad, 2.0, w,
                                 0.0, 1e-6)
        err = float(jnp.linalg.norm(faded.qdot - without.qdot))
        if prev is not None:
            assert err <= prev + 1e-12
        prev = err
    assert prev < 1e-6


def test_complete_law_gradient_is_finite_and_matches_finite_differences_at_a_singular_jacobian():
    J, J1, J2, G, xc, v1, v2, grad, w = _stack_problem(7)
    J = J.at[2].set(J[1])  # main Jacobian loses rank

    @jax.jit
    def f(J):
        out = planned_velocity(J, G, xc, [J1], [v1], jnp.ones(1), grad, 1.0, w, 0.05, 1e-3)
        return jnp.sum(out.qdot**2)

    g = jax.grad(f)(J)
    assert bool(jnp.all(jnp.isfinite(g)))
    h = 1e-6
    E = jnp.zeros_like(J).at[1, 2].set(h)
    fd = (f(J + E) - f(J - E)) / (2 * h)
    np.testing.assert_allclose(float(g[1, 2]), float(fd), rtol=1e-5)


def test_task_jacobian_with_wrong_column_count_is_rejected():
    with pytest.raises(InputError, match="task Jacobian 0"):
        augmented_projection(jnp.zeros((2, 5)), [jnp.zeros((1, 4))])
