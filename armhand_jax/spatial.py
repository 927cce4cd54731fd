"""Spatial math (layer 1): skew matrices, quaternions, rotation errors, twist/wrench maps.

Conventions: quaternions are ``[w, x, y, z]`` (MuJoCo's order), unit norm; rotation matrices
map a frame's coordinates to world coordinates; twists and wrenches are ``[linear; angular]``.
Every function is written for one element and is safe under ``jit``, ``vmap`` and ``grad``,
including at the identity rotation and at zero-length vectors (double-``where``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array


def skew(v: Array) -> Array:
    """(3,) -> (3, 3) skew-symmetric matrix S(v) with S(v) w = v x w."""
    x, y, z = v[0], v[1], v[2]
    zero = jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([zero, -z, y]), jnp.stack([z, zero, -x]), jnp.stack([-y, x, zero])]
    )


def safe_norm(v: Array, axis: int = -1, eps: float = 1e-12) -> Array:
    """Euclidean norm with a finite gradient at zero (the gradient there is 0)."""
    sq = jnp.sum(v * v, axis=axis)
    nonzero = sq > eps * eps
    safe_sq = jnp.where(nonzero, sq, 1.0)
    return jnp.where(nonzero, jnp.sqrt(safe_sq), 0.0)


def safe_normalize(v: Array, axis: int = -1, eps: float = 1e-12) -> Array:
    """v / |v| with a finite gradient; a zero vector maps to zero."""
    n = safe_norm(v, axis=axis, eps=eps)
    n = jnp.expand_dims(n, axis)
    return jnp.where(n > 0, v / jnp.where(n > 0, n, 1.0), 0.0)


def quat_mul(a: Array, b: Array) -> Array:
    """Hamilton product a * b of (4,) quaternions [w, x, y, z]."""
    w1, v1 = a[0], a[1:]
    w2, v2 = b[0], b[1:]
    w = w1 * w2 - jnp.dot(v1, v2)
    v = w1 * v2 + w2 * v1 + jnp.cross(v1, v2)
    return jnp.concatenate([w[None], v])


def quat_conj(q: Array) -> Array:
    """Conjugate (inverse of a unit quaternion)."""
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def quat_to_mat(q: Array) -> Array:
    """Unit quaternion [w, x, y, z] -> (3, 3) rotation matrix."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]),
        ]
    )


def mat_to_quat(R: Array) -> Array:
    """(3, 3) rotation matrix -> unit quaternion [w, x, y, z] with w >= 0.

    Shepperd's method: the branch with the largest diagonal term is used, so the square root
    never sees a value near zero and the gradient is finite everywhere (identity included).
    """
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    cands = jnp.stack([tr, R[0, 0], R[1, 1], R[2, 2]])
    k = jnp.argmax(cands)

    def q_w():
        s = jnp.sqrt(jnp.maximum(1.0 + tr, 1e-12)) * 2
        return jnp.stack([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s,
                          (R[1, 0] - R[0, 1]) / s])

    def q_x():
        s = jnp.sqrt(jnp.maximum(1.0 + R[0, 0] - R[1, 1] - R[2, 2], 1e-12)) * 2
        return jnp.stack([(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s,
                          (R[0, 2] + R[2, 0]) / s])

    def q_y():
        s = jnp.sqrt(jnp.maximum(1.0 + R[1, 1] - R[0, 0] - R[2, 2], 1e-12)) * 2
        return jnp.stack([(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s,
                          (R[1, 2] + R[2, 1]) / s])

    def q_z():
        s = jnp.sqrt(jnp.maximum(1.0 + R[2, 2] - R[0, 0] - R[1, 1], 1e-12)) * 2
        return jnp.stack([(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s,
                          (R[1, 2] + R[2, 1]) / s, 0.25 * s])

    q = jax.lax.switch(k, [q_w, q_x, q_y, q_z])
    q = q * jnp.where(q[0] < 0, -1.0, 1.0)
    return q / jnp.linalg.norm(q)


def quat_error(q_d: Array, q: Array) -> Array:
    """Orientation error (3,): vector part of q_d * conj(q), world frame.

    The quaternion form of the orientation error of the CLIK (3.6) and of the
    rotational stiffness in the impedance laws (4.1), (5.2): zero at q = q_d, equal to
    sin(theta/2) times the rotation axis; the sign of the scalar part is fixed so the error
    takes the short way round.
    """
    e = quat_mul(q_d, quat_conj(q))
    return jnp.where(e[0] < 0, -1.0, 1.0) * e[1:]


def quat_angle(q: Array) -> Array:
    """Rotation angle () in [0, pi] of a unit quaternion q (4,) [w, x, y, z], either sign of q:
    2 atan2(|v|, |w|), gradient-safe at the identity (the angle of the pose errors (5.9))."""
    return 2.0 * jnp.arctan2(safe_norm(q[1:]), jnp.abs(q[0]))


def rot_error(R_d: Array, R: Array) -> Array:
    """Orientation error (3,) between rotation matrices, as :func:`quat_error`."""
    return quat_error(mat_to_quat(R_d), mat_to_quat(R))


def axis_angle_to_quat(w: Array) -> Array:
    """Rotation vector (3,) -> unit quaternion, gradient-safe at zero rotation."""
    th = safe_norm(w)
    small = th < 1e-6
    th_safe = jnp.where(small, 1.0, th)
    s = jnp.where(small, 0.5 - th * th / 48.0, jnp.sin(th_safe / 2) / th_safe)
    return jnp.concatenate([jnp.cos(th / 2)[None], s * w])


def wrench_transfer(r: Array) -> Array:
    """(6, 6) matrix mapping a wrench [f; mu] applied at point p + r to the equivalent
    wrench at p: [f; mu + r x f]. Its transpose maps a twist at p to the twist at p + r.

    This is the matrix W(r) = [[I, 0], [S(r), I]] used in the grasp matrix (2.66) and in the
    composition J_F = [G_a^T J_a, ...] of (2.5).
    """
    eye = jnp.eye(3, dtype=r.dtype)
    zero = jnp.zeros((3, 3), dtype=r.dtype)
    return jnp.block([[eye, zero], [skew(r), eye]])


def twist_transfer(r: Array) -> Array:
    """(6, 6) matrix mapping a twist [v; w] of a body at p to the twist at p + r:
    [v + w x r; w] = [[I, -S(r)], [0, I]] [v; w]. Equal to ``wrench_transfer(r).T``."""
    return wrench_transfer(r).T


def block_rotation(R: Array) -> Array:
    """(6, 6) block-diagonal diag(R, R): rotates a twist or wrench between frames (R-bar)."""
    zero = jnp.zeros((3, 3), dtype=R.dtype)
    return jnp.block([[R, zero], [zero, R]])
