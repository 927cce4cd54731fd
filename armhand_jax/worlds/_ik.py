"""Host-side damped least-squares inverse kinematics with MuJoCo C, for the initial grasps.

Each target asks a point rigidly attached to a body (given in the body frame) to reach a world
position, and optionally a body-fixed unit axis to align with a world direction. Only the listed
DOFs move; joint ranges are respected with a margin. Used once, when a world is built.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import mujoco
import numpy as np


@dataclasses.dataclass(frozen=True)
class Target:
    """Put ``point`` (body frame) of ``body`` at ``pos`` (world); align ``axis`` (body frame)
    with ``direction`` (world)."""

    body: int
    point: np.ndarray
    pos: np.ndarray
    axis: np.ndarray | None = None
    direction: np.ndarray | None = None
    orient_weight: float = 0.1  # metres per radian: trades orientation against position error


def solve(m: mujoco.MjModel, qpos_init: np.ndarray, targets: Sequence[Target],
          joint_ids: Sequence[int], *, posture: np.ndarray | None = None,
          posture_weight: float = 1e-3, damping: float = 1e-4, iters: int = 500,
          margin: float = 0.02, tol: float = 1e-10) -> tuple[np.ndarray, float]:
    """DLS IK over the joints ``joint_ids`` (hinge/slide); returns (qpos, residual norm)."""
    d = mujoco.MjData(m)
    qpos = np.array(qpos_init, dtype=float)
    joint_ids = list(joint_ids)
    qadr = np.array([m.jnt_qposadr[j] for j in joint_ids])
    dadr = np.array([m.jnt_dofadr[j] for j in joint_ids])
    lo = np.array([m.jnt_range[j, 0] + margin if m.jnt_limited[j] else -np.inf
                   for j in joint_ids])
    hi = np.array([m.jnt_range[j, 1] - margin if m.jnt_limited[j] else np.inf
                   for j in joint_ids])
    q_post = qpos[qadr].copy() if posture is None else np.asarray(posture, dtype=float)
    jacp = np.zeros((3, m.nv))
    jacr = np.zeros((3, m.nv))

    def residual_and_jac(qpos):
        d.qpos[:] = qpos
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        rows, jrows = [], []
        for t in targets:
            R = d.xmat[t.body].reshape(3, 3)
            p = d.xpos[t.body] + R @ t.point
            mujoco.mj_jac(m, d, jacp, jacr, p, t.body)
            rows.append(p - t.pos)
            jrows.append(jacp[:, dadr].copy())
            if t.axis is not None:
                a = R @ t.axis
                # e = a - d vanishes only when aligned (a x d also vanishes when opposed);
                # da/dt = w x a, so the columns of de/dq are (jacr column) x a.
                Ja = np.cross(jacr[:, dadr].T, a).T
                rows.append(t.orient_weight * (a - t.direction))
                jrows.append(t.orient_weight * Ja)
        return np.concatenate(rows), np.vstack(jrows)

    r, J = residual_and_jac(qpos)
    for _ in range(iters):
        q = qpos[qadr]
        # Damped least squares with a weak posture term (keeps the redundant DOFs sensible).
        H = J.T @ J + (damping + posture_weight) * np.eye(len(qadr))
        g = J.T @ r + posture_weight * (q - q_post)
        dq = -np.linalg.solve(H, g)
        step = 1.0
        cost0 = r @ r + posture_weight * np.sum((q - q_post) ** 2)
        while step > 1e-4:
            qn = np.clip(q + step * dq, lo, hi)
            trial = qpos.copy()
            trial[qadr] = qn
            rn, Jn = residual_and_jac(trial)
            cost = rn @ rn + posture_weight * np.sum((qn - q_post) ** 2)
            if cost <= cost0:
                break
            step *= 0.5
        else:
            break
        qpos, r, J = trial, rn, Jn
        if np.linalg.norm(step * dq) < tol:
            break
    # Final polish without the posture pull, so the targets are met as closely as possible.
    for _ in range(50):
        q = qpos[qadr]
        dq = -np.linalg.solve(J.T @ J + damping * 1e-2 * np.eye(len(qadr)), J.T @ r)
        qn = np.clip(q + dq, lo, hi)
        trial = qpos.copy()
        trial[qadr] = qn
        rn, Jn = residual_and_jac(trial)
        if rn @ rn >= r @ r:
            break
        qpos, r, J = trial, rn, Jn
    return qpos, float(np.linalg.norm(r))
