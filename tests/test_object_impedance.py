"""Chapter 4 controller (4.1)-(4.9): object impedance, internal forces, grasp cost and virtual
forces, direct force control with dynamic compensation. References: MuJoCo C (a free rigid
body), closed forms, scipy rotations, central finite differences, small analytic arms."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from armhand_jax import InputError, grasp, surfaces
from armhand_jax.control import object_impedance as oi

RNG = np.random.default_rng(4)


def _rot(axis, angle):
    return Rotation.from_rotvec(np.asarray(axis, float) / np.linalg.norm(axis) * angle).as_matrix()


def _spd(n, rng, lo=0.5, hi=3.0):
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return Q @ np.diag(rng.uniform(lo, hi, n)) @ Q.T


def _skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


# --------------------------------------------------------------------------------------------
# h_Delta, orientation error
# --------------------------------------------------------------------------------------------


def test_orientation_error_is_the_quaternion_of_the_mutual_rotation_in_world_frame():
    for _ in range(5):
        R_o = Rotation.random(random_state=RNG).as_matrix()
        axis, th = RNG.normal(size=3), RNG.uniform(0.1, 3.0)
        R_od = _rot(axis, th) @ R_o  # world-frame rotation error of angle th about axis
        eta, eps = oi.orientation_error(jnp.array(R_o), jnp.array(R_od))
        a = axis / np.linalg.norm(axis)
        np.testing.assert_allclose(eta, np.cos(th / 2), atol=1e-12)
        np.testing.assert_allclose(eps, np.sin(th / 2) * a, atol=1e-12)
        # object-frame vector part from scipy's quaternion of R_o^T R_od (x, y, z, w)
        qs = Rotation.from_matrix(R_o.T @ R_od).as_quat()
        qs = qs * np.sign(qs[3])
        np.testing.assert_allclose(R_o.T @ np.asarray(eps), qs[:3], atol=1e-12)


def _h_delta_as_printed(p_o, R_o, p_od, R_od, K_p, K_o):
    """Independent numpy/scipy transcription of h_Delta in (4.1)."""
    dp = p_od - p_o
    q = Rotation.from_matrix(R_o.T @ R_od).as_quat()
    q = q * np.sign(q[3])
    eta, eps = q[3], R_o @ q[:3]
    Kp1 = 0.5 * R_od @ K_p @ R_od.T + 0.5 * R_o @ K_p @ R_o.T
    Kpo = 0.5 * _skew(dp) @ R_od @ K_p @ R_od.T
    Ko1 = 2 * (eta * np.eye(3) - _skew(eps)) @ R_o @ K_o @ R_o.T
    return np.concatenate([Kp1 @ dp, Kpo @ dp + Ko1 @ eps])


def test_elastic_wrench_matches_a_transcription_of_the_printed_stiffness_blocks():
    f = jax.jit(oi.elastic_wrench)
    for _ in range(5):
        R_o = Rotation.random(random_state=RNG).as_matrix()
        R_od = Rotation.random(random_state=RNG).as_matrix()
        p_o, p_od = RNG.normal(size=3), RNG.normal(size=3)
        K_p, K_o = _spd(3, RNG, 100, 3000), _spd(3, RNG, 1, 20)
        h = f(*(jnp.array(x) for x in (p_o, R_o, p_od, R_od, K_p, K_o)))
        np.testing.assert_allclose(h, _h_delta_as_printed(p_o, R_o, p_od, R_od, K_p, K_o),
                                   rtol=1e-11, atol=1e-9)


def test_elastic_moment_is_ko_sin_theta_about_the_error_axis_for_isotropic_ko():
    k_o = 12.0
    for th in (1e-3, 0.3, 1.2, 2.9):
        R_o = Rotation.random(random_state=RNG).as_matrix()
        axis = RNG.normal(size=3)
        R_od = _rot(axis, th) @ R_o
        p = jnp.zeros(3)
        h = oi.elastic_wrench(p, jnp.array(R_o), p, jnp.array(R_od), jnp.eye(3) * 3e3,
                              jnp.eye(3) * k_o)
        np.testing.assert_allclose(h[:3], 0.0, atol=1e-12)
        np.testing.assert_allclose(h[3:], k_o * np.sin(th) * axis / np.linalg.norm(axis),
                                   atol=1e-11)


def test_elastic_moment_is_the_world_frame_stiffness_for_small_rotation_errors():
    R_o = Rotation.random(random_state=RNG).as_matrix()
    K_o = _spd(3, RNG, 2, 20)
    direction = RNG.normal(size=3)
    rel = []
    for size in (1e-3, 1e-4):
        delta = direction * size / np.linalg.norm(direction)
        R_od = Rotation.from_rotvec(delta).as_matrix() @ R_o
        p = jnp.zeros(3)
        h = oi.elastic_wrench(p, jnp.array(R_o), p, jnp.array(R_od), jnp.eye(3), jnp.array(K_o))
        lin = R_o @ K_o @ R_o.T @ delta
        rel.append(np.linalg.norm(np.asarray(h[3:]) - lin) / np.linalg.norm(lin))
    # first-order agreement: the relative error is O(|delta|) and shrinks with it
    assert rel[0] < 5e-3 and rel[1] < 5e-4 and rel[1] < 0.2 * rel[0]


def test_elastic_force_is_the_rotated_stiffness_when_orientations_agree():
    R_o = Rotation.random(random_state=RNG).as_matrix()
    K_p = _spd(3, RNG, 100, 3000)
    dp = RNG.normal(size=3) * 0.01
    h = oi.elastic_wrench(jnp.zeros(3), jnp.array(R_o), jnp.array(dp), jnp.array(R_o),
                          jnp.array(K_p), jnp.eye(3))
    Kw = R_o @ K_p @ R_o.T
    np.testing.assert_allclose(h[:3], Kw @ dp, rtol=1e-12)
    np.testing.assert_allclose(h[3:], 0.5 * np.cross(dp, Kw @ dp), rtol=1e-10, atol=1e-14)


def test_elastic_wrench_gradient_is_finite_at_zero_error():
    R = jnp.array(Rotation.random(random_state=RNG).as_matrix())

    def f(x):
        return jnp.sum(oi.elastic_wrench(x[:3], R, jnp.zeros(3), R, jnp.eye(3), jnp.eye(3)) ** 2)

    g = jax.grad(f)(jnp.zeros(3))
    assert np.all(np.isfinite(g))
    gR = jax.grad(lambda Rd: jnp.sum(oi.elastic_wrench(jnp.zeros(3), R, jnp.zeros(3), Rd,
                                                       jnp.eye(3), jnp.eye(3))))(R)
    assert np.all(np.isfinite(gR)) and np.any(gR != 0)


# --------------------------------------------------------------------------------------------
# (4.1) -> (4.2) on a free rigid body simulated by MuJoCo C
# --------------------------------------------------------------------------------------------

_BODY_XML = """
<mujoco>
  <option gravity="0 0 -9.81"/>
  <worldbody>
    <body name="obj">
      <freejoint/>
      <inertial pos="0 0 0" quat="0.9 0.2 -0.3 0.25" mass="0.95" diaginertia="0.021 0.034 0.047"/>
    </body>
  </worldbody>
</mujoco>
"""


def _ellipsoid_point(u, v, abc=(0.07, 0.05, 0.03)):
    a, b, c = abc
    r = np.array([a * np.cos(u) * np.cos(v), b * np.sin(u) * np.cos(v), c * np.sin(v)])
    n = np.array([np.cos(u) * np.cos(v) / a, np.sin(u) * np.cos(v) / b, np.sin(v) / c])
    return r, n / np.linalg.norm(n)


def test_external_forces_impose_the_impedance_dynamics_4_2_on_a_free_body():
    m = mujoco.MjModel.from_xml_string(_BODY_XML)
    d = mujoco.MjData(m)
    mass = float(m.body_mass[1])
    Ri = Rotation.from_quat(np.roll(m.body_iquat[1], -1)).as_matrix()
    I_body = Ri @ np.diag(m.body_inertia[1]) @ Ri.T
    for trial in range(4):
        rng = np.random.default_rng(10 + trial)
        R_o = Rotation.random(random_state=rng).as_matrix()
        p_o, w_b = rng.normal(size=3) * 0.1, rng.normal(size=3)
        v_lin = rng.normal(size=3) * 0.2
        d.qpos[:3], d.qpos[3:7] = p_o, np.roll(Rotation.from_matrix(R_o).as_quat(), 1)
        d.qvel[:3], d.qvel[3:6] = v_lin, w_b
        w = R_o @ w_b
        v_o = np.concatenate([v_lin, w])
        # nominal (here: exact) object model of (2.65), world frame
        M_w = R_o @ I_body @ R_o.T
        B_o = np.block([[mass * np.eye(3), np.zeros((3, 3))], [np.zeros((3, 3)), M_w]])
        c_o = np.concatenate([np.zeros(3), np.cross(w, M_w @ w)])
        g_o = np.array([0, 0, mass * 9.81, 0, 0, 0])
        # desired motion and gains
        p_od, R_od = p_o + rng.normal(size=3) * 0.02, _rot(rng.normal(size=3), 0.4) @ R_o
        v_od, vdot_od = rng.normal(size=6), rng.normal(size=6)
        K_v, K_p, K_o = _spd(6, rng, 4, 120), _spd(3, rng, 100, 3000), _spd(3, rng, 2, 12)
        # four contacts on an ellipsoid fixed to the object
        pts = [_ellipsoid_point(u, v) for u, v in rng.uniform(-1.5, 1.5, size=(4, 2)) * 2]
        r = np.array([R_o @ p for p, _ in pts])
        normals = np.array([R_o @ n for _, n in pts])
        obj = oi.ObjectTerms(*(jnp.array(x) for x in (p_o, R_o, v_o, B_o, c_o, g_o)))
        tgt = oi.ObjectTarget(*(jnp.array(x) for x in (p_od, R_od, v_od, vdot_od)))
        out = oi.desired_contact_forces(obj, tgt, jnp.array(r), jnp.array(normals),
                                        jnp.array(K_v), jnp.array(K_p), jnp.array(K_o), 10.0,
                                        damping=0.0)
        G, h_delta = np.asarray(out["G"]), np.asarray(out["h_delta"])
        f_cEd, f_cId = np.asarray(out["f_cEd"]), np.asarray(out["f_cId"])
        np.testing.assert_allclose(
            h_delta, _h_delta_as_printed(p_o, R_o, p_od, R_od, K_p, K_o), rtol=1e-10, atol=1e-9)
        h_e = rng.normal(size=6) * [1, 1, 1, 0.1, 0.1, 0.1]
        for df in (np.zeros(12), rng.normal(size=12)):
            f_applied = f_cEd - df + f_cId
            d.xfrc_applied[1] = G @ f_applied - h_e  # wrench at the CoG, world frame, (2.65)
            mujoco.mj_forward(m, d)
            vdot_o = np.concatenate([d.qacc[:3], R_o @ d.qacc[3:6]])
            lhs = B_o @ (vdot_od - vdot_o) + K_v @ (v_od - v_o) + h_delta
            np.testing.assert_allclose(lhs, h_e + G @ df, atol=1e-9)


# --------------------------------------------------------------------------------------------
# internal forces (4.2.1)
# --------------------------------------------------------------------------------------------


def test_internal_forces_exert_no_net_wrench_and_project_the_inward_normals():
    pts = [_ellipsoid_point(u, v) for u, v in RNG.uniform(-3, 3, size=(4, 2))]
    r = jnp.array([p for p, _ in pts])
    n = jnp.array([q for _, q in pts])
    G = grasp.grasp_matrix(r, n, "hard_finger")
    f = np.asarray(oi.internal_forces(G, n, 10.0, damping=0.0))
    np.testing.assert_allclose(G @ f, 0.0, atol=1e-12)
    # -f_o n - f lies in range(G^T) (orthogonal to the null space): f is the internal force
    # closest to pushing with f_o along every inward normal
    resid = -10.0 * np.asarray(n).reshape(-1) - f
    coef = np.linalg.lstsq(np.asarray(G).T, resid, rcond=None)[0]
    np.testing.assert_allclose(np.asarray(G).T @ coef, resid, atol=1e-10)


def test_internal_forces_squeeze_along_the_normals_at_frictionless_equilibrium():
    a, b = 0.07, 0.028
    us = np.array([0.0, np.pi / 2, np.pi, 3 * np.pi / 2]) + 0.0
    r = np.stack([a * np.cos(us), np.zeros(4), b * np.sin(us)], axis=1)
    n = np.stack([b * np.cos(us), np.zeros(4), a * np.sin(us)], axis=1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    G = grasp.grasp_matrix(jnp.array(r), jnp.array(n), "hard_finger")
    f = oi.internal_forces(G, jnp.array(n), 10.0, damping=0.0)
    np.testing.assert_allclose(f, -10.0 * n.reshape(-1), atol=1e-12)


# --------------------------------------------------------------------------------------------
# grasp cost (4.8) and virtual forces (4.3)-(4.4)
# --------------------------------------------------------------------------------------------

A_ELL, B_ELL = 0.07, 0.028
CHARTS = {
    "planar_ellipse": surfaces.PlanarEllipse(jnp.array([A_ELL, B_ELL])),
    "ellipsoid": surfaces.Ellipsoid(jnp.array([0.07, 0.05, 0.03])),
    "sphere": surfaces.Sphere(jnp.array(0.05)),
}


def _chart_xi(chart, rng):
    if chart.dim == 1:
        return rng.uniform(-0.5, 0.5, size=(4, 1)) + np.arange(4)[:, None] * 1.6
    return np.stack([rng.uniform(-1.2, 1.2, 4), rng.uniform(-3, 3, 4)], axis=1)


def _fd_grad(fun, x, h=1e-6):
    g = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        e = np.zeros_like(x)
        e[idx] = h
        g[idx] = (fun(x + e) - fun(x - e)) / (2 * h)
    return g


def _cost_of_xi(chart, R_o):
    """U (4.8) of contacts xi written out with numpy from the chart's points and normals."""
    def U(xi):
        r = np.array([R_o @ np.asarray(chart.point(jnp.array(x))) for x in xi])
        n = np.array([R_o @ np.asarray(chart.normal(jnp.array(x))) for x in xi])
        rho_f = np.sum(n.sum(0) ** 2)
        rho_m = np.sum(np.cross(r, n).sum(0) ** 2)
        return np.exp(0.5 * rho_f + 0.5 * rho_m / np.sum(r**2)) - 1
    return U


@pytest.mark.parametrize("name", list(CHARTS))
def test_virtual_forces_are_tangent_and_equal_minus_the_surface_gradient(name):
    chart = CHARTS[name]
    rng = np.random.default_rng(7)
    xi = _chart_xi(chart, rng)
    R_o = _rot([0, 1, 0], 0.4) if chart.dim == 1 else Rotation.random(random_state=rng).as_matrix()
    f, U = jax.jit(oi.virtual_forces)(chart, jnp.array(xi), jnp.array(R_o))
    f = np.asarray(f)
    U_of = _cost_of_xi(chart, R_o)
    np.testing.assert_allclose(U, U_of(xi), rtol=1e-12)
    assert float(U) > 1e-3 and np.linalg.norm(f) > 1e-3
    # tangent to the surface at every contact
    n = np.array([R_o @ np.asarray(chart.normal(jnp.array(x))) for x in xi])
    np.testing.assert_allclose(np.sum(f * n, axis=1), 0.0, atol=1e-12)
    # in the chart's tangent span (for the planar ellipse: in the x-z plane)
    T = np.array([R_o @ np.asarray(chart.tangents(jnp.array(x))) for x in xi])  # (N, 3, dim)
    for Tj, fj in zip(T, f, strict=True):
        coef = np.linalg.lstsq(Tj, fj, rcond=None)[0]
        np.testing.assert_allclose(Tj @ coef, fj, atol=1e-12)
    # dU/dxi_j = T_j^T nabla_r U_j, against central finite differences of U(xi)
    dU = _fd_grad(U_of, xi)
    np.testing.assert_allclose(np.einsum("nik,ni->nk", T, -f), dU, rtol=1e-6, atol=1e-9)
    if name != "ellipsoid":  # orthogonal charts: (4.4) as printed
        h = np.linalg.norm(T, axis=1)  # (N, dim): h_u, h_v
        printed = np.einsum("nk,nik->ni", dU / h, T / h[:, None, :])
        np.testing.assert_allclose(-f, printed, rtol=1e-6, atol=1e-9)


def test_virtual_forces_and_cost_vanish_at_the_optimal_grasp():
    xi_opt = jnp.array([[0.0], [np.pi / 2], [np.pi], [3 * np.pi / 2]])
    f, U = oi.virtual_forces(CHARTS["planar_ellipse"], xi_opt, jnp.eye(3))
    np.testing.assert_allclose(f, 0.0, atol=1e-12)
    assert abs(float(U)) < 1e-14


def test_virtual_forces_have_a_finite_gradient_at_the_optimal_grasp():
    chart = CHARTS["planar_ellipse"]

    def f(xi):
        return jnp.sum(oi.virtual_forces(chart, xi, jnp.eye(3))[0] ** 2)

    g = jax.grad(f)(jnp.array([[0.0], [np.pi / 2], [np.pi], [3 * np.pi / 2]]))
    assert np.all(np.isfinite(g))


# --------------------------------------------------------------------------------------------
# direct force control (4.5)-(4.7) on small analytic arms
# --------------------------------------------------------------------------------------------

L1, L2, LC1, LC2, M1, M2, I1, I2, G0 = 0.3, 0.25, 0.15, 0.12, 1.2, 0.8, 0.01, 0.006, 9.81


def _tip(q):
    return jnp.stack([L1 * jnp.cos(q[0]) + L2 * jnp.cos(q[0] + q[1]),
                      L1 * jnp.sin(q[0]) + L2 * jnp.sin(q[0] + q[1])])


def _jac2(q):
    s1, c1 = np.sin(q[0]), np.cos(q[0])
    s12, c12 = np.sin(q[0] + q[1]), np.cos(q[0] + q[1])
    return np.array([[-L1 * s1 - L2 * s12, -L2 * s12], [L1 * c1 + L2 * c12, L2 * c12]])


def _jdot_qdot2(q, qd):
    w1, w12 = qd[0], qd[0] + qd[1]
    c1, s1 = np.cos(q[0]), np.sin(q[0])
    c12, s12 = np.cos(q[0] + q[1]), np.sin(q[0] + q[1])
    return np.array([-L1 * c1 * w1**2 - L2 * c12 * w12**2, -L1 * s1 * w1**2 - L2 * s12 * w12**2])


def _model2(q, qd):
    """Closed-form B(q), C(q, qdot) qdot, g(q) of a planar 2R arm (gravity along -y)."""
    c2, s2 = np.cos(q[1]), np.sin(q[1])
    b11 = M1 * LC1**2 + I1 + M2 * (L1**2 + LC2**2 + 2 * L1 * LC2 * c2) + I2
    b12 = M2 * (LC2**2 + L1 * LC2 * c2) + I2
    B = np.array([[b11, b12], [b12, M2 * LC2**2 + I2]])
    h = M2 * L1 * LC2 * s2
    c = np.array([-h * (2 * qd[0] * qd[1] + qd[1] ** 2), h * qd[0] ** 2])
    c1, c12 = np.cos(q[0]), np.cos(q[0] + q[1])
    g = np.array([(M1 * LC1 + M2 * L1) * G0 * c1 + M2 * LC2 * G0 * c12, M2 * LC2 * G0 * c12])
    return B, c, g


def test_jacobian_rate_term_matches_the_closed_form():
    q, qd = RNG.normal(size=2), RNG.normal(size=2)
    jac = jax.jacfwd(_tip)
    np.testing.assert_allclose(jac(jnp.array(q)), _jac2(q), rtol=1e-12)
    got = oi.jacobian_rate_term(jac, jnp.array(q), jnp.array(qd))
    np.testing.assert_allclose(got, _jdot_qdot2(q, qd), rtol=1e-11, atol=1e-13)


def test_direct_force_law_closes_the_loop_to_the_fingertip_impedance_b8():
    M_d, K_d, K_pf = np.array([1.0, 1.5]), np.array([900.0, 700.0]), np.array([800.0, 600.0])
    k_fc, k_fn = 30.0, 25.0
    for _ in range(5):
        q, qd = RNG.uniform(0.3, 1.2, size=2), RNG.normal(size=2)
        J, Jdq = _jac2(q), _jdot_qdot2(q, qd)
        B, c, g = _model2(q, qd)
        th = RNG.uniform(0, 2 * np.pi)
        nrm = np.array([[np.cos(th), np.sin(th)]])
        tan = np.array([[-np.sin(th), np.cos(th)]]) * RNG.normal()
        f_cd, f_c = RNG.normal(size=2) * 5, RNG.normal(size=2) * 5
        p_fc = oi.force_error_term(jnp.array(nrm), jnp.array(f_cd), jnp.array(f_c), k_fc)
        np.testing.assert_allclose(p_fc, k_fc * nrm[0] * (nrm[0] @ (f_cd - f_c)), rtol=1e-12)
        p_fn = oi.virtual_force_term(jnp.array(tan), k_fn)
        jac = jax.jacfwd(_tip)
        Jdq_jvp = oi.jacobian_rate_term(jac, jnp.array(q), jnp.array(qd))
        y = oi.direct_force_acceleration(jnp.array(J), Jdq_jvp, jnp.array(qd), p_fc + p_fn,
                                         jnp.array(M_d), jnp.array(K_d), jnp.array(K_pf))
        tau = oi.direct_force_torques(*(jnp.array(x) for x in (B, c, g)), y, jnp.array(J),
                                      jnp.array(f_c))
        # plant (2.39) with the exact model: B qddot + C qdot + g = tau - J^T h_c
        qdd = np.linalg.solve(B, np.asarray(tau) - c - g - J.T @ f_c)
        pd, pdd = J @ qd, J @ qdd + Jdq
        np.testing.assert_allclose(M_d * pdd + K_d * pd,
                                   K_pf * np.asarray(p_fc + p_fn), rtol=1e-9, atol=1e-8)


LR = np.array([0.3, 0.25, 0.2])


def _tip3(q):
    a = jnp.cumsum(q)
    return jnp.stack([jnp.sum(LR * jnp.cos(a)), jnp.sum(LR * jnp.sin(a))])


def test_null_space_damping_of_4_7_leaves_the_task_acceleration_unchanged():
    jac = jax.jacfwd(_tip3)
    q, qd = RNG.uniform(0.2, 1.0, size=3), RNG.normal(size=3)
    J = np.asarray(jac(jnp.array(q)))
    h = 1e-6
    Jdq_fd = (np.asarray(jac(jnp.array(q + h * qd))) - np.asarray(jac(jnp.array(q - h * qd)))
              ) / (2 * h) @ qd
    Jdq = oi.jacobian_rate_term(jac, jnp.array(q), jnp.array(qd))
    np.testing.assert_allclose(Jdq, Jdq_fd, rtol=1e-6)
    p_f, M_d, K_d, K_pf = RNG.normal(size=2), jnp.ones(2), 900.0, 800.0
    args = (jnp.array(J), Jdq, jnp.array(qd), jnp.array(p_f), M_d, K_d, K_pf)
    y0 = np.asarray(oi.direct_force_acceleration(*args, K_q0=0.0))
    y1 = np.asarray(oi.direct_force_acceleration(*args, K_q0=jnp.array([20.0, 5.0, 40.0])))
    # the task acceleration pddot = J y + Jdot qdot is the fingertip impedance in both cases
    want = (K_pf * p_f - K_d * (J @ qd)) / 1.0
    for y in (y0, y1):
        np.testing.assert_allclose(J @ y + np.asarray(Jdq), want, rtol=1e-10, atol=1e-8)
    # minimum-norm solution without damping (numpy pinv), and a real null-space motion with it
    np.testing.assert_allclose(y0, np.linalg.pinv(J) @ (want - np.asarray(Jdq)), rtol=1e-10)
    N = np.eye(3) - np.linalg.pinv(J) @ J
    np.testing.assert_allclose(y1 - y0, -N @ (np.array([20.0, 5.0, 40.0]) * qd), atol=1e-10)
    assert np.linalg.norm(y1 - y0) > 1e-3


def test_damped_law_has_a_finite_gradient_at_a_singular_arm():
    jac = jax.jacfwd(_tip3)
    q = jnp.zeros(3)  # fully stretched: rank 1

    def f(qd):
        return jnp.sum(oi.direct_force_acceleration(jac(q), jnp.zeros(2), qd, jnp.ones(2), 1.0,
                                                    900.0, 800.0, K_q0=10.0, damping=1e-2))

    g = jax.grad(f)(jnp.array([0.1, -0.2, 0.3]))
    assert np.all(np.isfinite(g)) and np.any(g != 0)


# --------------------------------------------------------------------------------------------
# the whole law: gains, gradients, input errors
# --------------------------------------------------------------------------------------------


def _planar_scene(rng, n=14):
    """Random but consistent arrays of a planar 4-finger grasp of the 4.2 ellipse (world x-z)."""
    th = 0.2
    R_o = _rot([0, 1, 0], th)
    us = np.array([0.3, 1.9, 3.4, 4.8])
    r = np.stack([A_ELL * np.cos(us), 0 * us, B_ELL * np.sin(us)], 1) @ R_o.T
    nrm = np.stack([B_ELL * np.cos(us), 0 * us, A_ELL * np.sin(us)], 1) @ R_o.T
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    f_c = -8 * nrm + rng.normal(size=(4, 3)) * [1, 0, 1]
    f_nab = np.cross(nrm, [0, 1, 0]) * rng.normal(size=(4, 1))
    obj = oi.ObjectTerms(p_o=jnp.array([0.01, 0, 0.15]), R_o=jnp.array(R_o),
                         v_o=jnp.array([0.02, 0, -0.01, 0, 0.05, 0]),
                         B_o=jnp.diag(jnp.array([0.95, 0.95, 0.95, 9.5, 9.5, 9.5])),
                         c_o=jnp.zeros(6), g_o=jnp.array([0, 0, 0.95 * 9.81, 0, 0, 0]))
    tgt = oi.ObjectTarget(p_od=jnp.array([0.0, 0, 0.152]), R_od=jnp.array(_rot([0, 1, 0], 0.15)),
                          v_od=jnp.array([0.03, 0, 0.02, 0, -0.04, 0]),
                          vdot_od=jnp.array([0.1, 0, 0.2, 0, 0.3, 0]))
    con = oi.ContactTerms(r=jnp.array(r), normals=jnp.array(nrm), f_c=jnp.array(f_c),
                          f_nabla=jnp.array(f_nab))
    J = rng.normal(size=(12, n)) * 0.2
    J[1::3] = 0.0  # a planar arm has no y motion
    Bm = _spd(n, rng, 0.01, 1.0)
    fin = oi.FingerTerms(qdot=jnp.array(rng.normal(size=n)), J_p=jnp.array(J),
                         Jdot_qdot=jnp.array(rng.normal(size=12)), B=jnp.array(Bm),
                         c=jnp.array(rng.normal(size=n)), g=jnp.array(rng.normal(size=n)),
                         J_c=jnp.array(J))
    return obj, tgt, con, fin


def test_control_law_assembles_the_pieces_into_the_thesis_forces():
    obj, tgt, con, fin = _planar_scene(np.random.default_rng(1))
    tau, info = oi.control_law(oi.default_gains(), obj, tgt, con, fin, planar=True)
    G = np.asarray(grasp.grasp_matrix(con.r, con.normals, "hard_finger"))
    np.testing.assert_allclose(G @ np.asarray(info["f_cEd"]), info["wrench"], atol=1e-8)
    np.testing.assert_allclose(G @ np.asarray(info["f_cId"]), 0.0, atol=1e-8)
    # a planar grasp gets planar forces: no y components
    np.testing.assert_allclose(np.asarray(info["f_cd"]).reshape(4, 3)[:, 1], 0.0, atol=1e-9)
    # planar rows of the object wrench: K_v acts on (x, z, theta_y) of the velocity error
    pl = [0, 2, 4]
    dv = np.asarray(tgt.v_od - obj.v_o)[pl]
    w = (np.asarray(obj.g_o)[pl] + np.asarray(obj.B_o)[np.ix_(pl, pl)]
         @ np.asarray(tgt.vdot_od)[pl] + np.array([120, 120, 4.0]) * dv
         + np.asarray(info["h_delta"])[pl])
    np.testing.assert_allclose(np.asarray(info["wrench"])[pl], w, rtol=1e-12)
    # planar h_Delta: K_p dp in x-z (equal isotropic stiffness), k_o sin(dtheta) about y
    dp = np.asarray(tgt.p_od - obj.p_o)[[0, 2]]
    np.testing.assert_allclose(np.asarray(info["h_delta"])[[0, 2]], 3e3 * dp, rtol=1e-12)
    np.testing.assert_allclose(info["h_delta"][4], 12 * np.sin(0.15 - 0.2), rtol=1e-12)
    # the force term of (4.6) is the normal part of f_cd - f_c on the (x, z) rows
    e = (np.asarray(info["f_cd"]) - np.asarray(con.f_c).reshape(-1)).reshape(4, 3)
    nrm = np.asarray(con.normals)
    want = 30 * (np.sum(e * nrm, 1)[:, None] * nrm)[:, [0, 2]]
    np.testing.assert_allclose(info["p_fc"], want.reshape(-1), rtol=1e-10)
    assert tau.shape == (14,) and np.all(np.isfinite(tau))


def test_gradients_of_the_torques_wrt_every_gain_are_finite_nonzero_and_match_fd():
    obj, tgt, con, fin = _planar_scene(np.random.default_rng(2))
    params = oi.gains_to_params(oi.default_gains())
    wts = jnp.array(np.random.default_rng(3).normal(size=14))

    @jax.jit
    def loss(p):
        tau, _ = oi.control_law(oi.params_to_gains(p), obj, tgt, con, fin, planar=True)
        return jnp.dot(wts, tau)

    grads = jax.grad(loss)(params)
    for name, gr in grads._asdict().items():
        gr = np.asarray(gr)
        assert np.all(np.isfinite(gr)), name
        assert np.all(np.abs(gr) > 1e-9), f"{name}: {gr}"
    # central finite differences in log-gain space, one entry per gain
    for name in oi.Gains._fields:
        leaf = getattr(params, name)
        e = jnp.zeros_like(leaf).reshape(-1).at[0].set(1e-4).reshape(leaf.shape)
        fd = (loss(params._replace(**{name: leaf + e})) -
              loss(params._replace(**{name: leaf - e}))) / 2e-4
        ad = np.asarray(getattr(grads, name)).reshape(-1)[0]
        np.testing.assert_allclose(ad, fd, rtol=1e-6, atol=1e-8, err_msg=name)


def test_positivity_transform_round_trips_and_keeps_gains_positive():
    g = oi.default_gains()
    p = oi.gains_to_params(g)
    back = oi.params_to_gains(p)
    for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(back), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6)
    assert all(np.all(np.asarray(x) > 0)
               for x in jax.tree.leaves(oi.params_to_gains(jax.tree.map(lambda x: x - 50, p))))


def test_raises_if_the_fingertip_jacobian_has_more_rows_than_joints():
    with pytest.raises(InputError, match="more task rows"):
        oi.direct_force_acceleration(jnp.ones((4, 3)), jnp.zeros(4), jnp.zeros(3), jnp.zeros(4),
                                     1.0, 1.0, 1.0)


def test_raises_if_a_diagonal_gain_has_the_wrong_length():
    with pytest.raises(InputError, match="diagonal gain"):
        oi.direct_force_acceleration(jnp.eye(2), jnp.zeros(2), jnp.zeros(2), jnp.zeros(2),
                                     jnp.ones(3), 1.0, 1.0)


def test_raises_if_null_space_damping_is_given_for_a_square_jacobian():
    with pytest.raises(InputError, match="redundant"):
        oi.direct_force_acceleration(jnp.eye(2), jnp.zeros(2), jnp.zeros(2), jnp.zeros(2),
                                     1.0, 1.0, 1.0, K_q0=1.0)


def test_raises_if_normals_do_not_match_the_grasp_matrix():
    r = jnp.array(RNG.normal(size=(4, 3)))
    n = r / jnp.linalg.norm(r, axis=1, keepdims=True)
    G = grasp.grasp_matrix(r, n, "hard_finger")
    with pytest.raises(InputError, match="columns of G"):
        oi.internal_forces(G, n[:3], 10.0)


def test_raises_if_chart_coordinates_have_the_wrong_shape():
    with pytest.raises(InputError, match=r"\(N, 1\)"):
        oi.virtual_forces(CHARTS["planar_ellipse"], jnp.zeros((4, 2)), jnp.eye(3))


# --------------------------------------------------------------------------------------------
# helpers of the Controller: projection, trajectory, config
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["planar_ellipse", "ellipsoid"])
def test_projection_finds_the_foot_of_the_normal_from_points_off_the_surface(name):
    chart = CHARTS[name]
    rng = np.random.default_rng(11)
    xi_true = _chart_xi(chart, rng)
    r = jax.vmap(chart.point)(jnp.array(xi_true))
    n = jax.vmap(chart.normal)(jnp.array(xi_true))
    d = rng.uniform(0.005, 0.02, size=(4, 1))  # 5-20 mm outside, like a pad sphere's centre
    s = r + d * n
    xi = jax.jit(oi.initial_contacts, static_argnums=(2, 3))(chart, s, 10, 48)
    c = jax.vmap(chart.point)(xi)
    np.testing.assert_allclose(c, r, atol=1e-10)
    # and warm-started Newton from a nearby guess converges to the same foot
    xi2 = oi.project_to_surface(chart, s, jnp.array(xi_true) + 0.05, 4)
    np.testing.assert_allclose(jax.vmap(chart.point)(xi2), r, atol=1e-9)


def test_object_target_is_a_rest_to_rest_quintic():
    traj = oi.ObjectTrajectory(displacement=np.array([0.05, 0.0, 0.10]),
                               rotation=np.array([0.0, 0.3, 0.0]), start=0.5, duration=2.5)
    p0, R0 = jnp.array([0.0, 0.0, 0.15]), jnp.eye(3)
    f = jax.jit(lambda t: oi.object_target(traj, p0, R0, t))
    a, b = f(0.2), f(3.5)
    np.testing.assert_allclose(a.p_od, p0, atol=1e-15)
    np.testing.assert_allclose(b.p_od, [0.05, 0.0, 0.25], atol=1e-14)
    np.testing.assert_allclose(b.R_od, _rot([0, 1, 0], 0.3), atol=1e-14)
    for x in (a, b):
        np.testing.assert_allclose(x.v_od, 0.0, atol=1e-15)
        np.testing.assert_allclose(x.vdot_od, 0.0, atol=1e-15)
    for t in (0.9, 1.75, 2.6):  # velocity and acceleration are the time derivatives
        h = 1e-5
        fp, fm, f0 = f(t + h), f(t - h), f(t)
        np.testing.assert_allclose(f0.v_od[:3], (fp.p_od - fm.p_od) / (2 * h), rtol=1e-7)
        np.testing.assert_allclose(f0.vdot_od, (fp.v_od - fm.v_od) / (2 * h), rtol=1e-6,
                                   atol=1e-9)
        w_fd = np.asarray(fp.R_od @ fm.R_od.T)
        w_fd = np.array([w_fd[2, 1], w_fd[0, 2], w_fd[1, 0]]) / (2 * h)
        np.testing.assert_allclose(f0.v_od[3:], w_fd, rtol=1e-6, atol=1e-12)


def test_trajectory_from_a_planar_config_reads_dx_dz_dtheta():
    traj = oi.trajectory_from_config({"start": [0.0, 0.15, 0.0], "displacement": [0.05, 0.1, 0.2],
                                      "t_start": 0.5, "t_end": 3.0}, planar=True)
    np.testing.assert_allclose(traj.displacement, [0.05, 0.0, 0.1])
    np.testing.assert_allclose(traj.rotation, [0.0, 0.2, 0.0])
    assert traj.start == 0.5 and traj.duration == 2.5
    from armhand_jax import ConfigError

    with pytest.raises(ConfigError, match="unknown keys"):
        oi.trajectory_from_config({"displacment": [0, 0, 0]}, planar=True)


# --------------------------------------------------------------------------------------------
# the Controller on the planar world of 4.2 (exact nominal model: the plant's)
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def planar_ctrl():
    from armhand_jax import control, worlds
    from armhand_jax.sim import sensors as sens

    w = worlds.build({"name": "planar", "object": "ellipse"})
    ctrl, params = control.make("object_impedance", w.system, w,
                                {"k_fgrad": 30.0, "k_o": 12.0, "null_stiffness": 400.0})
    sm = sens.sensor_model(w.system, sens.Noise(enabled=False))
    return w, ctrl, params, sm, jax.jit(ctrl.init), jax.jit(ctrl.step)


def _obs_at(w, sm, qvel_sys=None, obj_vel=None):
    from armhand_jax.sim import sensors as sens

    m, d = w.mj_model, w.make_data()
    if qvel_sys is not None:
        d.qvel[w.system.dof_adr] = qvel_sys
    if obj_vel is not None:
        adr = m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "object_x")]
        d.qvel[adr:adr + 3] = obj_vel
    mujoco.mj_forward(m, d)
    obs = sens.truth(sm, sens.raw_from_mujoco(sm, m, d), 0.0)
    return jax.tree.map(jnp.asarray, obs), d


def test_controller_finds_the_contact_points_of_the_initial_grasp(planar_ctrl):
    w, ctrl, params, sm, init, step = planar_ctrl
    obs, _ = _obs_at(w, sm)
    st = init(params, obs)
    pts = jax.vmap(oi.chart_from_config(None, w).point)(st.xi)
    np.testing.assert_allclose(pts, w.meta["contacts"]["point_object"], atol=2e-4)
    _, _, info = step(params, st, obs, 0.0)
    # the symmetric grasp of the world: the residuals (3.35) vanish, so do U and f_nabla
    assert float(info["grasp_cost"]) < 1e-8
    np.testing.assert_allclose(info["f_nabla"], 0.0, atol=1e-4)
    # f_cId pushes along the inward normals (f_o = 10 N each); f_cEd carries the weight
    f_cId = np.asarray(info["f_cId"]).reshape(4, 3)
    np.testing.assert_allclose(f_cId, -10.0 * np.asarray(info["normals"]), atol=1e-3)
    G = np.asarray(grasp.grasp_matrix(info["contact_points"] - np.asarray(obs.object_pos),
                                      info["normals"], "hard_finger"))
    np.testing.assert_allclose((G @ np.asarray(info["f_cEd"]))[[0, 2, 4]],
                               [0.0, 9.81 * w.meta["object"]["mass"], 0.0], atol=1e-3)


def test_controller_torques_equal_the_law_on_mujoco_c_kinematics_and_dynamics(planar_ctrl):
    w, ctrl, params, sm, init, step = planar_ctrl
    rng = np.random.default_rng(5)
    qd = rng.normal(size=14) * 0.3
    v_obj = np.array([0.02, -0.01, 0.3])  # object_x, object_z, object_rot rates
    obs, _ = _obs_at(w, sm, qd, v_obj)
    st = init(params, obs)
    _, cmd, info = step(params, st, obs, 0.0)
    # reference terms from MuJoCo C at the controller's convention: system joints at q, qd,
    # everything else at qpos0 and at rest
    m = w.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = m.qpos0
    d.qpos[w.system.qpos_adr] = np.asarray(obs.q)
    d.qvel[w.system.dof_adr] = qd
    mujoco.mj_forward(m, d)
    dof = np.asarray(w.system.dof_adr)
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, M, d.qM) if hasattr(d, "qM") else mujoco.mj_fullM(m, d, M)
    J, Jd = [], []
    for f in w.system.fingers:
        jp, jdp = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jp, None, f.tip_site_id)
        mujoco.mj_jacDot(m, d, jdp, None, d.site_xpos[f.tip_site_id], f.tip_body_id)
        J.append(jp[:, dof])
        Jd.append(jdp[:, dof] @ qd)
    J, Jdq = np.concatenate(J), np.concatenate(Jd)
    fin = oi.FingerTerms(qdot=jnp.array(qd), J_p=jnp.array(J), Jdot_qdot=jnp.array(Jdq),
                         B=jnp.array(M[np.ix_(dof, dof)]), c=jnp.array(d.qfrc_bias[dof]),
                         g=jnp.zeros(14), J_c=jnp.array(J))
    # object model (2.65) written out: planar body, CoG at the body origin
    ob = w.system.object_body_id
    R_o = np.asarray(d.xmat[ob]).reshape(3, 3)
    mass, I_y = float(m.body_mass[ob]), float(m.body_inertia[ob][1])
    v_o = np.array([v_obj[0], 0.0, v_obj[1], 0.0, v_obj[2], 0.0])
    B_o = np.diag([mass] * 3 + list(m.body_inertia[ob]))
    obj = oi.ObjectTerms(p_o=obs.object_pos, R_o=jnp.array(R_o), v_o=jnp.array(v_o),
                         B_o=jnp.array(B_o), c_o=jnp.zeros(6),
                         g_o=jnp.array([0, 0, 9.81 * mass, 0, 0, 0]))
    tgt = oi.ObjectTarget(p_od=st.p0, R_od=st.R0, v_od=jnp.zeros(6), vdot_od=jnp.zeros(6))
    nrm = jnp.asarray(info["normals"])
    con = oi.ContactTerms(r=info["contact_points"] - obs.object_pos, normals=nrm,
                          f_c=-obs.normal_force[:, None] * nrm, f_nabla=info["f_nabla"])
    gains = oi.params_to_gains(params)
    null = -400.0 * (obs.q - st.q_ref)
    tau, _ = oi.control_law(gains, obj, tgt, con, fin, planar=True, damping=1e-3,
                            length_unit=1e-3, null_acc=null)
    assert I_y > 0 and np.abs(np.asarray(tau)).max() > 1e-2
    np.testing.assert_allclose(cmd.tau, tau, rtol=1e-7, atol=1e-9)


def test_gradients_of_the_controller_torques_wrt_every_gain_are_finite_and_nonzero(planar_ctrl):
    w, ctrl, params, sm, init, step = planar_ctrl
    obs, _ = _obs_at(w, sm, np.random.default_rng(6).normal(size=14) * 0.2,
                     np.array([0.01, 0.02, -0.1]))
    st = init(params, obs)
    tilt = Rotation.from_rotvec([0.0, 0.02, 0.0]) * Rotation.from_quat(
        np.roll(np.asarray(obs.object_quat), -1))
    obs = obs._replace(normal_force=obs.normal_force + jnp.array([0.3, -0.2, 0.1, -0.4]),
                       object_pos=obs.object_pos + jnp.array([1e-3, 0.0, -2e-3]),
                       object_quat=jnp.array(np.roll(tilt.as_quat(), 1)))
    wts = jnp.array(np.random.default_rng(7).normal(size=14))
    g = jax.jit(jax.grad(lambda p: jnp.dot(wts, ctrl.step(p, st, obs, 0.3)[1].tau)))(params)
    for name, gr in g._asdict().items():
        gr = np.asarray(gr)
        assert np.all(np.isfinite(gr)), name
        assert np.all(np.abs(gr) > 1e-10), f"{name}: {gr}"


def test_registry_rejects_an_unknown_option_and_names_the_valid_ones(planar_ctrl):
    from armhand_jax import ConfigError, control

    w = planar_ctrl[0]
    with pytest.raises(ConfigError, match="K_pf"):
        control.make("object_impedance", w.system, w, {"K_pff": 800.0})
    with pytest.raises(ConfigError, match="ellipse"):
        oi.chart_from_config({"shape": "box", "half_size": [0.07, 0.025]})


def test_contact_weights_make_the_external_forces_lean_on_the_normals():
    rng = np.random.default_rng(12)
    # 7 contacts: enough for frictionless contacts to produce any wrench (rank 6)
    xi = np.stack([[0.7, -0.7, 0.7, -0.7, 0.0, 0.3, -0.3], np.arange(7) * 0.9], axis=1)
    r = jax.vmap(CHARTS["ellipsoid"].point)(jnp.array(xi))
    n = jax.vmap(CHARTS["ellipsoid"].normal)(jnp.array(xi))
    G = grasp.grasp_matrix(r, n, "hard_finger")
    w = jnp.array(rng.normal(size=6))
    plain = grasp.external_forces(G, w, None, 0.0)
    same = grasp.external_forces(G, w, oi.contact_weights(n, 1.0), 0.0)
    np.testing.assert_allclose(same, plain, atol=1e-12)
    # heavy tangential weights: the frictionless solution, forces along the normals only
    heavy = np.asarray(grasp.external_forces(G, w, oi.contact_weights(n, 1e6), 0.0))
    np.testing.assert_allclose(np.asarray(G) @ heavy, w, atol=1e-9)
    f = heavy.reshape(7, 3)
    tang = f - np.sum(f * np.asarray(n), 1, keepdims=True) * np.asarray(n)
    assert np.abs(tang).max() < 1e-3 * np.abs(f).max()
    Gn = -np.stack([np.concatenate([ni, np.cross(ri, ni)]) for ri, ni in
                    zip(np.asarray(r), np.asarray(n), strict=True)], 1)  # (6, 7) frictionless
    lam = np.linalg.lstsq(Gn, np.asarray(w), rcond=None)[0]  # compressive magnitudes
    np.testing.assert_allclose(f, -lam[:, None] * np.asarray(n), atol=1e-3 * np.abs(f).max())


# --------------------------------------------------------------------------------------------
# the rollout gradient through the controller (issue 5, item 4): MJX, float64, noise off
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_rollout_gradient_through_object_impedance_is_finite_and_matches_central_fd():
    """d(loss)/d(log-gains) of a 20 ms MJX rollout of the regrasp config (noise off, nominal
    mismatch on, float64), loss = 1e3 |qpos(T) - qpos(0)|^2 (joints, pads, object), against
    central differences along a random direction in the log-gain space and along single
    gains (K_p, k_fc)."""
    import os

    from armhand_jax.config import load_config
    from armhand_jax.sim import world_keys
    from armhand_jax.sim.setup import from_config

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    periods = 20
    cfg = load_config(os.path.join(root, "configs", "ch4_regrasp.yaml"),
                      ["sensors.noise=false", f"output.log_every={periods}"])
    st = from_config(cfg)
    eng, model = st.engine, st.plant.model
    q0 = jnp.asarray(st.world.qpos0)
    qv0 = jnp.asarray(st.world.qvel0)
    key = world_keys(0, 1)[0]

    def loss(p):
        carry = eng.init(p, model, q0, qv0, key)
        carry, _ = eng.run(p, model, carry, 0, 1)
        return 1e3 * jnp.sum((carry.data.qpos - q0) ** 2), carry.diverged

    vg = jax.jit(jax.value_and_grad(loss, has_aux=True))
    p0 = st.params
    (L0, div), g = vg(p0)
    assert not bool(div) and float(L0) > 0
    leaves = jax.tree.leaves(g)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in leaves)

    rng = np.random.default_rng(0)
    d = jax.tree.map(lambda x: jnp.asarray(rng.standard_normal(np.shape(x))), p0)
    eps = 1e-5

    def along(direction):
        lp = float(vg(jax.tree.map(lambda x, y: x + eps * y, p0, direction))[0][0])
        lm = float(vg(jax.tree.map(lambda x, y: x - eps * y, p0, direction))[0][0])
        fd = (lp - lm) / (2 * eps)
        ad = float(sum(jnp.sum(a * b) for a, b in zip(jax.tree.leaves(g),
                                                        jax.tree.leaves(direction),
                                                        strict=True)))
        return ad, fd

    results = {"random": along(d)}
    zero = jax.tree.map(jnp.zeros_like, p0)
    for name in ("K_p", "k_fc"):
        e = zero._replace(**{name: jnp.ones_like(getattr(p0, name))})
        results[name] = along(e)
    print({k: (ad, fd, abs(ad - fd) / max(abs(fd), 1e-12)) for k, (ad, fd) in results.items()})
    for name, (ad, fd) in results.items():
        assert abs(fd) > 1e-8, name
        assert ad == pytest.approx(fd, rel=1e-3), (name, ad, fd)


def test_measured_pad_positions_give_the_kinematic_contacts_with_the_exact_model(planar_ctrl):
    """contact_points="measured" (sensed pad centres, MuJoCo geom_xpos) and "kinematic" (the
    nominal forward kinematics plus the pad compression) agree when nominal = plant."""
    from armhand_jax import control

    w, ctrl, params, sm, init, step = planar_ctrl
    ctrl_m, params_m = control.make("object_impedance", w.system, w,
                                    {"k_fgrad": 30.0, "k_o": 12.0, "null_stiffness": 400.0,
                                     "contact_points": "measured"})
    obs, d = _obs_at(w, sm)
    pads = [mujoco.mj_name2id(w.mj_model, mujoco.mjtObj.mjOBJ_GEOM, f"pad{i}_geom")
            for i in range(1, 5)]
    np.testing.assert_allclose(obs.pad_pos, d.geom_xpos[pads], atol=1e-12)
    st_k, st_m = init(params, obs), jax.jit(ctrl_m.init)(params_m, obs)
    np.testing.assert_allclose(st_m.xi, st_k.xi, atol=1e-6)
    _, cmd_k, info_k = step(params, st_k, obs, 0.0)
    _, cmd_m, info_m = jax.jit(ctrl_m.step)(params_m, st_m, obs, 0.0)
    np.testing.assert_allclose(info_m["normals"], info_k["normals"], atol=1e-5)
    np.testing.assert_allclose(cmd_m.tau, cmd_k.tau, rtol=1e-4, atol=1e-4)
    # an Obs built without pad positions is refused with the reason
    with pytest.raises(InputError, match="pad_pos"):
        ctrl_m.init(params_m, obs._replace(pad_pos=None))


def test_following_the_object_shifts_the_damped_velocity_and_adds_the_acceleration():
    """follow_object: M_d (pddot - a_ref) + K_d (pdot - v_ref) = K_pf p_f with the exact model."""
    M_d, K_d, K_pf = np.array([1.0, 1.5]), np.array([900.0, 700.0]), np.array([800.0, 600.0])
    q, qd = RNG.uniform(0.3, 1.2, size=2), RNG.normal(size=2)
    J, Jdq = _jac2(q), _jdot_qdot2(q, qd)
    B, c, g = _model2(q, qd)
    p_f, v_ref, a_ref = RNG.normal(size=2) * 1e-3, RNG.normal(size=2), RNG.normal(size=2)
    y = oi.direct_force_acceleration(jnp.array(J), jnp.array(Jdq), jnp.array(qd),
                                     jnp.array(p_f), jnp.array(M_d), jnp.array(K_d),
                                     jnp.array(K_pf), pdot_ref=jnp.array(v_ref),
                                     acc_ref=jnp.array(a_ref))
    tau = oi.direct_force_torques(*(jnp.array(x) for x in (B, c, g)), y, jnp.array(J),
                                  jnp.zeros(2))
    qdd = np.linalg.solve(B, np.asarray(tau) - c - g)
    pd, pdd = J @ qd, J @ qdd + Jdq
    np.testing.assert_allclose(M_d * (pdd - a_ref) + K_d * (pd - v_ref), K_pf * p_f,
                               rtol=1e-9, atol=1e-8)


def test_object_filter_is_a_first_order_lag_of_the_measured_pose():
    from armhand_jax import control, worlds

    a = 0.001 / (0.02 + 0.001)
    p_f, q_f = jnp.zeros(3), jnp.array([1.0, 0.0, 0.0, 0.0])
    p, q = jnp.array([1e-3, 0.0, 0.0]), jnp.array([np.cos(0.05), 0.0, np.sin(0.05), 0.0])
    for k in range(1, 4):
        # the measurement's sign flips every step: the double cover must not matter
        p_f, q_f = oi.lowpass_pose(p_f, q_f, p, q * (-1.0) ** k, a)
        np.testing.assert_allclose(p_f[0], 1e-3 * (1 - (1 - a) ** k), rtol=1e-6)
        assert abs(float(jnp.linalg.norm(q_f)) - 1.0) < 1e-6
        assert float(q_f[0]) > 0.99 and 0 < float(q_f[2]) < np.sin(0.05)
    # converges to the measurement
    for _ in range(400):
        p_f, q_f = oi.lowpass_pose(p_f, q_f, p, q, a)
    np.testing.assert_allclose(p_f, p, atol=1e-8)
    np.testing.assert_allclose(q_f, q, atol=1e-6)
    w = worlds.build({"name": "planar", "object": "ellipse"})
    with pytest.raises(InputError, match="object_filter"):
        control.make("object_impedance", w.system, w, {"object_filter": -1.0})


# --------------------------------------------------------------------------------------------
# internal motions: per-joint posture spring and the joint-limit cost (3.44) in the null space
# --------------------------------------------------------------------------------------------


def test_null_space_acceleration_vector_stiffness_equals_the_scalar_when_entries_agree():
    q, q_ref = RNG.uniform(-1.5, 1.5, size=5), RNG.uniform(-1.5, 1.5, size=5)
    a_s = oi.null_space_acceleration(jnp.array(q), jnp.array(q_ref), 400.0)
    a_v = oi.null_space_acceleration(jnp.array(q), jnp.array(q_ref), jnp.full(5, 400.0))
    np.testing.assert_allclose(a_v, a_s, rtol=1e-12)
    np.testing.assert_allclose(a_s, -400.0 * (q - q_ref), rtol=1e-12)
    k = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    np.testing.assert_allclose(oi.null_space_acceleration(jnp.array(q), jnp.array(q_ref),
                                                          jnp.array(k)), -k * (q - q_ref),
                               rtol=1e-12)
    with pytest.raises(InputError, match="stiffness"):
        oi.null_space_acceleration(jnp.array(q), jnp.array(q_ref), jnp.ones(4))


def test_null_space_acceleration_joint_limit_term_is_minus_the_gradient_of_3_44():
    from armhand_jax.planner.tasks import joint_limit_cost

    q = jnp.array([0.3, 1.7, -1.9, 1.55, -0.2])   # two joints beyond +-1.6, three inside
    a = np.asarray(oi.null_space_acceleration(q, q, 0.0, limit_gain=5.0))
    # central differences of the cost (3.44) with k_j = 2, delta = 2.2 at +-1.6 rad
    h, fd = 1e-6, np.zeros(5)
    for j in range(5):
        e = np.zeros(5)
        e[j] = h
        fd[j] = (joint_limit_cost(np.asarray(q) + e, -1.6, 1.6, 2.0, 2.2)
                 - joint_limit_cost(np.asarray(q) - e, -1.6, 1.6, 2.0, 2.2)) / (2 * h)
    np.testing.assert_allclose(a, -5.0 * fd, rtol=1e-5, atol=1e-9)
    assert a[1] < 0 < a[2]                      # pushes back inside the safety range
    np.testing.assert_array_equal(a[[0, 3, 4]], 0.0)
    # finite gradient through it, at a joint on a threshold too
    g = jax.grad(lambda x: jnp.sum(oi.null_space_acceleration(x, q, 3.0, 5.0) ** 2))(
        q.at[0].set(1.6))
    assert np.all(np.isfinite(np.asarray(g)))


def test_projected_null_space_acceleration_lies_in_the_null_space_of_j_p():
    """The posture/joint-limit term changes y only by N(J_p) a_0: J_p (y1 - y0) = 0 for a
    per-joint stiffness and the joint-limit term, with y1 - y0 = N(J_p) a_0 exactly."""
    jac = jax.jacfwd(_tip3)
    q, qd = RNG.uniform(0.2, 1.0, size=3), RNG.normal(size=3)
    J = np.asarray(jac(jnp.array(q)))
    Jdq = oi.jacobian_rate_term(jac, jnp.array(q), jnp.array(qd))
    p_f = RNG.normal(size=2)
    args = (jnp.array(J), Jdq, jnp.array(qd), jnp.array(p_f), jnp.ones(2), 900.0, 800.0)
    q_ref = q + np.array([0.3, -0.2, 0.1])
    qq = jnp.array(q).at[2].set(1.8)             # beyond the threshold: the limit term acts
    a0 = oi.null_space_acceleration(qq, jnp.array(q_ref), jnp.array([5.0, 400.0, 2500.0]),
                                    limit_gain=50.0)
    y0 = np.asarray(oi.direct_force_acceleration(*args, K_q0=10.0))
    y1 = np.asarray(oi.direct_force_acceleration(*args, K_q0=10.0, null_acc=a0))
    N = np.eye(3) - np.linalg.pinv(J) @ J
    np.testing.assert_allclose(J @ (y1 - y0), 0.0, atol=1e-9)
    np.testing.assert_allclose(y1 - y0, N @ np.asarray(a0), rtol=1e-8, atol=1e-10)
    assert np.linalg.norm(y1 - y0) > 1e-2


def test_controller_per_joint_null_stiffness_equal_entries_give_the_scalar_torques(planar_ctrl):
    from armhand_jax import control

    w, ctrl, params, sm, init, step = planar_ctrl
    n = w.system.n
    ctrl_v, params_v = control.make("object_impedance", w.system, w,
                                    {"k_fgrad": 30.0, "k_o": 12.0,
                                     "null_stiffness": [400.0] * n})
    obs, _ = _obs_at(w, sm, qvel_sys=RNG.normal(size=n) * 0.1)
    st = init(params, obs)
    moved = obs._replace(q=obs.q + 0.05 * jnp.asarray(RNG.normal(size=n), obs.q.dtype))
    _, cmd_s, _ = step(params, st, moved, 0.0)
    _, cmd_v, _ = jax.jit(ctrl_v.step)(params_v, st, moved, 0.0)
    np.testing.assert_allclose(cmd_v.tau, cmd_s.tau, rtol=1e-6, atol=1e-6)
    # a different per-joint stiffness changes the torques; wrong shapes and signs are refused
    ctrl_w, params_w = control.make("object_impedance", w.system, w,
                                    {"k_fgrad": 30.0, "k_o": 12.0,
                                     "null_stiffness": [25.0] * 2 + [2500.0] * (n - 2)})
    _, cmd_w, _ = jax.jit(ctrl_w.step)(params_w, st, moved, 0.0)
    assert float(jnp.max(jnp.abs(cmd_w.tau - cmd_s.tau))) > 1e-3
    with pytest.raises(InputError, match="null_stiffness"):
        control.make("object_impedance", w.system, w, {"null_stiffness": [1.0, 2.0]})
    with pytest.raises(InputError, match="null_stiffness"):
        control.make("object_impedance", w.system, w, {"null_stiffness": -1.0})
    with pytest.raises(InputError, match="joint_limit_range"):
        control.make("object_impedance", w.system, w, {"joint_limit_gain": 1.0,
                                                       "joint_limit_range": [1.6, -1.6]})


def test_following_the_planned_motion_uses_the_planned_twist_at_the_contacts():
    """follow_object="planned": the finger law of "measured" with the object's measured twist
    replaced by the planned v_od (4.1): the task accelerations of the two differ by
    K_d / M_d (v_od - v_o) at the contact points (the object level is the same in both)."""
    obj, tgt, con, fin = _planar_scene(np.random.default_rng(3))
    g = oi.default_gains()
    tau_p, info_p = oi.control_law(g, obj, tgt, con, fin, planar=True, follow_object="planned")
    _, info_m2 = oi.control_law(g, obj, tgt, con, fin, planar=True, follow_object=True)
    rows = (3 * np.arange(4)[:, None] + np.array([0, 2])[None]).reshape(-1)
    J = np.asarray(fin.J_p)[rows]
    r = np.asarray(con.r)
    v_pts = lambda v: (np.asarray(v)[None, :3] + np.cross(np.asarray(v)[None, 3:], r)  # noqa: E731
                       ).reshape(-1)[rows]
    dy_task = J @ (np.asarray(info_p["y"]) - np.asarray(info_m2["y"]))
    np.testing.assert_allclose(dy_task, 900.0 * (v_pts(tgt.v_od) - v_pts(obj.v_o)),
                               rtol=1e-6, atol=1e-6)
    assert np.all(np.isfinite(np.asarray(tau_p)))
    with pytest.raises(InputError, match="follow_object"):
        oi.control_law(g, obj, tgt, con, fin, planar=True, follow_object="plan")
