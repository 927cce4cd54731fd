"""Grasp restraint tests (layer 3): form closure, frictional form closure and force closure,
also under bilateral constraints. Thesis 2.6.1, (2.73)-(2.95).

Each test comes twice:

- a host function (:func:`form_closure`, :func:`frictional_form_closure`,
  :func:`force_closure`) returning a :class:`ClosureResult` whose ``closed`` is the exact
  verdict of the thesis' condition, decided by a linear program (SciPy's HiGHS): the
  (reduced) primitive contact wrenches W have full row rank and some strictly positive
  combination of them balances, W lambda = 0 with lambda > 0 ((2.76), (2.88), and the same
  for the linearised friction cones of (2.90), (2.94)); force closure also needs
  N(G_t) cap N(J^T) = 0 ((2.91), (2.95));
- a jit-able, differentiable margin (:func:`form_closure_margin`, ...), the ``margin`` of
  the result, usable as a task or tuning loss.

The margin is a signed Ferrari-Canny-like distance computed exactly (no sampling). With the
primitive wrenches of :func:`armhand_jax.grasp.primitive_wrenches` (unit compressive normal
force per primitive, moments divided by a characteristic length L, default max_i |r_i|) and
their convex hull K (the wrenches resisted with total normal force <= 1), it is

    eps_1 = min over ||u||_inf = 1 of  max_j u . w_j,

the radius of the largest L1 ball (sum of |force components| + sum of |moment components|/L)
about the origin inside K when the grasp is closed, and minus the L1 distance from the origin
to K when it is not. The surface ||u||_inf = 1 is 2d faces of a cube; on each face the
minimum is a small linear program, solved by a fixed-iteration Mehrotra interior-point
method (jit/vmap-able), and its gradient comes from the optimal dual variables (the envelope
theorem: d eps_1 / d w_j = lambda_j u*). The returned margin is eps_1 minus a resolution
(default sqrt(machine epsilon)), so grasps exactly on the boundary (origin on a face of K,
e.g. two frictionless antipodal contacts, eps_1 = 0) get a negative margin: margin > 0
means the grasp resists every wrench of L1 norm up to the resolution.

Under bilateral constraints F (2.77), wrenches are reduced to the d = 6 - n_rho coordinates
A_F w of (2.84), in an orthonormal basis of the moment-normalised metric
(:func:`armhand_jax.grasp.wrench_space`).

Friction cones are linearised with k-edge pyramids oriented by the tangents of
:func:`armhand_jax.grasp.contact_frame` (continuous except at normals +-e_y), so frictional
margins are piecewise smooth in n with that orientation; the exact-cone verdict can only be
more favourable. Accuracy of the margin against HiGHS: about 1e-13 in float64, 2e-6 in
float32. The host functions cannot be traced; use the ``*_margin`` functions under jit.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from armhand_jax.errors import InputError
from armhand_jax.grasp import (
    _as_float,
    _check_length,
    _is_concrete,
    characteristic_length,
    check_contacts,
    contact_dim,
    grasp_matrix,
    primitive_wrenches,
    wrench_scaling,
    wrench_space,
)

Array = jax.Array

_CLOSURE_CONTACTS = ("frictionless", "hard_finger", "soft_finger")
_IPM_ITERS = 25
_COLUMN_BUCKET = 8


class ClosureResult(NamedTuple):
    """Outcome of a closure test.

    closed: exact verdict (host linear program and rank test).
    margin: () signed, differentiable margin (> 0 when closed), see the module docstring.
    rank: rank of the (reduced) primitive wrench matrix; closure needs rank == dim.
    dim: dimension of the (reduced) wrench space, 6 - n_rho.
    weights: (m,) strictly positive weights lambda of the primitive wrenches with
        W lambda = 0, sum lambda = 1 (the squeezing internal force of (2.76)); None if
        none exists.
    null_dim: dim of N(G_t) cap N(J^T) (force closure; 0 otherwise).
    """

    closed: bool
    margin: Array
    rank: int
    dim: int
    weights: np.ndarray | None
    null_dim: int = 0


# --------------------------------------------------------------------------- hull margin


def _face_lp(Wm: Array, wi: Array, s: Array, iters: int) -> tuple[Array, Array]:
    """Solve min_{u', t} t s.t. Wm^T u' + s wi <= t, -1 <= u' <= 1 by Mehrotra's method.

    Inequality form A x <= b with x = (u', t); returns the best x found and the duals of the
    m hull rows at that iterate. Primal- and dual-feasible start (so the residuals stay at
    round-off and convergence is judged on the complementarity alone), fixed iteration
    count, steps frozen once converged; the iterate of least objective max_j w_j . u is
    kept, which guards float32 against drifting once the Newton systems become
    ill-conditioned.
    """
    dm1, m = Wm.shape
    p = dm1 + 1
    dt = Wm.dtype
    eye = jnp.eye(dm1, dtype=dt)
    zc = jnp.zeros((dm1, 1), dt)
    A = jnp.concatenate([
        jnp.concatenate([Wm.T, -jnp.ones((m, 1), dt)], axis=1),
        jnp.concatenate([eye, zc], axis=1),
        jnp.concatenate([-eye, zc], axis=1)], axis=0)
    b = jnp.concatenate([-s * wi, jnp.ones(2 * dm1, dt)])
    c = jnp.zeros(p, dt).at[-1].set(1.0)
    n_rows = A.shape[0]
    x = jnp.zeros(p, dt).at[-1].set(jnp.max(s * wi) + 1.0)
    sl = b - A @ x
    # dual-feasible start: A^T z + c = 0 with z > 0
    z_hull = jnp.full((m,), 1.0 / m, dt)
    gk = Wm @ z_hull
    z = jnp.concatenate([z_hull, jnp.maximum(-gk, 0) + 0.5, jnp.maximum(gk, 0) + 0.5])
    eps = jnp.finfo(dt).eps
    tol = eps ** 0.85

    def step_len(v, dv):
        neg = dv < 0
        ratio = jnp.where(neg, -v / jnp.where(neg, dv, -1.0), jnp.inf)
        return jnp.minimum(1.0, jnp.min(ratio))

    def objective(x):
        return jnp.max(Wm.T @ x[:-1] + s * wi)

    def body(_, state):
        x, sl, z, best = state
        rd = A.T @ z + c
        rp = A @ x + sl - b
        mu = jnp.dot(sl, z) / n_rows
        # Normal equations (A^T D A) dx = A^T D y - r_d, D = z / s, solved through the QR
        # factors of D^(1/2) A (condition number the square root of that of A^T D A).
        dh = jnp.sqrt(z / sl)
        q, rr = jnp.linalg.qr(dh[:, None] * A)

        def newton(rc):
            y = -(rc + z * rp) / z
            v = jax.scipy.linalg.solve_triangular(rr, rd, trans=1, lower=False)
            dx = jax.scipy.linalg.solve_triangular(rr, q.T @ (dh * y) - v, lower=False)
            ds = -rp - A @ dx
            dz = (rc - z * ds) / sl
            return dx, ds, dz

        dxa, dsa, dza = newton(-sl * z)
        mu_aff = jnp.dot(sl + step_len(sl, dsa) * dsa, z + step_len(z, dza) * dza) / n_rows
        sigma = (mu_aff / mu) ** 3
        dx, ds, dz = newton(-sl * z - dsa * dza + sigma * mu)
        ap = 0.99 * step_len(sl, ds)
        ad = 0.99 * step_len(z, dz)
        done = jnp.dot(sl, z) < tol * (1.0 + jnp.abs(x[-1]))
        new = (x + ap * dx, sl + ap * ds, z + ad * dz)
        ok = ~done & jnp.all(jnp.stack([jnp.all(jnp.isfinite(v)) for v in new]))
        x, sl, z = jax.tree.map(lambda a, o: jnp.where(ok, a, o), new, (x, sl, z))
        f = objective(x)
        # ties (within round-off) go to the later iterate, whose duals are better converged
        better = f <= best[0] + 10 * eps * (1.0 + jnp.abs(best[0]))
        best = jax.tree.map(lambda a, o: jnp.where(better, a, o),
                            (jnp.minimum(f, best[0]), x, z), best)
        return x, sl, z, best

    best0 = (objective(x), x, z)
    *_, (_, x, z) = jax.lax.fori_loop(0, iters, body, (x, sl, z, best0))
    return x, z[:m]


def _hull_value(W: Array, iters: int) -> Array:
    d, m = W.shape
    idx = np.repeat(np.arange(d), 2)
    sg = np.tile([1.0, -1.0], d)
    others = np.array([[k for k in range(d) if k != i] for i in idx], dtype=int)
    others = others.reshape(2 * d, d - 1)
    Wc = jax.lax.stop_gradient(W)
    x, z = jax.vmap(lambda a, w, s: _face_lp(a, w, s, iters))(
        Wc[others], Wc[idx], jnp.asarray(sg, W.dtype))
    rows = np.arange(2 * d)
    u = jnp.zeros((2 * d, d), W.dtype)
    u = u.at[rows[:, None], others].set(x[:, :-1]).at[rows, idx].set(jnp.asarray(sg, W.dtype))
    zsum = jnp.sum(z, axis=1, keepdims=True)
    lam = z / jnp.where(zsum > 0, zsum, 1.0)
    u, lam = jax.lax.stop_gradient(u), jax.lax.stop_gradient(lam)
    # Envelope theorem: at the optimum, t* = u*^T W lambda* (complementary slackness), and
    # this expression has the gradient d t* / d W = u* lambda*^T. The value is the primal
    # objective max_j u . w_j of the kept iterate (feasible, so never below the face's
    # optimum): where the iterations never leave a start that is already primal-optimal (a
    # face whose Newton steps are not finite keeps its start), the start duals make
    # u^T W lambda meaningless (-0.0625 against the optimum 1.0 on a three-contact soft-finger
    # grasp at the poles and the equator), while the primal value is still exact.
    env = jnp.einsum("fd,dm,fm->f", u, W, lam)
    primal = jnp.max(jnp.einsum("fd,dm->fm", u, jax.lax.stop_gradient(W)), axis=1)
    vals = jax.lax.stop_gradient(primal) + env - jax.lax.stop_gradient(env)
    return jnp.min(vals)


_hull_value_jit = jax.jit(_hull_value, static_argnames=("iters",))


def _default_resolution(dtype) -> float:
    return float(np.sqrt(np.finfo(dtype).eps))


def hull_margin(W, resolution: float | None = None, iters: int = _IPM_ITERS) -> Array:
    """Signed L1 closure margin of wrenches W (d, m): eps_1 - resolution, jit-able.

    eps_1 = min over ||u||_inf = 1 of max_j u . w_j: the radius of the largest L1 ball about
    the origin inside conv(W) if the origin is interior, else minus the L1 distance from the
    origin to conv(W). Positive exactly when the columns of W positively span R^d (by more
    than ``resolution``, default sqrt(machine epsilon) of W's dtype). Differentiable in W
    (envelope theorem). ``iters`` interior-point iterations per face: the default reaches
    the HiGHS optimum to about 1e-13 in float64 and 2e-6 in float32 on random wrench sets
    (convergence takes about 20; converged faces stop moving).
    """
    W = _as_float(W, "W")
    if W.ndim != 2 or W.shape[0] < 1 or W.shape[1] < 1:
        raise InputError(f"W must have shape (d, m) with d, m >= 1, got {tuple(W.shape)}")
    res = _default_resolution(W.dtype) if resolution is None else resolution
    m = W.shape[1]
    m_pad = -(-m // _COLUMN_BUCKET) * _COLUMN_BUCKET
    if m_pad != m:  # repeated columns leave the hull unchanged; fewer shapes to compile
        W = W[:, np.concatenate([np.arange(m), np.zeros(m_pad - m, dtype=int)])]
    return _hull_value_jit(W, iters=iters) - res


# --------------------------------------------------------------------------- host verdict


def positive_span(W, tol: float = 1e-9, rank_tol: float = 1e-9):
    """Exact host test of whether the columns of W (d, m) positively span R^d.

    True iff rank W = d (singular values above ``rank_tol`` sigma_max) and the linear program
    max t s.t. W lambda = 0, sum lambda = 1, lambda_j >= t has t* > ``tol`` (a strictly
    positive balancing combination, as in (2.76)). Returns ``(spans, rank, lambda or None)``.
    """
    from scipy.optimize import linprog

    W = np.asarray(W, dtype=np.float64)
    d, m = W.shape
    s = np.linalg.svd(W, compute_uv=False)
    rank = int(np.sum(s > rank_tol * max(s[0], 1e-300))) if s.size else 0
    c = np.zeros(m + 1)
    c[-1] = -1.0
    A_eq = np.zeros((d + 1, m + 1))
    A_eq[:d, :m] = W
    A_eq[d, :m] = 1.0
    b_eq = np.zeros(d + 1)
    b_eq[d] = 1.0
    A_ub = np.hstack([-np.eye(m), np.ones((m, 1))])
    res = linprog(c, A_ub=A_ub, b_ub=np.zeros(m), A_eq=A_eq, b_eq=b_eq,
                  bounds=[(0, None)] * m + [(-1.0, 1.0)], method="highs")
    if res.status != 0:
        return False, rank, None
    t = -res.fun
    lam = res.x[:m] if t > tol else None
    return bool(rank == d and t > tol), rank, lam


# --------------------------------------------------------------------------- margins


def _reduced_primitives(r, n, mu, contact, k, nu, length, bilateral):
    contact_dim(contact, valid=_CLOSURE_CONTACTS)
    r, n = check_contacts(r, n, where="closure")
    L = characteristic_length(r) if length is None else _check_length(length)
    W = primitive_wrenches(r, n, mu, contact, k, nu, L)
    space = wrench_space(bilateral)
    return space.reduce(W, L), space, L


def form_closure_margin(r, n, bilateral=None, *, length=None,
                        resolution: float | None = None) -> Array:
    """() jit-able signed margin of form closure (2.73)/(2.76), or (2.85)/(2.88) under F.

    The L1 hull margin (module docstring) of the frictionless contact wrenches
    -[n_i; r_i x n_i / L]. ``bilateral``: the constant (6, n_rho) matrix F of (2.77).
    """
    W, _, _ = _reduced_primitives(r, n, 0.0, "frictionless", 3, None, length, bilateral)
    return hull_margin(W, resolution)


def frictional_form_closure_margin(r, n, mu, contact: str = "hard_finger", bilateral=None, *,
                                   k: int = 8, nu=None, length=None,
                                   resolution: float | None = None) -> Array:
    """() jit-able signed margin of frictional form closure (2.90), (2.94).

    The L1 hull margin of the primitive wrenches of the linearised cones (k-edge pyramids
    inscribed in (2.68); soft fingers add the torsion edges of (2.69) with torsional
    coefficient ``nu`` and length a = L). ``contact``: "hard_finger", "soft_finger" or
    "frictionless" (then mu is ignored).
    """
    W, _, _ = _reduced_primitives(r, n, mu, contact, k, nu, length, bilateral)
    return hull_margin(W, resolution)


def _check_hand_jacobian(J, n_rows):
    J = _as_float(J, "hand_jacobian")
    if J.ndim != 2 or J.shape[0] != n_rows:
        raise InputError(
            f"hand_jacobian must have shape ({n_rows}, n_q) (one row per transmitted contact "
            f"component, as the columns of grasp_matrix), got {tuple(J.shape)}")
    if _is_concrete(J) and not np.all(np.isfinite(np.asarray(J))):
        raise InputError("hand_jacobian has non-finite entries")
    return J


def _null_matrix(r, n, J, contact, space, L):
    G_t = grasp_matrix(r, n, contact)
    J = _check_hand_jacobian(J, G_t.shape[1])
    G_n = wrench_scaling(L, G_t.dtype)[:, None] * G_t
    return jnp.concatenate([space.reduce(G_n, L), J.T], axis=0)


def _null_term(M: Array, res: float) -> Array:
    rows, cols = M.shape
    if rows < cols:
        return jnp.asarray(-1.0, M.dtype)
    s = jnp.linalg.svd(M, compute_uv=False)
    pos = s[0] > 0
    return jnp.where(pos, s[cols - 1] / jnp.where(pos, s[0], 1.0), 0.0) - res


def force_closure_margin(r, n, mu, hand_jacobian, contact: str = "hard_finger",
                         bilateral=None, *, k: int = 8, nu=None, length=None,
                         resolution: float | None = None) -> Array:
    """() jit-able signed margin of force closure (2.91), (2.95).

    min(frictional form closure margin, sigma_min(M) / sigma_max(M) - resolution) with
    M = [A_F G_t; J^T] ((d + n_q) x n_t n_c): M has full column rank iff
    N(A_F G_t) cap N(J^T) = 0, i.e. every internal force is controllable by the joints.
    ``hand_jacobian`` J (n_t n_c, n_q) maps joint velocities to the transmitted contact
    velocity components (world-aligned, ordered as the columns of ``grasp_matrix``).
    """
    W, space, L = _reduced_primitives(r, n, mu, contact, k, nu, length, bilateral)
    res = _default_resolution(W.dtype) if resolution is None else resolution
    M = _null_matrix(r, n, hand_jacobian, contact, space, L)
    return jnp.minimum(hull_margin(W, res), _null_term(M, res))


# --------------------------------------------------------------------------- host tests


def _require_concrete(fn, *xs):
    if not _is_concrete(*xs):
        raise InputError(f"{fn} decides closure on the host and cannot be traced; use "
                         f"{fn}_margin under jit, vmap or grad")


def form_closure(r, n, bilateral=None, *, length=None, tol: float = 1e-9) -> ClosureResult:
    """Form closure (2.73) via (2.76); with bilateral constraints F (2.77) via (2.85)/(2.88).

    ``r``, ``n`` (n_c, 3): contact points (relative to the object origin, world-aligned) and
    outward unit normals; frictionless contacts. ``bilateral``: constant (6, n_rho) F, its
    columns the constrained wrench directions (F^T v_o = 0). Host function: ``closed`` comes
    from a linear program (tolerance ``tol``), ``margin`` from
    :func:`form_closure_margin`.
    """
    _require_concrete("form_closure", r, n)
    W, space, _ = _reduced_primitives(r, n, 0.0, "frictionless", 3, None, length, bilateral)
    closed, rank, lam = positive_span(np.asarray(W), tol)
    margin = hull_margin(W)
    return ClosureResult(closed, margin, rank, space.dim, lam)


def frictional_form_closure(r, n, mu, contact: str = "hard_finger", bilateral=None, *,
                            k: int = 8, nu=None, length=None,
                            tol: float = 1e-9) -> ClosureResult:
    """Frictional form closure (2.90); with bilateral constraints F, (2.94).

    Friction cones linearised as k-edge pyramids inscribed in (2.68) (a closed verdict holds
    for the exact cones too; near the boundary the linearisation is conservative), soft
    fingers with the torsion edges of (2.69) (``nu``, a = L). ``mu``: scalar or (n_c,),
    >= 0. Host function, see :func:`form_closure`.
    """
    _require_concrete("frictional_form_closure", r, n, mu)
    W, space, _ = _reduced_primitives(r, n, mu, contact, k, nu, length, bilateral)
    closed, rank, lam = positive_span(np.asarray(W), tol)
    margin = hull_margin(W)
    return ClosureResult(closed, margin, rank, space.dim, lam)


def force_closure(r, n, mu, hand_jacobian, contact: str = "hard_finger", bilateral=None, *,
                  k: int = 8, nu=None, length=None, tol: float = 1e-9,
                  rank_tol: float = 1e-9) -> ClosureResult:
    """Force closure (2.91); with bilateral constraints F, (2.95).

    Frictional form closure and N(G_t) cap N(J^T) = 0, decided as rank [A_F G_t; J^T] =
    n_t n_c (singular values above ``rank_tol`` sigma_max); ``null_dim`` reports the
    dimension of the uncontrollable internal forces. ``hand_jacobian`` J_fc
    (n_t n_c, n_q). Host function, see :func:`form_closure`.
    """
    _require_concrete("force_closure", r, n, mu, hand_jacobian)
    W, space, L = _reduced_primitives(r, n, mu, contact, k, nu, length, bilateral)
    closed, rank, lam = positive_span(np.asarray(W), tol)
    M = np.asarray(_null_matrix(r, n, hand_jacobian, contact, space, L))
    s = np.linalg.svd(M, compute_uv=False)
    m_rank = int(np.sum(s > rank_tol * max(s[0], 1e-300))) if s.size else 0
    null_dim = M.shape[1] - m_rank
    margin = force_closure_margin(r, n, mu, hand_jacobian, contact, bilateral, k=k, nu=nu,
                                  length=length)
    return ClosureResult(bool(closed and null_dim == 0), margin, rank, space.dim, lam, null_dim)
