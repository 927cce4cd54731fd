"""armhand_jax.closure: form closure, frictional form closure and force closure (2.73)-(2.95),
on closed-form grasps, against a second LP solver (HiGHS) for the margin, Qhull's
Ferrari-Canny epsilon, finite differences, and hypothesis-generated grasps."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.optimize import linprog

from armhand_jax import InputError
from armhand_jax import closure as c
from armhand_jax import grasp as g

PROPS = settings(max_examples=15, deadline=None)
RES = float(np.sqrt(np.finfo(np.float64).eps))  # the margins' default resolution
BAND = 1e-6  # |eps_1| below this: too close to the boundary to compare two tolerances

PLANAR_F = np.zeros((6, 3))
PLANAR_F[1, 0] = PLANAR_F[3, 1] = PLANAR_F[5, 2] = 1.0  # no f_y, no rotation about x or z
AXES = np.array([1.0, 0.8, 0.6])


def unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def on_ellipsoid(theta, phi):
    """Points on the ellipsoid with semi-axes AXES and their outward unit normals."""
    v = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
    p = v * AXES
    return p, unit(p / AXES ** 2)


def random_ellipsoid_grasp(rng, n_c):
    return on_ellipsoid(np.arccos(rng.uniform(-1, 1, n_c)), rng.uniform(0, 2 * np.pi, n_c))


def pinwheel(z1, z2, x3, x4):
    """Four frictionless contacts on the square |x|, |z| <= 1: left, right, bottom, top."""
    r = np.array([[-1.0, 0, z1], [1, 0, z2], [x3, 0, -1], [x4, 0, 1]])
    n = np.array([[-1.0, 0, 0], [1, 0, 0], [0, 0, -1], [0, 0, 1]])
    return r, n


# Seven frictionless contacts on the cube [-1, 1]^3. By hand: the unit pushes -n_i weighted by
# LAMBDA_7 sum to zero force, and their moments r_i x (-n_i) weighted by LAMBDA_7 are
# (1,0,0), (0,1,0), (-.5,0,-.5), (-.5,0,.5), (0,-1,-1), (0,0,1), 0, summing to zero.
CUBE_R = np.array([[0, 0.5, -1], [0.5, 0, 1], [-0.5, -1, 0.5], [0.5, -1, 0.5], [1, -0.5, 0.5],
                   [-0.5, 1, 0], [-1, 0, 0]])
CUBE_N = np.array([[0, 0, -1], [0, 0, 1], [0, -1, 0], [0, -1, 0], [1, 0, 0], [0, 1, 0],
                   [-1, 0, 0.0]])
LAMBDA_7 = np.array([2.0, 2, 1, 1, 2, 2, 2])


def tripod(R=0.05):
    """Three contacts at 120 degrees on the equator of a sphere, normals outward."""
    a = 2 * np.pi * np.arange(3) / 3
    n = np.stack([np.cos(a), np.sin(a), np.zeros(3)], axis=1)
    return R * n, n


# --------------------------------------------------------------------------- closed forms


@pytest.mark.parametrize("mu", [0.1, 0.5, 1.0])
def test_planar_antipodal_grasp_closes_for_positive_friction_with_margin_mu(mu):
    # Under the planar constraint the reduced primitive wrenches (f_x, f_z, m_y / L) of
    # contacts at x = +-1 span the tetrahedron (-1, -+mu, +-mu), (1, +-mu, +-mu): its faces
    # (-mu, 1, 1) . x <= mu give the largest L1 ball the radius mu (mu <= 1).
    r = np.array([[1.0, 0, 0], [-1, 0, 0]])
    res = c.frictional_form_closure(r, r, mu, "hard_finger", PLANAR_F)
    assert res.closed and res.dim == 3 and res.rank == 3
    assert float(res.margin) == pytest.approx(mu - RES, abs=1e-10)
    eps = g.ferrari_canny(r, r, mu, "hard_finger", bilateral=PLANAR_F)
    assert eps <= float(res.margin) + RES <= np.sqrt(3) * eps  # L2 ball vs L1 ball


def test_planar_antipodal_grasp_does_not_close_without_friction():
    r = np.array([[1.0, 0, 0], [-1, 0, 0]])
    res = c.frictional_form_closure(r, r, 0.0, "hard_finger", PLANAR_F)
    assert not res.closed and res.rank == 1
    assert float(res.margin) < 0
    assert not c.form_closure(r, r, PLANAR_F).closed


@pytest.mark.parametrize("mu", [0.2, 0.8])
def test_3d_antipodal_grasp_closes_with_soft_fingers_but_hard_fingers_let_it_spin(mu):
    r = np.array([[0.04, 0, 0], [-0.04, 0, 0]])
    soft = c.frictional_form_closure(r, unit(r), mu, "soft_finger", nu=0.3)
    assert soft.closed and float(soft.margin) > 0
    # hard fingers cannot resist a moment about the contact axis (rank 5)
    hard = c.frictional_form_closure(r, unit(r), mu, "hard_finger")
    assert not hard.closed and hard.rank == 5 and float(hard.margin) < 0
    none = c.frictional_form_closure(r, unit(r), 0.0, "soft_finger", nu=0.3)
    assert not none.closed and float(none.margin) < 0


def test_planar_frictionless_grasps_close_exactly_when_the_pinwheel_condition_holds():
    # With equal forces on opposite faces, the moment balance is
    # lambda_1 (z1 - z2) + lambda_3 (x4 - x3) = 0: a positive solution with full rank exists
    # iff (z1 - z2)(x4 - x3) < 0.
    vals = [-0.5, 0.0, 0.5]
    seen = set()
    for z1 in vals:
        for z2 in vals:
            for x3 in vals:
                for x4 in vals:
                    r, n = pinwheel(z1, z2, x3, x4)
                    expected = (z1 - z2) * (x4 - x3) < 0
                    res = c.form_closure(r, n, PLANAR_F)
                    assert res.closed == expected, (z1, z2, x3, x4)
                    assert (float(res.margin) > 0) == expected, (z1, z2, x3, x4)
                    seen.add(expected)
    assert seen == {True, False}


def test_pinwheel_margin_is_the_l1_ball_of_its_tetrahedron_and_needs_the_constraint():
    r, n = pinwheel(0.5, -0.5, 0.5, -0.5)
    # reduced wrenches (1,0,.5), (-1,0,.5), (0,1,-.5), (0,-1,-.5): faces (0, +-1, +-1).x <= .5
    assert float(c.form_closure_margin(r, n, PLANAR_F, length=1.0)) == pytest.approx(
        0.5 - RES, abs=1e-10)
    free = c.form_closure(r, n)  # without the bilateral constraint it can move along y
    assert not free.closed and free.dim == 6 and float(free.margin) < 0


def test_seven_frictionless_contacts_hold_a_cube_in_form_closure():
    W = np.asarray(g.grasp_matrix(CUBE_R, CUBE_N, "frictionless"))
    np.testing.assert_allclose(W @ LAMBDA_7, 0.0, atol=1e-15)
    assert np.linalg.matrix_rank(W) == 6  # so N(G) is spanned by LAMBDA_7 > 0: (2.76) holds
    res = c.form_closure(CUBE_R, CUBE_N)
    assert res.closed and res.rank == 6 and float(res.margin) > 0.01
    np.testing.assert_allclose(res.weights, LAMBDA_7 / LAMBDA_7.sum(), atol=1e-8)
    for drop in range(7):  # six frictionless contacts never hold a 3D object
        keep = np.arange(7) != drop
        res6 = c.form_closure(CUBE_R[keep], CUBE_N[keep])
        assert not res6.closed and float(res6.margin) < 0


def test_hand_jacobian_hiding_the_squeeze_breaks_force_closure_but_not_frictional_closure():
    r, n = tripod()
    h_squeeze = (-n).reshape(-1)  # all fingers push inward: an internal force
    np.testing.assert_allclose(g.grasp_matrix(r, n) @ h_squeeze, 0.0, atol=1e-15)
    ffc = c.frictional_form_closure(r, n, 0.5)
    assert ffc.closed and float(ffc.margin) > 0
    J0 = np.random.default_rng(0).normal(size=(9, 9)) * 0.05
    fc = c.force_closure(r, n, 0.5, J0)
    assert fc.closed and fc.null_dim == 0 and float(fc.margin) > 0
    P = np.outer(h_squeeze, h_squeeze) / (h_squeeze @ h_squeeze)
    J = (np.eye(9) - P) @ J0  # J^T h_squeeze = 0: no joint torque can squeeze
    hidden = c.force_closure(r, n, 0.5, J)
    assert not hidden.closed and hidden.null_dim == 1 and float(hidden.margin) < 0
    assert float(hidden.margin) == pytest.approx(-RES, abs=1e-12)


def test_planar_force_closure_fails_when_the_joints_cannot_squeeze():
    r = np.array([[1.0, 0, 0], [-1, 0, 0]])
    J0 = np.random.default_rng(1).normal(size=(6, 6))
    ok = c.force_closure(r, r, 0.5, J0, bilateral=PLANAR_F)
    assert ok.closed and ok.null_dim == 0 and float(ok.margin) > 0
    h_squeeze = (-r).reshape(-1)  # in N(A_F G): the two fingers push toward each other
    np.testing.assert_allclose(g.grasp_matrix(r, r) @ h_squeeze, 0.0, atol=1e-15)
    P = np.outer(h_squeeze, h_squeeze) / (h_squeeze @ h_squeeze)
    hidden = c.force_closure(r, r, 0.5, (np.eye(6) - P) @ J0, bilateral=PLANAR_F)
    assert not hidden.closed and hidden.null_dim == 1 and float(hidden.margin) < 0
    assert c.frictional_form_closure(r, r, 0.5, bilateral=PLANAR_F).closed


# --------------------------------------------------------------------------- the margin


def highs_l1_margin(W):
    """Reference eps_1: min over the 2d faces of ||u||_inf = 1 of max_j u.w_j, by HiGHS."""
    d, m = W.shape
    best = np.inf
    for i in range(d):
        for s in (1.0, -1.0):
            others = [k for k in range(d) if k != i]
            cost = np.zeros(d)
            cost[-1] = 1.0
            A = np.hstack([W[others].T, -np.ones((m, 1))])
            res = linprog(cost, A_ub=A, b_ub=-s * W[i], method="highs",
                          bounds=[(-1, 1)] * (d - 1) + [(None, None)])
            best = min(best, res.fun)
    return best


@pytest.mark.parametrize("shape", [(6, 16), (3, 8)])
def test_interior_point_margin_matches_highs_on_random_wrench_sets(shape):
    rng = np.random.default_rng(2)
    errs = []
    for _ in range(6):
        W = rng.normal(size=shape) + rng.normal(size=(shape[0], 1)) * rng.uniform(0, 1.2)
        errs.append(abs(float(c.hull_margin(W, resolution=0.0)) - highs_l1_margin(W)))
    assert max(errs) < 1e-9


def test_interior_point_margin_is_accurate_in_float32_too():
    rng = np.random.default_rng(6)
    errs = []
    for _ in range(6):
        W = rng.normal(size=(6, 16)) + rng.normal(size=(6, 1)) * rng.uniform(0, 1.2)
        m32 = c.hull_margin(jnp.asarray(W, jnp.float32), resolution=0.0)
        assert m32.dtype == jnp.float32
        errs.append(abs(float(m32) - highs_l1_margin(W)))
    assert max(errs) < 2e-5


def test_margin_gradient_matches_finite_differences():
    rng = np.random.default_rng(3)
    r, n = tripod(R=1.0)
    r = r + rng.normal(size=r.shape) * 0.05  # generic, still closed
    f = jax.jit(lambda r, n: c.frictional_form_closure_margin(r, n, 0.5, length=1.0))
    gr, gn = jax.jit(jax.grad(lambda r, n: c.frictional_form_closure_margin(
        r, n, 0.5, length=1.0), (0, 1)))(jnp.asarray(r), jnp.asarray(n))
    assert float(f(r, n)) > 0.05
    h = 1e-5
    for _ in range(3):
        dr = rng.normal(size=r.shape)
        dn = rng.normal(size=n.shape)
        dn -= np.sum(dn * n, axis=1, keepdims=True) * n  # stay (to first order) unit
        fd = (float(f(r + h * dr, unit(n + h * dn))) - float(f(r - h * dr, unit(n - h * dn))))
        fd /= 2 * h
        assert float(np.sum(gr * dr) + np.sum(gn * dn)) == pytest.approx(fd, rel=1e-4, abs=1e-7)
    assert np.max(np.abs(gr)) > 1e-3


_FORM_BATCH = jax.jit(jax.vmap(lambda r, n: c.form_closure_margin(r, n)))
_FRIC_BATCH = jax.jit(jax.vmap(lambda r, n, mu: c.frictional_form_closure_margin(r, n, mu)))


def _agree(margin, verdict):
    eps1 = margin + RES
    return abs(eps1) < BAND or (margin > 0) == verdict


def test_batched_margins_agree_in_sign_with_the_lp_verdicts():
    rng = np.random.default_rng(4)
    grasps = [random_ellipsoid_grasp(rng, 10) for _ in range(32)]
    r = np.stack([x[0] for x in grasps])
    n = np.stack([x[1] for x in grasps])
    margins = np.asarray(_FORM_BATCH(r, n))
    verdicts = [c.form_closure(r[i], n[i]).closed for i in range(32)]
    assert all(_agree(m, v) for m, v in zip(margins, verdicts, strict=True))
    assert 0 < sum(verdicts) < 32

    grasps = [random_ellipsoid_grasp(rng, 3) for _ in range(32)]
    r = np.stack([x[0] for x in grasps])
    n = np.stack([x[1] for x in grasps])
    mu = rng.uniform(0, 1, 32)
    margins = np.asarray(_FRIC_BATCH(r, n, mu))
    results = [c.frictional_form_closure(r[i], n[i], mu[i]) for i in range(32)]
    assert all(_agree(m, res.closed) for m, res in zip(margins, results, strict=True))
    assert 0 < sum(res.closed for res in results) < 32
    # eps <= eps_1 <= sqrt(6) eps between Qhull's L2 ball and the L1 ball of the margin
    for i, res in enumerate(results):
        if res.closed:
            eps = g.ferrari_canny(r[i], n[i], mu[i])
            assert eps - 1e-9 <= margins[i] + RES <= np.sqrt(6) * eps + 1e-9


angles = hnp.arrays(np.float64, (10,), elements=st.floats(0, 1)).map(
    lambda a: np.arccos(1 - 2 * a))
phases = hnp.arrays(np.float64, (10,), elements=st.floats(0, 2 * np.pi))


@PROPS
@given(angles, phases)
def test_form_closure_margin_agrees_in_sign_with_the_verdict(theta, phi):
    r, n = on_ellipsoid(theta, phi)
    res = c.form_closure(r, n)
    assert _agree(float(res.margin), res.closed)


@PROPS
@given(angles, phases, st.floats(0, 1.2), st.sampled_from(["hard_finger", "soft_finger"]))
@example(theta=np.arccos(1 - 2 * np.array([0.0, 0.5, 1.0] + [1.0] * 7)), phi=np.zeros(10),
         mu=1.0, contact="soft_finger")  # two faces whose interior-point steps never move
def test_frictional_margin_agrees_in_sign_with_the_verdict(theta, phi, mu, contact):
    r, n = on_ellipsoid(theta[:3], phi[:3])
    res = c.frictional_form_closure(r, n, mu, contact, nu=0.2)
    assert _agree(float(res.margin), res.closed)


# --------------------------------------------------------------------------- degenerate


_J12 = np.random.default_rng(5).normal(size=(12, 12))


def _three_margins(r, n):
    return jnp.stack([c.form_closure_margin(r, n),
                      c.frictional_form_closure_margin(r, n, 0.4),
                      c.force_closure_margin(r, n, 0.4, _J12)])


_THREE_MARGINS = jax.jit(_three_margins)
_THREE_JAC = jax.jit(jax.jacrev(_three_margins, (0, 1)))  # shared by both cases


@pytest.mark.parametrize("case", ["normals_sum_to_zero", "parallel_normals"])
def test_margin_gradients_are_finite_at_degenerate_grasps(case):
    if case == "normals_sum_to_zero":
        r = np.array([[1.0, 0, 0], [-1, 0, 0], [0, 0.5, 0], [0, -0.5, 0]])
        n = unit(r)
    else:
        r = np.array([[0.0, 0, 1], [0.3, 0.2, 1], [-0.2, 0.4, 1], [0.1, -0.3, 1]])
        n = np.tile([0.0, 0, 1], (4, 1))
    vals = np.asarray(_THREE_MARGINS(r, n))
    assert np.all(np.isfinite(vals))
    assert vals[0] < 0  # four frictionless contacts never hold a 3D object
    if case == "parallel_normals":  # all pushes along -z: nothing resists lifting
        assert np.all(vals < 0)
    gr, gn = _THREE_JAC(jnp.asarray(r), jnp.asarray(n))
    assert np.all(np.isfinite(gr)) and np.all(np.isfinite(gn))


@PROPS
@given(hnp.arrays(np.float64, (4, 3), elements=st.floats(-1, 1)),
       hnp.arrays(np.float64, (3,), elements=st.floats(-1, 1)).filter(
           lambda v: np.linalg.norm(v) > 0.2).map(unit),
       hnp.arrays(np.bool_, (4,)), st.booleans())
def test_margin_gradients_are_finite_at_random_degenerate_grasps(r, v, flip, antipodal):
    n = np.where(flip[:, None], -v, v)  # parallel normals
    if antipodal:  # two antipodal pairs: normals sum to zero
        n = np.stack([v, -v, n[2], -n[2]])
    gr, gn = _THREE_JAC(jnp.asarray(r), jnp.asarray(n))
    assert np.all(np.isfinite(gr)) and np.all(np.isfinite(gn))


# --------------------------------------------------------------------------- bad input


def test_raises_on_contact_types_without_a_closure_test():
    r, n = tripod()
    with pytest.raises(InputError, match="'rigid' has no cone or closure test.*'hard_finger'"):
        c.frictional_form_closure(r, n, 0.5, "rigid")
    with pytest.raises(InputError, match="unknown contact type 'soft'.*'soft_finger'"):
        c.frictional_form_closure_margin(r, n, 0.5, "soft")


def test_raises_on_bad_closure_inputs():
    r, n = tripod()
    with pytest.raises(InputError, match="mu must be finite and >= 0"):
        c.frictional_form_closure(r, n, -0.5)
    with pytest.raises(InputError, match="same contacts"):
        c.form_closure(r, n[:2])
    with pytest.raises(InputError, match=r"hand_jacobian must have shape \(9, n_q\)"):
        c.force_closure(r, n, 0.5, np.zeros((6, 9)))
    with pytest.raises(InputError, match=r"shape \(6, n_rho\)"):
        c.form_closure(r, n, np.zeros((3, 3)))
    with pytest.raises(InputError, match="torsional friction coefficient nu"):
        c.frictional_form_closure(r, n, 0.5, "soft_finger")


def test_host_verdicts_refuse_tracing_and_point_to_the_margin():
    r, n = tripod()
    with pytest.raises(InputError, match="use form_closure_margin under jit"):
        jax.jit(lambda r: c.form_closure(r, n).margin)(r)
