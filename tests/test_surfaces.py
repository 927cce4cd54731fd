"""Surface charts (thesis 2.3.1): Gauss frames (2.8), normals, tangents, curvature and C(xi) (2.11).

References: the implicit surface function of each shape (its normalized gradient is the normal),
central finite differences of the chart and of the Gauss frame, and closed-form curvatures.
Each check evaluates a batch of points with one jitted, vmapped function per chart type.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from armhand_jax import InputError
from armhand_jax import surfaces as S

B = 24  # points per hypothesis example
SETTINGS = settings(max_examples=12, deadline=None)


# ----- the cases: chart factory from 3 size draws in [1, 2], domain box, implicit function --------
def _sphere(s):
    return S.Sphere(0.05 * s[0])


def _ellipsoid(s):
    return S.Ellipsoid(0.04 * s)


def _cylinder(s):
    return S.Cylinder(0.03 * s[0], 0.05 * s[1])


def _lat_lon_box(chart):
    return np.array([-1.45, -10.0]), np.array([1.45, 10.0])


def _box_domain(chart):
    k, _, iu, iv = S._BOX_FACES[chart.face]
    h = np.asarray(chart.half_extents)
    return -np.array([h[iu], h[iv]]), np.array([h[iu], h[iv]])


def _planar_rect_domain(chart):
    k = S._PLANAR_FACES[chart.face][0]
    half = float(np.asarray(chart.half_extents)[1 - k])
    return np.array([-half]), np.array([half])


def _implicit_box(chart, p):
    k, s, _, _ = S._BOX_FACES[chart.face]
    return s * p[k] - chart.half_extents[k]


def _implicit_planar_rect(chart, p):
    k, s, _ = S._PLANAR_FACES[chart.face]
    return s * p[2 * k] - chart.half_extents[k]


CASES = {
    "sphere": (_sphere, _lat_lon_box, lambda c, p: p @ p - c.radius**2),
    "ellipsoid": (_ellipsoid, _lat_lon_box, lambda c, p: jnp.sum(p**2 / c.semi_axes**2) - 1.0),
    "cylinder": (_cylinder, lambda c: (np.array([-7.0, -float(c.half_height)]),
                                       np.array([7.0, float(c.half_height)])),
                 lambda c, p: p[0] ** 2 + p[1] ** 2 - c.radius**2),
    "planar_ellipse": (lambda s: S.PlanarEllipse(0.03 * s[:2]),
                       lambda c: (np.array([-7.0]), np.array([7.0])),
                       lambda c, p: (p[0] / c.semi_axes[0]) ** 2 + (p[2] / c.semi_axes[1]) ** 2
                       - 1.0),
}
for _f in ("+x", "-x", "+y", "-y", "+z", "-z"):
    CASES[f"box{_f}"] = (functools.partial(lambda f, s: S.BoxFace(0.04 * s, f), _f),
                         _box_domain, _implicit_box)
for _f in ("+x", "-x", "+z", "-z"):
    CASES[f"planar_rect{_f}"] = (functools.partial(
        lambda f, s: S.PlanarRectangleFace(0.04 * s[:2], f), _f), _planar_rect_domain,
        _implicit_planar_rect)

ORTHOGONAL = {k for k in CASES if k != "ellipsoid"}
PLANAR = {k for k in CASES if k.startswith("planar")}

sizes_st = hnp.arrays(np.float64, (3,), elements=st.floats(1.0, 2.0))
unit_st = hnp.arrays(np.float64, (B, 2), elements=st.floats(0.0, 1.0))


def _draw(name, sizes, unit):
    make, domain, implicit = CASES[name]
    chart = make(sizes)
    lo, hi = domain(chart)
    xi = lo + (hi - lo) * unit[:, : chart.dim]
    return chart, jnp.asarray(xi), implicit


def _fd(f, xi, h=1e-6):
    """(dim,) -> central differences of f along each xi coordinate, stacked on a last axis."""
    cols = [(f(xi + h * e) - f(xi - h * e)) / (2 * h) for e in jnp.eye(xi.shape[-1])]
    return jnp.stack(cols, axis=-1)


def _fd_omega(chart, x):
    """(3, dim) angular velocity of the Gauss frame per unit xi, by central differences."""
    R = chart.gauss_frame(x)
    W = jnp.einsum("ijk,lj->ilk", _fd(chart.gauss_frame, x), R)  # dR/dxi_k R^T, skew
    return jnp.stack([W[2, 1], W[0, 2], W[1, 0]])


def _one(chart, x):
    return {"point": chart.point(x), "tangents": chart.tangents(x), "normal": chart.normal(x),
            "frame": chart.gauss_frame(x), "C": chart.rotation_jacobian(x),
            "K": chart.curvature(x), "metric": chart.metric(x), "torsion": chart.torsion(x),
            "fd_tangents": _fd(chart.point, x), "fd_omega": _fd_omega(chart, x)}


_geometry_jit = jax.jit(jax.vmap(_one, in_axes=(None, 0)))


def _geometry(chart, xi):
    """Every chart quantity at a batch of points: one compilation per chart type (treedef)."""
    return {k: np.asarray(v) for k, v in _geometry_jit(chart, xi).items()}


@functools.cache
def _implicit_jit(name):
    implicit = CASES[name][2]
    f = lambda c, p: implicit(c, p)
    return jax.jit(jax.vmap(lambda c, p: (f(c, p), jax.grad(f, argnums=1)(c, p)),
                            in_axes=(None, 0)))


# ----- Gauss frames -------------------------------------------------------------------------------
@pytest.mark.parametrize("name", sorted(CASES))
@SETTINGS
@given(sizes=sizes_st, unit=unit_st)
def test_gauss_frames_are_right_handed_orthonormal_with_the_analytic_outward_normal(
        name, sizes, unit):
    chart, xi, _ = _draw(name, sizes, unit)
    g = _geometry(chart, xi)
    R, n, p = g["frame"], g["normal"], g["point"]
    eye = np.broadcast_to(np.eye(3), R.shape)
    assert np.abs(np.swapaxes(R, 1, 2) @ R - eye).max() < 1e-12
    assert np.abs(np.linalg.det(R) - 1.0).max() < 1e-12
    assert np.abs(R[:, :, 2] - n).max() < 1e-12
    # the point lies on the implicit surface, the normal is its normalized gradient
    F, grad = _implicit_jit(name)(chart, jnp.asarray(p))
    grad = np.asarray(grad) / np.linalg.norm(grad, axis=1, keepdims=True)
    assert np.abs(F).max() < 1e-12
    assert np.abs(n - grad).max() < 1e-12
    # outward: the normal points away from the object's interior (centre at the origin)
    assert np.all(np.einsum("bi,bi->b", n, p) > 0)
    if name in PLANAR:
        assert np.abs(R[:, :, 1] - np.array([0.0, 1.0, 0.0])).max() < 1e-15
        assert np.abs(p[:, 1]).max() == 0.0


@pytest.mark.parametrize("name", sorted(CASES))
@SETTINGS
@given(sizes=sizes_st, unit=unit_st)
def test_gauss_frame_columns_are_the_normalized_chart_tangents_of_2_8(name, sizes, unit):
    chart, xi, _ = _draw(name, sizes, unit)
    g = _geometry(chart, xi)
    R, T = g["frame"], g["tangents"]
    assert np.abs(T - g["fd_tangents"]).max() < 1e-8
    cu = T[:, :, 0] / np.linalg.norm(T[:, :, 0], axis=1, keepdims=True)
    assert np.abs(R[:, :, 0] - cu).max() < 1e-12
    if chart.dim == 2:
        cv = T[:, :, 1] / np.linalg.norm(T[:, :, 1], axis=1, keepdims=True)
        if name in ORTHOGONAL:  # (2.8) exactly
            assert np.abs(R[:, :, 1] - cv).max() < 1e-12
        else:  # right-handed chart: c_u x c_v along +n, y on c_v's side
            assert np.all(np.einsum("bi,bi->b", R[:, :, 1], cv) > 0)
            cross = np.cross(T[:, :, 0], T[:, :, 1])
            assert np.all(np.einsum("bi,bi->b", cross, R[:, :, 2]) > 0)


# ----- C(xi) (2.11) and the curvature forms ---------------------------------------------
@pytest.mark.parametrize("name", sorted(CASES))
@SETTINGS
@given(sizes=sizes_st, unit=unit_st)
def test_rotation_jacobian_C_matches_finite_differences_of_the_gauss_frame(name, sizes, unit):
    chart, xi, _ = _draw(name, sizes, unit)
    g = _geometry(chart, xi)
    C, ref = g["C"], g["fd_omega"]
    scale = max(1.0, float(np.abs(ref).max()))
    assert np.abs(C - ref).max() < 1e-7 * scale
    if name in PLANAR:  # planar charts turn about y only
        assert np.abs(C[:, [0, 2], :]).max() < 1e-12


@SETTINGS
@given(sizes=sizes_st, unit=unit_st)
def test_curvatures_match_closed_forms(sizes, unit):
    # sphere: K = I / r, metric diag(r^2, r^2 cos^2 u), torsion (0, -sin u)
    ch, xi, _ = _draw("sphere", sizes, unit)
    r = float(ch.radius)
    g = _geometry(ch, xi)
    K = g["K"]
    assert np.abs(K - np.eye(2) / r).max() < 1e-9 / r
    M = g["metric"]
    u = np.asarray(xi[:, 0])
    ref = np.zeros_like(M)
    ref[:, 0, 0], ref[:, 1, 1] = r**2, (r * np.cos(u)) ** 2
    assert np.abs(M - ref).max() < 1e-15
    tors = g["torsion"]
    assert np.abs(tors - np.stack([0 * u, -np.sin(u)], 1)).max() < 1e-12
    # cylinder: principal curvatures 1/r around, 0 along the axis
    ch, xi, _ = _draw("cylinder", sizes, unit)
    K = _geometry(ch, xi)["K"]
    assert np.abs(K - np.diag([1 / float(ch.radius), 0.0])).max() < 1e-9
    # ellipsoid: Gaussian curvature 1/(a b c h^2)^2 and mean curvature
    # (a^2 + b^2 + c^2 - |p|^2) / (2 (abc)^2 h^3), h^2 = sum p_i^2 / a_i^4
    ch, xi, _ = _draw("ellipsoid", sizes, unit)
    a = np.asarray(ch.semi_axes)
    g = _geometry(ch, xi)
    p = g["point"]
    h = np.sqrt(np.sum(p**2 / a**4, axis=1))
    K = g["K"]
    gauss = 1.0 / (np.prod(a) ** 2 * h**4)
    mean = (np.sum(a**2) - np.sum(p**2, axis=1)) / (2 * np.prod(a) ** 2 * h**3)
    assert np.abs(K - np.swapaxes(K, 1, 2)).max() < 1e-9 * np.abs(K).max()
    assert np.abs(np.linalg.det(K) / gauss - 1).max() < 1e-9
    assert np.abs(np.trace(K, axis1=1, axis2=2) / 2 / mean - 1).max() < 1e-9
    # planar ellipse c = (a sin s, 0, b cos s): kappa = a b / (a^2 cos^2 s + b^2 sin^2 s)^(3/2)
    ch, xi, _ = _draw("planar_ellipse", sizes, unit)
    a, b = np.asarray(ch.semi_axes)
    s = np.asarray(xi[:, 0])
    speed = np.sqrt(a**2 * np.cos(s) ** 2 + b**2 * np.sin(s) ** 2)
    kappa = a * b / speed**3
    g = _geometry(ch, xi)
    K = g["K"][:, 0, 0]
    assert np.abs(K / kappa - 1).max() < 1e-9
    # increasing s turns positively about +y: C = kappa |c'| y
    C = g["C"]
    assert np.abs(C[:, 1, 0] - kappa * speed).max() < 1e-9 * kappa.max()


@pytest.mark.parametrize("name", ["box+x", "box-z", "planar_rect+x", "planar_rect-z"])
def test_flat_charts_have_zero_curvature_and_zero_C(name):
    chart, xi, _ = _draw(name, np.array([1.2, 1.5, 1.7]), np.random.default_rng(0).random((B, 2)))
    g = _geometry(chart, xi)
    assert np.abs(g["K"]).max() == 0.0
    assert np.abs(g["C"]).max() == 0.0
    assert np.abs(g["torsion"]).max() == 0.0


def test_planar_charts_are_the_mirror_of_the_planar_world_charts():
    """The planar world records charts with c_u = n x y (box: xi = u; ellipse: theta with
    (a cos theta, 0, b sin theta)); these charts run the other way: xi = -u, s = pi/2 - theta."""
    from armhand_jax.worlds import planar

    for obj in ("box", "ellipse"):
        p = planar.default_params(obj)
        if obj == "box":
            cases = [(S.PlanarRectangleFace(p["box"]["half_size"], f), f, u, -u)
                     for f in ("top", "bottom", "left", "right") for u in (-0.02, 0.0, 0.015)]
        else:
            cases = [(S.PlanarEllipse(p["ellipse"]["semi_axes"]), None, th, np.pi / 2 - th)
                     for th in np.linspace(-4, 4, 9)]
        for chart, face, x_world, x in cases:
            c, n, t = planar.chart(obj, p, x_world, face)
            xi = jnp.array([x])
            assert np.abs(chart.point(xi) - c).max() < 1e-15
            assert np.abs(chart.normal(xi) - n).max() < 1e-15
            assert np.abs(chart.gauss_frame(xi)[:, 0] + t).max() < 1e-15
    assert S.PlanarRectangleFace([0.1, 0.05], "top").face == "+z"


# ----- domains and bad input ---------------------------------------------------------------------
@pytest.mark.parametrize(
    ("chart", "xi", "words"),
    [
        (S.Sphere(0.1), [np.pi / 2 + 0.01, 0.0], "|xi[0]| < pi/2"),
        (S.Ellipsoid([0.1, 0.2, 0.3]), [-2.0, 0.0], "latitude"),
        (S.BoxFace([0.1, 0.05, 0.02], "+x"), [0.06, 0.0], "half extent along y"),
        (S.BoxFace([0.1, 0.05, 0.02], "+x"), [0.0, 0.03], "half extent along z"),
        (S.Cylinder(0.04, 0.1), [0.0, 0.11], "half_height"),
        (S.PlanarRectangleFace([0.1, 0.05], "+z"), [0.11], "half length"),
        (S.PlanarRectangleFace([0.1, 0.05], "+x"), [0.06], "half length"),
        (S.Sphere(0.1), [np.nan, 0.0], "finite"),
    ],
)
def test_check_domain_rejects_a_parameter_outside_the_chart_domain(chart, xi, words):
    with pytest.raises(InputError, match="xi") as e:
        chart.check_domain(jnp.asarray(xi))
    assert words in str(e.value)
    assert type(chart).__name__ in str(e.value)


def test_check_domain_accepts_the_domain_and_periodic_coordinates():
    S.Sphere(0.1).check_domain(jnp.array([1.5, 25.0]))  # longitude is periodic
    S.Cylinder(0.04, 0.1).check_domain(jnp.array([-40.0, 0.1]))  # closed height interval
    S.BoxFace([0.1, 0.05, 0.02], "-y").check_domain(jnp.array([0.1, -0.02]))  # face corner
    S.PlanarEllipse([0.07, 0.028]).check_domain(jnp.array([12.0]))


@pytest.mark.parametrize(
    ("chart", "shape"),
    [(S.Sphere(0.1), (1,)), (S.PlanarEllipse([0.07, 0.028]), (2,)),
     (S.BoxFace([0.1, 0.1, 0.1]), ()), (S.Cylinder(0.1, 0.1), (2, 1))],
)
def test_check_domain_rejects_wrong_shapes_even_when_traced(chart, shape):
    with pytest.raises(InputError, match=rf"shape \({chart.dim},\)"):
        chart.check_domain(jnp.zeros(shape))
    with pytest.raises(InputError, match="shape"):
        jax.jit(chart.check_domain)(jnp.zeros(shape))


def test_bad_chart_parameters_raise_with_the_valid_options():
    with pytest.raises(InputError, match="positive"):
        S.Sphere(-0.1)
    with pytest.raises(InputError, match=r"shape \(3,\)"):
        S.Ellipsoid([0.1, 0.2])
    with pytest.raises(InputError, match="positive"):
        S.Cylinder(0.1, 0.0)
    with pytest.raises(InputError, match="'\\+z'") as e:  # closest first
        S.BoxFace([0.1, 0.1, 0.1], "z+")
    assert "'-x'" in str(e.value)
    with pytest.raises(InputError, match="valid faces"):
        S.BoxFace([1, 1, 1], "y")
    with pytest.raises(InputError, match="valid faces: .*'top'"):
        S.PlanarRectangleFace([0.1, 0.1], "+y")


# ----- pytree: sizes are leaves ------------------------------------------------------------------
def test_chart_sizes_are_pytree_leaves_that_vmap_and_differentiate():
    xi = jnp.array([0.3, -0.7])
    # d c / d r = n for the sphere (closed form)
    dc_dr = jax.jacfwd(lambda r: S.Sphere(r).point(xi))(0.1)
    assert np.abs(dc_dr - S.Sphere(0.1).normal(xi)).max() < 1e-15
    # a batch of radii through one compiled function agrees with a loop
    radii = jnp.array([0.05, 0.1, 0.2])
    charts = jax.vmap(S.Sphere)(radii)
    pts = jax.jit(jax.vmap(lambda c: c.point(xi)))(charts)
    for r, pt in zip(radii, pts, strict=True):
        assert np.abs(pt - S.Sphere(r).point(xi)).max() < 1e-15
    # the face is static aux data: two faces are two tree structures, equal sizes equal leaves
    a, b = S.BoxFace([1.0, 2.0, 3.0], "+x"), S.BoxFace([1.0, 2.0, 3.0], "-x")
    assert jax.tree_util.tree_structure(a) != jax.tree_util.tree_structure(b)
    assert len(S.box_faces([1.0, 2.0, 3.0])) == 6
    assert len(S.planar_rectangle_faces([1.0, 2.0])) == 4
    # d/d(half extent) of a point on the +x face is the normal's x component
    g = jax.grad(lambda h: S.BoxFace(h, "+x").point(jnp.array([0.1, 0.2]))[0])(
        jnp.array([1.0, 2.0, 3.0]))
    assert np.allclose(g, [1.0, 0.0, 0.0])


def test_gradients_of_frames_are_finite_near_the_domain_edges():
    cases = [(S.Sphere(0.1), jnp.array([np.pi / 2 - 1e-6, 0.0])),
             (S.Ellipsoid([0.1, 0.05, 0.03]), jnp.array([-(np.pi / 2 - 1e-6), 3.0])),
             (S.BoxFace([0.1, 0.05, 0.02], "-z"), jnp.array([0.05, 0.1])),
             (S.Cylinder(0.04, 0.1), jnp.array([0.0, -0.1])),
             (S.PlanarEllipse([0.07, 0.028]), jnp.array([np.pi / 2]))]
    def loss(chart, x):
        return (jnp.sum(chart.gauss_frame(x)) + jnp.sum(chart.rotation_jacobian(x))
                + jnp.sum(chart.curvature(x)))

    grad = jax.jit(jax.grad(loss, argnums=(0, 1)))
    for chart, xi in cases:
        chart.check_domain(xi)
        g_chart, g_xi = grad(chart, xi)
        assert np.all(np.isfinite(g_xi)), chart
        assert all(np.all(np.isfinite(v)) for v in jax.tree_util.tree_leaves(g_chart)), chart
