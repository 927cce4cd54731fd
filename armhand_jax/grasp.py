"""Grasp analysis on plain arrays (layer 2): contact models, grasp matrices, friction cones,
the external/internal force split, frictionless residuals, the grasp-quality cost and the
quality indices. Thesis 2.2 and 2.6, (2.65)-(2.72); 3.2.3 (3.35); 4.1.2 (4.3)-(4.8).

Conventions of every function here (one grasp; ``jax.vmap`` batches them):

- ``r`` ``(n_c, 3)``: contact points relative to the object origin o_o, world-aligned;
- ``n`` ``(n_c, 3)``: outward unit normals of the object surface at the contacts;
- wrenches are ``[force; moment]`` about the object origin, world-aligned;
- a contact force ``f`` is the force the finger applies to the object; its normal component
  ``f_n = -n . f`` is positive when compressive (the finger pushes along ``-n``);
- the transmitted forces ``h_t`` of a grasp are stacked contact by contact, ``n_t`` numbers
  per contact (1 frictionless, 3 hard finger, 4 soft finger, 6 rigid), matching the columns
  of :func:`grasp_matrix`.

The functions are jit-, vmap- and grad-safe (gradients stay finite at degenerate inputs such
as parallel normals or normals summing to zero); shape checks and, for concrete arrays,
value checks (unit normals, non-negative friction) run on the host at call time and raise
:class:`~armhand_jax.errors.InputError`. :func:`ferrari_canny` is a host (NumPy/SciPy)
function; its jit-able counterpart is the closure margin of :mod:`armhand_jax.closure`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from armhand_jax.errors import InputError, closest_first
from armhand_jax.spatial import safe_norm, skew

Array = jax.Array

#: Contact models of thesis 2.6 and the number n_t of transmitted components of each.
CONTACT_TYPES: dict[str, int] = {
    "frictionless": 1,
    "hard_finger": 3,
    "soft_finger": 4,
    "rigid": 6,
}

#: Default Tikhonov damping of the pseudo-inverses (see :func:`weighted_pinv`).
DEFAULT_DAMPING = 1e-6


# --------------------------------------------------------------------------- input checks


def _is_concrete(*xs) -> bool:
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


def _as_float(x, name: str) -> Array:
    try:
        x = jnp.asarray(x)
    except TypeError as e:
        raise InputError(f"{name} must be an array of numbers, got {type(x).__name__}") from e
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


def contact_dim(contact: str, valid=CONTACT_TYPES) -> int:
    """Number n_t of components a contact of model ``contact`` transmits (thesis 2.6).

    Raises InputError for an unknown model, listing the valid ones (closest first).
    """
    if not isinstance(contact, str) or contact not in valid:
        shown = ", ".join(repr(v) for v in closest_first(str(contact), valid))
        if contact == "rigid":
            raise InputError("contact type 'rigid' has no cone or closure test here (a welded "
                             f"contact restrains the object by itself); valid contact types: "
                             f"{shown}")
        raise InputError(f"unknown contact type {contact!r}; valid contact types: {shown}")
    return CONTACT_TYPES[contact]


def check_contacts(r, n, *, where: str = "", normal_tol: float = 1e-6) -> tuple[Array, Array]:
    """Validate contact points ``r`` and normals ``n``, both ``(n_c, 3)``; return them as arrays.

    Shapes are always checked; for concrete (non-traced) arrays the values are checked too:
    finite entries, non-zero and unit normals (to ``normal_tol``). Raises InputError.
    """
    loc = f"{where}: " if where else ""
    r = _as_float(r, "r")
    n = _as_float(n, "n")
    for name, x in (("r", r), ("n", n)):
        if x.ndim != 2 or x.shape[-1] != 3:
            raise InputError(f"{loc}{name} must have shape (n_c, 3), got {tuple(x.shape)}")
    if r.shape[0] != n.shape[0]:
        raise InputError(
            f"{loc}r and n must list the same contacts: r has {r.shape[0]} rows, "
            f"n has {n.shape[0]}")
    if r.shape[0] == 0:
        raise InputError(f"{loc}a grasp needs at least one contact (got n_c = 0)")
    if _is_concrete(r, n):
        rn, nn = np.asarray(r), np.asarray(n)
        if not np.all(np.isfinite(rn)):
            raise InputError(f"{loc}r has non-finite entries (rows {_bad_rows(rn)})")
        if not np.all(np.isfinite(nn)):
            raise InputError(f"{loc}n has non-finite entries (rows {_bad_rows(nn)})")
        norms = np.linalg.norm(nn, axis=1)
        zero = np.flatnonzero(norms < 1e-9)
        if zero.size:
            raise InputError(f"{loc}normal(s) {zero.tolist()} are zero; pass outward unit "
                             "normals of the object surface")
        off = np.flatnonzero(np.abs(norms - 1.0) > normal_tol)
        if off.size:
            raise InputError(
                f"{loc}normal(s) {off.tolist()} are not unit vectors (norms "
                f"{np.round(norms[off], 6).tolist()}); pass n / |n|")
    return r, n


def _bad_rows(x: np.ndarray) -> list[int]:
    return np.flatnonzero(~np.all(np.isfinite(x), axis=1)).tolist()


def check_friction(mu, n_c: int, name: str = "mu") -> Array:
    """Validate a friction coefficient: a scalar or ``(n_c,)``, finite and ``>= 0``.

    Returns it broadcast to ``(n_c,)``. Raises InputError.
    """
    mu = _as_float(mu, name)
    if mu.ndim > 1 or (mu.ndim == 1 and mu.shape[0] != n_c):
        raise InputError(f"{name} must be a scalar or have shape ({n_c},), got {tuple(mu.shape)}")
    if _is_concrete(mu):
        m = np.atleast_1d(np.asarray(mu))
        bad = np.flatnonzero(~np.isfinite(m) | (m < 0))
        if bad.size:
            raise InputError(
                f"friction coefficient {name} must be finite and >= 0, got "
                f"{m[bad].tolist()} (contacts {bad.tolist() if m.size > 1 else 'all'})")
    return jnp.broadcast_to(mu, (n_c,))


def _check_length(length, name: str = "length") -> Array:
    length = _as_float(length, name)
    if length.ndim != 0:
        raise InputError(f"{name} must be a scalar, got shape {tuple(length.shape)}")
    if _is_concrete(length) and not (np.isfinite(float(length)) and float(length) > 0):
        raise InputError(f"{name} must be a positive length, got {float(length)}")
    return length


# --------------------------------------------------------------------------- contact frames


def contact_frame(n_i: Array) -> Array:
    """(3,) outward unit normal -> (3, 3) rotation R_c = [t k n] of the contact frame.

    Columns: two tangent unit vectors t, k and the normal n (the Z axis of Sigma_c, thesis
    2.3), right-handed: t = e_y x n / |e_y x n| and k = n x t. No tangent field on the
    sphere is continuous everywhere; this one is smooth except at the two poles n = +-e_y,
    where it switches (double-``where``) to e_z as reference, so its gradient is finite for
    every unit n (up to about 1e6 within 1e-6 of a pole). For planar worlds in the x-z plane
    (hinge axes along y, as in the case studies) t lies in the plane and k = e_y. Quantities
    that do not depend on how the tangent pair is rotated about n (exact cones, grasp
    matrices) are smooth everywhere.
    """
    x, y, z = n_i[0], n_i[1], n_i[2]
    zero = jnp.zeros_like(x)
    c_y = jnp.stack([z, zero, -x])  # e_y x n
    c_z = jnp.stack([-y, x, zero])  # e_z x n, used near n = +-e_y
    s_y = z * z + x * x
    near_pole = s_y <= 1e-12
    c = jnp.where(near_pole, c_z, c_y)
    s = jnp.where(near_pole, x * x + y * y, s_y)
    t = c / jnp.sqrt(jnp.where(s > 0, s, 1.0))
    k = jnp.cross(n_i, t)
    return jnp.stack([t, k, n_i], axis=1)


def contact_frames(n: Array) -> Array:
    """(n_c, 3) normals -> (n_c, 3, 3) contact frames, see :func:`contact_frame`."""
    return jax.vmap(contact_frame)(n)


# --------------------------------------------------------------------------- grasp matrices


def selection_matrix(n_i: Array, contact: str) -> Array:
    """(n_t, 6) selection H_i with h_t_i = H_i h_c_i for one contact (thesis 2.6).

    frictionless: ``[-n^T 0]`` (the compressive normal force, positive when pushing);
    hard_finger: ``H_3 = [I_3 O_3]``; soft_finger: ``[[I_3, O_3], [0, n^T]]``; rigid: I_6.
    The grasp matrix of the model is then G_i = G_c_i H_i^T.
    """
    nt = contact_dim(contact)
    dt = n_i.dtype
    if nt == 1:
        return jnp.concatenate([-n_i, jnp.zeros(3, dt)])[None, :]
    if nt == 3:
        return jnp.eye(3, 6, dtype=dt)
    if nt == 4:
        return jnp.concatenate([jnp.eye(3, 6, dtype=dt),
                                jnp.concatenate([jnp.zeros(3, dt), n_i])[None, :]])
    return jnp.eye(6, dtype=dt)


def selection_matrices(n: Array, contact: str) -> Array:
    """(n_c, 3) normals -> (n_c, n_t, 6) selections H_i, see :func:`selection_matrix`."""
    contact_dim(contact)
    return jax.vmap(lambda ni: selection_matrix(ni, contact))(n)


def full_grasp_matrix(r) -> Array:
    """(n_c, 3) contact points -> (6, 6 n_c) grasp matrix G_c of (2.66).

    Block i is G_c_i = [[I_3, O_3], [S(r_i), I_3]]: it maps the contact wrench h_c_i (force
    and moment at the contact point, world-aligned) to the wrench about the object origin.
    """
    r = _as_float(r, "r")
    if r.ndim != 2 or r.shape[-1] != 3:
        raise InputError(f"r must have shape (n_c, 3), got {tuple(r.shape)}")
    eye = jnp.eye(3, dtype=r.dtype)
    zero = jnp.zeros((3, 3), r.dtype)
    blocks = jax.vmap(lambda ri: jnp.block([[eye, zero], [skew(ri), eye]]))(r)
    return jnp.concatenate(list(blocks), axis=1) if r.shape[0] > 1 else blocks[0]


def grasp_matrix(r, n, contact: str = "hard_finger") -> Array:
    """(6, n_t n_c) grasp matrix G = [G_1 ... G_nc] of (2.67) for one contact model.

    The four cases of thesis 2.6, with compressive normal forces positive:

    - ``"frictionless"`` (n_t = 1): G_i = -[n_i; r_i x n_i], the wrench of a unit compressive
      force (the finger pushes along -n_i); the thesis writes [n_i; S(r_i) n_i] with the
      opposite sign of the normal force;
    - ``"hard_finger"`` (n_t = 3): G_i = [I_3; S(r_i)], forces world-aligned;
    - ``"soft_finger"`` (n_t = 4): G_i = [[I_3, 0], [S(r_i), n_i]], forces and the torsional
      moment about n_i;
    - ``"rigid"`` (n_t = 6): G_i = G_c_i of (2.66).

    Equal to ``full_grasp_matrix(r) @ blockdiag(H_i^T)`` with the selections H_i of
    :func:`selection_matrix`.
    """
    nt = contact_dim(contact)
    r, n = check_contacts(r, n, where="grasp_matrix")

    def one(ri, ni):
        if nt == 1:
            return -jnp.concatenate([ni, jnp.cross(ri, ni)])[:, None]
        eye = jnp.eye(3, dtype=ri.dtype)
        cols = jnp.concatenate([eye, skew(ri)], axis=0)
        if nt == 3:
            return cols
        if nt == 4:
            tors = jnp.concatenate([jnp.zeros(3, ri.dtype), ni])[:, None]
            return jnp.concatenate([cols, tors], axis=1)
        zero = jnp.zeros((3, 3), ri.dtype)
        return jnp.block([[eye, zero], [skew(ri), eye]])

    blocks = jax.vmap(one)(r, n)  # (n_c, 6, n_t)
    return jnp.transpose(blocks, (1, 0, 2)).reshape(6, -1)


def characteristic_length(r: Array) -> Array:
    """Default characteristic length of a grasp: max_i |r_i| (gradient-safe; 1 if all r = 0).

    Used to divide moments so that force and moment components of a wrench are comparable
    (torque normalisation of the quality indices and closure margins), and as the length a
    of the soft-finger cone (2.69).
    """
    L = jnp.max(safe_norm(r, axis=-1))
    return jnp.where(L > 0, L, 1.0)  # all contacts at the origin: no scale, use 1


def wrench_scaling(length: Array | float, dtype=None) -> Array:
    """(6,) diagonal D = [1, 1, 1, 1/L, 1/L, 1/L] that normalises the moments of a wrench."""
    length = jnp.asarray(length, dtype=dtype)
    one = jnp.ones(3, dtype=length.dtype)
    return jnp.concatenate([one, one / length])


# --------------------------------------------------------------------------- friction cones


def _split_transmitted(h_t, n, contact, nt):
    h_t = _as_float(h_t, "h_t")
    n_c = n.shape[0]
    if h_t.shape == (n_c * nt,):
        h_t = h_t.reshape(n_c, nt)
    if h_t.shape != (n_c, nt):
        raise InputError(
            f"h_t for {n_c} {contact} contacts must have shape ({n_c}, {nt}) or "
            f"({n_c * nt},), got {tuple(h_t.shape)}")
    return h_t


def friction_cone_margin(h_t, n, mu, contact: str = "hard_finger", nu=None,
                         length=None) -> Array:
    """Signed slack of the friction cones (2.68), (2.69) per contact: (n_c,), >= 0 inside.

    ``h_t`` ``(n_c, n_t)`` (or stacked ``(n_c n_t,)``) are the transmitted forces of the
    grasp (world-aligned forces on the object; for soft fingers a 4th entry, the moment about
    n). With f_n = -n . f (compressive positive) and f_t the tangential part:

    - hard finger (2.68): ``mu f_n - |f_t|``;
    - soft finger (2.69): ``mu (f_n - |m_t| / (a nu)) - |f_t|``, i.e. (2.69)
      ``|f_t| / mu + |m_t| / (a nu) <= f_n`` multiplied by mu, with a = ``length`` (the
      characteristic length of the object; required) and torsional coefficient ``nu > 0``;
    - frictionless: ``f_n`` (h_t is the compressive normal force itself);
    - rigid: no cone, +inf.

    The thesis prints (2.68) with |n^T h| on the right; the cone used here admits only
    compressive normal forces (a finger cannot pull). Differentiable (|f_t| with a zero
    gradient at f_t = 0).
    """
    nt = contact_dim(contact)
    n = _as_float(n, "n")
    if n.ndim != 2 or n.shape[-1] != 3:
        raise InputError(f"n must have shape (n_c, 3), got {tuple(n.shape)}")
    h_t = _split_transmitted(h_t, n, contact, nt)
    n_c = n.shape[0]
    if nt == 1:
        return h_t[:, 0]
    if nt == 6:
        return jnp.full((n_c,), jnp.inf, dtype=h_t.dtype)
    mu = check_friction(mu, n_c)
    f = h_t[:, :3]
    f_n = -jnp.sum(f * n, axis=1)
    f_t = f + f_n[:, None] * n
    slack = mu * f_n - safe_norm(f_t, axis=-1)
    if nt == 3:
        return slack
    a, nu = _torsion_params(nu, length, n_c)
    return slack - mu * jnp.abs(h_t[:, 3]) / (a * nu)


def _torsion_params(nu, length, n_c):
    if nu is None:
        raise InputError("soft_finger contacts need the torsional friction coefficient nu "
                         "of (2.69) (nu > 0)")
    if length is None:
        raise InputError("soft_finger contacts need the characteristic length a of (2.69) "
                         "(pass length=...)")
    nu = check_friction(nu, n_c, "nu")
    if _is_concrete(nu) and np.any(np.asarray(nu) <= 0):
        raise InputError(f"torsional friction nu must be > 0 for soft_finger contacts, got "
                         f"{np.asarray(nu).tolist()}")
    return _check_length(length), nu


def in_friction_cone(h_t, n, mu, contact: str = "hard_finger", nu=None, length=None,
                     tol: float = 0.0) -> Array:
    """(n_c,) bool: whether each transmitted force lies in its cone (2.68)/(2.69), to ``tol``.

    Membership of the composite cone F = F_1 x ... x F_nc is ``in_friction_cone(...).all()``.
    """
    return friction_cone_margin(h_t, n, mu, contact, nu, length) >= -tol


def friction_pyramid(n, mu, k: int = 8) -> Array:
    """(n_c, k, 3) edges of the linearised friction cones: k-sided pyramids inscribed in (2.68).

    Edge j of contact i is the contact force ``-n_i + mu_i (cos(th_j) t_i + sin(th_j) k_i)``,
    th_j = 2 pi j / k, with the tangents of :func:`contact_frame`: unit compressive normal
    force, on the surface of the cone. The pyramid lies inside the cone (conservative).
    """
    if int(k) != k or k < 3:
        raise InputError(f"a friction pyramid needs k >= 3 edges, got {k}")
    n = _as_float(n, "n")
    if n.ndim != 2 or n.shape[-1] != 3:
        raise InputError(f"n must have shape (n_c, 3), got {tuple(n.shape)}")
    mu = check_friction(mu, n.shape[0])
    th = 2.0 * np.pi * np.arange(k) / k
    cs = jnp.asarray(np.stack([np.cos(th), np.sin(th)], axis=1), dtype=n.dtype)  # (k, 2)
    R = contact_frames(n)  # (n_c, 3, 3): columns t, k, n
    tang = jnp.einsum("kj,cij->cki", cs, R[:, :, :2])  # (n_c, k, 3)
    return -n[:, None, :] + mu[:, None, None] * tang


def primitive_wrenches(r, n, mu=0.0, contact: str = "hard_finger", k: int = 8, nu=None,
                       length=None) -> Array:
    """(6, n_c n_e) primitive contact wrenches of the linearised cones, moments divided by L.

    The wrenches that each contact can apply with a unit compressive normal force, at the
    edges of its linearised cone (columns grouped by contact): the frictionless force -n
    (n_e = 1); the k pyramid edges of :func:`friction_pyramid` for hard fingers (n_e = k);
    for soft fingers the k edges and the two pure-torsion edges ``-n`` with moment
    ``+- a nu n`` of (2.69) (n_e = k + 2). The non-negative combinations of the columns are
    the wrenches of the composite (linearised) cone; those of total normal force <= 1 form
    the L1 wrench hull of Ferrari and Canny.

    Torque normalisation: moments are divided by ``length`` L (default
    :func:`characteristic_length`, max_i |r_i|), and for soft fingers the length a of (2.69)
    is the same L, so the torsion edges carry the moment ``+- nu n`` after normalisation.
    """
    nt = contact_dim(contact, valid=("frictionless", "hard_finger", "soft_finger"))
    r, n = check_contacts(r, n, where="primitive_wrenches")
    L = characteristic_length(r) if length is None else _check_length(length)
    n_c = r.shape[0]
    if nt == 1:
        forces = -n[:, None, :]
    else:
        forces = friction_pyramid(n, mu, k)
    moments = jnp.cross(r[:, None, :], forces) / L
    w = jnp.concatenate([forces, moments], axis=-1)  # (n_c, n_e, 6)
    if nt == 4:
        if nu is None:
            raise InputError("soft_finger contacts need the torsional friction coefficient "
                             "nu of (2.69) (nu > 0)")
        nu = check_friction(nu, n_c, "nu")
        if _is_concrete(nu) and np.any(np.asarray(nu) <= 0):
            raise InputError(f"torsional friction nu must be > 0 for soft_finger contacts, "
                             f"got {np.asarray(nu).tolist()}")
        base = jnp.concatenate([-n, -jnp.cross(r, n) / L], axis=-1)  # (n_c, 6)
        tors = jnp.concatenate([jnp.zeros_like(n), nu[:, None] * n], axis=-1)
        w = jnp.concatenate([w, (base + tors)[:, None], (base - tors)[:, None]], axis=1)
    return w.reshape(-1, 6).T


# --------------------------------------------------------------------------- force split


def _check_G(G) -> Array:
    G = _as_float(G, "G")
    if G.ndim != 2 or G.shape[0] != 6:
        raise InputError(f"G must have shape (6, m), got {tuple(G.shape)}")
    return G


def _apply_w_inverse(weights, X, m):
    """W^{-1} X for weights None (identity), (m,) diagonal or (m, m) SPD."""
    if weights is None:
        return X
    w = _as_float(weights, "weights")
    if w.shape == (m,):
        if _is_concrete(w) and np.any(np.asarray(w) <= 0):
            raise InputError("diagonal weights must be positive")
        return X / w.reshape((m,) + (1,) * (X.ndim - 1))
    if w.shape == (m, m):
        return jnp.linalg.solve(w, X)
    raise InputError(f"weights must have shape ({m},) or ({m}, {m}), got {tuple(w.shape)}")


def weighted_pinv(G, weights=None, damping: float = DEFAULT_DAMPING) -> Array:
    """(m, 6) weighted right pseudo-inverse G_W^+ of (2.70).

    G_W^+ = W^{-1} G^T (G W^{-1} G^T + damping^2 I)^{-1}: the map from an object wrench w to
    the contact forces of least weighted norm h^T W h with G h = w. ``weights``: None
    (W = I), ``(m,)`` positive diagonal or ``(m, m)`` symmetric positive definite.

    The Tikhonov ``damping`` keeps the inverse and its gradient finite when G loses rank
    (parallel normals, too few contacts); for full-rank G it changes G G_W^+ = I by about
    (damping / sigma_min)^2. Pass ``damping=0`` for the exact inverse of a full-rank G.
    """
    G = _check_G(G)
    m = G.shape[1]
    WiGt = _apply_w_inverse(weights, G.T, m)  # (m, 6)
    A = G @ WiGt + (damping ** 2) * jnp.eye(6, dtype=G.dtype)
    return jnp.linalg.solve(A, WiGt.T).T


def null_space_projector(G, weights=None, damping: float = DEFAULT_DAMPING) -> Array:
    """(m, m) null-space projector N_GW = I - G_W^+ G of (2.70): G N_GW = 0, N_GW^2 = N_GW."""
    G = _check_G(G)
    return jnp.eye(G.shape[1], dtype=G.dtype) - weighted_pinv(G, weights, damping) @ G


def external_forces(G, wrench, weights=None, damping: float = DEFAULT_DAMPING) -> Array:
    """(m,) external contact forces h_tE = G_W^+ w of (2.71) for an object wrench ``w`` (6,).

    ``w`` is what the contacts must supply, B_o dv_o + C v_o + g_o - h_e of (2.65)/(2.67).
    """
    G = _check_G(G)
    wrench = _as_float(wrench, "wrench")
    if wrench.shape != (6,):
        raise InputError(f"wrench must have shape (6,), got {tuple(wrench.shape)}")
    return weighted_pinv(G, weights, damping) @ wrench


def decompose_forces(G, h, weights=None,
                     damping: float = DEFAULT_DAMPING) -> tuple[Array, Array]:
    """Split contact forces h (m,) into external and internal parts, (2.70)-(2.72).

    Returns ``(h_external, h_internal)`` with h_external = G_W^+ G h (the least-W-norm forces
    producing the same net wrench, (2.71)), h_internal = N_GW h (no net wrench,
    G h_internal = 0) and h = h_external + h_internal (2.72); the two parts are
    W-orthogonal.
    """
    G = _check_G(G)
    h = _as_float(h, "h")
    if h.shape != (G.shape[1],):
        raise InputError(f"h must have shape ({G.shape[1]},) to match G {tuple(G.shape)}, "
                         f"got {tuple(h.shape)}")
    h_e = weighted_pinv(G, weights, damping) @ (G @ h)
    return h_e, h - h_e


def internal_force_basis(G, rank: int | None = None) -> Array:
    """(m, m - rank) orthonormal basis of N(G), the internal forces (2.70).

    ``rank`` is static; by default the numerical rank of a concrete G (tolerance 1e-10
    sigma_max), or min(6, m) when G is traced. Computed from the SVD of G (its gradient is
    not defined where singular values repeat).
    """
    G = _check_G(G)
    m = G.shape[1]
    if rank is None:
        if _is_concrete(G):
            s = np.linalg.svd(np.asarray(G), compute_uv=False)
            rank = int(np.sum(s > 1e-10 * max(s[0], 1e-300))) if s.size else 0
        else:
            rank = min(6, m)
    if not 0 <= rank <= min(6, m):
        raise InputError(f"rank must lie in [0, {min(6, m)}], got {rank}")
    _, _, vt = jnp.linalg.svd(G, full_matrices=True)
    return vt[rank:].T


# --------------------------------------------------------------------------- grasp quality


def frictionless_residuals(r, n) -> tuple[Array, Array]:
    """Unit frictionless force and moment residuals (eps_f, eps_m) of (3.35).

    eps_f = |sum_i n_i|^2 / 2 and eps_m = |sum_i r_i x n_i|^2 / 2; both vanish at the unit
    frictionless equilibrium, a force-closure condition for any non-zero friction [50, 51].
    The thesis takes c_i and n_i in the object frame; with world-aligned r, n the residuals
    are the same (they are rotation-invariant).
    """
    r, n = check_contacts(r, n, where="frictionless_residuals")
    f = jnp.sum(n, axis=0)
    m = jnp.sum(jnp.cross(r, n), axis=0)
    return 0.5 * jnp.dot(f, f), 0.5 * jnp.dot(m, m)


def grasp_cost(r, n) -> Array:
    """Grasp-quality cost U(r) = exp(rho_f / 2 + rho_m / (2 |r|^2)) - 1 of (4.8).

    (4.9) as printed makes rho_f = sum_i n_i^T n_i = N a constant; here rho_f and rho_m are
    the unit frictionless residuals of (3.35) (times two): rho_f = |sum n_i|^2,
    rho_m = |sum r_i x n_i|^2, so U >= 0 vanishes exactly at the unit frictionless
    equilibrium. |r|^2 = sum_i |r_i|^2 makes rho_m dimensionless (guarded at r = 0).
    """
    eps_f, eps_m = frictionless_residuals(r, n)
    r2 = jnp.sum(jnp.asarray(r) ** 2)
    pos = r2 > 1e-30
    r2 = jnp.where(pos, r2, 1.0)
    return jnp.expm1(eps_f + jnp.where(pos, eps_m / r2, 0.0))


def virtual_forces(r, n, dn_dr=None) -> Array:
    """(n_c, 3) virtual forces f_grad = -grad_r U of (4.3)-(4.4), in the tangent planes.

    The surface gradient (4.4) of U(r_1(u_1, v_1), ...) equals, for each contact, the
    projection onto the tangent plane of the ambient gradient dU/dr_i + (dn_i/dr_i)^T dU/dn_i,
    where the normal is a function of the contact point through the surface: ``dn_dr``
    ``(n_c, 3, 3)`` is that derivative (the Weingarten map; only its action on tangent
    vectors matters, e.g. (I - n n^T)/R on a sphere of radius R), default zero (flat faces,
    as the box and rectangle of the case studies). Appendix B.1's expression
    f_u u_hat + f_v v_hat with f_u = (1/h_u) dU/du is the same vector for an orthogonal
    parametrisation. U is :func:`grasp_cost`.
    """
    r, n = check_contacts(r, n, where="virtual_forces")
    g_r, g_n = jax.grad(grasp_cost, argnums=(0, 1))(r, n)
    if dn_dr is not None:
        dn_dr = _as_float(dn_dr, "dn_dr")
        if dn_dr.shape != (r.shape[0], 3, 3):
            raise InputError(f"dn_dr must have shape ({r.shape[0]}, 3, 3), got "
                             f"{tuple(dn_dr.shape)}")
        g_r = g_r + jnp.einsum("cij,ci->cj", dn_dr, g_n)
    g_t = g_r - jnp.sum(g_r * n, axis=1, keepdims=True) * n
    return -g_t


def min_singular_value(G, length=1.0) -> Array:
    """Smallest singular value of diag(1, 1, 1, 1/L, 1/L, 1/L) G (0 when G has < 6 columns).

    A distance of the grasp from losing a wrench direction; moments are divided by the
    characteristic length ``length`` L so the index does not depend on the unit of length.
    """
    G = _check_G(G)
    if G.shape[1] < 6:
        return jnp.zeros((), G.dtype)
    Gs = wrench_scaling(_check_length(length), G.dtype)[:, None] * G
    return jnp.linalg.svd(Gs, compute_uv=False)[5]


def isotropy(G, length=1.0) -> Array:
    """sigma_min / sigma_max of diag(1, 1, 1, 1/L, 1/L, 1/L) G, in [0, 1] (1: isotropic)."""
    G = _check_G(G)
    if G.shape[1] < 6:
        return jnp.zeros((), G.dtype)
    Gs = wrench_scaling(_check_length(length), G.dtype)[:, None] * G
    s = jnp.linalg.svd(Gs, compute_uv=False)
    pos = s[0] > 0
    return jnp.where(pos, s[5] / jnp.where(pos, s[0], 1.0), 0.0)


# --------------------------------------------------------------------------- bilateral basis


class WrenchSpace(NamedTuple):
    """Reduced wrench coordinates under bilateral constraints (2.77)-(2.84).

    ``A_F`` ``(d, 6)``: orthonormal rows spanning N(F^T) (the free object twists,
    v_o = A_F^T rho); :meth:`reduce` maps moment-normalised wrenches to the reduced wrenches
    A_F w of (2.84), expressed in an orthonormal basis of the moment-normalised metric.
    """

    A_F: np.ndarray

    @property
    def dim(self) -> int:
        return self.A_F.shape[0]

    def reduce(self, w: Array, length) -> Array:
        """(6, m) wrenches with moments divided by L -> (d, m) reduced wrenches.

        In normalised coordinates w' = D w (D = diag(1, 1, 1, 1/L, 1/L, 1/L)) the free
        twists are D^{-1} N(F^T); their orthonormal basis is C^{-1} A_F D^{-1} with
        C C^T = A_F D^{-2} A_F^T (Cholesky: a canonical, differentiable choice), and the
        reduced wrench is C^{-1} A_F D^{-1} w' = C^{-1} A_F w. Without constraints it is w'.
        """
        A = jnp.asarray(self.A_F, dtype=w.dtype)
        L = jnp.asarray(length, dtype=w.dtype)
        dinv = jnp.concatenate([jnp.ones(3, w.dtype), jnp.ones(3, w.dtype) * L])
        B = A * dinv
        C = jnp.linalg.cholesky(B @ B.T)
        return jax.scipy.linalg.solve_triangular(C, B @ w, lower=True)


def wrench_space(bilateral=None) -> WrenchSpace:
    """Reduced wrench space of an object under bilateral constraints F (6, n_rho), (2.77).

    ``bilateral`` is the constant matrix F whose columns are the constrained directions
    (F^T v_o = 0); None means no constraint (d = 6). A_F (rows: an orthonormal basis of
    N(F^T), chosen canonically: the coordinate axes projected off range(F), greedily in the
    order of largest remainder, then Gram-Schmidt) is computed on the host, so F must be
    concrete. Raises InputError if F is not (6, n_rho) or has dependent columns (the thesis
    assumes n_rho = rank F).
    """
    if bilateral is None:
        return WrenchSpace(np.eye(6))
    if isinstance(bilateral, jax.core.Tracer):
        raise InputError("the bilateral constraint matrix F must be a concrete (host) array; "
                         "close over it instead of tracing it")
    F = np.asarray(bilateral, dtype=np.float64)
    if F.ndim == 1:
        F = F[:, None]
    if F.ndim != 2 or F.shape[0] != 6:
        raise InputError(f"bilateral constraint matrix F must have shape (6, n_rho), got "
                         f"{F.shape}")
    if not np.all(np.isfinite(F)):
        raise InputError("bilateral constraint matrix F has non-finite entries")
    n_rho = F.shape[1]
    if n_rho == 0:
        return WrenchSpace(np.eye(6))
    s = np.linalg.svd(F, compute_uv=False)
    if n_rho > 6 or s[-1] <= 1e-9 * s[0]:
        raise InputError(f"the columns of F must be independent (n_rho = rank F, (2.77)); "
                         f"F {F.shape} has singular values {np.round(s, 9).tolist()}")
    if n_rho == 6:
        raise InputError("F constrains all 6 object directions: nothing left to close")
    Q, _ = np.linalg.qr(F)
    P = np.eye(6) - Q @ Q.T
    rows: list[np.ndarray] = []
    for _ in range(6 - n_rho):
        cand = P.copy()
        for b in rows:
            cand -= np.outer(b, b @ cand)
        j = int(np.argmax(np.linalg.norm(cand, axis=0)))
        v = cand[:, j] / np.linalg.norm(cand[:, j])
        v[np.abs(v) < 1e-15] = 0.0
        rows.append(v)
    return WrenchSpace(np.stack(rows))


# --------------------------------------------------------------------------- Ferrari-Canny


def ferrari_canny(r, n, mu=0.0, contact: str = "hard_finger", k: int = 8, nu=None,
                  length=None, bilateral=None) -> float:
    """Ferrari-Canny epsilon (L1) of a grasp from linearised cones; a host function.

    The radius of the largest ball about the origin inside the convex hull of the
    :func:`primitive_wrenches` (unit compressive normal force per primitive, so the hull is
    the set of wrenches the grasp resists with a total normal force <= 1), computed exactly
    with Qhull. Returns 0.0 when the origin is not inside the hull (no closure).

    Torque normalisation: moments are divided by ``length`` L, default max_i |r_i|, so
    epsilon is dimensionless and invariant to the unit of length; the soft-finger length a
    of (2.69) is the same L. With ``bilateral`` (F of (2.77)) the hull is taken in the
    reduced wrench space of :func:`wrench_space`. For a jit-able, differentiable, signed
    counterpart use the closure margins of :mod:`armhand_jax.closure`.
    """
    from scipy.spatial import ConvexHull, QhullError

    r, n = check_contacts(r, n, where="ferrari_canny")
    L = characteristic_length(r) if length is None else _check_length(length)
    W = primitive_wrenches(r, n, mu, contact, k, nu, L)
    Wr = np.asarray(wrench_space(bilateral).reduce(W, L), dtype=np.float64)
    d = Wr.shape[0]
    s = np.linalg.svd(Wr, compute_uv=False)
    if Wr.shape[1] <= d or s[-1] <= 1e-10 * max(s[0], 1e-300):
        return 0.0
    if d == 1:
        return float(max(0.0, min(Wr.max(), -Wr.min())))
    try:
        hull = ConvexHull(Wr.T)
    except QhullError:
        return 0.0
    normals, offsets = hull.equations[:, :-1], hull.equations[:, -1]
    dist = -offsets / np.linalg.norm(normals, axis=1)
    return float(max(0.0, dist.min()))
