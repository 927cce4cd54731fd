"""Parallel force/pose law (3.21) and Theorem 1's conditions (A.19)-(A.30)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from armhand_jax.control.parallel_force import (
    Theorem1Bounds,
    Theorem1Gains,
    finger_torques,
    lyapunov_matrix,
    parallel_force_wrench,
    q_matrix,
    theorem1_conditions,
    theorem1_rho_scan,
)
from armhand_jax.errors import InputError


def test_wrench_of_3_21_is_the_sum_of_its_terms_with_matrix_or_diagonal_gains():
    dx = jnp.array([0.01, -0.02, 0.03])
    xd = jnp.array([0.1, 0.0, -0.2])
    n = jnp.array([0.0, 1.0, 0.0])
    u = parallel_force_wrench(dx, xd, n, 2.0, 1.5, 0.3, jnp.array([100.0, 200.0, 5.0]),
                              jnp.diag(jnp.array([3.0, 4.0, 0.5])), 12.5, 10.0)
    ref = np.array([100 * 0.01 - 3 * 0.1, 200 * -0.02 + 2.0 + 12.5 * 0.5 + 10 * 0.3,
                    5 * 0.03 + 0.5 * 0.2])
    np.testing.assert_allclose(np.asarray(u), ref, rtol=1e-12)
    J = jnp.array([[1.0, 0.5], [0.0, 2.0], [0.3, 0.0]])
    np.testing.assert_allclose(np.asarray(finger_torques(J, u, jnp.array([0.1, -0.1]))),
                               np.asarray(J).T @ ref + [0.1, -0.1], rtol=1e-12)
    with pytest.raises(InputError):
        parallel_force_wrench(dx, xd[:2], n, 2.0, 1.5, 0.0, 1.0, 1.0, 1.0, 1.0)


# A planar "finger" (rigid body, x tangential, z normal, theta) pressing an elastic pad on a flat
# object face at z = 0: the object pushes back with k * penetration + c * penetration rate.
M_DIAG = np.array([0.05, 0.05, 2e-4])
K_PAD, C_PAD = 1000.0, 20.0
GAINS = dict(K_P=jnp.array([500.0, 500.0, 2.0]), K_D=jnp.array([20.0, 20.0, 0.08]), k_F=1.25,
             k_I=50.0)


def _closed_loop(x_d, f_d, T=2.0, dt=1e-4):
    n = jnp.array([0.0, 1.0, 0.0])

    def step(carry, _):
        x, v, integ = carry
        pen = jnp.maximum(x[1], 0.0)
        f_n = K_PAD * pen + C_PAD * v[1] * (pen > 0)
        u = parallel_force_wrench(x_d - x, v, n, f_d, f_n, integ, **GAINS)
        a = (u - f_n * n) / M_DIAG
        v = v + dt * a
        x = x + dt * v
        return (x, v, integ + dt * (f_d - f_n)), f_n

    init = (jnp.array([0.0, -0.001, 0.05]), jnp.zeros(3), jnp.zeros(()))
    (x, v, integ), f = jax.lax.scan(step, init, None, length=int(T / dt))
    return x, v, f


def test_closed_loop_reaches_the_equilibrium_of_a2_force_on_target_tangent_pose_on_target():
    """Appendix A.2: with the integral action f_n -> f_d and the tangential pose -> x_d even
    when x_d's normal component does not match f_d / k (here 1 mm against 2 mm)."""
    x_d = jnp.array([0.01, 0.001, 0.0])
    x, v, f = jax.jit(_closed_loop)(x_d, 2.0)
    assert abs(float(f[-1]) - 2.0) < 1e-3
    np.testing.assert_allclose(float(x[1]), 2.0 / K_PAD, atol=2e-6)  # normal: set by the force
    np.testing.assert_allclose(np.asarray(x)[[0, 2]], [0.01, 0.0], atol=1e-6)
    assert float(jnp.linalg.norm(v)) < 1e-4


def _random_M(rng, d, lo, hi):
    Q = np.linalg.qr(rng.normal(size=(d, d)))[0]
    return Q @ np.diag(rng.uniform(lo, hi, d)) @ Q.T


def _unit_n(rng, d):
    n = np.zeros(d)
    v = rng.normal(size=3)
    n[:3] = v / np.linalg.norm(v)
    return n


BOUNDS = Theorem1Bounds(lambda_m=0.01, lambda_M=0.05, k_c=0.1, k_n=2.0, Phi=0.1, rho=10.0,
                        k=1000.0)
THESIS_12 = Theorem1Gains(K_P=2e5, K_D=150.0, k_F=1.25, k_I=10.0)  # fingers 3, 4 of 3.2.4


def test_gains_that_satisfy_theorem1_give_a_positive_lyapunov_matrix_and_q():
    res = theorem1_conditions(THESIS_12, BOUNDS)
    assert bool(res.a20) and bool(res.a29) and bool(res.q22_positive) and bool(res.holds)
    assert bool(res.p_sufficient) and bool(res.holds_corrected)
    assert float(jnp.linalg.eigvalsh(q_matrix(THESIS_12, BOUNDS))[0]) > 0
    rng = np.random.default_rng(0)
    for _ in range(20):
        M = _random_M(rng, 6, 0.01, 0.05)
        P = lyapunov_matrix(jnp.asarray(M), 2e5, 150.0, 10.0, 1000.0, 10.0,
                            jnp.asarray(_unit_n(rng, 6)))
        assert float(jnp.linalg.eigvalsh(P)[0]) > 0


def test_gains_that_violate_a29_are_flagged_and_q_is_indefinite():
    weak = THESIS_12._replace(K_D=1.0)
    res = theorem1_conditions(weak, BOUNDS)
    assert not bool(res.a29) and not bool(res.holds)
    assert float(res.a29_margin) < 0
    assert float(jnp.linalg.eigvalsh(q_matrix(weak, BOUNDS))[0]) < 0
    # and the thesis's gains for fingers 1, 2 (k_F = 12.5) fail at rho = 1 but pass at rho = 10
    g12 = THESIS_12._replace(k_F=12.5)
    assert not bool(theorem1_conditions(g12, BOUNDS._replace(rho=1.0)).holds)
    assert bool(theorem1_conditions(g12, BOUNDS).holds)


def test_a20_as_printed_is_not_sufficient_for_a_positive_lyapunov_matrix():
    """rho^2 m = 1, k_I k / rho = 1.5: (A.20) asks rho K_D + K_P > 2, but P > 0 needs > 2.5."""
    g = Theorem1Gains(K_P=1.6, K_D=0.6, k_F=0.0, k_I=1.5)
    b = Theorem1Bounds(lambda_m=1.0, lambda_M=1.0, k_c=0.0, k_n=0.0, Phi=1.0, rho=1.0, k=1.0)
    res = theorem1_conditions(g, b)
    assert bool(res.a20) and not bool(res.p_sufficient)
    n = jnp.array([0.0, 0.0, 1.0])
    P = lyapunov_matrix(jnp.eye(3), 1.6, 0.6, 1.5, 1.0, 1.0, n)
    assert float(jnp.linalg.eigvalsh(P)[0]) < 0
    # raising K_P past the corrected bound makes P positive definite
    g2 = g._replace(K_P=1.95)
    assert bool(theorem1_conditions(g2, b).p_sufficient)
    P2 = lyapunov_matrix(jnp.eye(3), 1.95, 0.6, 1.5, 1.0, 1.0, n)
    assert float(jnp.linalg.eigvalsh(P2)[0]) > 0


def test_corrected_p_condition_implies_a_positive_lyapunov_matrix_for_random_inertias():
    rng = np.random.default_rng(3)
    checked = 0
    for _ in range(200):
        lm = rng.uniform(0.1, 1.0)
        lM = lm * rng.uniform(1.0, 5.0)
        g = Theorem1Gains(K_P=rng.uniform(0.1, 5), K_D=rng.uniform(0.1, 5), k_F=0.0,
                          k_I=rng.uniform(0.1, 2))
        b = Theorem1Bounds(lambda_m=lm, lambda_M=lM, k_c=0.0, k_n=0.0, Phi=1.0,
                           rho=rng.uniform(0.2, 2), k=rng.uniform(0.5, 2))
        if not bool(theorem1_conditions(g, b).p_sufficient):
            continue
        checked += 1
        M = _random_M(rng, 3, lm, lM)
        P = lyapunov_matrix(jnp.asarray(M), g.K_P, g.K_D, g.k_I, b.k, b.rho,
                            jnp.asarray(_unit_n(rng, 3)))
        assert float(jnp.linalg.eigvalsh(P)[0]) > 0
    assert checked > 20


def test_a29_can_hold_with_a_negative_q22_and_is_then_not_enough():
    g = Theorem1Gains(K_P=10.0, K_D=150.0, k_F=1.25, k_I=10.0)  # rho K_P << k_I k
    res = theorem1_conditions(g, BOUNDS)
    assert bool(res.a29) and not bool(res.q22_positive) and not bool(res.holds)
    assert float(jnp.linalg.eigvalsh(q_matrix(g, BOUNDS))[0]) < 0


def test_rho_scan_finds_the_rho_values_for_which_the_conditions_hold():
    g12 = THESIS_12._replace(k_F=12.5)
    rhos = jnp.array([0.1, 1.0, 10.0, 1e4])
    res = theorem1_rho_scan(g12, BOUNDS, rhos)
    for i, r in enumerate(np.asarray(rhos)):
        one = theorem1_conditions(g12, BOUNDS._replace(rho=float(r)))
        assert bool(res.holds[i]) == bool(one.holds)
        np.testing.assert_allclose(float(res.a29_margin[i]), float(one.a29_margin))
    np.testing.assert_array_equal(np.asarray(res.holds), [False, False, True, False])


def test_theorem1_margins_are_differentiable_in_the_gains():
    f = lambda kd: theorem1_conditions(THESIS_12._replace(K_D=kd), BOUNDS).a29_margin
    np.testing.assert_allclose(float(jax.grad(f)(150.0)), 1.0)
