"""Object surface charts c(xi), Gauss frames (2.8) and the rotation of the contact frame (2.11).

A chart maps contact coordinates ``xi`` (shape ``(dim,)``) to a point on the object surface,
expressed in the object frame Sigma_o (thesis 2.3.1). Every chart gives, for one point:

- ``point(xi)`` (3,): c^o(xi);
- ``tangents(xi)`` (3, dim): dc/dxi, analytic;
- ``normal(xi)`` (3,): the outward unit normal n^o(xi), analytic;
- ``gauss_frame(xi)`` (3, 3): R^o_c(xi) of (2.8), columns (tangent u, tangent v, outward normal);
- ``metric(xi)`` (dim, dim): the first fundamental form (dc/dxi)^T (dc/dxi);
- ``normal_jacobian(xi)`` (3, dim): dn^o/dxi, which (2.16)-(2.17) use;
- ``curvature(xi)`` (dim, dim): the shape operator in the orthonormal tangent basis of the Gauss
  frame (symmetric; eigenvalues are the principal curvatures, positive on a convex surface);
- ``torsion(xi)`` (dim,): the geodesic torsion form y^T dx/dxi of the frame;
- ``rotation_jacobian(xi)`` (3, dim): C(xi) of (2.11), omega^o_{o,c} = C(xi) xi_dot;
- ``check_domain(xi)``: raises :class:`~armhand_jax.errors.InputError` for a wrong shape (always)
  and, for concrete inputs, for a parameter outside the chart's domain.

Charts: :class:`Sphere`, :class:`Ellipsoid`, :class:`BoxFace` (one chart per face, chosen by a
static face name), :class:`Cylinder` (lateral surface), and the planar case-study shapes
:class:`PlanarRectangleFace` and :class:`PlanarEllipse`: one-parameter charts in the x-z plane of
a planar world (motion in x-z, rotations about y), whose Gauss frame is (tangent, +y, normal)
with the tangent t chosen so that t x y = n. Increasing xi therefore moves the contact point in
the positive sense of rotation about +y (from +z towards +x), and C(xi) is a multiple of +y.
These are the mirror of the charts recorded by ``armhand_jax.worlds.planar`` (c_u = n x y,
c_v = -y): a box side's xi here is minus the world's u, and the ellipse's s here is
pi/2 - theta for the world's theta.

Gauss frame: the columns are x = c_u / |c_u|, z = n and y = z x x. For an orthogonal, right-handed
chart (sphere, cylinder, box, planar shapes) y = c_v / |c_v| and the frame is exactly (2.8). The
ellipsoid's latitude/longitude chart is not orthogonal (c_u . c_v != 0 unless the two equatorial
semi-axes are equal), so there y is the unit tangent orthogonal to x, which keeps the frame a
rotation; C(xi) below is derived for any smooth frame field, so (2.11) holds either way.

Design choice: each chart is a frozen dataclass registered as a JAX pytree whose size
parameters (radius, semi-axes, half extents) are the leaves and whose face choice is static.
Sizes can then be randomized and vmapped over worlds (nominal vs. real objects, chapter 4's
mismatch) and differentiated (jax.grad with respect to a radius), and a chart passes through
``jit`` as an ordinary argument without recompiling when a size changes. A chart is not
hashable and is not meant to be a ``static_argnums`` argument; the face, which changes the
program, is aux data of the pytree, so jit specialises on it.

C(xi), derived (Montana's contact equations for an arbitrary frame field): with the Gauss frame
R = [x y z] and R^T dR/dt = S(w^c), w^c = [-y^T n_xi; x^T n_xi; y^T x_xi] xi_dot, hence
C(xi) = R [-y^T n_xi; x^T n_xi; y^T x_xi]. For an orthogonal chart this is Montana's
R [E K M; T M] with metric M, curvature K, torsion T.

Periodic coordinates (the longitude of sphere and ellipsoid, the angle of cylinder and planar
ellipse) take any finite value. All functions are for one point; ``jax.vmap`` them.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from armhand_jax.errors import InputError, closest_first
from armhand_jax.spatial import safe_normalize

Array = jax.Array

__all__ = [
    "BoxFace",
    "Chart",
    "Cylinder",
    "Ellipsoid",
    "PlanarEllipse",
    "PlanarRectangleFace",
    "Sphere",
    "box_faces",
    "planar_rectangle_faces",
]


def _concrete(x) -> np.ndarray | None:
    """Host value of ``x`` or None when it is traced (or not a number)."""
    if isinstance(x, jax.core.Tracer):
        return None
    try:
        return np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        return None


def _register(cls):
    """Register a chart dataclass as a pytree: ``_params`` are leaves, ``_static`` aux data.

    Unflattening bypasses ``__init__`` so that jax's placeholder leaves (tracers, None,
    sentinels) never meet the constructor's validation.
    """
    params, static = cls._params, cls._static

    def flatten(c):
        return tuple(getattr(c, p) for p in params), tuple(getattr(c, s) for s in static)

    def unflatten(aux, children):
        obj = object.__new__(cls)
        for name, val in zip(params, children, strict=True):
            object.__setattr__(obj, name, val)
        for name, val in zip(static, aux, strict=True):
            object.__setattr__(obj, name, val)
        return obj

    jax.tree_util.register_pytree_node(cls, flatten, unflatten)
    return cls


def _param(value, shape: tuple[int, ...], what: str, owner: str):
    """Validate a size parameter: shape, and (when concrete) finite and positive."""
    if isinstance(value, int | float):
        value = float(value)
    arr = jnp.asarray(value) if not isinstance(value, jax.core.Tracer) else value
    if tuple(arr.shape) != shape:
        raise InputError(f"{owner}: {what} must have shape {shape}, got {tuple(arr.shape)}")
    host = _concrete(arr)
    if host is not None and not (np.all(np.isfinite(host)) and np.all(host > 0)):
        raise InputError(f"{owner}: {what} must be finite and positive, got {host.tolist()}")
    return arr


class Chart:
    """Base class of surface charts; subclasses give ``point``, ``tangents``, ``normal`` and
    ``_domain_violation``. See the module docstring for the quantities and frames."""

    dim: ClassVar[int] = 2
    _params: ClassVar[tuple[str, ...]] = ()
    _static: ClassVar[tuple[str, ...]] = ()

    # ----- chart-specific, analytic ---------------------------------------------------------
    def point(self, xi: Array) -> Array:
        """(dim,) -> (3,) surface point c^o(xi) in the object frame."""
        raise NotImplementedError

    def tangents(self, xi: Array) -> Array:
        """(dim,) -> (3, dim) tangent vectors dc^o/dxi (columns c_u, c_v)."""
        return jax.jacfwd(self.point)(xi)

    def normal(self, xi: Array) -> Array:
        """(dim,) -> (3,) outward unit normal n^o(xi) in the object frame."""
        raise NotImplementedError

    def _domain_violation(self, xi: np.ndarray) -> str | None:
        """A message if the concrete ``xi`` lies outside the chart's domain, else None."""
        return None

    # ----- domain ---------------------------------------------------------------------------
    def check_domain(self, xi) -> None:
        """Raise InputError if ``xi`` is not of shape (dim,), or (for concrete values) is not
        finite or lies outside the chart's domain. Traced values get the shape check only."""
        shape = tuple(jnp.shape(xi))
        if shape != (self.dim,):
            raise InputError(f"{self!r}: contact coordinates xi must have shape ({self.dim},), "
                             f"got {shape}")
        host = _concrete(xi)
        if host is None:
            return
        if not np.all(np.isfinite(host)):
            raise InputError(f"{self!r}: contact coordinates xi must be finite, got "
                             f"{host.tolist()}")
        msg = self._domain_violation(host)
        if msg is not None:
            raise InputError(f"{self!r}: xi = {host.tolist()} is outside the chart's domain: "
                             f"{msg}")

    # ----- generic geometry -----------------------------------------------------------------
    def gauss_frame(self, xi: Array) -> Array:
        """(dim,) -> (3, 3) Gauss frame R^o_c(xi) of (2.8): columns x = c_u/|c_u|, y = n x x,
        z = n (for an orthogonal chart y = c_v/|c_v|, exactly (2.8))."""
        x = safe_normalize(self.tangents(xi)[:, 0])
        z = self.normal(xi)
        y = jnp.cross(z, x)
        return jnp.stack([x, y, z], axis=1)

    def metric(self, xi: Array) -> Array:
        """(dim,) -> (dim, dim) first fundamental form (dc/dxi)^T (dc/dxi); for an orthogonal
        chart diag(|c_u|^2, |c_v|^2), the square of Montana's metric M of (2.11)."""
        t = self.tangents(xi)
        return t.T @ t

    def normal_jacobian(self, xi: Array) -> Array:
        """(dim,) -> (3, dim) dn^o/dxi, the normal's derivative of (2.16)-(2.17)."""
        return jax.jacfwd(self.normal)(xi)

    def _tangent_basis(self, xi: Array) -> Array:
        return self.gauss_frame(xi)[:, : self.dim]

    def curvature(self, xi: Array) -> Array:
        """(dim,) -> (dim, dim) shape operator in the orthonormal tangent basis of the Gauss
        frame (dn = S dc): symmetric, eigenvalues the principal curvatures (> 0 where convex)."""
        tb = self._tangent_basis(xi)
        a = tb.T @ self.normal_jacobian(xi)  # (dim, dim): tb^T dn/dxi
        b = tb.T @ self.tangents(xi)  # (dim, dim): tb^T dc/dxi
        # K b = a  ->  b^T K^T = a^T
        return jnp.linalg.solve(b.T, a.T).T

    def torsion(self, xi: Array) -> Array:
        """(dim,) -> (dim,) torsion form y^T dx/dxi of the Gauss frame (zero on planar charts)."""
        dx = jax.jacfwd(lambda s: self.gauss_frame(s)[:, 0])(xi)
        return self.gauss_frame(xi)[:, 1] @ dx

    def rotation_jacobian(self, xi: Array) -> Array:
        """(dim,) -> (3, dim) C(xi) of (2.11): the angular velocity of the contact frame relative
        to the object, in the object frame, is C(xi) xi_dot."""
        R = self.gauss_frame(xi)
        dn = self.normal_jacobian(xi)
        w_c = jnp.stack([-R[:, 1] @ dn, R[:, 0] @ dn, self.torsion(xi)])  # (3, dim), contact frame
        return R @ w_c

    def __repr__(self) -> str:
        parts = []
        for s in self._static:
            parts.append(f"{s}={getattr(self, s)!r}")
        for p in self._params:
            host = _concrete(getattr(self, p))
            parts.append(f"{p}={host.tolist() if host is not None else '<traced>'}")
        return f"{type(self).__name__}({', '.join(parts)})"


def _lat_lon(xi):
    u, v = xi[0], xi[1]
    return jnp.cos(u), jnp.sin(u), jnp.cos(v), jnp.sin(v)


def _latitude_violation(xi: np.ndarray) -> str | None:
    if abs(xi[0]) >= np.pi / 2:
        return (f"the latitude xi[0] must satisfy |xi[0]| < pi/2 (the chart is singular at the "
                f"poles), got {xi[0]!r}; xi[1] (longitude) is periodic")
    return None


@_register
@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class Sphere(Chart):
    """Sphere of ``radius`` centred at the object origin; xi = (latitude u, longitude v),
    c = r (cos u cos v, -cos u sin v, sin u), |u| < pi/2, v periodic (orthogonal chart)."""

    radius: Array
    dim: ClassVar[int] = 2
    _params: ClassVar[tuple[str, ...]] = ("radius",)

    def __post_init__(self):
        object.__setattr__(self, "radius", _param(self.radius, (), "radius", "Sphere"))

    def point(self, xi):
        return self.radius * self.normal(xi)

    def tangents(self, xi):
        cu, su, cv, sv = _lat_lon(xi)
        r = self.radius
        return r * jnp.stack([jnp.stack([-su * cv, -cu * sv]),
                              jnp.stack([su * sv, -cu * cv]),
                              jnp.stack([cu, jnp.zeros_like(cu)])])

    def normal(self, xi):
        cu, su, cv, sv = _lat_lon(xi)
        return jnp.stack([cu * cv, -cu * sv, su])

    def _domain_violation(self, xi):
        return _latitude_violation(xi)


@_register
@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class Ellipsoid(Chart):
    """Ellipsoid with ``semi_axes`` (a, b, c) along the object's x, y, z; xi = (u, v),
    c = (a cos u cos v, -b cos u sin v, c sin u), |u| < pi/2, v periodic. The chart is not
    orthogonal unless a = b; the Gauss frame is completed as the module docstring says."""

    semi_axes: Array
    dim: ClassVar[int] = 2
    _params: ClassVar[tuple[str, ...]] = ("semi_axes",)

    def __post_init__(self):
        object.__setattr__(self, "semi_axes",
                           _param(self.semi_axes, (3,), "semi_axes", "Ellipsoid"))

    def point(self, xi):
        cu, su, cv, sv = _lat_lon(xi)
        a, b, c = self.semi_axes[0], self.semi_axes[1], self.semi_axes[2]
        return jnp.stack([a * cu * cv, -b * cu * sv, c * su])

    def tangents(self, xi):
        cu, su, cv, sv = _lat_lon(xi)
        a, b, c = self.semi_axes[0], self.semi_axes[1], self.semi_axes[2]
        return jnp.stack([jnp.stack([-a * su * cv, -a * cu * sv]),
                          jnp.stack([b * su * sv, -b * cu * cv]),
                          jnp.stack([c * cu, jnp.zeros_like(cu)])])

    def normal(self, xi):
        # half the gradient of x^2/a^2 + y^2/b^2 + z^2/c^2 at c(xi), then normalized
        cu, su, cv, sv = _lat_lon(xi)
        a, b, c = self.semi_axes[0], self.semi_axes[1], self.semi_axes[2]
        g = jnp.stack([cu * cv / a, -cu * sv / b, su / c])
        return g / jnp.linalg.norm(g)  # |g| >= min(1/a, 1/b, 1/c) > 0

    def _domain_violation(self, xi):
        return _latitude_violation(xi)


# Box faces: outward normal axis and sign, and the in-face axes (u, v) with e_u x e_v = n.
_BOX_FACES: dict[str, tuple[int, float, int, int]] = {
    "+x": (0, 1.0, 1, 2), "-x": (0, -1.0, 2, 1),
    "+y": (1, 1.0, 2, 0), "-y": (1, -1.0, 0, 2),
    "+z": (2, 1.0, 0, 1), "-z": (2, -1.0, 1, 0),
}


def _face_name(face, valid, owner: str) -> str:
    if not isinstance(face, str) or face not in valid:
        opts = ", ".join(repr(v) for v in closest_first(str(face), valid))
        raise InputError(f"{owner}: unknown face {face!r}; valid faces: {opts}")
    return face


@_register
@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class BoxFace(Chart):
    """One face of a box with ``half_extents`` (hx, hy, hz) centred at the object origin.

    ``face`` is one of "+x", "-x", "+y", "-y", "+z", "-z" (static). xi = (u, v) are coordinates
    in the face from its centre along in-face axes e_u, e_v with e_u x e_v = n: "+x": (y, z),
    "-x": (z, y), "+y": (z, x), "-y": (x, z), "+z": (x, y), "-z": (y, x). Domain: the closed face.
    """

    half_extents: Array
    face: str = "+z"
    dim: ClassVar[int] = 2
    _params: ClassVar[tuple[str, ...]] = ("half_extents",)
    _static: ClassVar[tuple[str, ...]] = ("face",)

    def __post_init__(self):
        object.__setattr__(self, "face", _face_name(self.face, tuple(_BOX_FACES), "BoxFace"))
        object.__setattr__(self, "half_extents",
                           _param(self.half_extents, (3,), "half_extents", "BoxFace"))

    def _axes(self):
        k, s, iu, iv = _BOX_FACES[self.face]
        dt = jnp.result_type(self.half_extents, float)
        e = jnp.eye(3, dtype=dt)
        return k, s, e[:, iu], e[:, iv], s * e[:, k], iu, iv

    def point(self, xi):
        k, _, eu, ev, n, _, _ = self._axes()
        return self.half_extents[k] * n + xi[0] * eu + xi[1] * ev

    def tangents(self, xi):
        _, _, eu, ev, _, _, _ = self._axes()
        return jnp.stack([eu, ev], axis=1).astype(jnp.result_type(xi, eu))

    def normal(self, xi):
        return self._axes()[4].astype(jnp.result_type(xi, float))

    def _domain_violation(self, xi):
        _, _, _, _, _, iu, iv = self._axes()
        h = _concrete(self.half_extents)
        if h is None:
            return None
        names = "xyz"
        for i, ax in ((0, iu), (1, iv)):
            if abs(xi[i]) > h[ax]:
                return (f"|xi[{i}]| must not exceed the half extent along {names[ax]} "
                        f"({h[ax]!r}) on face {self.face!r}, got {xi[i]!r}")
        return None


def box_faces(half_extents) -> tuple[BoxFace, ...]:
    """The six face charts of a box, in the order +x, -x, +y, -y, +z, -z."""
    return tuple(BoxFace(half_extents, f) for f in _BOX_FACES)


@_register
@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class Cylinder(Chart):
    """Lateral surface of a cylinder of ``radius`` and ``half_height`` about the object z axis;
    xi = (phi, h), c = (r cos phi, r sin phi, h), phi periodic, |h| <= half_height."""

    radius: Array
    half_height: Array
    dim: ClassVar[int] = 2
    _params: ClassVar[tuple[str, ...]] = ("radius", "half_height")

    def __post_init__(self):
        object.__setattr__(self, "radius", _param(self.radius, (), "radius", "Cylinder"))
        object.__setattr__(self, "half_height",
                           _param(self.half_height, (), "half_height", "Cylinder"))

    def point(self, xi):
        return jnp.stack([self.radius * jnp.cos(xi[0]), self.radius * jnp.sin(xi[0]),
                          xi[1] + 0.0 * self.radius])

    def tangents(self, xi):
        c, s = jnp.cos(xi[0]), jnp.sin(xi[0])
        z, o = jnp.zeros_like(c), jnp.ones_like(c)
        return jnp.stack([jnp.stack([-self.radius * s, z]), jnp.stack([self.radius * c, z]),
                          jnp.stack([z, o])])

    def normal(self, xi):
        c, s = jnp.cos(xi[0]), jnp.sin(xi[0])
        return jnp.stack([c, s, jnp.zeros_like(c)])

    def _domain_violation(self, xi):
        h = _concrete(self.half_height)
        if h is not None and abs(xi[1]) > h:
            return (f"the height xi[1] must satisfy |xi[1]| <= half_height ({float(h)!r}), "
                    f"got {xi[1]!r}; xi[0] (angle) is periodic")
        return None


# Planar rectangle faces in the x-z plane: normal axis (0 = x, 1 = z), sign, and tangent t
# (as (tx, tz)) with t x y = n, so increasing xi turns positively about +y.
_PLANAR_FACES: dict[str, tuple[int, float, tuple[float, float]]] = {
    "+z": (1, 1.0, (1.0, 0.0)), "+x": (0, 1.0, (0.0, -1.0)),
    "-z": (1, -1.0, (-1.0, 0.0)), "-x": (0, -1.0, (0.0, 1.0)),
}
# the planar world's face names
_PLANAR_ALIASES = {"top": "+z", "bottom": "-z", "left": "-x", "right": "+x"}


@_register
@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class PlanarRectangleFace(Chart):
    """One side of the planar world's rectangle of ``half_extents`` (hx, hz) in the x-z plane.

    ``face`` is "+x", "-x", "+z", "-z" or the planar world's names "right", "left", "top",
    "bottom" (static). xi (shape (1,)) is the signed distance from the side's midpoint along
    the tangent t with t x y = n: along +x on the top ("+z"), -z on "+x", -x on the bottom
    ("-z") and +z on "-x" (the positive sense about +y, from +z towards +x; minus the planar
    world's u). Gauss frame (t, +y, n). Domain: |xi| <= the side's half length.
    """

    half_extents: Array
    face: str = "+x"
    dim: ClassVar[int] = 1
    _params: ClassVar[tuple[str, ...]] = ("half_extents",)
    _static: ClassVar[tuple[str, ...]] = ("face",)

    def __post_init__(self):
        face = _PLANAR_ALIASES.get(self.face, self.face) if isinstance(self.face, str) else None
        if face not in _PLANAR_FACES:
            _face_name(self.face, tuple(_PLANAR_FACES) + tuple(_PLANAR_ALIASES),
                       "PlanarRectangleFace")
        object.__setattr__(self, "face", face)
        object.__setattr__(self, "half_extents", _param(self.half_extents, (2,),
                                                        "half_extents (hx, hz)",
                                                        "PlanarRectangleFace"))

    def _t_n(self, dtype):
        k, s, (tx, tz) = _PLANAR_FACES[self.face]
        t = jnp.array([tx, 0.0, tz], dtype=dtype)
        n = jnp.zeros(3, dtype=dtype).at[2 * k].set(s)
        return k, t, n

    def point(self, xi):
        dt = jnp.result_type(xi, self.half_extents, float)
        k, t, n = self._t_n(dt)
        return self.half_extents[k] * n + xi[0] * t

    def tangents(self, xi):
        return self._t_n(jnp.result_type(xi, float))[1][:, None]

    def normal(self, xi):
        return self._t_n(jnp.result_type(xi, float))[2]

    def _domain_violation(self, xi):
        h = _concrete(self.half_extents)
        if h is None:
            return None
        k = _PLANAR_FACES[self.face][0]
        half = h[1 - k]
        if abs(xi[0]) > half:
            return (f"|xi[0]| must not exceed the half length of side {self.face!r} "
                    f"({half!r}), got {xi[0]!r}")
        return None


def planar_rectangle_faces(half_extents) -> tuple[PlanarRectangleFace, ...]:
    """The four side charts of the planar rectangle, in the order +z, +x, -z, -x (top, right,
    bottom, left)."""
    return tuple(PlanarRectangleFace(half_extents, f) for f in _PLANAR_FACES)


@_register
@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class PlanarEllipse(Chart):
    """The planar world's ellipse with ``semi_axes`` (a along x, b along z) in the x-z plane
    (chapter 4's object: a = 70 mm, b = 28 mm); xi (shape (1,)) is the angle s with
    c = (a sin s, 0, b cos s), periodic; s = 0 is the top (+z) and increasing s turns
    positively about +y (s = pi/2 - theta for the planar world's theta). Gauss frame
    (t, +y, n)."""

    semi_axes: Array
    dim: ClassVar[int] = 1
    _params: ClassVar[tuple[str, ...]] = ("semi_axes",)

    def __post_init__(self):
        object.__setattr__(self, "semi_axes",
                           _param(self.semi_axes, (2,), "semi_axes (a, b)", "PlanarEllipse"))

    def point(self, xi):
        a, b = self.semi_axes[0], self.semi_axes[1]
        return jnp.stack([a * jnp.sin(xi[0]), jnp.zeros_like(a * xi[0]), b * jnp.cos(xi[0])])

    def tangents(self, xi):
        a, b = self.semi_axes[0], self.semi_axes[1]
        return jnp.stack([a * jnp.cos(xi[0]), jnp.zeros_like(a * xi[0]),
                          -b * jnp.sin(xi[0])])[:, None]

    def normal(self, xi):
        a, b = self.semi_axes[0], self.semi_axes[1]
        g = jnp.stack([b * jnp.sin(xi[0]), jnp.zeros_like(a * xi[0]), a * jnp.cos(xi[0])])
        return g / jnp.linalg.norm(g)  # |g| >= min(a, b) > 0
