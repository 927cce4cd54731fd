"""armhand_jax.grasp: grasp matrices, contact frames, friction cones, the force split,
frictionless residuals, the grasp cost and quality indices, checked against closed forms,
explicit cross products, second formulations, a KKT solve and finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from armhand_jax import InputError
from armhand_jax import grasp as g

PROPS = settings(max_examples=20, deadline=None)
CONTACTS = ["frictionless", "hard_finger", "soft_finger", "rigid"]
E = np.eye(3)


def unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def grasps(n_c):
    """Hypothesis strategy: (r, n), points in [-1, 1]^3 and random unit normals."""
    pts = hnp.arrays(np.float64, (n_c, 3), elements=st.floats(-1, 1))
    nrm = hnp.arrays(np.float64, (n_c, 3), elements=st.floats(-1, 1)).filter(
        lambda a: np.all(np.linalg.norm(a, axis=1) > 0.2))
    return st.tuples(pts, nrm.map(unit))


def random_grasp(seed, n_c):
    rng = np.random.default_rng(seed)
    return rng.uniform(-1, 1, (n_c, 3)), unit(rng.normal(size=(n_c, 3)))


def expected_columns(r, n, contact):
    """Grasp matrix built column by column from the wrench [f; r x f] of unit contact actions."""
    cols = []
    for ri, ni in zip(r, n, strict=True):
        if contact == "frictionless":
            cols.append(np.concatenate([-ni, np.cross(ri, -ni)]))
            continue
        for e in E:
            cols.append(np.concatenate([e, np.cross(ri, e)]))
        if contact == "soft_finger":
            cols.append(np.concatenate([np.zeros(3), ni]))
        if contact == "rigid":
            for e in E:
                cols.append(np.concatenate([np.zeros(3), e]))
    return np.stack(cols, axis=1)


def degenerate_grasps():
    """Normals summing to zero (antipodal pairs) and all-parallel normals."""
    r_anti = np.array([[1.0, 0, 0], [-1, 0, 0], [0, 0.5, 0], [0, -0.5, 0]])
    n_anti = unit(r_anti)
    r_par = np.array([[0.0, 0, 1], [0.3, 0.2, 1], [-0.2, 0.4, 1], [0.1, -0.3, 1]])
    n_par = np.tile([0.0, 0, 1], (4, 1))
    return [(r_anti, n_anti), (r_par, n_par)]


# --------------------------------------------------------------------------- grasp matrices


@pytest.mark.parametrize("contact", CONTACTS)
def test_grasp_matrix_columns_are_wrenches_of_unit_contact_actions(contact):
    r, n = random_grasp(0, 4)
    G = np.asarray(g.grasp_matrix(r, n, contact))
    np.testing.assert_allclose(G, expected_columns(r, n, contact), atol=1e-14)
    assert G.shape == (6, g.CONTACT_TYPES[contact] * 4)


@pytest.mark.parametrize("contact", CONTACTS)
def test_grasp_matrix_equals_full_grasp_matrix_times_selection_transposes(contact):
    r, n = random_grasp(1, 3)
    Gc = np.asarray(g.full_grasp_matrix(r))
    H = np.asarray(g.selection_matrices(jnp.asarray(n), contact))
    blocks = [Gc[:, 6 * i:6 * i + 6] @ H[i].T for i in range(3)]
    np.testing.assert_allclose(g.grasp_matrix(r, n, contact), np.hstack(blocks), atol=1e-14)


def test_frictionless_column_is_the_wrench_of_a_unit_push_along_minus_n():
    r = np.array([[0.0, 0.0, 0.5]])
    n = np.array([[0.0, 0.0, 1.0]])  # top face: the finger pushes down
    G = np.asarray(g.grasp_matrix(r, n, "frictionless"))
    np.testing.assert_allclose(G[:, 0], [0, 0, -1, 0, 0, 0], atol=1e-15)
    r = np.array([[1.0, 0.0, 0.0]])
    n = np.array([[0.0, 1.0, 0.0]])  # push along -y at x = 1: moment about z is -1
    np.testing.assert_allclose(g.grasp_matrix(r, n, "frictionless")[:, 0],
                               [0, -1, 0, 0, 0, -1], atol=1e-15)


def test_full_grasp_matrix_transfers_contact_wrenches_to_the_object_origin():
    from armhand_jax.spatial import wrench_transfer

    r, _ = random_grasp(2, 3)
    h = np.random.default_rng(3).normal(size=18)
    net = sum(np.asarray(wrench_transfer(jnp.asarray(r[i]))) @ h[6 * i:6 * i + 6]
              for i in range(3))
    np.testing.assert_allclose(g.full_grasp_matrix(r) @ h, net, atol=1e-13)


# --------------------------------------------------------------------------- contact frames


@PROPS
@given(hnp.arrays(np.float64, (3,), elements=st.floats(-1, 1)).filter(
    lambda v: np.linalg.norm(v) > 0.2))
def test_contact_frame_is_a_rotation_with_z_along_the_normal(v):
    n = unit(v)
    R = np.asarray(g.contact_frame(jnp.asarray(n)))
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(R[:, 2], n, atol=1e-15)


@pytest.mark.parametrize("n", [[0, 0, 1], [0, 0, -1], [1, 0, 0], [0, -1, 0], [0, 1, 0],
                               [1e-7, 1, 0], [0, 0.6, -0.8], [0.6, 0.0, 1e-17]])
def test_contact_frame_gradient_is_finite_for_every_unit_normal(n):
    n = unit(n)
    J = jax.jacfwd(g.contact_frame)(jnp.asarray(n))
    Jr = jax.jacrev(g.contact_frame)(jnp.asarray(n))
    assert np.all(np.isfinite(J)) and np.all(np.isfinite(Jr))
    np.testing.assert_allclose(J, Jr, atol=1e-12)
    # The frame is orthonormal for unit n, so its derivative along a tangent direction
    # keeps it orthonormal to first order: R^T dR is skew for every tangent dn.
    R = np.asarray(g.contact_frame(jnp.asarray(n)))
    t = R[:, 0]
    dR = np.asarray(J) @ t
    S = R.T @ dR
    np.testing.assert_allclose(S, -S.T, atol=1e-12)


def test_contact_frame_is_continuous_across_the_coordinate_planes():
    # a path of normals through n_z = 0 and n_x = 0 (box side faces, planar worlds)
    a = np.linspace(-0.3, 0.3, 601)
    for path in (np.stack([np.cos(a), 0.3 + 0 * a, np.sin(a)], 1),
                 np.stack([np.sin(a), 0.2 + 0 * a, np.cos(a)], 1)):
        R = np.asarray(g.contact_frames(jnp.asarray(unit(path))))
        step = np.max(np.abs(np.diff(R, axis=0)))
        assert step < 5 * (a[1] - a[0])


def test_contact_frame_of_a_planar_world_keeps_t_in_the_plane():
    n = unit([[1.0, 0, 0.3], [-0.2, 0, -1], [0, 0, 1]])
    R = np.asarray(g.contact_frames(jnp.asarray(n)))
    np.testing.assert_allclose(R[:, 1, 0], 0.0, atol=1e-15)  # t has no y component
    np.testing.assert_allclose(R[:, :, 1], np.tile([0, 1.0, 0], (3, 1)), atol=1e-15)


# --------------------------------------------------------------------------- friction cones


@PROPS
@given(grasps(3), hnp.arrays(np.float64, (3, 4), elements=st.floats(-2, 2)),
       st.floats(0, 1.5), st.floats(0.05, 1.0))
def test_friction_cone_margins_match_2_68_and_2_69_in_contact_coordinates(rn, c, mu, nu):
    _, n = rn
    R = np.asarray(g.contact_frames(jnp.asarray(n)))
    f_n = c[:, 0]
    f_t_vec = c[:, 1:3]
    f = np.einsum("cij,cj->ci", R[:, :, :2], f_t_vec) - f_n[:, None] * n
    m_t = c[:, 3] * 0.3
    a = 0.7
    ft = np.linalg.norm(f_t_vec, axis=1)
    hf = np.asarray(g.friction_cone_margin(f, n, mu, "hard_finger"))
    np.testing.assert_allclose(hf, mu * f_n - ft, atol=1e-12)
    sf = np.asarray(g.friction_cone_margin(np.column_stack([f, m_t]), n, mu, "soft_finger",
                                           nu=nu, length=a))
    np.testing.assert_allclose(sf, mu * (f_n - np.abs(m_t) / (a * nu)) - ft, atol=1e-12)
    inside = np.asarray(g.in_friction_cone(np.column_stack([f, m_t]), n, mu, "soft_finger",
                                           nu=nu, length=a))
    if mu > 1e-6:  # (2.69) as written, with f_n the compressive normal force
        direct = ft / mu + np.abs(m_t) / (a * nu) <= f_n
        clear = np.abs(ft / mu + np.abs(m_t) / (a * nu) - f_n) > 1e-9
        np.testing.assert_array_equal(inside[clear], direct[clear])


def test_frictionless_and_rigid_cones():
    n = unit([[0, 0, 1.0], [1, 0, 0]])
    np.testing.assert_allclose(g.friction_cone_margin([[2.0], [-1.0]], n, 0.0, "frictionless"),
                               [2.0, -1.0])
    assert np.all(np.isinf(g.friction_cone_margin(np.zeros((2, 6)), n, 0.3, "rigid")))


def test_pyramid_edges_lie_on_the_cone_and_their_combinations_inside_it():
    _, n = random_grasp(4, 3)
    mu = np.array([0.2, 0.5, 1.0])
    edges = np.asarray(g.friction_pyramid(n, mu, k=6))
    assert edges.shape == (3, 6, 3)
    np.testing.assert_allclose(-np.einsum("cki,ci->ck", edges, n), 1.0, atol=1e-14)
    for j in range(6):
        np.testing.assert_allclose(g.friction_cone_margin(edges[:, j], n, mu), 0.0, atol=1e-14)
    lam = np.random.default_rng(5).uniform(0, 1, (50, 6))
    for w in lam:
        f = np.einsum("k,cki->ci", w, edges)
        assert np.all(np.asarray(g.friction_cone_margin(f, n, mu)) >= -1e-12)


def test_friction_cone_margin_gradient_is_finite_at_zero_tangential_force():
    n = unit([[0.0, 0.0, 1.0]])
    grad = jax.grad(lambda f: g.friction_cone_margin(f, n, 0.5).sum())(jnp.array([[0, 0, -1.0]]))
    assert np.all(np.isfinite(grad))
    np.testing.assert_allclose(grad, [[0, 0, -0.5]])


# --------------------------------------------------------------------------- force split


_PINV = jax.jit(g.weighted_pinv)
_SPLIT = jax.jit(lambda G, h, w: (g.null_space_projector(G, w, 0.0),
                                  g.decompose_forces(G, h, w, 0.0)))


def _full_rank(r, n, contact):
    G = expected_columns(r, n, contact)  # the grasp matrix, checked above
    s = np.linalg.svd(G, compute_uv=False)
    return G, (s.size == 6 and s[-1] > 0.05)


@PROPS
@given(grasps(7), st.sampled_from(CONTACTS),
       hnp.arrays(np.float64, (42,), elements=st.floats(0.2, 5.0)))
def test_weighted_pinv_is_a_right_inverse_of_a_full_rank_grasp_matrix(rn, contact, w):
    r, n = rn
    G, ok = _full_rank(r, n, contact)
    assume(ok)
    m = G.shape[1]
    w = w[:m]
    exact = np.asarray(_PINV(G, w, 0.0))
    np.testing.assert_allclose(G @ exact, np.eye(6), atol=1e-9)
    s_min = np.linalg.svd(G * np.sqrt(1.0 / w), compute_uv=False)[-1]
    damped = np.asarray(_PINV(G, w, g.DEFAULT_DAMPING))
    bound = 10 * g.DEFAULT_DAMPING ** 2 / s_min ** 2 + 1e-12
    assert np.max(np.abs(G @ damped - np.eye(6))) < bound


def test_weighted_pinv_gives_the_least_weighted_norm_forces_of_a_kkt_solve():
    r, n = random_grasp(6, 4)
    G = np.asarray(g.grasp_matrix(r, n, "soft_finger"))
    m = G.shape[1]
    A = np.random.default_rng(7).normal(size=(m, m))
    W = A @ A.T + m * np.eye(m)
    wrench = np.random.default_rng(8).normal(size=6)
    kkt = np.block([[W, G.T], [G, np.zeros((6, 6))]])
    h_ref = np.linalg.solve(kkt, np.concatenate([np.zeros(m), wrench]))[:m]
    np.testing.assert_allclose(g.external_forces(G, wrench, W, damping=0.0), h_ref, atol=1e-10)
    np.testing.assert_allclose(g.external_forces(G, wrench, np.ones(m), damping=0.0),
                               np.linalg.pinv(G) @ wrench, atol=1e-10)


@PROPS
@given(grasps(4), st.sampled_from(["hard_finger", "soft_finger"]),
       hnp.arrays(np.float64, (16,), elements=st.floats(0.2, 5.0)),
       hnp.arrays(np.float64, (16,), elements=st.floats(-3, 3)))
def test_null_projector_is_idempotent_and_its_range_gives_zero_net_wrench(rn, contact, w, h):
    r, n = rn
    G, ok = _full_rank(r, n, contact)
    assume(ok)
    m = G.shape[1]
    w, h = w[:m], h[:m]
    N, (h_e, h_i) = jax.tree.map(np.asarray, _SPLIT(G, h, w))
    np.testing.assert_allclose(N @ N, N, atol=1e-9)
    np.testing.assert_allclose(G @ N, 0.0, atol=1e-9)
    np.testing.assert_allclose(h_e + h_i, h, atol=1e-12)
    np.testing.assert_allclose(G @ h_i, 0.0, atol=1e-9)
    np.testing.assert_allclose(G @ h_e, G @ h, atol=1e-9)
    assert abs(h_e @ (w * h_i)) < 1e-8 * (1 + np.abs(h) @ (w * np.abs(h)))


def test_internal_force_basis_is_orthonormal_and_spans_the_null_space():
    r, n = random_grasp(9, 4)
    G = np.asarray(g.grasp_matrix(r, n, "hard_finger"))
    B = np.asarray(g.internal_force_basis(G))
    assert B.shape == (12, 6)
    np.testing.assert_allclose(B.T @ B, np.eye(6), atol=1e-12)
    np.testing.assert_allclose(G @ B, 0.0, atol=1e-12)
    # frictionless contacts with parallel normals: G has rank 3, so N(G) has dimension 1
    r_par, n_par = degenerate_grasps()[1]
    Gp = np.asarray(g.grasp_matrix(r_par, n_par, "frictionless"))
    Bp = np.asarray(g.internal_force_basis(Gp))
    assert Bp.shape == (4, 4 - np.linalg.matrix_rank(Gp)) == (4, 1)
    np.testing.assert_allclose(Gp @ Bp, 0.0, atol=1e-12)


# --------------------------------------------------------------------------- residuals, cost


def test_frictionless_residuals_on_a_box_match_the_closed_form():
    a, b, z1, z2 = 0.3, 0.2, 0.05, -0.08
    r = np.array([[-a, 0, z1], [a, 0, z2], [0, 0, b]])
    n = np.array([[-1.0, 0, 0], [1, 0, 0], [0, 0, 1]])
    eps_f, eps_m = g.frictionless_residuals(r, n)
    # sum n = e_z; r x n = (0, -z1, 0) + (0, z2, 0) + 0
    assert float(eps_f) == pytest.approx(0.5)
    assert float(eps_m) == pytest.approx(0.5 * (z2 - z1) ** 2)
    U = float(g.grasp_cost(r, n))
    assert U == pytest.approx(np.expm1(0.5 + 0.5 * (z2 - z1) ** 2 / np.sum(r ** 2)))
    assert float(g.grasp_cost(r[:2] * [1, 0, 0], n[:2])) == pytest.approx(0.0, abs=1e-15)


def _cost_from_grasp_matrix(r, n):
    """A second formulation of U (4.8): the frictionless net wrench of unit pushes."""
    w = g.grasp_matrix(r, n, "frictionless") @ jnp.ones(r.shape[0])
    return jnp.expm1(0.5 * w[:3] @ w[:3] + 0.5 * (w[3:] @ w[3:]) / jnp.sum(r * r))


def test_grasp_cost_gradient_agrees_with_a_grasp_matrix_formulation():
    r, n = (jnp.asarray(x) for x in random_grasp(10, 4))
    np.testing.assert_allclose(g.grasp_cost(r, n), _cost_from_grasp_matrix(r, n), rtol=1e-13)
    grads = jax.jit(jax.grad(g.grasp_cost, (0, 1)))(r, n)
    grads2 = jax.jit(jax.grad(_cost_from_grasp_matrix, (0, 1)))(r, n)
    for a, b in zip(grads, grads2, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12)


def _elliptic_cylinder(uv, a=0.3, b=0.2):
    """Chart of an elliptic cylinder: c(u, v) and its outward unit normal (orthogonal u, v)."""
    u, v = uv[0], uv[1]
    c = jnp.stack([a * jnp.cos(u), b * jnp.sin(u), v])
    nn = jnp.stack([b * jnp.cos(u), a * jnp.sin(u), 0.0 * u])
    return c, nn / jnp.linalg.norm(nn)


@jax.jit
def _b1_comparison(uv):
    """Virtual forces from the package and from Appendix B.1 on an elliptic-cylinder chart."""
    chart = jax.vmap(_elliptic_cylinder)
    r, n = chart(uv)
    dc = jax.vmap(jax.jacfwd(lambda q: _elliptic_cylinder(q)[0]))(uv)  # (n_c, 3, 2)
    dnn = jax.vmap(jax.jacfwd(lambda q: _elliptic_cylinder(q)[1]))(uv)
    h2 = jnp.sum(dc * dc, axis=1)  # (n_c, 2): h_u^2, h_v^2
    # the normal field's derivative on the tangent plane, from the chart
    dn_dr = jnp.einsum("cij,ckj,cj->cik", dnn, dc, 1.0 / h2)
    f_virt = g.virtual_forces(r, n, dn_dr)
    # Appendix B.1: grad = f_u u_hat + f_v v_hat with f_u = (1/h_u) dU/du, u_hat = c_u / h_u
    dU = jax.grad(lambda q: g.grasp_cost(*chart(q)))(uv)
    grad_b1 = jnp.einsum("cj,cij->ci", dU / h2, dc)
    return f_virt, grad_b1, n


def test_virtual_forces_match_appendix_b1_on_a_curved_surface():
    uv = jnp.array([[0.3, 0.05], [2.9, -0.1], [4.0, 0.12], [5.5, 0.0]])
    f_virt, grad_b1, n = (np.asarray(x) for x in _b1_comparison(uv))
    np.testing.assert_allclose(f_virt, -grad_b1, atol=1e-12)
    np.testing.assert_allclose(np.sum(f_virt * n, axis=1), 0.0, atol=1e-14)
    assert np.max(np.abs(f_virt)) > 1e-3  # the comparison is not between zeros


def test_virtual_forces_on_flat_faces_match_finite_differences_of_the_cost():
    r = np.array([[-0.3, 0.05, 0.04], [0.3, -0.02, -0.07], [0.1, 0.0, 0.2], [-0.05, 0.02, -0.2]])
    n = np.array([[-1.0, 0, 0], [1, 0, 0], [0, 0, 1], [0, 0, -1]])
    f = np.asarray(g.virtual_forces(r, n))
    h = 1e-6
    for i in range(4):
        for e in E:
            if abs(e @ n[i]) > 0.5:
                assert abs(f[i] @ e) < 1e-15
                continue
            rp, rm = r.copy(), r.copy()
            rp[i] += h * e
            rm[i] -= h * e
            fd = -(float(g.grasp_cost(rp, n)) - float(g.grasp_cost(rm, n))) / (2 * h)
            assert f[i] @ e == pytest.approx(fd, rel=1e-6, abs=1e-10)


# --------------------------------------------------------------------------- quality indices


def test_singular_value_indices_match_numpy_on_the_moment_normalised_matrix():
    r, n = random_grasp(11, 3)
    G = np.asarray(g.grasp_matrix(r, n, "hard_finger"))
    L = 0.4
    s = np.linalg.svd(np.diag([1, 1, 1, 1 / L, 1 / L, 1 / L]) @ G, compute_uv=False)
    assert float(g.min_singular_value(G, L)) == pytest.approx(s[-1], rel=1e-12)
    assert float(g.isotropy(G, L)) == pytest.approx(s[-1] / s[0], rel=1e-12)
    assert float(g.min_singular_value(G[:, :5])) == 0.0


def _pinwheel(z1, z2, x3, x4):
    r = np.array([[-1.0, 0, z1], [1, 0, z2], [x3, 0, -1], [x4, 0, 1]])
    n = np.array([[-1.0, 0, 0], [1, 0, 0], [0, 0, -1], [0, 0, 1]])
    return r, n


PLANAR_F = np.zeros((6, 3))
PLANAR_F[1, 0] = PLANAR_F[3, 1] = PLANAR_F[5, 2] = 1.0  # no f_y, no rotation about x or z


def test_ferrari_canny_of_a_planar_pinwheel_grasp_matches_its_tetrahedron():
    # Reduced wrenches (f_x, f_z, m_y): (1,0,.5), (-1,0,.5), (0,1,-.5), (0,-1,-.5); each face
    # of their tetrahedron lies at distance 1/(2 sqrt 2) from the origin.
    r, n = _pinwheel(0.5, -0.5, 0.5, -0.5)
    eps = g.ferrari_canny(r, n, bilateral=PLANAR_F, length=1.0, contact="frictionless")
    assert eps == pytest.approx(1 / (2 * np.sqrt(2)), rel=1e-12)
    assert g.ferrari_canny(r, n, contact="frictionless") == 0.0  # free out of the plane
    assert g.ferrari_canny(*_pinwheel(0.5, -0.5, -0.5, 0.5), bilateral=PLANAR_F,
                           contact="frictionless") == 0.0


@pytest.mark.parametrize("mu", [0.1, 0.5, 1.0])
def test_ferrari_canny_of_a_planar_antipodal_grasp_is_mu_over_sqrt_mu2_plus_2(mu):
    # Reduced primitive wrenches (f_x, f_z, m_y / L) of contacts at x = +-1 with normals +-x:
    # (-1, -c, c) and (1, c, c), c in [-mu, mu]; the tetrahedron of the four extreme ones has
    # its faces at distance mu / sqrt(mu^2 + 2).
    r = np.array([[1.0, 0, 0], [-1, 0, 0]])
    eps = g.ferrari_canny(r, r, mu, "hard_finger", bilateral=PLANAR_F)
    assert eps == pytest.approx(mu / np.sqrt(mu ** 2 + 2), rel=1e-9)


def test_ferrari_canny_ball_lies_inside_the_wrench_hull_and_is_unit_invariant():
    ax = np.array([1.0, 0.8, 0.6])
    rng = np.random.default_rng(12)
    for _ in range(20):
        v = unit(rng.normal(size=(3, 3)))
        r, n = v * ax, unit(v / ax)
        eps = g.ferrari_canny(r, n, 0.6, "hard_finger")
        if eps > 0:
            break
    assert eps > 0
    W = np.asarray(g.primitive_wrenches(r, n, 0.6, "hard_finger"))
    u = unit(rng.normal(size=(20000, 6)))
    assert np.min(np.max(u @ W, axis=1)) >= eps - 1e-12  # support function >= eps everywhere
    assert g.ferrari_canny(10 * r, n, 0.6, "hard_finger") == pytest.approx(eps, rel=1e-9)


# --------------------------------------------------------------------------- degenerate inputs


def _degenerate_losses(r, n):
    G = g.grasp_matrix(r, n, "frictionless")
    Gh = g.grasp_matrix(r, n, "hard_finger")
    h = jnp.ones(4)
    h_e, h_i = g.decompose_forces(G, h)
    eps_f, eps_m = g.frictionless_residuals(r, n)
    f = g.virtual_forces(r, n)
    W = g.primitive_wrenches(r, n, 0.3, "soft_finger", nu=0.2)
    return jnp.stack([
        h_e.sum(), (h_i ** 2).sum(), eps_f + eps_m, g.grasp_cost(r, n), (f ** 2).sum(),
        g.min_singular_value(Gh), g.isotropy(Gh), g.min_singular_value(G),
        W.sum(), jnp.sum(g.null_space_projector(Gh) ** 2),
        g.friction_cone_margin(-n, n, 0.5).sum()])


# one compilation shared by all degenerate cases (same shapes)
_DEGENERATE_JAC = jax.jit(jax.jacrev(_degenerate_losses, argnums=(0, 1)))


@pytest.mark.parametrize("case", [0, 1], ids=["normals_sum_to_zero", "parallel_normals"])
def test_gradients_are_finite_at_degenerate_grasps(case):
    r, n = (jnp.asarray(x) for x in degenerate_grasps()[case])
    Jr, Jn = _DEGENERATE_JAC(r, n)
    assert np.all(np.isfinite(Jr)) and np.all(np.isfinite(Jn))
    assert np.all(np.isfinite(jax.jit(_degenerate_losses)(r, n)))


unit_vectors = hnp.arrays(np.float64, (3,), elements=st.floats(-1, 1)).filter(
    lambda v: np.linalg.norm(v) > 0.2).map(unit)


@PROPS
@given(hnp.arrays(np.float64, (4, 3), elements=st.floats(-1, 1)), unit_vectors,
       hnp.arrays(np.bool_, (4,)), st.booleans())
def test_gradients_are_finite_at_random_degenerate_grasps(r, v, flip, antipodal):
    # parallel normals (+-v, random signs), or two antipodal pairs (normals summing to zero)
    n = np.where(flip[:, None], -v, v)
    if antipodal:
        n = np.stack([v, -v, n[2], -n[2]])
    Jr, Jn = _DEGENERATE_JAC(jnp.asarray(r), jnp.asarray(n))
    assert np.all(np.isfinite(Jr)) and np.all(np.isfinite(Jn))


# --------------------------------------------------------------------------- bad input


def test_raises_on_unknown_contact_type_listing_valid_ones_closest_first():
    r, n = random_grasp(13, 2)
    with pytest.raises(InputError, match=r"unknown contact type 'hard_fingr'.*'hard_finger', "):
        g.grasp_matrix(r, n, "hard_fingr")
    with pytest.raises(InputError, match="valid contact types: .*'rigid'"):
        g.selection_matrices(jnp.asarray(n), "welded")


def test_raises_on_mismatched_or_malformed_shapes():
    r, n = random_grasp(14, 3)
    with pytest.raises(InputError, match="same contacts: r has 3 rows, n has 2"):
        g.grasp_matrix(r, n[:2])
    with pytest.raises(InputError, match=r"r must have shape \(n_c, 3\), got \(3, 2\)"):
        g.grasp_matrix(r[:, :2], n)
    with pytest.raises(InputError, match=r"shape \(3, 3\) or \(9,\)"):
        g.friction_cone_margin(np.zeros((3, 4)), n, 0.5)
    with pytest.raises(InputError, match=r"h must have shape \(9,\)"):
        g.decompose_forces(g.grasp_matrix(r, n), np.zeros(8))
    with pytest.raises(InputError, match=r"weights must have shape"):
        g.weighted_pinv(g.grasp_matrix(r, n), np.ones(4))
    with pytest.raises(InputError, match=r"mu must be a scalar or have shape \(3,\)"):
        g.friction_pyramid(n, [0.1, 0.2])


def test_raises_on_zero_or_non_unit_normals():
    r, n = random_grasp(15, 3)
    n0 = n.copy()
    n0[1] = 0.0
    with pytest.raises(InputError, match=r"normal\(s\) \[1\] are zero"):
        g.grasp_matrix(r, n0, "frictionless")
    with pytest.raises(InputError, match=r"normal\(s\) \[0, 1, 2\] are not unit.*n / \|n\|"):
        g.frictionless_residuals(r, 2 * n)
    n_nan = n.copy()
    n_nan[2, 0] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        g.grasp_cost(r, n_nan)


def test_raises_on_negative_friction_and_missing_soft_finger_parameters():
    r, n = random_grasp(16, 2)
    with pytest.raises(InputError, match=r"mu must be finite and >= 0, got \[-0.1\]"):
        g.friction_pyramid(n, -0.1)
    with pytest.raises(InputError, match=r"got \[-0.2\] \(contacts \[1\]\)"):
        g.primitive_wrenches(r, n, [0.3, -0.2])
    with pytest.raises(InputError, match="torsional friction coefficient nu"):
        g.primitive_wrenches(r, n, 0.3, "soft_finger")
    with pytest.raises(InputError, match="characteristic length a"):
        g.friction_cone_margin(np.zeros((2, 4)), n, 0.3, "soft_finger", nu=0.1)
    with pytest.raises(InputError, match="k >= 3"):
        g.friction_pyramid(n, 0.3, k=2)


def test_raises_on_bad_bilateral_constraint_matrices():
    with pytest.raises(InputError, match=r"shape \(6, n_rho\)"):
        g.wrench_space(np.zeros((5, 2)))
    F = np.zeros((6, 2))
    F[0, 0] = F[0, 1] = 1.0
    with pytest.raises(InputError, match="independent"):
        g.wrench_space(F)


def test_checks_are_skipped_for_traced_values_but_shapes_still_checked():
    r, n = random_grasp(17, 2)
    f = jax.jit(lambda r, n: g.grasp_cost(r, n))
    assert np.isfinite(f(r, 2 * n))  # values cannot be checked under jit
    with pytest.raises(InputError, match="same contacts"):
        f(r, n[:1])
