"""Tasks and constraints of 3.2.3 (3.35)-(3.46): values against closed forms, autodiff task
Jacobians against the thesis's hand-derived expressions (3.36), (3.37), (3.39), (3.43), and
finite gradients where the functions are singular."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from armhand_jax.errors import InputError
from armhand_jax.grasp import frictionless_residuals
from armhand_jax.planner import (
    all_pairs,
    collision_cost,
    constraint_cost,
    force_residual_task,
    joint_limit_cost,
    manipulability,
    manipulability_index_sets,
    moment_residual_task,
    simplified_manipulability,
    simplified_manipulability_task,
    symmetric_grasp_task,
    task_jacobian,
)

# ----- an ellipsoid with analytic contact geometry (independent of the library's charts) --------
AX = np.array([0.08, 0.05, 0.04])


def _ell_point(xi):
    u, v = xi[0], xi[1]
    return jnp.array([AX[0] * jnp.cos(u) * jnp.cos(v), AX[1] * jnp.sin(u) * jnp.cos(v),
                      AX[2] * jnp.sin(v)])


def _ell_grad(xi):
    """Unnormalised outward normal (gradient of the implicit function / 2)."""
    return _ell_point(xi) / AX**2


def _ell_derivs(xi):
    """Hand-derived dc/dxi (3, 2) and dn/dxi (3, 2) with n = g / |g|."""
    u, v = float(xi[0]), float(xi[1])
    cu, su, cv, sv = np.cos(u), np.sin(u), np.cos(v), np.sin(v)
    dc = np.array([[-AX[0] * su * cv, -AX[0] * cu * sv],
                   [AX[1] * cu * cv, -AX[1] * su * sv],
                   [0.0, AX[2] * cv]])
    g = np.asarray(_ell_grad(jnp.asarray(xi)))
    dg = dc / AX[:, None] ** 2
    ng = np.linalg.norm(g)
    n = g / ng
    dn = (np.eye(3) - np.outer(n, n)) @ dg / ng
    return dc, n, dn


def _contact_fn(xi):
    c = jax.vmap(_ell_point)(xi)
    g = jax.vmap(_ell_grad)(xi)
    return c, g / jnp.linalg.norm(g, axis=1, keepdims=True)


XI = np.array([[0.3, 0.2], [2.9, -0.4], [-1.2, 0.7], [1.7, -0.1]])
N_EXTRA = 3  # q~ = [3 joints, xi_1, ..., xi_4 (8 values), 2 more]: xi not at the front
XI_INDEX = N_EXTRA + np.arange(8).reshape(4, 2)[:, ::-1]  # stored (v, u): index maps tested too


def _q_tilde():
    q = np.zeros(N_EXTRA + 8 + 2)
    q[XI_INDEX] = XI
    q[:N_EXTRA] = [0.1, -0.2, 0.3]
    return jnp.asarray(q)


def test_frictionless_residuals_match_a_loop_and_vanish_for_opposite_collinear_normals():
    c, n = _contact_fn(jnp.asarray(XI))
    ef, em = frictionless_residuals(c, n)
    f = sum(np.asarray(n[i]) for i in range(4))
    m = sum(np.cross(np.asarray(c[i]), np.asarray(n[i])) for i in range(4))
    np.testing.assert_allclose(float(ef), 0.5 * f @ f, rtol=1e-12)
    np.testing.assert_allclose(float(em), 0.5 * m @ m, rtol=1e-12)
    # two opposite contacts on one line through both points: unit frictionless equilibrium
    c2 = jnp.array([[0.05, 0.01, 0.0], [-0.05, 0.01, 0.0]])
    n2 = jnp.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    ef2, em2 = frictionless_residuals(c2, n2)
    assert float(ef2) == 0.0 and float(em2) < 1e-30


def test_force_residual_jacobian_equals_the_hand_derived_3_36():
    q = _q_tilde()
    sigma, J = task_jacobian(force_residual_task, q, _contact_fn, XI_INDEX)
    c, n = _contact_fn(jnp.asarray(XI))
    f = np.asarray(n).sum(0)
    J_ref = np.zeros(q.shape[0])
    for i in range(4):
        _, _, dn = _ell_derivs(XI[i])
        J_ref[XI_INDEX[i]] += f @ dn  # f^T dn_i/dxi_i, then d xi / d q~ (a selection)
    np.testing.assert_allclose(np.asarray(J[0]), J_ref, atol=1e-12)
    np.testing.assert_allclose(float(sigma[0]), 0.5 * f @ f, rtol=1e-12)
    assert np.all(np.asarray(J[0])[:N_EXTRA] == 0.0)


def test_moment_residual_jacobian_equals_the_hand_derived_3_37():
    q = _q_tilde()
    _, J = task_jacobian(moment_residual_task, q, _contact_fn, XI_INDEX)
    c, n = _contact_fn(jnp.asarray(XI))
    m = np.cross(np.asarray(c), np.asarray(n)).sum(0)
    J_ref = np.zeros(q.shape[0])
    for i in range(4):
        dc, ni, dn = _ell_derivs(XI[i])
        ci = np.asarray(c[i])
        # d(c x n)/dxi = dc/dxi x n + c x dn/dxi, column by column
        dm = np.stack([np.cross(dc[:, k], ni) + np.cross(ci, dn[:, k]) for k in range(2)], 1)
        J_ref[XI_INDEX[i]] += m @ dm
    np.testing.assert_allclose(np.asarray(J[0]), J_ref, atol=1e-12)
    assert np.linalg.norm(J_ref) > 1e-4


def test_symmetric_grasp_task_and_its_jacobian_follow_3_38_and_3_39():
    q = jnp.array([0.0, 0.2, -0.01, 0.06, 0.0])
    idx = np.array([2, 3])
    xi_d = jnp.array([-0.03, 0.0845])
    sigma, J = task_jacobian(symmetric_grasp_task, q, idx, xi_d, 0.0)
    np.testing.assert_allclose(np.asarray(sigma), [0.02, 0.0245], atol=1e-15)
    J_ref = np.zeros((2, 5))
    J_ref[0, 2] = -np.sign(-0.03 - (-0.01))
    J_ref[1, 3] = -np.sign(0.0845 - 0.06)
    np.testing.assert_allclose(np.asarray(J), J_ref)
    # inside the activation threshold the task and its Jacobian vanish
    sigma, J = task_jacobian(symmetric_grasp_task, q, idx, xi_d, jnp.array([0.03, 0.01]))
    np.testing.assert_allclose(np.asarray(sigma), [0.0, 0.0245])
    assert np.all(np.asarray(J)[0] == 0.0) and np.asarray(J)[1, 3] == -1.0


def test_manipulability_of_a_two_link_arm_is_l1_l2_abs_sin_q2_with_a_finite_gradient():
    l1, l2 = 0.3, 0.2

    def J2(q):
        a = jnp.cumsum(q)
        return jnp.array([[-l1 * jnp.sin(a[0]) - l2 * jnp.sin(a[1]), -l2 * jnp.sin(a[1])],
                          [l1 * jnp.cos(a[0]) + l2 * jnp.cos(a[1]), l2 * jnp.cos(a[1])]])

    for q2 in [0.4, -1.1, 2.0]:
        w = manipulability(J2(jnp.array([0.3, q2])))
        np.testing.assert_allclose(float(w), l1 * l2 * abs(np.sin(q2)), rtol=1e-12)
    g = jax.grad(lambda q: manipulability(J2(q)))(jnp.array([0.3, 0.0]))  # singular
    assert bool(jnp.all(jnp.isfinite(g)))


PLANAR_SETS = ((1, 2, 3, 4), (1, 5, 6), (8, 9, 10, 11), (8, 12, 13))  # (3.41), 0-based


def test_simplified_manipulability_matches_3_41_written_out():
    q = jnp.asarray(np.random.default_rng(0).uniform(-1.5, 1.5, 14))
    s = np.sin(np.asarray(q))
    ref = [0.5 * (s[1] ** 2 + s[2] ** 2 + s[3] ** 2 + s[4] ** 2),
           0.5 * (s[1] ** 2 + s[5] ** 2 + s[6] ** 2),
           0.5 * (s[8] ** 2 + s[9] ** 2 + s[10] ** 2 + s[11] ** 2),
           0.5 * (s[8] ** 2 + s[12] ** 2 + s[13] ** 2)]
    np.testing.assert_allclose(np.asarray(simplified_manipulability(q, PLANAR_SETS)), ref,
                               rtol=1e-12)


def test_manipulability_task_jacobian_equals_the_hand_derived_3_43():
    rng = np.random.default_rng(1)
    q = jnp.asarray(np.concatenate([rng.uniform(-1.5, 1.5, 14), np.zeros(8)]))  # q~ with eta
    w_d = jnp.array([1.80, 1.30, 1.80, 1.30])
    w = np.asarray(simplified_manipulability(q, PLANAR_SETS))
    w_bar = jnp.array([0.0, 0.0, 10.0, 0.0])  # finger 3 inside its threshold: inactive
    sigma, J = task_jacobian(simplified_manipulability_task, q, PLANAR_SETS, w_d, w_bar)
    J_ref = np.zeros((4, 22))
    qn = np.asarray(q)
    for i, S in enumerate(PLANAR_SETS):
        if abs(w_d[i] - w[i]) > w_bar[i]:
            for a in S:  # dw_i/dq_a = sin(q_a) cos(q_a)
                J_ref[i, a] = -np.sign(w_d[i] - w[i]) * np.sin(qn[a]) * np.cos(qn[a])
    np.testing.assert_allclose(np.asarray(J), J_ref, atol=1e-12)
    np.testing.assert_allclose(np.asarray(sigma)[[0, 1, 3]], np.abs(w_d - w)[[0, 1, 3]])
    assert float(sigma[2]) == 0.0


def test_manipulability_index_sets_take_the_arm_joints_after_the_first_and_the_finger(two_arm):
    sets = manipulability_index_sets(two_arm)
    assert len(sets) == two_arm.n_fingers
    for S, f in zip(sets, two_arm.fingers, strict=True):
        arm = two_arm.arms[f.arm]
        assert S == tuple(np.asarray(arm.q_index)[1:]) + tuple(np.asarray(f.q_index))


def test_joint_limit_cost_matches_3_44_inside_outside_and_as_printed():
    lo, hi, k, d = -1.6, 1.6, 2.0, 2.2
    q = jnp.array([0.0, 1.7, -1.9, 1.6])
    ref = k * (np.exp(d * 0.1**2) - 1) + k * (np.exp(d * 0.3**2) - 1)
    np.testing.assert_allclose(float(joint_limit_cost(q, lo, hi, k, d)), ref, rtol=1e-12)
    printed = (k * np.exp(d * 0.1**2) - 1) + (k * np.exp(d * 0.3**2) - 1)
    np.testing.assert_allclose(float(joint_limit_cost(q, lo, hi, k, d, printed=True)), printed,
                               rtol=1e-12)
    # continuity at the safety threshold (the printed form jumps by k - 1 there)
    eps = 1e-9
    assert float(joint_limit_cost(jnp.array([hi + eps]), lo, hi, k, d)) < 1e-12
    jump = float(joint_limit_cost(jnp.array([hi + eps]), lo, hi, k, d, printed=True))
    np.testing.assert_allclose(jump, k - 1, rtol=1e-6)
    g = jax.grad(lambda q: joint_limit_cost(q, lo, hi, k, d))(q)
    np.testing.assert_allclose(np.asarray(g), [0.0, 2 * k * d * 0.1 * np.exp(d * 0.01),
                                               -2 * k * d * 0.3 * np.exp(d * 0.09), 0.0],
                               rtol=1e-10)


def test_collision_cost_matches_3_46_and_stays_finite_when_tips_coincide():
    p = jnp.array([[0.0, 0.0, 0.0], [0.03, 0.0, 0.0], [0.0, 0.0, 0.2], [0.0, 0.0, 0.0]])
    d_s, k = 0.05, 1.0
    # pairs within d_s: (0,1) d = 0.03; (1,3) d = 0.03; (0,3) d = 0 (clamped)
    c = float(collision_cost(p[:3], d_s, k))
    np.testing.assert_allclose(c, (0.05 - 0.03) / 0.03**2, rtol=1e-12)
    assert all_pairs(4).shape == (6, 2)
    f = jax.jit(lambda p: collision_cost(p, d_s, k))
    g = jax.grad(f)(p)
    assert bool(jnp.all(jnp.isfinite(g)))
    # gradient vs finite differences away from the clamp
    h = 1e-7
    E = jnp.zeros_like(p[:3]).at[1, 0].set(h)
    fd = (f(p[:3] + E) - f(p[:3] - E)) / (2 * h)
    np.testing.assert_allclose(float(jax.grad(f)(p[:3])[1, 0]), float(fd), rtol=1e-6)
    d = 0.03
    np.testing.assert_allclose(float(fd), -1 / d**2 - 2 * (d_s - d) / d**3, rtol=1e-6)
    assert float(collision_cost(p[:3] * 10, d_s, k)) == 0.0


def test_constraint_cost_is_the_weighted_sum_3_9_and_checks_its_weights():
    np.testing.assert_allclose(float(constraint_cost(jnp.array([1.0, 2.0]), jnp.array([0.5, 3.0]))),
                               6.5)
    with pytest.raises(InputError, match="gamma"):
        constraint_cost(jnp.array([1.0, 2.0]), jnp.array([1.0]))
