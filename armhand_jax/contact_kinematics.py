"""Contact kinematics of extended fingers with elastic pads (thesis 2.3, (2.9)-(2.18), (3.1)-(3.2)).

Frames and symbols (all vectors world frame unless a name says ``_o`` for the object frame):

- object pose (p_o, R_o) and twist v_o = [o_dot_o; omega_o];
- a contact on the object described by a chart (``armhand_jax.surfaces``) and its coordinates
  xi: the object contact point o_c = p_o + R_o c(xi) and contact frame R_c = R_o R^o_c(xi), whose
  z axis is the outward normal n = R_o n^o(xi);
- the finger frame Sigma_f (the fingertip site: p_f, R_f, twist J_F q_dot) and the elastic pad
  of rest length l and compression 0 <= dl <= l along the normal (2.13):
  p_f - o_k = (l - dl) n, where o_k, the pad's tip point, coincides with o_c (2.15);
- the ball-and-socket angles theta with R_c = R_f R(theta) (2.14): ``ball="xyz_euler"``,
  R(theta) = R_x(theta_1) R_y(theta_2) R_z(theta_3) (swing theta_1, theta_2, twist theta_3
  about the contact normal, singular at theta_2 = +-pi/2), or for planar worlds (motion in
  x-z, one angle about y) ``ball="hinge_y"``, R(theta) = R_y(theta_1), when the fingertip
  frame's y axis is the contact frame's y axis, and ``"hinge_y_flipped"``,
  R(theta) = R_y(theta_1) R_x(pi), when they are opposite (the planar charts of
  ``armhand_jax.surfaces`` have y = +y; in ``armhand_jax.worlds.planar`` hand 1's fingertip
  frames have +y, "hinge_y", and hand 2's -y, "hinge_y_flipped");
- the passive joints of the extended finger eta = [xi; theta] (2.18).

The contact kinematics of one finger (2.18):

    J_F q_dot + J_eta eta_dot + J_dl dl_dot = G^T v_o,

with J_eta = [-(J_xi + J'_xi), J_theta], G = G_xi + G_dl and J_dl = [n; 0] as in (2.12)-(2.17).
Writing it out, G^T = [[I, -S(R_o c + (l - dl) n)], [0, I]]: G^T v_o is the twist of the
object-fixed point that coincides with p_f. The whole system (3.2) stacks the fingers:
J~ = [J, diag(J_eta_1..N)], G~ = diag(G_1..N), v~_o = [v_o; ...; v_o].

Derivation notes: equating the finger-side rates (2.14), (2.16) with the object-side rates (2.9)-
(2.11) gives exactly (2.18) with the matrices above; (2.17) as printed multiplies J_dl by dl
where (2.16) and (2.18) have dl_dot, and the latter is implemented. D(theta) maps theta_dot to
the angular velocity of Sigma_c relative to Sigma_f expressed in Sigma_f, so J_theta = [0;
R_f D]. The "hinge_y" balls are the planar reduction of the ball-and-socket pair (not in the
thesis's text, which treats the 3D case); there D = y and n_theta = 1.

``contact_residual`` is the closure error of (2.15) and of R_c = R_f R(theta); its time
derivative equals J_F q_dot + J_eta eta_dot + J_dl dl_dot - G^T v_o exactly for the position
part and wherever the orientation closes for the orientation part, which is how the tests
check (2.18).

Each function is for one world; ``jax.vmap`` it. Shapes are checked at trace time; values
(chart domain, 0 <= dl <= l, rotation matrices) on the host when they are concrete.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from armhand_jax.errors import InputError, closest_first
from armhand_jax.spatial import safe_norm, skew, wrench_transfer
from armhand_jax.surfaces import Chart

Array = jax.Array

__all__ = [
    "BALLS",
    "ExtendedFinger",
    "ExtendedSystem",
    "PadJacobians",
    "ball_angles",
    "ball_rate_matrix",
    "ball_rotation",
    "consistent_object_position",
    "contact_angles",
    "contact_frame",
    "contact_normal",
    "contact_point",
    "contact_residual",
    "contact_twist",
    "euler_xyz_from_matrix",
    "euler_xyz_rate_matrix",
    "euler_xyz_to_matrix",
    "extended_finger",
    "extended_jacobians",
    "extended_residual",
    "extended_system",
    "pad_compression",
    "pad_deformation",
    "pad_force",
    "pad_jacobians",
    "pad_point",
    "stack_object_twist",
    "surface_jacobians",
]

#: ball-and-socket parametrizations and their number of angles
BALLS: dict[str, int] = {"xyz_euler": 3, "hinge_y": 1, "hinge_y_flipped": 1}
_FLIP = np.diag([1.0, -1.0, -1.0])  # rotation by pi about x


# ----- input checks (host side, at call/trace time) ---------------------------------------------
def _concrete(x) -> np.ndarray | None:
    if isinstance(x, jax.core.Tracer):
        return None
    try:
        return np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        return None


def _shape(x, shape: tuple[int, ...], name: str, fn: str) -> Array:
    got = tuple(jnp.shape(x))
    if got != shape:
        raise InputError(f"{fn}: {name} must have shape {shape}, got {got}")
    host = _concrete(x)
    if host is not None and not np.all(np.isfinite(host)):
        raise InputError(f"{fn}: {name} must be finite")
    return jnp.asarray(x)


def _rotation(R, name: str, fn: str) -> Array:
    R = _shape(R, (3, 3), name, fn)
    host = _concrete(R)
    if host is not None:
        err = np.abs(host.T @ host - np.eye(3)).max()
        if err > 1e-6 or np.linalg.det(host) < 0:
            raise InputError(f"{fn}: {name} is not a rotation matrix (|R^T R - I| = {err:.2e}, "
                             f"det = {np.linalg.det(host):.3f})")
    return R


def _chart(chart, fn: str, name: str = "chart") -> Chart:
    if not isinstance(chart, Chart):
        raise InputError(f"{fn}: {name} must be a surface chart from armhand_jax.surfaces "
                         f"(Sphere, Ellipsoid, BoxFace, Cylinder, PlanarRectangleFace, "
                         f"PlanarEllipse), got {type(chart).__name__}")
    return chart


def _ball(ball: str, fn: str) -> int:
    if ball not in BALLS:
        opts = ", ".join(repr(b) for b in closest_first(str(ball), BALLS))
        raise InputError(f"{fn}: unknown ball-and-socket parametrization {ball!r}; valid: {opts}")
    return BALLS[ball]


def _pad(l, dl, fn: str, shape: tuple[int, ...] = ()) -> tuple[Array, Array]:
    l_shape = tuple(jnp.shape(l))
    if l_shape not in ((), shape):
        raise InputError(f"{fn}: pad rest length l must be a scalar or of shape {shape}, "
                         f"got {l_shape}")
    dl = _shape(dl, shape, "pad compression dl", fn)
    l = jnp.asarray(l)
    hl, hd = _concrete(l), _concrete(dl)
    if hl is not None and not (np.all(np.isfinite(hl)) and np.all(hl > 0)):
        raise InputError(f"{fn}: pad rest length l must be finite and positive, got {hl.tolist()}")
    if hl is not None and hd is not None and not np.all((hd >= 0) & (hd <= hl)):
        raise InputError(f"{fn}: pad compression dl must satisfy 0 <= dl <= l (2.13); got "
                         f"dl = {hd.tolist()} with l = {hl.tolist()} (dl < 0 means the pad has "
                         f"lost contact)")
    return l, dl


# ----- ball-and-socket parametrization ---------------------------------------------------------
def euler_xyz_to_matrix(theta: Array) -> Array:
    """(3,) XYZ Euler angles -> (3, 3) R = R_x(theta_1) R_y(theta_2) R_z(theta_3) (2.14)."""
    c1, s1 = jnp.cos(theta[0]), jnp.sin(theta[0])
    c2, s2 = jnp.cos(theta[1]), jnp.sin(theta[1])
    c3, s3 = jnp.cos(theta[2]), jnp.sin(theta[2])
    return jnp.stack([
        jnp.stack([c2 * c3, -c2 * s3, s2]),
        jnp.stack([c1 * s3 + s1 * s2 * c3, c1 * c3 - s1 * s2 * s3, -s1 * c2]),
        jnp.stack([s1 * s3 - c1 * s2 * c3, s1 * c3 + c1 * s2 * s3, c1 * c2]),
    ])


def euler_xyz_rate_matrix(theta: Array) -> Array:
    """(3,) -> (3, 3) D(theta) of (2.14): omega = D(theta) theta_dot, in the frame the rotation
    is relative to (Sigma_f). Columns x, R_x y, R_x R_y z; det D = cos theta_2."""
    c1, s1 = jnp.cos(theta[0]), jnp.sin(theta[0])
    c2, s2 = jnp.cos(theta[1]), jnp.sin(theta[1])
    z, o = jnp.zeros_like(c1), jnp.ones_like(c1)
    return jnp.stack([jnp.stack([o, z, s2]),
                      jnp.stack([z, c1, -s1 * c2]),
                      jnp.stack([z, s1, c1 * c2])])


def _safe_atan2(y: Array, x: Array) -> Array:
    """atan2 with a finite (zero) gradient at y = x = 0 (double-where)."""
    bad = (y * y + x * x) < 1e-30
    return jnp.where(bad, 0.0, jnp.arctan2(jnp.where(bad, 0.0, y), jnp.where(bad, 1.0, x)))


def euler_xyz_from_matrix(R: Array) -> Array:
    """(3, 3) rotation -> (3,) XYZ Euler angles with theta_2 in [-pi/2, pi/2].

    Inverse of :func:`euler_xyz_to_matrix`. At gimbal lock (|theta_2| = pi/2) theta_1 + -
    theta_3 alone is defined; the function then returns theta_3 = 0 (by the safe atan2) with a
    finite gradient.
    """
    c2 = safe_norm(jnp.stack([R[1, 2], R[2, 2]]))  # |cos theta_2|, zero gradient at 0
    t2 = jnp.arctan2(R[0, 2], c2)  # R[0, 2]^2 + c2^2 = 1: never atan2(0, 0)
    locked = c2 < 1e-9
    t1_free = _safe_atan2(-R[1, 2], R[2, 2])
    t3_free = _safe_atan2(-R[0, 1], R[0, 0])
    # gimbal lock: R[1:, :2] is a rotation by theta_1 + s theta_3 with s = sign(sin theta_2)
    t1_lock = _safe_atan2(R[2, 1], R[1, 1])
    t1 = jnp.where(locked, t1_lock, t1_free)
    t3 = jnp.where(locked, 0.0, t3_free)
    return jnp.stack([t1, t2, t3])


def ball_rotation(theta: Array, ball: str = "xyz_euler") -> Array:
    """(n_theta,) -> (3, 3) relative rotation R^f_c(theta) of the ball-and-socket pair (2.14):
    R_x R_y R_z for "xyz_euler", R_y(theta) for "hinge_y", R_y(theta) R_x(pi) for
    "hinge_y_flipped"."""
    if _ball(ball, "ball_rotation") == 3:
        return euler_xyz_to_matrix(theta)
    c, s = jnp.cos(theta[0]), jnp.sin(theta[0])
    z, o = jnp.zeros_like(c), jnp.ones_like(c)
    R = jnp.stack([jnp.stack([c, z, s]), jnp.stack([z, o, z]), jnp.stack([-s, z, c])])
    return R @ _FLIP if ball == "hinge_y_flipped" else R


def ball_rate_matrix(theta: Array, ball: str = "xyz_euler") -> Array:
    """(n_theta,) -> (3, n_theta) D(theta) of (2.14), omega^f_{f,c} = D(theta) theta_dot."""
    if _ball(ball, "ball_rate_matrix") == 3:
        return euler_xyz_rate_matrix(theta)
    return jnp.zeros((3, 1), dtype=jnp.result_type(theta, float)).at[1, 0].set(1.0)


def ball_angles(R: Array, ball: str = "xyz_euler") -> Array:
    """(3, 3) relative rotation R^f_c -> (n_theta,) angles (inverse of :func:`ball_rotation`;
    for ``"hinge_y"`` the y-rotation part of R)."""
    if _ball(ball, "ball_angles") == 3:
        return euler_xyz_from_matrix(R)
    if ball == "hinge_y_flipped":
        R = R @ _FLIP
    return _safe_atan2(R[0, 2] - R[2, 0], R[0, 0] + R[2, 2])[None]


# ----- the object side (2.9)-(2.12) ------------------------------------------------------------
def contact_point(chart: Chart, xi: Array, p_o: Array, R_o: Array) -> Array:
    """(3,) object contact point o_c = p_o + R_o c^o(xi), world frame."""
    fn = "contact_point"
    _chart(chart, fn).check_domain(xi)
    p_o = _shape(p_o, (3,), "p_o", fn)
    R_o = _rotation(R_o, "R_o", fn)
    return p_o + R_o @ chart.point(xi)


def contact_frame(chart: Chart, xi: Array, R_o: Array) -> Array:
    """(3, 3) contact frame R_c = R_o R^o_c(xi) (Gauss frame (2.8)), world frame."""
    fn = "contact_frame"
    _chart(chart, fn).check_domain(xi)
    return _rotation(R_o, "R_o", fn) @ chart.gauss_frame(xi)


def contact_normal(chart: Chart, xi: Array, R_o: Array) -> Array:
    """(3,) outward unit normal R_o n^o(xi), world frame."""
    fn = "contact_normal"
    _chart(chart, fn).check_domain(xi)
    return _rotation(R_o, "R_o", fn) @ chart.normal(xi)


def surface_jacobians(chart: Chart, xi: Array, R_o: Array) -> tuple[Array, Array]:
    """(G_xi (6, 6), J_xi (6, dim)) of (2.12): v_c = G_xi^T v_o + J_xi xi_dot.

    G_xi^T = [[I, -S(R_o c)], [0, I]] and J_xi = [R_o dc/dxi; R_o C(xi)], world frame.
    """
    fn = "surface_jacobians"
    _chart(chart, fn).check_domain(xi)
    R_o = _rotation(R_o, "R_o", fn)
    G_xi = wrench_transfer(R_o @ chart.point(xi))
    J_xi = jnp.concatenate([R_o @ chart.tangents(xi), R_o @ chart.rotation_jacobian(xi)], axis=0)
    return G_xi, J_xi


def contact_twist(chart: Chart, xi: Array, R_o: Array, v_o: Array, xi_dot: Array) -> Array:
    """(6,) twist [o_c_dot; omega_c] of the contact frame moving on the object (2.12)."""
    fn = "contact_twist"
    v_o = _shape(v_o, (6,), "v_o", fn)
    xi_dot = _shape(xi_dot, (_chart(chart, fn).dim,), "xi_dot", fn)
    G_xi, J_xi = surface_jacobians(chart, xi, R_o)
    return G_xi.T @ v_o + J_xi @ xi_dot


# ----- the elastic pad (2.13)-(2.17), Assumption 3 ---------------------------------------------
def pad_force(dl: Array, k: Array) -> Array:
    """Normal contact force k dl of a pad of stiffness k compressed by dl (Assumption 3)."""
    return k * dl


def pad_compression(f_n: Array, k: Array) -> Array:
    """Pad compression dl = f_n / k for a normal force f_n (end of 2.3.2; (3.1)'s dl_d)."""
    return f_n / k


def pad_deformation(p_f: Array, p_c: Array, n: Array, l: Array) -> Array:
    """Compression dl = l - n^T (p_f - p_c) of the pad: (2.13) projected on the normal n, for
    the finger point p_f and the object contact point p_c (all (3,), world frame)."""
    fn = "pad_deformation"
    p_f = _shape(p_f, (3,), "p_f", fn)
    p_c = _shape(p_c, (3,), "p_c", fn)
    n = _shape(n, (3,), "n", fn)
    return l - n @ (p_f - p_c)


def pad_point(p_f: Array, n: Array, l: Array, dl: Array) -> Array:
    """(3,) the pad's tip point o_k = p_f - (l - dl) n of (2.15), world frame."""
    fn = "pad_point"
    p_f = _shape(p_f, (3,), "p_f", fn)
    n = _shape(n, (3,), "n", fn)
    l, dl = _pad(l, dl, fn)
    return p_f - (l - dl) * n


class PadJacobians(NamedTuple):
    """The elastic-pad terms of (2.17), world frame."""

    J_dl: Array  # (6,) [n; 0]: the pad's compression rate moves o_k along n
    J_xi_prime: Array  # (6, dim) [(l - dl) R_o dn^o/dxi; 0]
    G_dl: Array  # (6, 6) with G_dl^T = [[0, (dl - l) S(n)], [0, 0]]


def pad_jacobians(chart: Chart, xi: Array, R_o: Array, l: Array, dl: Array) -> PadJacobians:
    """J_dl, J'_xi and G_dl of (2.17) for a pad of rest length l and compression dl."""
    fn = "pad_jacobians"
    _chart(chart, fn).check_domain(xi)
    R_o = _rotation(R_o, "R_o", fn)
    l, dl = _pad(l, dl, fn)
    n = R_o @ chart.normal(xi)
    zero3 = jnp.zeros(3, dtype=n.dtype)
    J_dl = jnp.concatenate([n, zero3])
    J_xi_prime = jnp.concatenate(
        [(l - dl) * (R_o @ chart.normal_jacobian(xi)), jnp.zeros((3, chart.dim), n.dtype)], axis=0)
    Z = jnp.zeros((3, 3), dtype=n.dtype)
    G_dl = jnp.block([[Z, Z], [(l - dl) * skew(n), Z]])
    return PadJacobians(J_dl, J_xi_prime, G_dl)


# ----- the extended finger (2.18) --------------------------------------------------------------
class ExtendedFinger(NamedTuple):
    """Terms of the extended-finger kinematics (2.18), world frame; dim = the chart's, n_theta =
    the ball's (3 for "xyz_euler", 1 for "hinge_y"); eta = [xi; theta]."""

    J_eta: Array  # (6, dim + n_theta) [-(J_xi + J'_xi), J_theta]
    G: Array  # (6, 6) G_j = G_xi + G_dl
    J_dl: Array  # (6,) [n; 0]
    J_xi: Array  # (6, dim) of (2.12)
    J_xi_prime: Array  # (6, dim) of (2.17)
    J_theta: Array  # (6, n_theta) [0; R_f D(theta)]


def extended_finger(chart: Chart, xi: Array, theta: Array, R_o: Array, R_f: Array, l: Array,
                    dl: Array, ball: str = "xyz_euler") -> ExtendedFinger:
    """J_eta, G_j = G_xi + G_dl and J_dl of one extended finger (2.18):
    J_F q_dot + J_eta eta_dot + J_dl dl_dot = G_j^T v_o, with eta = [xi; theta].

    Args: chart and xi (dim,) the contact on the object; theta (n_theta,) the ball angles;
    R_o (3, 3) object and R_f (3, 3) finger orientation; l rest length and dl compression of
    the pad (scalars). Positions do not enter: G_j needs only R_o c^o(xi).
    """
    fn = "extended_finger"
    nt = _ball(ball, fn)
    _chart(chart, fn).check_domain(xi)
    theta = _shape(theta, (nt,), "theta", fn)
    R_f = _rotation(R_f, "R_f", fn)
    G_xi, J_xi = surface_jacobians(chart, xi, R_o)
    pad = pad_jacobians(chart, xi, R_o, l, dl)
    J_theta = jnp.concatenate(
        [jnp.zeros((3, nt), dtype=J_xi.dtype), R_f @ ball_rate_matrix(theta, ball)], axis=0)
    J_eta = jnp.concatenate([-(J_xi + pad.J_xi_prime), J_theta], axis=1)
    return ExtendedFinger(J_eta, G_xi + pad.G_dl, pad.J_dl, J_xi, pad.J_xi_prime, J_theta)


def contact_angles(chart: Chart, xi: Array, R_o: Array, R_f: Array,
                   ball: str = "xyz_euler") -> Array:
    """(n_theta,) ball angles closing the orientation loop R_f R(theta) = R_o R^o_c(xi).

    With ``"hinge_y"`` ("hinge_y_flipped") the loop closes only when R_f^T R_c is a rotation
    about y (times R_x(pi)), as in a planar world; otherwise the y-rotation part is returned."""
    fn = "contact_angles"
    R_f = _rotation(R_f, "R_f", fn)
    return ball_angles(R_f.T @ contact_frame(chart, xi, R_o), ball)


def consistent_object_position(chart: Chart, xi: Array, R_o: Array, p_f: Array, l: Array,
                               dl: Array) -> Array:
    """(3,) the object position p_o that closes the position loop (2.15) for a finger point p_f:
    p_o = p_f - (l - dl) R_o n^o(xi) - R_o c^o(xi)."""
    fn = "consistent_object_position"
    _chart(chart, fn).check_domain(xi)
    R_o = _rotation(R_o, "R_o", fn)
    p_f = _shape(p_f, (3,), "p_f", fn)
    l, dl = _pad(l, dl, fn)
    return p_f - (l - dl) * (R_o @ chart.normal(xi)) - R_o @ chart.point(xi)


def contact_residual(chart: Chart, xi: Array, theta: Array, p_o: Array, R_o: Array, p_f: Array,
                     R_f: Array, l: Array, dl: Array, ball: str = "xyz_euler") -> Array:
    """(6,) closure error of the extended finger: [o_k - o_c; orientation error], world frame.

    o_k = p_f - (l - dl) n (2.15) is the pad's tip, o_c = p_o + R_o c^o(xi) the object contact
    point; the orientation error is vee(skew(E)) with E = R_f R(theta) (R_o R^o_c(xi))^T, zero
    when the two contact frames agree. Its time derivative is
    J_F q_dot + J_eta eta_dot + J_dl dl_dot - G^T v_o (position part everywhere, orientation
    part where E = I), so driving it to zero is the closed-loop form of (2.18).
    """
    fn = "contact_residual"
    nt = _ball(ball, fn)
    theta = _shape(theta, (nt,), "theta", fn)
    R_f = _rotation(R_f, "R_f", fn)
    p_f = _shape(p_f, (3,), "p_f", fn)
    o_c = contact_point(chart, xi, p_o, R_o)
    o_k = pad_point(p_f, R_o @ chart.normal(xi), l, dl)
    E = R_f @ ball_rotation(theta, ball) @ contact_frame(chart, xi, R_o).T
    e_R = 0.5 * jnp.stack([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])
    return jnp.concatenate([o_k - o_c, e_R])


# ----- the whole system (3.2) ------------------------------------------------------------------
class ExtendedSystem(NamedTuple):
    """Whole-system differential kinematics (3.2), world frame; N fingers, n active joints,
    n_eta = dim + n_theta passive joints per finger, q~ = [q; eta_1; ...; eta_N]:
    J~ q~_dot + J_dl dl_dot = G~^T v~_o."""

    J_tilde: Array  # (6N, n + N n_eta) [J, J_eta]
    G_tilde: Array  # (6N, 6N) diag(G_1, ..., G_N)
    J_dl: Array  # (6N, N) diag(J_dl_1, ..., J_dl_N)
    J: Array  # (6N, n) stacked fingertip Jacobians J_F of (2.6)
    J_eta: Array  # (6N, N n_eta) diag(J_eta_1, ..., J_eta_N)
    residual: Array | None = None  # (N, 6) contact_residual per finger, when p_o is given


def _block_diag(blocks: Sequence[Array]) -> Array:
    rows = sum(b.shape[0] for b in blocks)
    cols = sum(b.shape[1] for b in blocks)
    out = jnp.zeros((rows, cols), dtype=jnp.result_type(*blocks))
    r = c = 0
    for b in blocks:
        out = out.at[r:r + b.shape[0], c:c + b.shape[1]].set(b)
        r, c = r + b.shape[0], c + b.shape[1]
    return out


def _balls(ball, N: int, fn: str) -> tuple[tuple[str, ...], int]:
    balls = (ball,) * N if isinstance(ball, str) else tuple(ball)
    if len(balls) != N:
        raise InputError(f"{fn}: expected one ball name or {N} (one per finger), got "
                         f"{len(balls)}")
    nts = {_ball(b, fn) for b in balls}
    if len(nts) != 1:
        raise InputError(f"{fn}: all fingers' balls must have the same number of angles "
                         f"(theta is (N, n_theta)); got {list(balls)}")
    return balls, nts.pop()


def _charts(charts, N: int, fn: str) -> tuple[Chart, ...]:
    if isinstance(charts, Chart):
        charts = (charts,) * N
    charts = tuple(charts)
    if len(charts) != N:
        raise InputError(f"{fn}: expected {N} charts (one per finger), got {len(charts)}")
    for j, c in enumerate(charts):
        _chart(c, fn, f"charts[{j}]")
    dims = {c.dim for c in charts}
    if len(dims) != 1:
        raise InputError(f"{fn}: all charts must have the same number of contact coordinates "
                         f"(xi is (N, dim)); got dims {[c.dim for c in charts]}")
    return charts


def stack_object_twist(v_o: Array, n_fingers: int) -> Array:
    """(6,) object twist -> (6N,) v~_o = [v_o; ...; v_o] of (3.2)."""
    v_o = _shape(v_o, (6,), "v_o", "stack_object_twist")
    return jnp.tile(v_o, n_fingers)


def extended_jacobians(J_F: Array, R_f: Array, charts, xi: Array, theta: Array, R_o: Array,
                       l: Array, dl: Array, ball: str | Sequence[str] = "xyz_euler"
                       ) -> ExtendedSystem:
    """J~ = [J, J_eta] and G~ of (3.2) from the fingertip Jacobians and orientations.

    Args: J_F (N, 6, n) fingertip Jacobians ([linear; angular], world frame), R_f (N, 3, 3)
    fingertip orientations, charts (one chart, or N), xi (N, dim), theta (N, n_theta),
    R_o (3, 3), l rest lengths (scalar or (N,)), dl compressions (N,), ball one name or one
    per finger (with equal n_theta; the planar world's hands 1 and 2 take "hinge_y" and
    "hinge_y_flipped").
    """
    fn = "extended_jacobians"
    if jnp.ndim(J_F) != 3 or tuple(jnp.shape(J_F))[1] != 6:
        raise InputError(f"{fn}: J_F must have shape (N, 6, n), got {tuple(jnp.shape(J_F))}")
    N, _, n = J_F.shape
    charts = _charts(charts, N, fn)
    balls, nt = _balls(ball, N, fn)
    dim = charts[0].dim
    R_f = _shape(R_f, (N, 3, 3), "R_f", fn)
    xi = _shape(xi, (N, dim), "xi", fn)
    theta = _shape(theta, (N, nt), "theta", fn)
    l, dl = _pad(l, dl, fn, (N,))
    l = jnp.broadcast_to(l, (N,))
    fingers = [extended_finger(charts[j], xi[j], theta[j], R_o, R_f[j], l[j], dl[j], balls[j])
               for j in range(N)]
    J = jnp.reshape(J_F, (6 * N, n))
    J_eta = _block_diag([f.J_eta for f in fingers])
    return ExtendedSystem(
        J_tilde=jnp.concatenate([J, J_eta], axis=1),
        G_tilde=_block_diag([f.G for f in fingers]),
        J_dl=_block_diag([f.J_dl[:, None] for f in fingers]),
        J=J,
        J_eta=J_eta,
    )


def extended_residual(p_f: Array, R_f: Array, charts, xi: Array, theta: Array, p_o: Array,
                      R_o: Array, l: Array, dl: Array, ball: str | Sequence[str] = "xyz_euler"
                      ) -> Array:
    """(N, 6) :func:`contact_residual` of every finger, from fingertip positions p_f (N, 3) and
    orientations R_f (N, 3, 3); other arguments as :func:`extended_jacobians`."""
    fn = "extended_residual"
    if jnp.ndim(p_f) != 2 or tuple(jnp.shape(p_f))[1] != 3:
        raise InputError(f"{fn}: p_f must have shape (N, 3), got {tuple(jnp.shape(p_f))}")
    N = p_f.shape[0]
    charts = _charts(charts, N, fn)
    balls, nt = _balls(ball, N, fn)
    dim = charts[0].dim
    R_f = _shape(R_f, (N, 3, 3), "R_f", fn)
    xi = _shape(xi, (N, dim), "xi", fn)
    theta = _shape(theta, (N, nt), "theta", fn)
    l, dl = _pad(l, dl, fn, (N,))
    l = jnp.broadcast_to(l, (N,))
    return jnp.stack([contact_residual(charts[j], xi[j], theta[j], p_o, R_o, p_f[j], R_f[j],
                                       l[j], dl[j], balls[j]) for j in range(N)])


def extended_system(system, q: Array, charts, xi: Array, theta: Array, R_o: Array, l: Array,
                    dl: Array, ball: str | Sequence[str] = "xyz_euler", p_o: Array | None = None,
                    qpos_ref: Array | None = None) -> ExtendedSystem:
    """Whole-system form (3.2) for a :class:`~armhand_jax.System` at joints q (n,):
    J~(q~, dl) q~_dot + J_dl dl_dot = G~^T(eta, dl) v~_o.

    J and R_f come from one pass of ``armhand_jax.kinematics.forward_kinematics`` (the
    fingertip Jacobians and frames of issue 2; ``qpos_ref`` sets the coordinates outside q).
    With the object position ``p_o`` (3,) the closure residuals (N, 6) of the same pass are
    returned too, as a CLIK step needs both. Other arguments as :func:`extended_jacobians`.
    """
    # deferred import: the array-level functions above do not need the MJX kinematics layer
    from armhand_jax.kinematics import forward_kinematics

    kin = forward_kinematics(system, q, qpos_ref)
    out = extended_jacobians(kin.tip_jac, kin.tip_rot, charts, xi, theta, R_o, l, dl, ball)
    if p_o is None:
        return out
    res = extended_residual(kin.tip_pos, kin.tip_rot, charts, xi, theta, p_o, R_o, l, dl, ball)
    return out._replace(residual=res)
