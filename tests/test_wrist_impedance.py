"""Tests of the chapter 5 wrist impedance filter (5.2), its axis selection, the contact-force
estimates (5.4)-(5.5) and the planned fifth-order trajectory.

References: closed-form step responses of a mass-spring-damper, scipy's ODE solver for the
nonlinear rotational spring, numpy's pseudo-inverse, finite differences.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate

from armhand_jax.control import wrist_impedance as wi
from armhand_jax.errors import InputError
from armhand_jax.spatial import axis_angle_to_quat, mat_to_quat, quat_angle, quat_to_mat, skew

GAINS = wi.ImpedanceGains(
    M_d=jnp.array([2.0, 3.0, 1.5, 0.05, 0.06, 0.04]),
    K_d=jnp.array([40.0, 20.0, 60.0, 0.3, 0.5, 0.2]),
    K_p=jnp.array([400.0, 800.0, 300.0]),
    K_o=jnp.array([2.0, 3.0, 1.5]),
)
R0 = np.asarray(quat_to_mat(axis_angle_to_quat(jnp.array([0.3, -0.4, 0.5]))))
TARGET = wi.WristTarget(p=jnp.array([0.4, -0.1, 0.6]), quat=mat_to_quat(jnp.asarray(R0)),
                        v=jnp.zeros(6), vdot=jnp.zeros(6))


def _run(gains, target, h, dt, steps):
    def body(ref, _):
        ref, vdot = wi.impedance_step(gains, target, ref, h, dt)
        return ref, (ref.p, ref.quat)

    return jax.lax.scan(body, wi.reference_from_target(target), None, length=steps)


_run_jit = jax.jit(_run, static_argnums=(3, 4))


def _msd_step(m, d, k, F, t):
    """Closed-form response x(t) of m x'' + d x' + k x = F from rest."""
    wn = np.sqrt(k / m)
    z = d / (2 * np.sqrt(k * m))
    if z < 1 - 1e-9:
        wd = wn * np.sqrt(1 - z * z)
        return F / k * (1 - np.exp(-z * wn * t) * (np.cos(wd * t) + z / np.sqrt(1 - z * z)
                                                    * np.sin(wd * t)))
    if z > 1 + 1e-9:
        r1, r2 = wn * (-z + np.sqrt(z * z - 1)), wn * (-z - np.sqrt(z * z - 1))
        return F / k * (1 + (r2 * np.exp(r1 * t) - r1 * np.exp(r2 * t)) / (r1 - r2))
    return F / k * (1 - (1 + wn * t) * np.exp(-wn * t))


def test_filter_step_force_response_matches_the_mass_spring_damper_closed_form():
    # The stiffness acts in the wrist frame R0, mass and damping are isotropic (M_d, K_d are
    # diagonal in the base frame): along wrist axis 0 the response is under-damped, along 1
    # over-damped, along 2 critically damped (d = 2 sqrt(k m)).
    d = 2 * np.sqrt(400.0 * 2.0)
    gains = GAINS._replace(M_d=jnp.array([2.0, 2, 2, 0.05, 0.05, 0.05]),
                           K_d=jnp.array([d, d, d, 0.3, 0.3, 0.3]),
                           K_p=jnp.array([1600.0, 200.0, 400.0]))
    dt, steps = 1e-4, 20000
    t = dt * np.arange(1, steps + 1)
    F = 12.0
    for i in range(3):
        push = F * R0[:, i]  # the environment pushes the held object along wrist axis i
        h = jnp.concatenate([-jnp.asarray(push), jnp.zeros(3)])  # what the object exerts on it
        _, (p, quat) = _run_jit(gains, TARGET, h, dt, steps)
        e = (np.asarray(p) - np.asarray(TARGET.p)) @ R0  # displacement in wrist axes
        ref = _msd_step(float(gains.M_d[i]), float(gains.K_d[i]), float(gains.K_p[i]), F, t)
        np.testing.assert_allclose(e[:, i], ref, atol=2e-3 * F / float(gains.K_p[i]))
        others = np.delete(e, i, axis=1)
        assert np.max(np.abs(others)) < 1e-12
        # Compliance: the steady displacement is K^-1 F along the push; orientation unchanged.
        np.testing.assert_allclose(e[-1, i], F / float(gains.K_p[i]), rtol=1e-3)
        np.testing.assert_allclose(np.asarray(quat[-1]), np.asarray(TARGET.quat), atol=1e-12)


def test_filter_step_torque_response_follows_the_rotational_spring_ode():
    # About wrist z (a principal axis of K_o): M th'' + D th' + k sin(th) = tau (K'_o exact).
    a = R0[:, 2]
    tau = 0.9  # N m, a large rotation (0.6 rad), so sin(th) differs from th
    h = jnp.concatenate([jnp.zeros(3), -tau * jnp.asarray(a)])
    dt, steps = 1e-4, 30000
    gains = GAINS._replace(M_d=GAINS.M_d.at[3:].set(0.04), K_d=GAINS.K_d.at[3:].set(0.2))
    _, (p, quat) = _run_jit(gains, TARGET, h, dt, steps)
    quat = np.asarray(quat)
    # rotation angle of the reference relative to the target about a (world frame)
    rel = [np.asarray(quat_to_mat(jnp.asarray(q))) @ R0.T for q in quat[::300]]
    th = np.array([np.arctan2(a @ np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0],
                                            r[1, 0] - r[0, 1]]) / 2, (np.trace(r) - 1) / 2)
                   for r in rel])
    m, d, k = 0.04, 0.2, float(GAINS.K_o[2])
    t = dt * np.arange(1, steps + 1)[::300]
    sol = scipy.integrate.solve_ivp(lambda _, y: [y[1], (tau - d * y[1] - k * np.sin(y[0])) / m],
                                    (0, t[-1]), [0.0, 0.0], t_eval=t, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(th, sol.y[0], atol=5e-3 * np.arcsin(tau / k))
    np.testing.assert_allclose(th[-1], np.arcsin(tau / k), rtol=2e-3)
    assert np.max(np.abs(np.asarray(p) - np.asarray(TARGET.p))) < 1e-12


def test_filter_tracks_the_planned_trajectory_exactly_without_interaction():
    p1 = TARGET.p + jnp.array([0.3, 0.0, -0.5])
    q1 = mat_to_quat(quat_to_mat(axis_angle_to_quat(jnp.array([0.0, 0.0, 0.4]))) @ R0)
    dt, steps = 2e-3, 1500

    def body(ref, k):
        tg = wi.quintic_pose(k * dt, 0.5, 2.0, TARGET.p, TARGET.quat, p1, q1)
        ref, _ = wi.impedance_step(GAINS, tg, ref, jnp.zeros(6), dt)
        tg1 = wi.quintic_pose((k + 1) * dt, 0.5, 2.0, TARGET.p, TARGET.quat, p1, q1)
        return ref, (jnp.linalg.norm(ref.p - tg1.p), jnp.linalg.norm(ref.quat - tg1.quat))

    _, (ep, eq) = jax.jit(lambda: jax.lax.scan(body, wi.reference_from_target(TARGET),
                                               jnp.arange(steps)))()
    # Without interaction the reference equals the plan up to the integration error.
    assert float(jnp.max(ep)) < 2e-4 and float(jnp.max(eq)) < 2e-4


def test_masked_axes_stay_stiff_along_base_y():
    mask = jnp.array([1.0, 0, 1, 1, 0, 1])  # the 5.2 experiment: no compliance along/about y
    push = jnp.array([5.0, 7.0, -3.0, 0.1, 0.2, -0.1])
    h = wi.interaction_wrench(h_a=jnp.zeros(6) + push, h_comp=jnp.zeros(6), mask=mask)
    np.testing.assert_array_equal(np.asarray(h), -np.asarray(push) * np.asarray(mask))
    target = TARGET._replace(quat=jnp.array([1.0, 0, 0, 0]))
    # A force along x and y: only x complies.
    hf = wi.interaction_wrench(jnp.array([5.0, 7.0, 0, 0, 0, 0]), jnp.zeros(6), mask)
    _, (p, quat) = _run_jit(GAINS, target, hf, 1e-3, 3000)
    assert abs(float(p[-1, 1] - target.p[1])) < 1e-12  # y untouched
    # h_a - h_comp = +5 x: the environment pushes the object along +x, the wrist yields +x.
    np.testing.assert_allclose(float(p[-1, 0] - target.p[0]), 5.0 / 400.0, rtol=1e-3)
    # A moment about x and y: the reference turns about x only.
    hm = wi.interaction_wrench(jnp.array([0, 0, 0, 0.1, 0.2, 0.0]), jnp.zeros(6), mask)
    _, (p, quat) = _run_jit(GAINS, target, hm, 1e-3, 3000)
    assert abs(float(quat[-1, 1])) > 1e-2 and np.max(np.abs(np.asarray(quat[:, 2:]))) < 1e-12
    # In a rotated frame: the frame's y component is removed, the rest kept.
    hr = wi.select_axes(push, mask, jnp.asarray(R0))
    local = np.concatenate([R0.T @ np.asarray(hr[:3]), R0.T @ np.asarray(hr[3:])])
    expect = np.concatenate([R0.T @ np.asarray(push[:3]), R0.T @ np.asarray(push[3:])]) * mask
    np.testing.assert_allclose(local, expect, atol=1e-12)
    with pytest.raises(InputError, match=r"\(6,\)"):
        wi.select_axes(push, jnp.ones(3))


def test_steady_displacement_gradient_matches_the_analytic_compliance():
    F = 12.0
    h = jnp.concatenate([-F * jnp.asarray(R0[:, 0]), jnp.zeros(3)])

    def final_disp(k):
        g = GAINS._replace(K_p=GAINS.K_p.at[0].set(k))
        ref, _ = _run(g, TARGET, h, 1e-3, 3000)
        return jnp.dot(ref.p - TARGET.p, jnp.asarray(R0[:, 0]))

    k = 400.0
    np.testing.assert_allclose(float(final_disp(k)), F / k, rtol=1e-4)
    np.testing.assert_allclose(float(jax.grad(final_disp)(k)), -F / k**2, rtol=1e-3)


def test_filter_gradient_is_finite_at_zero_pose_error():
    ref0 = wi.reference_from_target(TARGET)

    def f(p):
        return jnp.sum(wi.impedance_acceleration(GAINS, TARGET, ref0._replace(p=p),
                                                 jnp.zeros(6)) ** 2)

    g = jax.grad(f)(TARGET.p)
    assert np.all(np.isfinite(np.asarray(g)))
    gq = jax.grad(lambda q: jnp.sum(wi.impedance_acceleration(
        GAINS, TARGET, ref0._replace(quat=q), jnp.ones(6))))(TARGET.quat)
    assert np.all(np.isfinite(np.asarray(gq)))


def test_shift_wrench_moves_the_moment_point():
    h = jnp.array([1.0, 2.0, 3.0, 0.1, 0.2, 0.3])
    a, b = jnp.array([0.1, 0.0, 0.2]), jnp.array([-0.3, 0.4, 0.0])
    out = np.asarray(wi.shift_wrench(h, a, b))
    # moment about b of the force applied at a plus the free moment
    np.testing.assert_allclose(out[3:], np.asarray(h[3:]) + np.cross(a - b, h[:3]))
    np.testing.assert_allclose(np.asarray(wi.shift_wrench(jnp.asarray(out), b, a)),
                               np.asarray(h), atol=1e-15)


# ---------------------------------------------------------------------------------------------
# Contact-force estimates (5.4)-(5.5)
# ---------------------------------------------------------------------------------------------
def _grasp():
    r = np.array([[0.04, 0.025, 0.0], [0.04, -0.025, 0.0], [-0.04, 0.0, 0.01]])
    n = r / np.linalg.norm(r, axis=1, keepdims=True)
    return r, n


def _G(r):
    return np.concatenate([np.vstack([np.eye(3), np.asarray(skew(jnp.asarray(ri)))])
                           for ri in r], axis=1)


def test_static_contact_force_estimate_carries_the_object_weight_with_least_norm():
    r, n = _grasp()
    m_o = 0.8
    g_o = np.array([0.0, 0.0, m_o * 9.81, 0.0, 0.0, 0.0])  # (2.65): left-hand side, +m g e_z
    f = np.asarray(wi.contact_force_estimate(jnp.asarray(r), jnp.asarray(n), jnp.asarray(g_o)))
    np.testing.assert_allclose(_G(r) @ f.reshape(-1), g_o, atol=1e-9)
    np.testing.assert_allclose(f.reshape(-1), np.linalg.pinv(_G(r)) @ g_o, atol=1e-9)
    h = np.asarray(wi.contact_wrenches(jnp.asarray(f)))
    assert h.shape == (3, 6) and np.all(h[:, 3:] == 0)


def test_dynamic_contact_force_estimate_carries_the_object_dynamics():
    from armhand_jax.dynamics import object_dynamics

    r, n = _grasp()
    R = np.asarray(quat_to_mat(axis_angle_to_quat(jnp.array([0.2, 0.1, -0.3]))))
    v = jnp.array([0.1, -0.2, 0.05, 0.5, -1.0, 0.8])
    vdot = jnp.array([0.3, 0.1, -0.2, 2.0, 0.5, -1.0])
    B, c, g = object_dynamics(jnp.array(0.8), jnp.array([2e-3, 3e-3, 4e-3]), jnp.asarray(R), v)
    w = B @ vdot + c + g
    # independent Newton-Euler of the object: m (a - g), I w' + w x I w
    I_w = R @ np.diag([2e-3, 3e-3, 4e-3]) @ R.T
    w_np = np.concatenate([0.8 * (np.asarray(vdot[:3]) - np.array([0, 0, -9.81])),
                           I_w @ np.asarray(vdot[3:]) + np.cross(v[3:], I_w @ np.asarray(v[3:]))])
    np.testing.assert_allclose(np.asarray(w), w_np, atol=1e-12)
    f = np.asarray(wi.contact_force_estimate(jnp.asarray(r), jnp.asarray(n), w))
    np.testing.assert_allclose(_G(r) @ f.reshape(-1), w_np, atol=1e-8)


# ---------------------------------------------------------------------------------------------
# Fifth-order trajectory
# ---------------------------------------------------------------------------------------------
def test_quintic_pose_is_rest_to_rest_and_its_rates_are_derivatives():
    p0, p1 = jnp.array([0.4, -0.1, 0.6]), jnp.array([0.7, -0.1, 0.1])
    q0 = TARGET.quat
    q1 = mat_to_quat(quat_to_mat(axis_angle_to_quat(jnp.array([0.2, 0.0, 0.5]))) @ R0)
    f = lambda t: wi.quintic_pose(t, 1.0, 4.0, p0, q0, p1, q1)
    a, b = f(0.5), f(6.0)
    np.testing.assert_allclose(np.asarray(a.p), np.asarray(p0))
    np.testing.assert_allclose(np.asarray(b.p), np.asarray(p1), atol=1e-15)
    np.testing.assert_allclose(np.abs(np.dot(np.asarray(b.quat), np.asarray(q1))), 1.0, atol=1e-12)
    for s in (a, b, f(1.0), f(5.0)):
        assert np.max(np.abs(np.asarray(s.v))) < 1e-12
        assert np.max(np.abs(np.asarray(s.vdot))) < 1e-9
    h = 1e-5
    for t in (1.7, 3.0, 4.4):
        sp, sm, s0 = f(t + h), f(t - h), f(t)
        np.testing.assert_allclose(np.asarray(s0.v[:3]), np.asarray(sp.p - sm.p) / (2 * h),
                                   atol=1e-8)
        Rd = (quat_to_mat(sp.quat) - quat_to_mat(sm.quat)) / (2 * h)
        W = np.asarray(Rd @ quat_to_mat(s0.quat).T)
        np.testing.assert_allclose(np.asarray(s0.v[3:]), [W[2, 1], W[0, 2], W[1, 0]], atol=1e-7)
        np.testing.assert_allclose(np.asarray(s0.vdot), np.asarray(sp.v - sm.v) / (2 * h),
                                   atol=1e-6)


# ---------------------------------------------------------------------------------------------
# h_comp against MuJoCo: inverse dynamics of the floating hand, and the wrist F/T sensor
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def seven_arm():
    from worlds import SEVEN_ARM_SPEC, SEVEN_ARM_XML

    from armhand_jax import System

    xml = SEVEN_ARM_XML.replace(
        "</mujoco>", '<sensor><force name="wrist_f" site="palm_site"/>'
        '<torque name="wrist_t" site="palm_site"/></sensor></mujoco>')
    return System.from_mjcf(xml, SEVEN_ARM_SPEC)


_static_comp = jax.jit(lambda s, q, p, f: wi.wrist_compensation(s, "arm", q, p, f))


def _palm_and_tips(system, q):
    import mujoco

    m = system.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(system.qpos(jnp.asarray(q)))
    mujoco.mj_kinematics(m, d)
    b = system.arms[0].palm_body_id
    return d.xpos[b].copy(), d.xquat[b].copy(), d.xmat[b].reshape(3, 3).copy(), \
        d.site_xpos[system.tip_site_ids].copy()


def test_dynamic_h_comp_equals_mujoco_inverse_dynamics_of_the_floating_hand(seven_arm):
    import mujoco
    from worlds import FLOATING_HAND_XML

    system = seven_arm
    rng = np.random.default_rng(7)
    n = system.n
    q = rng.uniform(-0.8, 0.8, n)
    qd, qdd = rng.normal(size=n), rng.normal(size=n) * 3
    v_a = rng.normal(size=6) * np.array([0.3, 0.3, 0.3, 1.0, 1.0, 1.0])
    a_a = rng.normal(size=6) * np.array([2.0, 2, 2, 5, 5, 5])
    f_c = rng.normal(size=(3, 3)) * 4.0
    p_a, quat_a, R_a, tips = _palm_and_tips(system, q)
    ours = np.asarray(jax.jit(wi.wrist_compensation, static_argnums=1)(
        system, "arm", jnp.asarray(q), jnp.asarray(tips), jnp.asarray(f_c), jnp.asarray(qd),
        jnp.asarray(qdd), jnp.asarray(v_a), jnp.asarray(a_a)))
    ours_static = np.asarray(_static_comp(system, jnp.asarray(q), jnp.asarray(tips),
                                          jnp.asarray(f_c)))

    mf = mujoco.MjModel.from_xml_string(FLOATING_HAND_XML)
    df = mujoco.MjData(mf)

    def floating_wrench(vel, acc, qd_f, qdd_f):
        df.qpos[:3], df.qpos[3:7] = p_a, quat_a
        df.qvel[:] = 0
        df.qacc[:] = 0
        df.qvel[:3], df.qvel[3:6] = vel[:3], R_a.T @ vel[3:]
        df.qacc[:3], df.qacc[3:6] = acc[:3], R_a.T @ acc[3:]
        for f in system.fingers:
            for j, name in zip(f.q_index, f.joints, strict=True):
                jid = mujoco.mj_name2id(mf, mujoco.mjtObj.mjOBJ_JOINT, name)
                df.qpos[mf.jnt_qposadr[jid]] = q[j]
                df.qvel[mf.jnt_dofadr[jid]] = qd_f[j]
                df.qacc[mf.jnt_dofadr[jid]] = qdd_f[j]
        mujoco.mj_inverse(mf, df)
        Q = df.qfrc_inverse.copy()
        for f, fc in zip(system.fingers, f_c, strict=True):  # contact forces through J_c^T
            sid = mujoco.mj_name2id(mf, mujoco.mjtObj.mjOBJ_SITE, f.tip)
            jp = np.zeros((3, mf.nv))
            mujoco.mj_jacSite(mf, df, jp, None, sid)
            Q += jp.T @ fc
        return -np.concatenate([Q[:3], R_a @ Q[3:6]])  # the hand's wrench on the arm

    ref = floating_wrench(v_a, a_a, qd, qdd)
    np.testing.assert_allclose(ours, ref, atol=1e-9)
    ref_static = floating_wrench(np.zeros(6), np.zeros(6), np.zeros(n), np.zeros(n))
    np.testing.assert_allclose(ours_static, ref_static, atol=1e-9)
    assert np.linalg.norm(ref - ref_static) > 0.1  # the dynamic terms matter here
    with pytest.raises(InputError, match="dynamic h_comp"):
        wi.wrist_compensation(system, "arm", jnp.asarray(q), jnp.asarray(tips),
                              jnp.asarray(f_c), qd=jnp.asarray(qd))


def test_static_h_comp_predicts_the_wrist_sensor_reading_through_the_sim_sensors(seven_arm):
    import mujoco

    from armhand_jax.sim import sensors

    system = seven_arm
    m = system.mj_model
    d = mujoco.MjData(m)
    rng = np.random.default_rng(11)
    q = rng.uniform(-0.8, 0.8, system.n)
    d.qpos[:] = np.asarray(system.qpos(jnp.asarray(q)))
    mujoco.mj_forward(m, d)
    tips = d.site_xpos[system.tip_site_ids].copy()
    f_c = rng.normal(size=(3, 3)) * 4.0  # forces of the fingers on an object
    # The object pushes back on the fingertips: -f_c at the tip points.
    for f, fc, p in zip(system.fingers, f_c, tips, strict=True):
        b = f.tip_body_id
        d.xfrc_applied[b, :3] = -fc
        d.xfrc_applied[b, 3:] = np.cross(p - d.xipos[b], -fc)
    # Hold the arm and hand still (qacc = 0): cancel bias and applied forces in joint space.
    qfrc_x = np.zeros(m.nv)
    for f, fc, p in zip(system.fingers, f_c, tips, strict=True):
        jp = np.zeros((3, m.nv))
        mujoco.mj_jac(m, d, jp, None, p, f.tip_body_id)
        qfrc_x += jp.T @ -fc
    hand_arm = np.r_[system.dof_adr, m.jnt_dofadr[system.fingers[2].pad_joint_id]]
    d.qfrc_applied[hand_arm] = (d.qfrc_bias - qfrc_x)[hand_arm]
    mujoco.mj_forward(m, d)
    assert np.max(np.abs(d.qacc[hand_arm])) < 1e-9
    sm = sensors.sensor_model(system, noise=sensors.Noise(enabled=False))
    obs = sensors.truth(sm, sensors.raw_from_mujoco(sm, m, d), 0.0)
    h_a = -np.asarray(obs.wrist_wrench[0])  # the sensor reads the arm's wrench on the hand
    h_comp = np.asarray(_static_comp(system, jnp.asarray(q), jnp.asarray(tips),
                                     jnp.asarray(f_c)))
    np.testing.assert_allclose(h_comp, h_a, atol=1e-8)
    # and the filter input vanishes: nothing but the modelled hand and contacts acts
    np.testing.assert_allclose(np.asarray(wi.interaction_wrench(jnp.asarray(h_a),
                                                                jnp.asarray(h_comp))), 0,
                               atol=1e-8)


# ---------------------------------------------------------------------------------------------
# The multi-rate controller closed around CPU MuJoCo (seven-joint arm, three-finger hand)
# ---------------------------------------------------------------------------------------------
Q_SEVEN = np.array([0.1, 0.6, -0.2, -1.3, 0.3, 0.8, 0.2,      # arm
                    0.3, 0.4, 0.3, 0.1, 0.4, 0.3, 0.2, 0.5])  # middle, index, thumb
PUSH = np.array([10.0, 8.0, 0.0, 0.0, 0.0, 0.0])  # on the palm, world frame, from T_PUSH
T_PUSH, T_END = 0.3, 1.6


@pytest.fixture(scope="module")
def closed_loop(seven_arm):
    """Run the controller on the plant (= its nominal model) in MuJoCo C, noise off; the
    hand's planner gains are made negligible (nothing to grasp), the palm is pushed."""
    import mujoco

    from armhand_jax.sim import sensors

    system = seven_arm
    ctrl, params = wi.wrist_impedance_controller(
        system, arm="arm", object_mass=0.0, force_feedforward=False,
        gains={"hand": {"C_f": 1e-12, "C_I": 1e-12},
               "joint": {"kp_finger": 0.5, "kd_finger": 0.005}})  # light test fingers
    m = system.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(system.qpos(jnp.asarray(Q_SEVEN)))
    mujoco.mj_forward(m, d)
    sm = sensors.sensor_model(system, noise=sensors.Noise(enabled=False))
    truth = jax.jit(lambda raw, t: sensors.truth(sm, raw, t))
    init = jax.jit(ctrl.init)
    step = jax.jit(ctrl.step)
    obs = truth(sensors.raw_from_mujoco(sm, m, d), 0.0)
    state = init(params, obs)
    palm = system.arms[0].palm_body_id
    p0 = d.xpos[palm].copy()
    log = {"t": [], "p_r": [], "p_d": [], "p_a": [], "hand_dx": [], "tick_hand": []}
    dt = ctrl.period
    assert dt == pytest.approx(float(m.opt.timestep))
    for k in range(int(round(T_END / dt))):
        t = k * dt
        obs = truth(sensors.raw_from_mujoco(sm, m, d), t)
        state, cmd, info = step(params, state, obs, t)
        d.qfrc_applied[:] = 0
        d.qfrc_applied[system.dof_adr] = np.asarray(cmd.tau)
        d.xfrc_applied[palm] = PUSH if t >= T_PUSH else 0.0
        mujoco.mj_step(m, d)
        log["t"].append(t)
        log["p_r"].append(np.asarray(info["arm"]["p_r"]))
        log["p_d"].append(np.asarray(info["arm"]["p_d"]))
        log["p_a"].append(d.xpos[palm].copy())
        log["hand_dx"].append(np.asarray(state.held["hand"].dx))
        log["tick_hand"].append(float(np.abs(np.asarray(info["hand"]["force_error"])).sum()))
    out = {k: np.asarray(v) for k, v in log.items()}
    out["p0"] = p0
    return out


def test_controller_holds_the_wrist_without_interaction(closed_loop):
    lg = closed_loop
    before = lg["t"] < T_PUSH
    # The sensor's reading is what h_comp predicts: the reference stays on the plan ...
    assert np.max(np.abs(lg["p_r"][before] - lg["p_d"][before])) < 2e-4
    # ... and the wrist on its initial pose (joint tracking of the CLIK references).
    assert np.max(np.abs(lg["p_a"][before] - lg["p0"])) < 1e-3


def test_controller_complies_along_x_and_stays_stiff_along_masked_y(closed_loop):
    lg = closed_loop
    dp_r = lg["p_r"][-1] - lg["p_d"][-1]
    K = 500.0  # default translational stiffness
    np.testing.assert_allclose(dp_r[0], PUSH[0] / K, rtol=0.05)  # K^-1 F along the push
    assert dp_r[1] == 0.0  # the y component never enters the filter
    moved = lg["p_a"][-1] - lg["p0"]
    np.testing.assert_allclose(moved[0], PUSH[0] / K, rtol=0.15)
    assert abs(moved[1]) < 0.15 * PUSH[1] / K  # y only yields to the joint tracking error


def test_hand_stage_runs_at_100_hz_inside_the_500_hz_controller(closed_loop):
    # The hand info is produced only on the hand's ticks (every 5th arm period), zero between.
    nz = closed_loop["tick_hand"] > 0
    ticks = np.flatnonzero(nz)
    assert ticks.size > 10 and np.all(ticks % 5 == 0)
    assert np.all(nz[::5])


def test_controller_is_registered_and_rejects_unknown_options(seven_arm):
    from armhand_jax import control
    from armhand_jax.errors import ConfigError

    with pytest.raises(ConfigError, match="unknown option; valid options: 'mask'"):
        control.make("wrist_impedance", seven_arm, None, {"maks": [1, 0, 1, 1, 0, 1]})
    with pytest.raises(ConfigError, match="positive"):
        control.make("wrist_impedance", seven_arm, None, {"gains": {"clik": {"k_s": -1.0}}})
    ctrl, params = control.make("wrist_impedance", seven_arm, None, {"arm_period": 0.002})
    assert ctrl.period == 0.002 and set(params) == {"hand", "arm", "joint"}
    # gains are softplus of the raw parameters: the defaults come back
    from armhand_jax.control.base import positive

    np.testing.assert_allclose(np.asarray(positive(params["arm"].impedance.K_p)), 500.0)


@pytest.mark.slow  # 45 s on 2 cores
def test_wam_grasp_is_held_at_the_set_points_through_the_world_motors():
    # The chapter 5 world: coupled fingers (meta couplings), motors (actuation matrix), pads;
    # the plant is its own nominal model here, noise off, 0.4 s of the grasp phase.
    import mujoco

    from armhand_jax import worlds
    from armhand_jax.sim import sensors

    w = worlds.build({"name": "wam", "object": "handle_box"}, {"timestep": 0.001})
    system = w.system
    ctrl, params = wi.wrist_impedance_controller(system, w)
    m = system.mj_model
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = w.qpos0, w.qvel0
    mujoco.mj_forward(m, d)
    sm = sensors.sensor_model(system, noise=sensors.Noise(enabled=False))
    truth = jax.jit(lambda raw, t: sensors.truth(sm, raw, t))
    step = jax.jit(ctrl.step)
    state = jax.jit(ctrl.init)(params, truth(sensors.raw_from_mujoco(sm, m, d), 0.0))
    palm, ob = system.arms[0].palm_body_id, system.object_body_id

    def obj_in_palm():
        return d.xmat[palm].reshape(3, 3).T @ (d.xpos[ob] - d.xpos[palm])

    rel0 = obj_in_palm()
    n_sub = int(round(ctrl.period / m.opt.timestep))
    for k in range(200):
        state, cmd, info = step(params, state, truth(sensors.raw_from_mujoco(sm, m, d),
                                                     k * ctrl.period), k * ctrl.period)
        assert np.all(np.asarray(cmd.tau) == 0)  # commands go through the motors
        if k == 0:  # the planned object pose is the measured one at init
            assert np.linalg.norm(np.asarray(info["object_position_error"])) < 1e-6
            assert float(info["object_orientation_error"]) < 1e-5
            assert np.linalg.norm(np.asarray(info["arm"]["object_slip"])) < 1e-9
            assert float(info["arm"]["object_slip_angle"]) < 1e-5
        d.ctrl[:] = np.asarray(cmd.ctrl)
        for _ in range(n_sub):
            mujoco.mj_step(m, d)
    f_n = np.asarray(truth(sensors.raw_from_mujoco(sm, m, d), 0.0).normal_force)
    np.testing.assert_allclose(f_n, [5.0, 5.0, 10.0], atol=0.4)
    assert np.linalg.norm(obj_in_palm() - rel0) < 1e-3
    # the slip the tuning loss reads is MuJoCo's object-in-palm displacement (measured one
    # period before the last steps)
    np.testing.assert_allclose(np.asarray(info["arm"]["object_slip"]), obj_in_palm() - rel0,
                               atol=5e-5)
    # the info the tuning loss reads (armhand_jax.tune.task): the set points of the symmetric
    # grasp balance already (f_nd = f_desired), the object stays on its plan (5.9)
    np.testing.assert_allclose(np.asarray(info["f_nd"]), [5.0, 5.0, 10.0], rtol=1e-6)
    assert np.linalg.norm(np.asarray(info["object_position_error"])) < 1e-3
    assert float(info["object_orientation_error"]) < 5e-3
    np.testing.assert_allclose(np.asarray(info["p_od"]) - np.asarray(
        info["object_position_error"]), d.xpos[ob], atol=2e-4)  # p_o measured one period ago
    # the distal joints follow their proximal ones at the world's ratio (underactuation)
    q = d.qpos[system.qpos_adr]
    np.testing.assert_allclose(q[[8, 10, 12]], q[[7, 9, 11]] / 3.0, atol=2e-3)


def test_quat_angle_is_the_rotation_angle_for_either_sign_and_finite_in_gradient_at_identity():
    w = jnp.asarray([0.3, -0.4, 1.2])  # |w| = 1.3 rad
    q = axis_angle_to_quat(w)
    np.testing.assert_allclose(float(quat_angle(q)), 1.3, rtol=1e-6)
    np.testing.assert_allclose(float(quat_angle(-q)), 1.3, rtol=1e-6)
    g = jax.grad(lambda a: quat_angle(axis_angle_to_quat(a * w)))(0.0)
    assert np.isfinite(float(g))
