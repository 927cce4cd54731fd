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
    parallel_force,
    parallel_force_wrench,
    q_matrix,
    theorem1_conditions,
    theorem1_penalty,
    theorem1_penalty_over_rho,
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


# ----- the Controller on the 3D two-arm test system, against MuJoCo C ----------------------------
def _hold_model(n, q0):
    """A planner that holds q~_d = q0 (main task J~ = I, no secondary tasks, no constraints)."""
    from armhand_jax.planner import MainTask, PlannerModel, PlannerParams, supervisor_params

    model = PlannerModel(
        main=lambda q, t: MainTask(J=jnp.eye(n), G=jnp.eye(n), error=q0 - q, xdot_d=jnp.zeros(n)),
        tasks=(), costs=lambda q, p: jnp.zeros(1), weights=np.ones(n))
    params = PlannerParams(K_o=jnp.asarray(5.0), task_gains=(), task_desired=(), task_params=(),
                           cost_params=None, gammas=jnp.ones(1), k_grad=jnp.asarray(1.0),
                           damping=jnp.asarray(0.0), task_damping=jnp.asarray(1e-6),
                           supervisor=supervisor_params(1.0, 0.5, 10.0))
    return model, params


@pytest.fixture(scope="module")
def held(two_arm):
    from armhand_jax.control.base import Obs

    n, N = two_arm.n, two_arm.n_fingers
    rng = np.random.default_rng(5)
    q0 = jnp.asarray(rng.uniform(-0.5, 0.5, n))
    model, pparams = _hold_model(n, q0)
    dirs = rng.normal(size=(N, 3))
    dirs = jnp.asarray(dirs / np.linalg.norm(dirs, axis=1, keepdims=True))
    f_d = np.array([2.0, 1.0, 0.5, 0.2, 1.5])
    ctrl, params = parallel_force(two_arm, model, pparams, np.zeros(0), lambda q: dirs, f_d,
                                  K_P=np.array([300.0, 300, 300, 2, 2, 2]), K_D=3.0, k_F=1.25,
                                  k_I=10.0, arm_kp=20.0, arm_kd=0.5, period=0.001)

    def obs(q, qd, f_n):
        return Obs(q=q, qd=qd, object_pos=jnp.zeros(3), object_quat=jnp.array([1.0, 0, 0, 0]),
                   object_vel=jnp.zeros(6), normal_force=f_n, wrist_wrench=jnp.zeros((2, 6)),
                   t=jnp.zeros(()))

    @jax.jit
    def run(q, qd, f_n):
        o = obs(q, qd, f_n)
        state = ctrl.init(params, obs(q0, jnp.zeros(n), f_n))
        return ctrl.step(params, state, o, jnp.zeros(()))

    return dict(system=two_arm, q0=q0, dirs=dirs, f_d=f_d, run=run, params=params, ctrl=ctrl)


def _mj_reference(system, q, qd, dirs, f_d, f_n, q_d, K_P, K_D, k_F):
    """Independent finger torques from MuJoCo C: site frames, mj_jacSite, mj_rne."""
    import mujoco

    m = system.mj_model
    d = mujoco.MjData(m)

    def frames(qq):
        d.qpos[:] = m.qpos0
        d.qpos[system.qpos_adr] = qq
        d.qvel[:] = 0
        d.qvel[system.dof_adr] = qd
        mujoco.mj_forward(m, d)
        out = []
        for f in system.fingers:
            pa = system.palm_body_ids[f.arm]
            Ra = d.xmat[pa].reshape(3, 3).copy()
            p = Ra.T @ (d.site_xpos[f.tip_site_id] - d.xpos[pa])
            R = Ra.T @ d.site_xmat[f.tip_site_id].reshape(3, 3)
            jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
            mujoco.mj_jacSite(m, d, jp, jr, f.tip_site_id)
            cols = system.dof_adr[np.asarray(f.q_index)]
            J = np.vstack([Ra.T @ jp[:, cols], Ra.T @ jr[:, cols]])
            out.append((p, R, J, Ra))
        return out

    cur, des = frames(np.asarray(q)), frames(np.asarray(q_d))
    tau = np.zeros(system.n)
    for j, f in enumerate(system.fingers):
        p, R, J, Ra = cur[j]
        pd_, Rd, _, _ = des[j]
        qe = np.zeros(4)
        mujoco.mju_mat2Quat(qe, (Rd @ R.T).flatten())
        qe *= np.sign(qe[0]) if qe[0] != 0 else 1.0
        dx = np.concatenate([pd_ - p, qe[1:]])
        xdot = J @ np.asarray(qd)[np.asarray(f.q_index)]
        nvec = np.concatenate([Ra.T @ np.asarray(dirs[j]), np.zeros(3)])
        u = K_P * dx - K_D * xdot + (f_d[j] + k_F * (f_d[j] - f_n[j])) * nvec
        tau[np.asarray(f.q_index)] = J.T @ u
    # gravity at zero velocity
    d.qpos[:] = m.qpos0
    d.qpos[system.qpos_adr] = np.asarray(q)
    d.qvel[:] = 0
    mujoco.mj_forward(m, d)
    g = d.qfrc_bias[system.dof_adr].copy()
    return tau, g


def test_controller_at_the_reference_applies_the_feedforward_forces_and_gravity(held):
    s = held["system"]
    f_n = jnp.asarray(held["f_d"])
    _, cmd, info = held["run"](held["q0"], jnp.zeros(s.n), f_n)
    tau_f, g = _mj_reference(s, held["q0"], np.zeros(s.n), held["dirs"], held["f_d"],
                             held["f_d"], held["q0"], np.array([300.0, 300, 300, 2, 2, 2]), 3.0,
                             1.25)
    arm = np.concatenate([np.asarray(a.q_index) for a in s.arms])
    np.testing.assert_allclose(np.asarray(cmd.tau), tau_f + g, atol=1e-9)
    assert np.abs(tau_f[arm]).max() == 0.0 and np.abs(tau_f).max() > 1e-3
    assert float(jnp.abs(info["finger_pose_error"]).max()) < 1e-12


def test_controller_finger_torques_match_an_independent_mujoco_computation(held):
    s = held["system"]
    rng = np.random.default_rng(9)
    q = held["q0"] + jnp.asarray(rng.normal(scale=0.05, size=s.n))
    qd = jnp.asarray(rng.normal(scale=0.3, size=s.n))
    f_n = jnp.asarray(held["f_d"]) + jnp.asarray(rng.normal(scale=0.3, size=s.n_fingers))
    state, cmd, info = held["run"](q, qd, f_n)
    # the planner moved q_d by one step towards q0 from q0: it stays q0
    np.testing.assert_allclose(np.asarray(info["q_d"]), np.asarray(held["q0"]), atol=1e-12)
    tau_f, g = _mj_reference(s, q, qd, held["dirs"], held["f_d"], np.asarray(f_n), held["q0"],
                             np.array([300.0, 300, 300, 2, 2, 2]), 3.0, 1.25)
    arm = np.concatenate([np.asarray(a.q_index) for a in s.arms])
    fing = np.setdiff1d(np.arange(s.n), arm)
    np.testing.assert_allclose(np.asarray(cmd.tau)[fing], (tau_f + g)[fing], atol=1e-9)
    # arms: joint PD on the planner's reference plus gravity
    pd = 20.0 * (np.asarray(held["q0"]) - np.asarray(q)) + 0.5 * (0 - np.asarray(qd))
    np.testing.assert_allclose(np.asarray(cmd.tau)[arm], (pd + g)[arm], atol=1e-9)
    # the force integral accumulates f_d - f_n over one period
    np.testing.assert_allclose(np.asarray(state.force_integral),
                               1e-3 * (held["f_d"] - np.asarray(f_n)), atol=1e-15)


def test_precomputed_plan_is_played_back_as_the_planners_euler_integration(two_arm):
    """plan_table mode: q_d(t) = q_d(k) + (t - k T) qdot_d(k) from the scanned planner, the
    same samples the planner gives when stepped one by one."""
    from armhand_jax.control.base import Obs
    from armhand_jax.control.parallel_force import precompute_plan
    from armhand_jax.planner import planner_init, planner_step

    n = two_arm.n
    rng = np.random.default_rng(2)
    q0 = jnp.asarray(rng.uniform(-0.5, 0.5, n))
    target = q0 + 0.1
    model, pparams = _hold_model(n, target)
    T = 0.002
    table = precompute_plan(model, pparams, q0, T, 5)
    st = planner_init(model, q0)
    for k in range(5):
        st, out = planner_step(model, pparams, st, k * T, T)
        np.testing.assert_allclose(np.asarray(table.q[k]), np.asarray(out.q), atol=1e-14)
    dirs = jnp.tile(jnp.array([0.0, 0.0, -1.0]), (two_arm.n_fingers, 1))
    ctrl, params = parallel_force(two_arm, model, pparams, np.zeros(0), lambda q: dirs, 1.0,
                                  period=0.0005, plan_table=table, plan_dt=T)
    obs = Obs(q=q0, qd=jnp.zeros(n), object_pos=jnp.zeros(3),
              object_quat=jnp.array([1.0, 0, 0, 0]), object_vel=jnp.zeros(6),
              normal_force=jnp.ones(two_arm.n_fingers), wrist_wrench=jnp.zeros((2, 6)),
              t=jnp.zeros(()))
    step = jax.jit(ctrl.step)
    state = ctrl.init(params, obs)
    for t in [0.0, 0.0015, 0.0045]:
        _, _, info = step(params, state, obs, jnp.asarray(t))
        k = int(np.floor(t / T + 1e-9))
        ref = table.q[k][:n] + (t - k * T) * table.qdot[k][:n]
        np.testing.assert_allclose(np.asarray(info["q_d"]), np.asarray(ref), atol=1e-13)
    assert float(jnp.abs(table.qdot[0]).max()) > 0.1


def test_operational_space_bounds_match_the_kinetic_energy_of_the_finger(two_arm):
    """M_x of (3.22) for finger a_index (3 joints, rows x, y, z): x_dot^T M_x x_dot = q_dot^T B
    q_dot for x_dot = J q_dot, with J from finite differences of the tip position and B from
    mj_mulM; the eigenvalue bounds then bracket the Rayleigh quotients, and k_c bounds the
    finite-difference rate of change of M_x along each unit operational velocity."""
    import mujoco

    from armhand_jax.control.parallel_force import operational_space_bounds

    s, j = two_arm, 0
    m, d = s.mj_model, mujoco.MjData(s.mj_model)
    f = s.fingers[j]
    qi = np.asarray(f.q_index)
    cols = np.asarray(s.dof_adr)[qi]
    rng = np.random.default_rng(4)
    q = rng.uniform(-0.8, 0.8, s.n)

    def tip(qq):
        d.qpos[:] = m.qpos0
        d.qpos[s.qpos_adr] = qq
        mujoco.mj_kinematics(m, d)
        return d.site_xpos[f.tip_site_id].copy()

    h = 1e-6
    J = np.stack([(tip(q + h * e) - tip(q - h * e)) / (2 * h)
                  for e in np.eye(s.n)[qi]], axis=1)  # (3, 3)
    b = operational_space_bounds(s, q[None], j, rows=(0, 1, 2))
    d.qpos[:] = m.qpos0
    d.qpos[s.qpos_adr] = q
    mujoco.mj_forward(m, d)
    for _ in range(5):
        qd = np.zeros(m.nv)
        qd[cols] = rng.normal(size=cols.size)
        Bqd = np.zeros(m.nv)
        mujoco.mj_mulM(m, d, Bqd, qd)
        xd = J @ qd[cols]
        Mx = np.linalg.inv(J @ np.linalg.solve(_finger_B(m, d, cols), J.T))
        np.testing.assert_allclose(xd @ Mx @ xd, qd @ Bqd, rtol=1e-6)
        ray = (qd @ Bqd) / (xd @ xd)
        assert b["lambda_m"] * (1 - 1e-6) <= ray <= b["lambda_M"] * (1 + 1e-6)
    assert b["k_c"] > 0 and np.isfinite(b["k_c"])
    with pytest.raises(InputError):
        operational_space_bounds(s, q[None], 1, rows=(0, 1, 2))  # a_thumb: 2 joints


def _finger_B(m, d, cols):
    import mujoco

    B = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, B)
    return B[np.ix_(cols, cols)]


def test_theorem1_penalty_is_zero_inside_the_proven_set_and_positive_outside():
    assert bool(theorem1_conditions(THESIS_12, BOUNDS).holds_corrected)
    assert float(theorem1_penalty(THESIS_12, BOUNDS)) == 0.0
    weak = THESIS_12._replace(K_P=10.0)  # rho K_P << k_I k: q22 < 0
    assert not bool(theorem1_conditions(weak, BOUNDS).holds_corrected)
    assert float(theorem1_penalty(weak, BOUNDS)) > 0.0
    # inside, but closer to the boundary than delta (q22 / (rho K_P) = 0.077): penalised at
    # delta = 0.1 though Theorem 1 holds, not at the default delta = 0.05
    near = THESIS_12._replace(K_P=1300.0, K_D=5000.0)
    assert bool(theorem1_conditions(near, BOUNDS).holds_corrected)
    assert float(theorem1_penalty(near, BOUNDS, delta=0.1)) > 0.0
    assert float(theorem1_penalty(near, BOUNDS)) == 0.0


def test_descending_theorem1_penalty_brings_weak_gains_into_the_proven_set():
    """Gradient descent on the penalty alone, in log-gain space, from gains that violate
    q22 > 0 and (A.29), ends where Theorem 1's corrected conditions hold."""
    weak = Theorem1Gains(K_P=10.0, K_D=5.0, k_F=1.25, k_I=10.0)
    assert not bool(theorem1_conditions(weak, BOUNDS).holds_corrected)
    pen = jax.jit(lambda lg: theorem1_penalty(
        Theorem1Gains(K_P=jnp.exp(lg[0]), K_D=jnp.exp(lg[1]), k_F=1.25, k_I=10.0), BOUNDS))
    grad = jax.jit(jax.grad(lambda lg: pen(lg)))
    lg = jnp.log(jnp.array([10.0, 5.0]))
    p0 = float(pen(lg))
    for _ in range(3000):
        g = grad(lg)
        assert np.all(np.isfinite(np.asarray(g)))
        lg = lg - 0.05 * g / (jnp.linalg.norm(g) + 1e-12)  # normalized steps
        if float(pen(lg)) == 0.0:
            break
    tuned = Theorem1Gains(K_P=jnp.exp(lg[0]), K_D=jnp.exp(lg[1]), k_F=1.25, k_I=10.0)
    assert float(pen(lg)) == 0.0 < p0
    assert bool(theorem1_conditions(tuned, BOUNDS).holds_corrected)


def test_theorem1_margins_and_penalty_have_finite_gradients_where_q22_is_zero():
    kp0 = float(BOUNDS.k * 10.0 * (1 + BOUNDS.Phi * BOUNDS.k_n) / BOUNDS.rho)  # q22(K_P) = 0
    g = THESIS_12._replace(K_P=kp0)
    np.testing.assert_allclose(float(theorem1_conditions(g, BOUNDS).q22), 0.0, atol=1e-9)
    for f in (lambda kp: theorem1_conditions(g._replace(K_P=kp), BOUNDS).a29_margin,
              lambda kp: theorem1_penalty(g._replace(K_P=kp), BOUNDS)):
        d = jax.grad(f)(kp0)
        assert np.isfinite(float(d))
    # the penalty is continuous across q22 = 0
    pm = float(theorem1_penalty(g._replace(K_P=kp0 * (1 - 1e-6)), BOUNDS))
    pp = float(theorem1_penalty(g._replace(K_P=kp0 * (1 + 1e-6)), BOUNDS))
    assert abs(pm - pp) < 1e-3 * max(1.0, abs(pm))


# a near-singular 3-joint planar finger (rows x, z, theta_y) with the soft rotational rows of
# 3.2 (K_P = 20, K_D = 0.2): the bounds' orders of magnitude of finger 1 at the case study's
# initial grasp (operational_space_bounds)
NEAR_SINGULAR = Theorem1Bounds(lambda_m=7e-4, lambda_M=190.0, k_c=4.6e6, k_n=0.0, Phi=0.01,
                               rho=16.0, k=1000.0)
SOFT_ROTATION = Theorem1Gains(K_P=jnp.array([2e5, 2e5, 20.0]),
                              K_D=jnp.array([150.0, 150.0, 0.2]), k_F=12.5, k_I=10.0)


def _sides_from_margins(g, b, delta):
    """Both sides of the three corrected conditions from :func:`theorem1_conditions`'s margins
    (the left sides written out here): P > 0, Q22 > 0 and (A.29) with q22 floored."""
    kP, kD = float(jnp.min(jnp.asarray(g.K_P))), float(jnp.min(jnp.asarray(g.K_D)))
    rho = float(b.rho)
    lhs = np.array([rho * kD + kP, rho * kP, kD])
    r = theorem1_conditions(g, b, q22_floor=rho * kP * delta / (1 + delta))
    rhs = lhs - np.array([float(r.p_margin), float(r.q22), float(r.a29_margin)])
    return lhs, rhs


def test_theorem1_penalty_is_the_squared_log_violation_and_bounded_by_its_largest():
    """penalty = sum_i max(0, log(1 + delta) + log(rhs_i / lhs_i))^2 <= 3 max(0, log(1 + delta)
    + max_i log(rhs_i / lhs_i))^2, over gains and bounds spanning orders of magnitude."""
    from armhand_jax.control.parallel_force import theorem1_sides

    rng = np.random.default_rng(7)
    cases = [(SOFT_ROTATION, NEAR_SINGULAR), (THESIS_12._replace(K_P=10.0), BOUNDS)]
    for _ in range(40):
        g = Theorem1Gains(K_P=10 ** rng.uniform(0, 6), K_D=10 ** rng.uniform(-1, 4),
                          k_F=10 ** rng.uniform(-1, 2), k_I=10 ** rng.uniform(-1, 2))
        lm = 10 ** rng.uniform(-4, 0)
        b = Theorem1Bounds(lambda_m=lm, lambda_M=lm * 10 ** rng.uniform(0, 5),
                           k_c=10 ** rng.uniform(-2, 6), k_n=rng.uniform(0, 5),
                           Phi=10 ** rng.uniform(-3, -1), rho=10 ** rng.uniform(-2, 2),
                           k=10 ** rng.uniform(2, 4))
        cases.append((g, b))
    for delta in (0.05, 0.2):
        for g, b in cases:
            lhs, rhs = _sides_from_margins(g, b, delta)
            l2, r2 = (np.asarray(x, float) for x in theorem1_sides(g, b, delta))
            np.testing.assert_allclose(l2, lhs, rtol=1e-5)
            np.testing.assert_allclose(r2, rhs, rtol=1e-4)
            v = np.log(rhs / lhs)
            want = np.sum(np.maximum(np.log1p(delta) + v, 0.0) ** 2)
            pen = float(theorem1_penalty(g, b, delta))
            np.testing.assert_allclose(pen, want, rtol=1e-4, atol=1e-6)
            assert pen <= 3 * max(0.0, np.log1p(delta) + v.max()) ** 2 * (1 + 1e-5) + 1e-9
    # the case study's scale: finite and of the order of the squared log-violations (the
    # (A.29) margin itself is about -1e6 N s/m against lambda_m(K_D) = 0.2)
    r = theorem1_conditions(SOFT_ROTATION, NEAR_SINGULAR)
    assert float(r.a29_margin) < -1e5
    lhs, rhs = _sides_from_margins(SOFT_ROTATION, NEAR_SINGULAR, 0.05)
    assert float(theorem1_penalty(SOFT_ROTATION, NEAR_SINGULAR)) <= 3 * (
        np.log1p(0.05) + np.log(rhs / lhs).max()) ** 2 * (1 + 1e-5)


def test_gains_a_factor_ten_short_of_a29_cost_the_squared_log_of_ten():
    """Only (A.29) failing, by K_D a factor 10 below its right side: the penalty is
    (log 1.05 + log 10)^2 whatever the size of the gains (here 2e5 and about 1e3)."""
    from armhand_jax.control.parallel_force import theorem1_sides

    lhs, rhs = theorem1_sides(THESIS_12, BOUNDS)
    g = THESIS_12._replace(K_D=float(rhs[2]) / 10)
    lhs, rhs = (np.asarray(x) for x in theorem1_sides(g, BOUNDS))
    assert np.all(lhs[:2] / rhs[:2] > 1.05)  # P > 0 and Q22 > 0 still hold with margin
    np.testing.assert_allclose(lhs[2] / rhs[2], 0.1, rtol=1e-5)
    np.testing.assert_allclose(float(theorem1_penalty(g, BOUNDS)),
                               (np.log(1.05) + np.log(10.0)) ** 2, rtol=1e-5)


def test_theorem1_penalty_gradient_matches_finite_differences_and_points_into_the_set():
    """Gradient in log-gain coordinates against central differences, at gains outside the set
    on both sides of the q22 floor (Q22 < 0 and Q22 > 0) and at the case study's scale; raising
    K_P, K_D and lowering k_I reduces the penalty."""

    def pen(lg, b):
        return theorem1_penalty(Theorem1Gains(K_P=jnp.exp(lg[0]), K_D=jnp.exp(lg[1]),
                                              k_F=jnp.exp(lg[2]), k_I=jnp.exp(lg[3])), b)

    grad = jax.jit(jax.grad(pen))
    points = [((10.0, 5.0, 1.25, 10.0), BOUNDS),            # q22 < 0: floored
              ((3000.0, 5.0, 1.25, 10.0), BOUNDS),          # q22 > 0, (A.29) fails
              ((2e5, 0.2, 12.5, 10.0), NEAR_SINGULAR._replace(rho=1.0))]
    for x, b in points:
        lg = jnp.log(jnp.asarray(x, jnp.float64 if jax.config.jax_enable_x64 else float))
        g = np.asarray(grad(lg, b))
        assert np.all(np.isfinite(g))
        h = 1e-3
        fd = np.array([(float(pen(lg + h * e, b)) - float(pen(lg - h * e, b))) / (2 * h)
                       for e in np.eye(4)])
        np.testing.assert_allclose(g, fd, rtol=2e-2, atol=1e-3 * np.abs(fd).max())
        assert g[0] <= 0 and g[1] < 0 and g[3] >= 0
    # a zero damping gain (a side at 0) keeps value and gradient finite
    z = jax.grad(lambda kd: theorem1_penalty(THESIS_12._replace(K_D=kd), BOUNDS))(0.0)
    assert np.isfinite(float(z))
    assert np.isfinite(float(theorem1_penalty(THESIS_12._replace(K_D=0.0), BOUNDS)))


def test_theorem1_penalty_over_rho_is_zero_when_some_candidate_rho_works():
    g12 = THESIS_12._replace(k_F=12.5)  # fails at rho = 1, holds at rho = 10 (test above)
    assert float(theorem1_penalty(g12, BOUNDS._replace(rho=1.0))) > 0.0
    rhos = jnp.array([1.0, 10.0])
    assert float(theorem1_penalty_over_rho(g12, BOUNDS, rhos)) == 0.0
    assert float(theorem1_penalty_over_rho(g12, BOUNDS, rhos[:1])) == float(
        theorem1_penalty(g12, BOUNDS._replace(rho=1.0)))
    weak = THESIS_12._replace(K_P=10.0)
    d = jax.grad(lambda kp: theorem1_penalty_over_rho(weak._replace(K_P=kp), BOUNDS,
                                                      jnp.logspace(-1, 2, 13)))(10.0)
    assert np.isfinite(float(d)) and float(d) < 0  # raising K_P reduces the penalty
    with pytest.raises(InputError, match="rhos"):
        theorem1_penalty_over_rho(weak, BOUNDS, jnp.array([-1.0]))
