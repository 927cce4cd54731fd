"""Kinematics of multi-arm/hand trees (thesis 2.1): frames, geometric Jacobians, manipulability.

Pure functions of ``(system, q)`` for one world, built on MJX (``mjx.kinematics``: poses, joint
axes and anchors, from which the Jacobians are formed as MuJoCo's ``mj_jac`` does) so that
controller and simulator share one model; batch them with ``jax.vmap``. Conventions:

- ``q`` is the system joint vector of length ``n`` in the thesis's order (arm 1, its fingers,
  arm 2, ...); every other coordinate of the MJCF (object, pads, environment) is taken from
  ``qpos_ref`` (default: the model's ``qpos0``) and held there.
- Frames are world frame. The fingertip frame Sigma_f is the finger's tip *site*; the palm
  frame Sigma_a is the palm *body* frame.
- Jacobians are geometric, ``[linear; angular]`` (6 rows), linear part of the frame origin,
  world frame, columns in ``q`` order: they are the thesis's J_F of (2.4)-(2.7) with the base
  rotation R_b of (2.7) already applied (MuJoCo's world frame is the common frame). A column of
  a joint that is not an ancestor of the frame is zero.
- Outputs take the floating dtype of ``q`` (float32 or float64).

A controller pays one ``mjx.kinematics`` per step with :func:`forward_kinematics` (a jitted
core, also fast when called eagerly); the single-purpose functions wrap it, and the per-arm and
per-finger ones accept its result as ``kin=`` to reuse one pass.
"""

from __future__ import annotations

import weakref
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from armhand_jax.errors import InputError, closest_first
from armhand_jax.spatial import block_rotation, twist_transfer
from armhand_jax.system import ArmInfo, FingerInfo, System

Array = jax.Array

__all__ = [
    "Kinematics",
    "arm_jacobian",
    "compose_finger_jacobian",
    "finger_chain_jacobian",
    "finger_jacobian_palm",
    "fingertip_frames",
    "fingertip_jacobians",
    "forward_kinematics",
    "make_data",
    "manipulability",
    "mjx_kinematics",
    "palm_frames",
    "palm_jacobians",
    "point_jacobian",
    "site_jacobian",
]


# ----- input checks and MJX data -----------------------------------------------------------

def _as_vector(system: System, x, name: str, length: int | None = None) -> Array:
    """Host-side shape check of a per-world vector; returns a floating jax array."""
    x = jnp.asarray(x)
    length = system.n if length is None else length
    if x.ndim != 1 or x.shape[0] != length:
        raise InputError(
            f"{name} must have shape ({length},) for one world, got {tuple(x.shape)}; "
            "for a batch of worlds use jax.vmap")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


def _check_q(system: System, q, qpos_ref=None) -> tuple[Array, Array | None]:
    q = _as_vector(system, q, "q")
    if qpos_ref is not None:
        qpos_ref = _as_vector(system, qpos_ref, "qpos_ref", system.mj_model.nq)
    return q, qpos_ref


_TEMPLATES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def make_data(system: System, dtype=None) -> mjx.Data:
    """A zeroed ``mjx.Data`` for ``system`` with float leaves cast to ``dtype``.

    Built once per system structure on the host (``mjx.make_data`` is slow to call per step)
    and cached; only static structure is used, so it also serves randomized or nominal models
    of the same structure (``system.with_model``).
    """
    dtype = jnp.dtype(jnp.result_type(float) if dtype is None else dtype)
    key = system._meta
    per = _TEMPLATES.setdefault(key, {})
    if dtype not in per:
        with jax.ensure_compile_time_eval():
            d = mjx.make_data(system.mj_model)
            per[dtype] = jax.tree.map(
                lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, d)
    return per[dtype]


def mjx_kinematics(system: System, q: Array, qpos_ref: Array | None = None,
                   qd: Array | None = None, com: bool = True) -> mjx.Data:
    """``mjx.kinematics`` (+ ``mjx.com_pos`` when ``com``) at joints ``q``, others at ``qpos_ref``.

    ``qd`` (optional, (n,)) sets ``qvel`` for the q dofs (others zero). Without ``com`` the data
    holds world-frame body/site poses and joint axes/anchors (enough for
    :func:`point_jacobian`); with it also subtree centres of mass, ``cdof`` and ``cinert``, as
    the dynamics need.
    """
    qpos = system.qpos(q, qpos_ref)
    d = make_data(system, qpos.dtype).replace(qpos=qpos)
    if qd is not None:
        d = d.replace(qvel=system.qvel(qd.astype(qpos.dtype)))
    d = mjx.kinematics(system.model, d)
    return mjx.com_pos(system.model, d) if com else d


_STATIC: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _cached(system: System, key, build):
    """Static (host numpy) structure derived from a system, computed once per structure."""
    per = _STATIC.setdefault(system._meta, {})
    if key not in per:
        per[key] = build()
    return per[key]


def _q_joint_ids(system: System) -> np.ndarray:
    def build():
        ids = [a.joint_ids if k < 0 else a.fingers[k].joint_ids
               for a in system.arms for k in range(-1, len(a.fingers))]
        return np.concatenate(ids).astype(np.int32)
    return _cached(system, "q_joint_ids", build)


def _ancestor_mask(system: System, body_id: int) -> np.ndarray:
    """(n,) True where q's joint moves ``body_id`` (its body is the body or an ancestor)."""
    def build():
        m = system.mj_model
        chain = set()
        b = int(body_id)
        while b > 0:
            chain.add(b)
            b = int(m.body_parentid[b])
        return np.array([int(m.jnt_bodyid[j]) in chain for j in _q_joint_ids(system)])
    return _cached(system, ("ancestors", int(body_id)), build)


def point_jacobian(system: System, d: mjx.Data, point: Array, body_id: int) -> Array:
    """(6, n) geometric Jacobian ``[linear; angular]`` of a world point fixed to a body.

    World frame, columns in q order, from MJX's joint axes and anchors (``d.xaxis``,
    ``d.xanchor`` after ``mjx.kinematics``): a hinge column is ``[a x (p - anchor); a]``, a slide
    column ``[a; 0]`` (MuJoCo's ``mj_jac``); joints that do not move the body give zero columns.
    ``body_id`` is a static int. The result takes the dtype of ``d.qpos``.
    """
    m = system.mj_model
    jid = _q_joint_ids(system)
    dt = d.qpos.dtype
    mask = jnp.asarray(_ancestor_mask(system, body_id), dtype=dt)
    slide = (m.jnt_type[jid] == 2)[:, None]  # mjJNT_SLIDE
    axis = d.xaxis[jid]
    lin = jnp.where(slide, axis, jnp.cross(axis, point[None, :] - d.xanchor[jid]))
    ang = jnp.where(slide, 0.0, axis)
    return (jnp.concatenate([lin.T, ang.T], axis=0) * mask[None, :]).astype(dt)


def site_jacobian(system: System, d: mjx.Data, site_id: int) -> Array:
    """(6, n) geometric Jacobian of a site's frame (origin velocity; angular), world frame."""
    body = int(system.mj_model.site_bodyid[site_id])
    return point_jacobian(system, d, d.site_xpos[site_id], body)


# ----- single pass -------------------------------------------------------------------------

class Kinematics(NamedTuple):
    """Everything a controller needs from one kinematics pass (world frame, q columns).

    N fingers, A arms, n joints.
    """

    tip_pos: Array   # (N, 3) fingertip frame origins o_f
    tip_rot: Array   # (N, 3, 3) fingertip frame rotations R_f
    tip_jac: Array   # (N, 6, n) fingertip Jacobians J_F (2.4), (2.6), (2.7)
    palm_pos: Array  # (A, 3) palm frame origins o_a
    palm_rot: Array  # (A, 3, 3) palm frame rotations R_a
    palm_jac: Array  # (A, 6, n) palm Jacobians (arm Jacobian J_a spread over q columns)
    data: mjx.Data   # the MJX data after mjx.kinematics


def forward_kinematics(system: System, q: Array, qpos_ref: Array | None = None) -> Kinematics:
    """Fingertip and palm frames and Jacobians in one MJX pass, (2.1)-(2.7).

    Args:
      system: the system.
      q: (n,) system joints.
      qpos_ref: (nq,) MuJoCo qpos for the coordinates outside q (default ``qpos0``).

    Returns:
      :class:`Kinematics`, world frame, fingers in spec order, arms in spec order.
    """
    q, qpos_ref = _check_q(system, q, qpos_ref)
    return _forward_kinematics(system, q, qpos_ref)


@jax.jit
def _forward_kinematics(system: System, q: Array, qpos_ref: Array | None) -> Kinematics:
    # jitted once per system structure and signature: the single-purpose wrappers called
    # together in one program share this trace, and eager calls run compiled code.
    d = mjx_kinematics(system, q, qpos_ref, com=False)
    dt = d.qpos.dtype
    tips = jnp.asarray(system.tip_site_ids)
    tip_pos = d.site_xpos[tips]
    tip_rot = d.site_xmat[tips]
    palms = jnp.asarray(system.palm_body_ids)
    palm_pos = d.xpos[palms]
    palm_rot = d.xmat[palms]
    tip_jac = jnp.stack([point_jacobian(system, d, tip_pos[i], int(b))
                         for i, b in enumerate(system.tip_body_ids)])
    palm_jac = jnp.stack([point_jacobian(system, d, palm_pos[i], int(b))
                          for i, b in enumerate(system.palm_body_ids)])
    cast = lambda x: x.astype(dt)
    return Kinematics(cast(tip_pos), cast(tip_rot), cast(tip_jac), cast(palm_pos),
                      cast(palm_rot), cast(palm_jac), d)


# ----- wrappers ----------------------------------------------------------------------------

def fingertip_frames(system: System, q: Array, qpos_ref: Array | None = None
                     ) -> tuple[Array, Array]:
    """Fingertip frames (2.3): positions (N, 3) and rotations (N, 3, 3), world frame,
    fingers in spec order (the tip sites' frames)."""
    k = forward_kinematics(system, q, qpos_ref)
    return k.tip_pos, k.tip_rot


def palm_frames(system: System, q: Array, qpos_ref: Array | None = None) -> tuple[Array, Array]:
    """Palm frames Sigma_a (2.1): positions (A, 3) and rotations (A, 3, 3), world frame."""
    k = forward_kinematics(system, q, qpos_ref)
    return k.palm_pos, k.palm_rot


def fingertip_jacobians(system: System, q: Array, qpos_ref: Array | None = None) -> Array:
    """(N, 6, n) fingertip Jacobians J_F, (2.4), (2.6), (2.7): world-frame twist
    ``[do_f/dt; omega_f]`` of each fingertip frame per unit joint velocity, q columns."""
    return forward_kinematics(system, q, qpos_ref).tip_jac


def palm_jacobians(system: System, q: Array, qpos_ref: Array | None = None) -> Array:
    """(A, 6, n) palm-frame Jacobians, world frame, q columns (nonzero only on the arm's
    own joints and the joints of any arm it is mounted on)."""
    return forward_kinematics(system, q, qpos_ref).palm_jac


def _arm(system: System, arm) -> ArmInfo:
    if isinstance(arm, ArmInfo):
        return arm
    names = [a.name for a in system.arms]
    if isinstance(arm, str):
        if arm not in names:
            opts = ", ".join(repr(v) for v in closest_first(arm, names))
            raise InputError(f"unknown arm {arm!r}; valid arm names: {opts}")
        return system.arms[names.index(arm)]
    if isinstance(arm, (int, np.integer)) and 0 <= int(arm) < len(names):
        return system.arms[int(arm)]
    raise InputError(f"arm must be a name in {names} or an index in [0, {len(names)}), got {arm!r}")


def _finger(system: System, finger) -> tuple[int, FingerInfo]:
    fingers = system.fingers
    names = [f.name for f in fingers]
    if isinstance(finger, FingerInfo):
        finger = finger.name
    if isinstance(finger, str):
        if finger not in names:
            opts = ", ".join(repr(v) for v in closest_first(finger, names))
            raise InputError(f"unknown finger {finger!r}; valid finger names: {opts}")
        i = names.index(finger)
        return i, fingers[i]
    if isinstance(finger, (int, np.integer)) and 0 <= int(finger) < len(names):
        return int(finger), fingers[int(finger)]
    raise InputError(
        f"finger must be a name in {names} or an index in [0, {len(names)}), got {finger!r}")


def _kin(system, q, qpos_ref, kin: Kinematics | None) -> Kinematics:
    if kin is not None:
        if not isinstance(kin, Kinematics):
            raise InputError(f"kin must be a Kinematics from forward_kinematics, got {type(kin)}")
        return kin
    return forward_kinematics(system, q, qpos_ref)


def arm_jacobian(system: System, q: Array | None, arm, qpos_ref: Array | None = None,
                 kin: Kinematics | None = None) -> Array:
    """(6, n_a) arm Jacobian J_a of (2.5): palm-frame twist per unit velocity of the arm's own
    joints (columns in the arm's spec order), world frame. ``arm``: name or index.

    ``kin``: a :class:`Kinematics` of the same q to reuse (then ``q`` may be None)."""
    a = _arm(system, arm)
    return _kin(system, q, qpos_ref, kin).palm_jac[system.arms.index(a)][:, a.q_index]


def finger_jacobian_palm(system: System, q: Array | None, finger,
                         qpos_ref: Array | None = None, kin: Kinematics | None = None) -> Array:
    """(6, n_f) finger Jacobian J_f^a of (2.5): the twist of the fingertip frame relative to
    its palm, ``[d(o_f^a)/dt; omega_{a,f}^a]``, expressed in the palm frame, per unit velocity
    of the finger's joints (columns in the finger's spec order). ``finger``: name or index.

    Computed as R_a-bar^T times the finger columns of the world Jacobian: with the palm at
    rest, the finger joints move Sigma_f relative to Sigma_a. ``kin``: as in
    :func:`arm_jacobian`.
    """
    i, f = _finger(system, finger)
    k = _kin(system, q, qpos_ref, kin)
    R_a = k.palm_rot[f.arm]
    return block_rotation(R_a).T @ k.tip_jac[i][:, f.q_index]


def compose_finger_jacobian(J_a: Array, J_f_palm: Array, R_a: Array, o_fa: Array) -> Array:
    """Finger Jacobian by composition (2.5): ``J_F = [G_a^T(o_{f,a}) J_a, R_a-bar J_f^a]``.

    Args:
      J_a: (6, n_a) arm Jacobian of the palm frame, world frame.
      J_f_palm: (6, n_f) finger Jacobian relative to the palm, palm frame.
      R_a: (3, 3) palm rotation.
      o_fa: (3,) o_f - o_a, fingertip origin relative to the palm origin, world frame.

    Returns:
      (6, n_a + n_f) Jacobian of the fingertip frame over ``[q_a, q_f]``, world frame.
    """
    return jnp.concatenate([twist_transfer(o_fa) @ J_a, block_rotation(R_a) @ J_f_palm], axis=1)


def finger_chain_jacobian(system: System, q: Array | None, finger,
                          qpos_ref: Array | None = None, kin: Kinematics | None = None) -> Array:
    """(6, n_a + n_f) Jacobian of the arm ending with ``finger`` over its chain
    ``q_j = [q_a, q_f]`` (2.4): the columns of the fingertip Jacobian that can be nonzero.
    ``kin``: as in :func:`arm_jacobian`."""
    i, f = _finger(system, finger)
    a = system.arms[f.arm]
    cols = np.concatenate([a.q_index, f.q_index])
    return _kin(system, q, qpos_ref, kin).tip_jac[i][:, cols]


def _chain_columns(system: System) -> list[np.ndarray]:
    return [np.concatenate([system.arms[f.arm].q_index, f.q_index]) for f in system.fingers]


def _safe_sqrt(x: Array) -> Array:
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def manipulability(system: System, q: Array | None, qpos_ref: Array | None = None,
                   rows=None, kin: Kinematics | None = None) -> Array:
    """(N,) manipulability index per finger, (3.40): ``w_j = sqrt(det(J_Fj J_Fj^T))``.

    J_Fj is the Jacobian of the arm ending with finger j (2.4): by default all 6 rows
    (linear and angular, world frame) and the columns of the chain ``q_j = [q_a, q_fj]`` (the
    arm's joints and finger j's joints), as in the thesis. ``rows`` (a sequence of row indices,
    e.g. ``(0, 1, 2)`` for the position part) selects a sub-Jacobian.

    Where the chain has fewer joints than the selected rows, ``det(J J^T)`` is identically
    zero; the index then generalizes to ``sqrt(det(J^T J))``. Both equal the product of the
    singular values of J. The square root is gradient-safe (double-``where``): at a singular
    configuration the value is ~0 and the gradient finite. ``kin``: as in :func:`arm_jacobian`.
    """
    sel = np.arange(6) if rows is None else np.asarray(rows, dtype=int).reshape(-1)
    if sel.size == 0 or sel.min() < 0 or sel.max() > 5:
        raise InputError(f"rows must be indices in 0..5, got {rows!r}")
    k = _kin(system, q, qpos_ref, kin)
    out = []
    for i, cols in enumerate(_chain_columns(system)):
        J = k.tip_jac[i][sel][:, cols]
        m, nc = J.shape
        if m == nc:
            w = jnp.abs(jnp.linalg.det(J))
        elif m < nc:
            w = _safe_sqrt(jnp.linalg.det(J @ J.T))
        else:
            w = _safe_sqrt(jnp.linalg.det(J.T @ J))
        out.append(w)
    return jnp.stack(out)
