"""Contact kinematics with elastic pads and extended fingers (thesis (2.12)-(2.18), (3.2)).

References: finite differences of positions and frames, an RK4 integration of the passive joints
that must keep the finger's pad tip on the object's contact point while both move, scipy's Euler
angles, and closed forms. The stand-in finger below is a 6-joint revolute chain whose Jacobian
comes from automatic differentiation of its own forward kinematics, independent of the package.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.linalg import block_diag
from scipy.spatial.transform import Rotation

from armhand_jax import InputError
from armhand_jax import contact_kinematics as ck
from armhand_jax import surfaces as S

L_REST = 0.0245  # pad rest length of chapter 3
SETTINGS = settings(max_examples=10, deadline=None)


# ----- stand-ins ----------------------------------------------------------------------------------
def _rot(axis, angle):
    """Rodrigues' rotation about a unit axis."""
    K = jnp.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return jnp.eye(3) + jnp.sin(angle) * K + (1 - jnp.cos(angle)) * K @ K


_AXES = np.array([[0, 0, 1], [0, 1, 0], [1, 0.2, 0], [0, 1, 0.3], [0.3, 0, 1], [0, 1, 0]], float)
_AXES /= np.linalg.norm(_AXES, axis=1, keepdims=True)
_OFFS = np.array([[0, 0, 0.1], [0.12, 0, 0], [0.08, 0.01, 0], [0.05, 0, 0.01], [0.03, 0, 0],
                  [0.02, 0, 0]])
_PLANAR_OFFS = np.array([[0.1, 0, 0], [0.06, 0, 0], [0.04, 0, 0]])


def _chain(axes, offs, base=np.eye(3)):
    def fk(q):
        R, p = jnp.asarray(base), jnp.zeros(3)
        for i in range(len(axes)):
            R = R @ _rot(axes[i], q[i])
            p = p + R @ offs[i]
        return p, R

    def jac(q):
        Jp = jax.jacfwd(lambda x: fk(x)[0])(q)
        R = fk(q)[1]
        W = jnp.einsum("ijk,lj->ilk", jax.jacfwd(lambda x: fk(x)[1])(q), R)
        return jnp.concatenate([Jp, jnp.stack([W[2, 1], W[0, 2], W[1, 0]])], axis=0)

    return fk, jac


FINGER = _chain(_AXES, _OFFS)
# planar fingers with hinge axes along +y (y_f = +y, the planar charts' y: the plain hinge)
# and, mounted turned by pi about z, along -y (y_f = -y: the flipped hinge), like the planar
# world's two hands
_Y_AXES = np.tile([0.0, 1.0, 0.0], (3, 1))
KINDS = {
    "3d": (FINGER, "xyz_euler"),
    "planar+y": (_chain(_Y_AXES, _PLANAR_OFFS), "hinge_y"),
    "planar-y": (_chain(_Y_AXES, _PLANAR_OFFS, np.diag([-1.0, -1.0, 1.0])), "hinge_y_flipped"),
}


def _exp_rot(w, h):
    """Rotation by the rotation vector w h."""
    th = np.linalg.norm(w) * h
    return np.eye(3) if th == 0 else np.asarray(_rot(w / np.linalg.norm(w), th))


CHARTS = {
    "sphere": (S.Sphere(0.05), np.array([0.3, -0.4])),
    "ellipsoid": (S.Ellipsoid([0.06, 0.04, 0.03]), np.array([-0.2, 0.7])),
    "box": (S.BoxFace([0.05, 0.04, 0.03], "+y"), np.array([0.01, -0.02])),
    "cylinder": (S.Cylinder(0.03, 0.05), np.array([1.0, 0.01])),
    "planar_ellipse": (S.PlanarEllipse([0.07, 0.028]), np.array([0.4])),
    "planar_rect": (S.PlanarRectangleFace([0.05, 0.03], "+x"), np.array([0.01])),
}
R0 = Rotation.from_rotvec([0.3, -0.5, 0.2]).as_matrix()


# ----- object side (2.12) -------------------------------------------------------------------------
@pytest.mark.parametrize("name", sorted(CHARTS))
def test_J_xi_matches_finite_differences_of_the_world_contact_point_and_frame(name):
    chart, xi = CHARTS[name]
    xi = jnp.asarray(xi)
    p_o = np.array([0.1, -0.2, 0.3])
    G_xi, J_xi = ck.surface_jacobians(chart, xi, R0)
    h = 1e-6
    for k in range(chart.dim):
        e = np.zeros(chart.dim)
        e[k] = h
        dp = (ck.contact_point(chart, xi + e, p_o, R0) - ck.contact_point(chart, xi - e, p_o, R0))
        dR = ck.contact_frame(chart, xi + e, R0) - ck.contact_frame(chart, xi - e, R0)
        W = np.asarray(dR / (2 * h)) @ np.asarray(ck.contact_frame(chart, xi, R0)).T
        assert np.abs(J_xi[:3, k] - dp / (2 * h)).max() < 1e-9
        assert np.abs(J_xi[3:, k] - np.array([W[2, 1], W[0, 2], W[1, 0]])).max() < 1e-7


@pytest.mark.parametrize("name", ["sphere", "box", "planar_ellipse"])
def test_G_xi_transpose_gives_the_velocity_of_the_object_point_under_the_contact(name):
    chart, xi = CHARTS[name]
    p_o = np.array([0.1, -0.2, 0.3])
    v_o = np.array([0.2, -0.1, 0.05, 0.7, -0.3, 0.4])
    G_xi, _ = ck.surface_jacobians(chart, jnp.asarray(xi), R0)
    c = np.asarray(chart.point(jnp.asarray(xi)))
    h = 1e-6
    moved = [p_o + s * h * v_o[:3] + _exp_rot(v_o[3:], s * h) @ R0 @ c for s in (1, -1)]
    fd = (moved[0] - moved[1]) / (2 * h)
    assert np.abs((G_xi.T @ v_o)[:3] - fd).max() < 1e-9
    assert np.abs((G_xi.T @ v_o)[3:] - v_o[3:]).max() == 0.0
    # and the contact twist of (2.12) adds J_xi xi_dot
    xi_dot = np.full(chart.dim, 0.3)
    tw = ck.contact_twist(chart, jnp.asarray(xi), R0, v_o, xi_dot)
    _, J_xi = ck.surface_jacobians(chart, jnp.asarray(xi), R0)
    assert np.allclose(tw, G_xi.T @ v_o + J_xi @ xi_dot, atol=1e-15)


# ----- ball-and-socket parametrization ------------------------------------------------------------
theta_st = hnp.arrays(np.float64, (3,), elements=st.floats(-3.0, 3.0))


@SETTINGS
@given(theta=theta_st, rate=hnp.arrays(np.float64, (3,), elements=st.floats(-1.0, 1.0)),
       lock=st.sampled_from([None, np.pi / 2, -np.pi / 2, np.pi / 2 - 1e-3]))
def test_euler_rate_matrix_D_matches_finite_differences_of_the_euler_rotation(theta, rate, lock):
    if lock is not None:
        theta = theta.copy()
        theta[1] = lock
    D = np.asarray(ck.euler_xyz_rate_matrix(jnp.asarray(theta)))
    R = np.asarray(ck.euler_xyz_to_matrix(jnp.asarray(theta)))
    h = 1e-6
    dR = (np.asarray(ck.euler_xyz_to_matrix(jnp.asarray(theta + h * rate)))
          - np.asarray(ck.euler_xyz_to_matrix(jnp.asarray(theta - h * rate)))) / (2 * h)
    W = dR @ R.T
    assert np.abs(W + W.T).max() < 1e-8
    assert np.abs(D @ rate - np.array([W[2, 1], W[0, 2], W[1, 0]])).max() < 1e-8
    assert abs(np.linalg.det(D) - np.cos(theta[1])) < 1e-12
    assert np.abs(R - Rotation.from_euler("XYZ", theta).as_matrix()).max() < 1e-12


@SETTINGS
@given(theta=theta_st, lock=st.sampled_from([None, np.pi / 2, -np.pi / 2]))
def test_euler_angles_from_matrix_invert_the_rotation_and_agree_with_scipy(theta, lock):
    if lock is not None:
        theta = theta.copy()
        theta[1] = lock
    R = Rotation.from_euler("XYZ", theta).as_matrix()
    back = np.asarray(ck.euler_xyz_from_matrix(jnp.asarray(R)))
    assert np.abs(np.asarray(ck.euler_xyz_to_matrix(jnp.asarray(back))) - R).max() < 1e-9
    if lock is None and abs(np.cos(theta[1])) > 1e-3:
        ref = Rotation.from_matrix(R).as_euler("XYZ")
        assert np.abs(np.angle(np.exp(1j * (back - ref)))).max() < 1e-9


def test_planar_hinge_balls_rotate_about_y():
    th = jnp.array([0.7])
    Ry = Rotation.from_rotvec([0, 0.7, 0]).as_matrix()
    for ball, ref in (("hinge_y", Ry), ("hinge_y_flipped", Ry @ np.diag([1.0, -1.0, -1.0]))):
        R = np.asarray(ck.ball_rotation(th, ball))
        assert np.abs(R - ref).max() < 1e-15
        assert abs(np.linalg.det(R) - 1) < 1e-15
        assert np.allclose(ck.ball_rate_matrix(th, ball)[:, 0], [0, 1, 0])
        assert abs(float(ck.ball_angles(jnp.asarray(R), ball)[0]) - 0.7) < 1e-14
        h = 1e-6  # D = y: the relative angular velocity is about y
        W = (np.asarray(ck.ball_rotation(th + h, ball) - ck.ball_rotation(th - h, ball))
             / (2 * h)) @ R.T
        assert np.abs(np.array([W[2, 1], W[0, 2], W[1, 0]]) - [0, 1, 0]).max() < 1e-9


# ----- the elastic pad ----------------------------------------------------------------------------
def test_pad_force_is_k_times_the_compression_and_the_deformation_closes_2_13():
    k, f = 1000.0, 2.0  # chapter 3: 1000 N/m and 2 N on fingers 1 and 2
    dl = ck.pad_compression(f, k)
    assert abs(dl - 0.002) < 1e-15 and abs(ck.pad_force(dl, k) - f) < 1e-15
    chart, xi = CHARTS["ellipsoid"]
    xi = jnp.asarray(xi)
    p_o = np.array([0.1, -0.2, 0.3])
    n = ck.contact_normal(chart, xi, R0)
    p_c = ck.contact_point(chart, xi, p_o, R0)
    p_f = p_c + (L_REST - dl) * n  # (2.13)
    assert abs(ck.pad_deformation(p_f, p_c, n, L_REST) - dl) < 1e-15
    assert np.abs(ck.pad_point(p_f, n, L_REST, dl) - p_c).max() < 1e-15
    assert np.abs(ck.consistent_object_position(chart, xi, R0, p_f, L_REST, dl) - p_o).max() < 1e-15


def test_G_j_transpose_gives_the_velocity_of_the_object_point_at_the_finger_frame():
    chart, xi = CHARTS["sphere"]
    xi = jnp.asarray(xi)
    dl = 0.004
    p_o = np.array([0.1, -0.2, 0.3])
    v_o = np.array([0.2, -0.1, 0.05, 0.7, -0.3, 0.4])
    ext = ck.extended_finger(chart, xi, jnp.zeros(3), R0, np.eye(3), L_REST, dl)
    # the object-fixed point at p_f = o_c + (l - dl) n, in object coordinates
    r_obj = np.asarray(chart.point(xi) + (L_REST - dl) * chart.normal(xi))
    h = 1e-6
    moved = [p_o + s * h * v_o[:3] + _exp_rot(v_o[3:], s * h) @ R0 @ r_obj for s in (1, -1)]
    assert np.abs((ext.G.T @ v_o)[:3] - (moved[0] - moved[1]) / (2 * h)).max() < 1e-9
    assert np.abs((ext.G.T @ v_o)[3:] - v_o[3:]).max() == 0.0


# ----- (2.18): the finger contact point and the object contact point stay together ----------------
def _object_pose(t, p0):
    """Prescribed object motion: translation and rotation about a fixed world axis."""
    axis = jnp.array([0.3, 0.8, -0.5]) / jnp.linalg.norm(jnp.array([0.3, 0.8, -0.5]))
    alpha, alpha_dot = 0.5 * t + 0.8 * t**2, 0.5 + 1.6 * t
    vel = jnp.array([0.02, -0.015, 0.01]) + jnp.array([0.05, 0.02, -0.05]) * t
    p = p0 + jnp.array([0.02, -0.015, 0.01]) * t + 0.5 * jnp.array([0.05, 0.02, -0.05]) * t**2
    return p, _rot(axis, alpha) @ R0, jnp.concatenate([vel, axis * alpha_dot])


def _planar_object_pose(t, p0):
    alpha, alpha_dot = 0.8 * t + 1.0 * t**2, 0.8 + 2.0 * t
    vel = jnp.array([0.05, 0.0, -0.03])
    R = _rot(jnp.array([0.0, 1.0, 0.0]), alpha + 0.3)
    return p0 + vel * t, R, jnp.concatenate([vel, jnp.array([0.0, alpha_dot, 0.0])])


def _joints(t, q0, amp):
    freq = jnp.linspace(2.0, 5.0, q0.shape[0])
    return q0 + amp * jnp.sin(freq * t), amp * freq * jnp.cos(freq * t)


@functools.partial(jax.jit, static_argnames=("kind", "drop_J_prime"))
def _rhs(chart, t, z, q0, p0, amp, kind, drop_J_prime=False):
    """z_dot for the passive joints z = [xi; theta; dl], solved from (2.18) given the finger's
    joint motion and the object's (for planar worlds from its x, z and omega_y rows)."""
    (fk, jac), ball = KINDS[kind]
    planar = kind != "3d"
    pose = _planar_object_pose if planar else _object_pose
    d, nt = chart.dim, ck.BALLS[ball]
    rows = jnp.array([0, 2, 4]) if planar else jnp.arange(6)
    q, qd = _joints(t, q0, amp)
    _, R_f = fk(q)
    _, R_o, v_o = pose(t, p0)
    ext = ck.extended_finger(chart, z[:d], z[d:d + nt], R_o, R_f, L_REST, z[-1], ball)
    J_eta = ext.J_eta
    if drop_J_prime:
        J_eta = jnp.concatenate([-ext.J_xi, ext.J_theta], axis=1)
    A = jnp.concatenate([J_eta, ext.J_dl[:, None]], axis=1)
    b = ext.G.T @ v_o - jac(q) @ qd
    return jnp.linalg.solve(A[rows], b[rows])


@functools.partial(jax.jit, static_argnames=("kind",))
def _residual(chart, t, z, q0, p0, amp, kind):
    (fk, _), ball = KINDS[kind]
    pose = _object_pose if kind == "3d" else _planar_object_pose
    d, nt = chart.dim, ck.BALLS[ball]
    p_f, R_f = fk(_joints(t, q0, amp)[0])
    p_o, R_o, _ = pose(t, p0)
    return ck.contact_residual(chart, z[:d], z[d:d + nt], p_o, R_o, p_f, R_f, L_REST, z[-1], ball)


def _integrate(chart, z0, q0, p0, amp, *, kind, drop_J_prime=False, steps=200, dt=1e-3):
    """RK4 of the passive joints under (2.18); returns z(T), the largest closure residual along
    the way and the range of dl."""
    f = lambda t, z: _rhs(chart, t, z, q0, p0, amp, kind, drop_J_prime)
    z = z0
    worst = float(jnp.abs(_residual(chart, 0.0, z, q0, p0, amp, kind)).max())
    dls = [float(z[-1])]
    for i in range(steps):
        t = i * dt
        k1 = f(t, z)
        k2 = f(t + dt / 2, z + dt / 2 * k1)
        k3 = f(t + dt / 2, z + dt / 2 * k2)
        k4 = f(t + dt, z + dt * k3)
        z = z + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        worst = max(worst, float(jnp.abs(_residual(chart, t + dt, z, q0, p0, amp, kind)).max()))
        dls.append(float(z[-1]))
    return np.asarray(z), worst, (min(dls), max(dls))


def _initial_state(chart, xi0, kind, dl0=0.010):
    (fk, _), ball = KINDS[kind]
    planar = kind != "3d"
    q0 = jnp.array([0.2, -0.4, 0.6]) if planar else jnp.array([0.3, -0.5, 0.4, 0.2, -0.3, 0.5])
    p_f, R_f = (np.asarray(x) for x in fk(q0))
    R_o0 = np.asarray(Rotation.from_rotvec([0, 0.3, 0]).as_matrix()) if planar else R0
    p_o0 = ck.consistent_object_position(chart, jnp.asarray(xi0), R_o0, p_f, L_REST, dl0)
    # the ball angles closing R_f R(theta) = R_o R_c^o(xi), from scipy (independent)
    R_rel = R_f.T @ R_o0 @ np.asarray(chart.gauss_frame(jnp.asarray(xi0)))
    if ball == "hinge_y_flipped":
        R_rel = R_rel @ np.diag([1.0, -1.0, -1.0])
    if planar:
        rotvec = Rotation.from_matrix(R_rel).as_rotvec()
        assert np.abs(rotvec[[0, 2]]).max() < 1e-12  # a pure rotation about y
        theta0 = rotvec[1:2]
    else:
        theta0 = Rotation.from_matrix(R_rel).as_euler("XYZ")
    z0 = jnp.concatenate([jnp.asarray(xi0), jnp.asarray(theta0), jnp.array([dl0])])
    return z0, q0, p_o0


@pytest.mark.parametrize(("name", "kind"), [
    ("sphere", "3d"), ("ellipsoid", "3d"), ("box", "3d"), ("cylinder", "3d"),
    ("planar_ellipse", "planar+y"), ("planar_rect", "planar-y")])
def test_passive_joints_moved_by_2_18_keep_the_finger_on_the_object_contact_point(name, kind):
    chart, xi0 = CHARTS[name]
    z0, q0, p0 = _initial_state(chart, xi0, kind)
    amp = jnp.full(q0.shape, 0.05)
    zT, worst, (dl_min, dl_max) = _integrate(chart, z0, q0, p0, amp, kind=kind)
    assert worst < 1e-9, worst
    # the contact really slid and rolled: xi, theta and dl all changed
    d = chart.dim
    assert np.abs(zT[:d] - np.asarray(z0[:d])).max() > 1e-3
    assert np.abs(zT[d:-1] - np.asarray(z0[d:-1])).max() > 1e-3
    assert abs(zT[-1] - float(z0[-1])) > 1e-4
    assert 0 < dl_min and dl_max < L_REST
    chart.check_domain(zT[:d])


@pytest.mark.parametrize(("name", "kind"), [("sphere", "3d"), ("planar_ellipse", "planar+y")])
def test_dropping_the_pad_term_J_xi_prime_breaks_the_contact_closure(name, kind):
    chart, xi0 = CHARTS[name]
    z0, q0, p0 = _initial_state(chart, xi0, kind)
    _, worst, _ = _integrate(chart, z0, q0, p0, jnp.full(q0.shape, 0.05), kind=kind,
                             drop_J_prime=True)
    assert worst > 1e-5, worst


# ----- (2.18) as a derivative of the closure residual, at random configurations -------------------
@functools.partial(jax.jit, static_argnames=("ball",))
def _residual_rate_check(chart, q, qd, xi, xid, theta, thd, dl, dld, p_o, R_o, v_o, ball):
    """(FD derivative of the residual, J_F q_dot + J_eta eta_dot + J_dl dl_dot - G^T v_o)."""
    fk, jac = FINGER

    def res(s):
        R = _rot(v_o[3:] / jnp.linalg.norm(v_o[3:]), s * jnp.linalg.norm(v_o[3:])) @ R_o
        p_f, R_f = fk(q + s * qd)
        return ck.contact_residual(chart, xi + s * xid, theta + s * thd, p_o + s * v_o[:3], R,
                                   p_f, R_f, L_REST, dl + s * dld, ball)

    h = 1e-6
    fd = (res(h) - res(-h)) / (2 * h)
    _, R_f = fk(q)
    ext = ck.extended_finger(chart, xi, theta, R_o, R_f, L_REST, dl, ball)
    pred = jac(q) @ qd + ext.J_eta @ jnp.concatenate([xid, thd]) + ext.J_dl * dld - ext.G.T @ v_o
    return fd, pred


@pytest.mark.parametrize("name", sorted(CHARTS))
@SETTINGS
@given(seed=st.integers(0, 2**31 - 1))
def test_closure_residual_rate_equals_the_extended_finger_kinematics_2_18(name, seed):
    rng = np.random.default_rng(seed)
    chart, xi0 = CHARTS[name]
    scale = {"box": [0.005, 0.005], "planar_rect": [0.005], "cylinder": [0.1, 0.005]}
    xi = jnp.asarray(xi0 + rng.standard_normal(chart.dim) * np.asarray(scale.get(name, 0.05)))
    q = jnp.asarray(rng.uniform(-1, 1, 6))
    R_o = Rotation.random(random_state=rng).as_matrix()
    p_f, R_f = (np.asarray(x) for x in FINGER[0](q))
    theta = ck.contact_angles(chart, xi, R_o, R_f)  # closes the orientation loop
    dl = rng.uniform(0.0, L_REST)
    p_o = rng.normal(size=3) * 0.1  # the position loop need not close: its rate is exact
    fd, pred = _residual_rate_check(
        chart, q, jnp.asarray(rng.normal(size=6)), xi, jnp.asarray(rng.normal(size=chart.dim)),
        theta, jnp.asarray(rng.normal(size=3)), dl, rng.normal(), p_o, R_o,
        jnp.asarray(rng.normal(size=6)), ball="xyz_euler")
    assert np.abs(np.asarray(fd) - np.asarray(pred)).max() < 1e-7


@pytest.mark.parametrize("name", ["sphere", "box", "ellipsoid", "cylinder"])
def test_J_eta_is_full_rank_and_with_J_dl_spans_all_six_directions(name):
    chart, xi = CHARTS[name]
    for theta in ([0.0, 0.0, 0.0], [0.4, -1.2, 2.0], [0.3, 1.4, -0.5]):
        ext = ck.extended_finger(chart, jnp.asarray(xi), jnp.asarray(theta), R0, R0.T, L_REST,
                                 0.005)
        s = np.linalg.svd(np.asarray(ext.J_eta), compute_uv=False)
        assert s.shape == (5,) and s.min() > 1e-3 * s.max()
        A = np.concatenate([ext.J_eta, ext.J_dl[:, None]], axis=1)
        assert abs(np.linalg.det(A)) > 1e-6
        assert abs(np.linalg.det(np.asarray(ext.G)) - 1.0) < 1e-12  # unit lower triangular


# ----- degenerate inputs --------------------------------------------------------------------------
def test_gradients_are_finite_at_degenerate_inputs():
    chart, xi = CHARTS["sphere"]
    xi = jnp.asarray(xi)

    @jax.jit
    def loss(xi, theta, dl, R_f):
        ext = ck.extended_finger(chart, xi, theta, R0, R_f, L_REST, dl)
        th = ck.contact_angles(chart, xi, R0, R_f)
        return jnp.sum(ext.J_eta) + jnp.sum(ext.G) + jnp.sum(ext.J_dl) + jnp.sum(th)

    grad = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3)))
    # R_f chosen so that R_f^T R_c is the identity or gimbal-locked (theta_2 = +-pi/2)
    R_c = np.asarray(ck.contact_frame(chart, xi, R0))
    up = Rotation.from_euler("XYZ", [0.3, np.pi / 2, 0.0]).as_matrix()
    down = Rotation.from_euler("XYZ", [-0.4, -np.pi / 2, 0.2]).as_matrix()
    for theta, dl, R_f in [([0.0, 0.0, 0.0], 0.0, R_c),  # zero pad compression, identity
                           ([0.2, np.pi / 2, -0.3], L_REST, R_c @ up.T),  # gimbal, full dl
                           ([0.2, -np.pi / 2, 0.1], 0.01, R_c @ down.T)]:
        gs = grad(xi, jnp.asarray(theta), jnp.asarray(dl), jnp.asarray(R_f))
        assert all(np.all(np.isfinite(g)) for g in gs)
    euler_grad = jax.jit(jax.grad(lambda R: jnp.sum(ck.euler_xyz_from_matrix(R))))
    for R in (np.eye(3), up, down, Rotation.from_euler("XYZ", [0, -np.pi / 2, 0]).as_matrix()):
        assert np.all(np.isfinite(euler_grad(jnp.asarray(R))))
    g = jax.grad(lambda R: ck.ball_angles(R, "hinge_y")[0])(jnp.eye(3))
    assert np.all(np.isfinite(g))


# ----- bad input ----------------------------------------------------------------------------------
_SPHERE = S.Sphere(0.05)
_XI = jnp.array([0.3, -0.4])


@pytest.mark.parametrize(
    ("call", "words"),
    [
        (lambda: ck.surface_jacobians(_SPHERE, jnp.array([2.0, 0.0]), R0), "outside the chart"),
        (lambda: ck.surface_jacobians(_SPHERE, jnp.array([0.1]), R0), r"shape \(2,\)"),
        (lambda: ck.contact_point(_SPHERE, _XI, jnp.zeros(2), R0), "p_o must have shape"),
        (lambda: ck.contact_frame(_SPHERE, _XI, np.eye(3)[:2]), "R_o must have shape"),
        (lambda: ck.contact_frame(_SPHERE, _XI, 2 * np.eye(3)), "not a rotation matrix"),
        (lambda: ck.extended_finger(_SPHERE, _XI, jnp.zeros(2), R0, R0, L_REST, 0.01),
         r"theta must have shape \(3,\)"),
        (lambda: ck.extended_finger(_SPHERE, _XI, jnp.zeros(3), R0, R0, L_REST, 0.03),
         "0 <= dl <= l"),
        (lambda: ck.extended_finger(_SPHERE, _XI, jnp.zeros(3), R0, R0, L_REST, -1e-3),
         "lost contact"),
        (lambda: ck.extended_finger(_SPHERE, _XI, jnp.zeros(3), R0, R0, -0.01, 0.0),
         "rest length l must be finite and positive"),
        (lambda: ck.extended_finger(_SPHERE, _XI, jnp.zeros(3), R0, R0, L_REST, 0.0,
                                    ball="xyz"), "valid: 'xyz_euler', 'hinge_y'"),
        (lambda: ck.extended_jacobians(jnp.zeros((2, 6, 4)), jnp.tile(R0, (2, 1, 1)), _SPHERE,
                                       jnp.zeros((2, 2)), jnp.zeros((2, 3)), R0, L_REST,
                                       jnp.zeros(2), ball=("xyz_euler", "hinge_y")),
         "same number of angles"),
        (lambda: ck.extended_jacobians(jnp.zeros((2, 6, 4)), jnp.tile(R0, (2, 1, 1)), _SPHERE,
                                       jnp.zeros((2, 2)), jnp.zeros((2, 3)), R0, L_REST,
                                       jnp.zeros(2), ball=("xyz_euler",)), "one per finger"),
        (lambda: ck.extended_finger("sphere", _XI, jnp.zeros(3), R0, R0, L_REST, 0.0),
         "surface chart"),
        (lambda: ck.extended_jacobians(jnp.zeros((2, 6, 4)), jnp.tile(R0, (2, 1, 1)), _SPHERE,
                                       jnp.zeros((3, 2)), jnp.zeros((2, 3)), R0, L_REST,
                                       jnp.zeros(2)), r"xi must have shape \(2, 2\)"),
        (lambda: ck.extended_jacobians(jnp.zeros((2, 6, 4)), jnp.tile(R0, (2, 1, 1)),
                                       (_SPHERE,) * 3, jnp.zeros((2, 2)), jnp.zeros((2, 3)), R0,
                                       L_REST, jnp.zeros(2)), "expected 2 charts"),
        (lambda: ck.extended_jacobians(jnp.zeros((2, 6, 4)), jnp.tile(R0, (2, 1, 1)),
                                       (_SPHERE, S.PlanarEllipse([0.1, 0.05])),
                                       jnp.zeros((2, 2)), jnp.zeros((2, 3)), R0, L_REST,
                                       jnp.zeros(2)), "same number of contact coordinates"),
        (lambda: ck.extended_jacobians(jnp.zeros((2, 3, 4)), jnp.tile(R0, (2, 1, 1)), _SPHERE,
                                       jnp.zeros((2, 2)), jnp.zeros((2, 3)), R0, L_REST,
                                       jnp.zeros(2)), r"J_F must have shape \(N, 6, n\)"),
        (lambda: ck.stack_object_twist(jnp.zeros(3), 2), r"v_o must have shape \(6,\)"),
    ],
)
def test_bad_input_raises_input_error_with_a_message(call, words):
    with pytest.raises(InputError, match=words):
        call()


def test_shape_errors_are_raised_under_jit_too():
    f = jax.jit(lambda xi: ck.extended_finger(_SPHERE, xi, jnp.zeros(3), R0, R0, L_REST, 0.0).G)
    with pytest.raises(InputError, match="shape"):
        f(jnp.zeros(3))


# ----- whole system (3.2) -------------------------------------------------------------------------
def test_extended_jacobians_place_each_finger_in_its_own_blocks():
    rng = np.random.default_rng(3)
    charts = (S.Sphere(0.05), S.BoxFace([0.05, 0.04, 0.03], "-z"), S.Ellipsoid([0.06, 0.04, 0.03]))
    N, n = 3, 6
    J_F = jnp.asarray(rng.normal(size=(N, 6, n)))
    R_f = jnp.asarray(Rotation.random(N, random_state=rng).as_matrix())
    xi = jnp.array([[0.3, -0.4], [0.01, 0.02], [-0.2, 0.7]])
    theta = jnp.asarray(rng.normal(size=(N, 3)))
    dl = jnp.array([0.0, 0.01, L_REST])
    out = ck.extended_jacobians(J_F, R_f, charts, xi, theta, R0, L_REST, dl)
    assert out.J_tilde.shape == (18, 6 + 15) and out.G_tilde.shape == (18, 18)
    assert out.J_dl.shape == (18, 3)
    assert np.abs(out.J_tilde[:, :n] - J_F.reshape(18, n)).max() == 0.0
    fingers = [ck.extended_finger(charts[j], xi[j], theta[j], R0, R_f[j], L_REST, dl[j])
               for j in range(N)]
    assert np.abs(out.J_tilde[:, n:] - block_diag(*[f.J_eta for f in fingers])).max() == 0.0
    assert np.abs(out.J_eta - block_diag(*[f.J_eta for f in fingers])).max() == 0.0
    assert np.abs(out.G_tilde - block_diag(*[f.G for f in fingers])).max() == 0.0
    assert np.abs(out.J_dl - block_diag(*[f.J_dl[:, None] for f in fingers])).max() == 0.0
    v_o = jnp.asarray(rng.normal(size=6))
    assert np.allclose(ck.stack_object_twist(v_o, N), np.tile(v_o, N))


SYSTEM_CHARTS = (S.Sphere(0.05), S.Ellipsoid([0.06, 0.04, 0.03]),
                 S.BoxFace([0.05, 0.05, 0.05], "+x"), S.Cylinder(0.03, 0.05),
                 S.BoxFace([0.05, 0.05, 0.05], "-y"))
SYSTEM_XI = np.array([[0.3, -0.4], [-0.2, 0.7], [0.01, -0.02], [1.0, 0.01], [0.02, 0.03]])


def _mujoco_tips(system, q):
    """Fingertip positions, rotations and (N, 6, n) Jacobians from MuJoCo C."""
    m = system.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = m.qpos0
    d.qpos[system.qpos_adr] = np.asarray(q)
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    p, R, J = [], [], []
    for sid in system.tip_site_ids:
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jp, jr, int(sid))
        p.append(d.site_xpos[sid].copy())
        R.append(d.site_xmat[sid].reshape(3, 3).copy())
        J.append(np.vstack([jp, jr])[:, system.dof_adr])
    return np.array(p), np.array(R), np.array(J)


def _system_state(system, seed):
    rng = np.random.default_rng(seed)
    N, n = system.n_fingers, system.n
    q = rng.uniform(-0.8, 0.8, n)
    R_o = Rotation.random(random_state=rng).as_matrix()
    _, R_f, _ = _mujoco_tips(system, q)
    xi = jnp.asarray(SYSTEM_XI)
    theta = jnp.stack([ck.contact_angles(SYSTEM_CHARTS[j], xi[j], R_o, R_f[j])
                       for j in range(N)])  # orientation loops closed
    dl = rng.uniform(0.0, L_REST, N)
    rates = dict(qd=rng.normal(size=n), xid=rng.normal(size=(N, 2)), thd=rng.normal(size=(N, 3)),
                 dld=rng.normal(size=N), v_o=rng.normal(size=6))
    return q, xi, theta, dl, np.array([0.6, 0.0, 0.5]), R_o, rates


def test_whole_system_form_3_2_matches_the_rate_of_the_closure_residuals_with_mujoco_c(two_arm):
    sysm = two_arm
    q, xi, theta, dl, p_o, R_o, r = _system_state(sysm, 7)
    N, n = sysm.n_fingers, sysm.n
    _, R_f, J_F = _mujoco_tips(sysm, q)
    ext = ck.extended_jacobians(J_F, R_f, SYSTEM_CHARTS, xi, theta, R_o, L_REST, dl)
    assert ext.J_tilde.shape == (6 * N, n + 5 * N)
    w = r["v_o"][3:]

    def res(s):
        p_f, R_f, _ = _mujoco_tips(sysm, q + s * r["qd"])
        return np.asarray(ck.extended_residual(
            p_f, R_f, SYSTEM_CHARTS, xi + s * r["xid"], theta + s * r["thd"],
            p_o + s * r["v_o"][:3], _exp_rot(w, s) @ R_o, L_REST, dl + s * r["dld"]))

    h = 1e-6
    fd = ((res(h) - res(-h)) / (2 * h)).reshape(-1)
    eta_dot = np.concatenate([r["xid"], r["thd"]], axis=1).reshape(-1)
    pred = (ext.J_tilde @ np.concatenate([r["qd"], eta_dot]) + ext.J_dl @ r["dld"]
            - ext.G_tilde.T @ ck.stack_object_twist(r["v_o"], N))
    assert np.abs(fd - np.asarray(pred)).max() < 1e-7
    assert np.abs(res(0.0)[:, 3:]).max() < 1e-12  # the orientation loops were closed


def test_extended_system_on_mjx_kinematics_agrees_with_mujoco_c(two_arm):
    sysm = two_arm
    q, xi, theta, dl, p_o, R_o, _ = _system_state(sysm, 11)
    p_f, R_f, J_F = _mujoco_tips(sysm, q)
    ref = ck.extended_jacobians(J_F, R_f, SYSTEM_CHARTS, xi, theta, R_o, L_REST, dl)
    ref_res = ck.extended_residual(p_f, R_f, SYSTEM_CHARTS, xi, theta, p_o, R_o, L_REST, dl)

    @jax.jit
    def f(q, xi, theta, R_o, dl, p_o):
        return ck.extended_system(sysm, q, SYSTEM_CHARTS, xi, theta, R_o, L_REST, dl, p_o=p_o)

    out = f(jnp.asarray(q), xi, theta, jnp.asarray(R_o), jnp.asarray(dl), jnp.asarray(p_o))
    for name in ("J_tilde", "G_tilde", "J_dl"):
        assert np.abs(np.asarray(getattr(out, name)) - np.asarray(getattr(ref, name))).max() < 1e-10
    assert np.abs(np.asarray(out.residual) - np.asarray(ref_res)).max() < 1e-12


def test_planar_world_grasp_closes_the_orientation_loops_with_its_charts():
    """The planar world's initial grasp of the box (its own charts and IK) seen through this
    module: the charts reproduce its contact points (with xi = -u), hand 1 takes the plain
    hinge and hand 2 the flipped one, and the pad tip o_k = p_f - (l - dl) n lies on the
    normal through the contact point (the world leaves a soft-contact gap along n, below a
    millimetre)."""
    from armhand_jax.worlds import planar

    balls = ("hinge_y", "hinge_y", "hinge_y_flipped", "hinge_y_flipped")
    xml, _, meta = planar.build("box", planar.default_params("box"), None)
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_kinematics(m, d)
    o, c = meta["object"], meta["contacts"]
    charts = [S.PlanarRectangleFace(o["half_size"], f) for f in c["faces"]]
    b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, o["body"])
    p_o, R_o = d.xpos[b].copy(), d.xmat[b].reshape(3, 3).copy()
    sites = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, f"tip{f + 1}") for f in range(4)]
    p_f = np.array([d.site_xpos[i] for i in sites])
    R_f = np.array([d.site_xmat[i].reshape(3, 3) for i in sites])
    xi = -jnp.asarray(c["xi"])[:, None]
    for j in range(4):
        assert np.abs(charts[j].point(xi[j]) - c["point_object"][j]).max() < 1e-15
    theta = jnp.stack([ck.contact_angles(charts[j], xi[j], R_o, R_f[j], balls[j])
                       for j in range(4)])
    res = np.asarray(ck.extended_residual(p_f, R_f, charts, xi, theta, p_o, R_o,
                                          meta["pad"]["rest_length"],
                                          jnp.asarray(c["pad_compression"]), balls))
    n = np.array([R_o @ charts[j].normal(xi[j]) for j in range(4)])
    along = np.einsum("ij,ij->i", res[:, :3], n)
    assert np.abs(res[:, 3:]).max() < 1e-12
    assert np.abs(res[:, :3] - along[:, None] * n).max() < 1e-9
    assert np.abs(along).max() < 1e-3
