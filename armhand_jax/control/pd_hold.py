"""``pd_hold``: joint-space PD with gravity compensation holding the initial grasp.

    tau = g_nom(q) + tau_ff + K_p (q_ref - q) - K_d qd

with ``q``, ``qd`` the measured joints, ``g_nom`` the gravity term (2.38) of the controller's
*nominal* model (:func:`armhand_jax.dynamics.gravity_forces`, the q-rows of MuJoCo's
``qfrc_bias`` at zero velocity, dofs outside q at their reference), ``q_ref`` the joints
measured at ``init`` (the initial grasp) unless given, and ``tau_ff`` a constant feedforward.
A PD alone cannot keep a grasp squeezed: the pads push the fingers back until ``K_p`` times
the joint error balances their force, and the pads relax. The registry's factory
(``control.make("pd_hold", ...)``) therefore feeds forward the squeeze of the world's initial
grasp, ``ctrl_ff = ctrl0 - A g_nom(q0)`` with ``ctrl0`` the keyframe's static controls
(gravity plus the reaction ``-J^T f_c`` of the planned contact forces) and ``A`` the map from
joint torques to actuators, so that at the initial grasp the command equals ``ctrl0``.

The baseline that tests the engine before the thesis controllers; its gains are tunable
(``K_p = softplus(kp_raw)``, ``K_d = softplus(kd_raw)``, per joint).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from armhand_jax.control.base import Command, Controller, Obs, positive, raw_positive
from armhand_jax.errors import InputError
from armhand_jax.system import System

Array = jax.Array


def _gravity(system: System, q: Array) -> Array:
    try:
        from armhand_jax.dynamics import gravity_forces
    except ImportError:  # pragma: no cover - the fallback when dynamics is unavailable
        from mujoco import mjx

        m = system.model
        d = mjx.make_data(m).replace(qpos=system.qpos(q))
        d = mjx.kinematics(m, d)
        d = mjx.com_pos(m, d)
        d = mjx.com_vel(m, d)
        return mjx.rne(m, d).qfrc_bias[system.dof_adr]
    return gravity_forces(system, q)


class PdHoldParams(NamedTuple):
    """Unconstrained gains: ``K_p = softplus(kp_raw)`` [N m/rad], ``K_d = softplus(kd_raw)``
    [N m s/rad], each (n,) per system joint."""

    kp_raw: Array
    kd_raw: Array


class PdHoldState(NamedTuple):
    q_ref: Array  # (n,) held joint reference


def gains(params: PdHoldParams) -> tuple[Array, Array]:
    """(K_p, K_d), each (n,), from the raw parameters."""
    return positive(params.kp_raw), positive(params.kd_raw)


def pd_hold(system: System, kp=3.0, kd=0.1, gravity_compensation: bool = True,
            q_ref=None, period: float | None = None, tau_ff=None, actuation=None,
            ctrl_ff=None) -> tuple[Controller, PdHoldParams]:
    """Joint PD + nominal gravity compensation holding ``q_ref`` (default: the joints
    measured at ``init``).

    Args:
      system: the controller's nominal system (never the plant).
      kp, kd: positive gains, scalars or (n,). The defaults hold the planar world's grasps
        (Table 4.1 links) at a 1 kHz control rate.
      gravity_compensation: add ``g_nom(q)``.
      q_ref: (n,) fixed reference; ``None`` holds the first measurement.
      period: control period in seconds (default: the model's timestep).
      tau_ff: (n,) constant feedforward torque (default 0).
      actuation: (nu, n) map from joint torques to actuator controls, ``ctrl = A tau`` (for
        underactuated hands: coupled joints' torques go to their motor by virtual work). With
        it the command is ``Command(tau=0, ctrl=A tau + ctrl_ff)``; without it the torques are
        applied on the joints directly (``Command(tau=tau, ctrl=0)``).
      ctrl_ff: (nu,) constant feedforward control added after ``actuation``.

    Returns:
      ``(controller, params)`` with ``params`` the raw gains for ``kp``, ``kd``.
    """
    n = system.n
    def vec(x, name):
        x = np.asarray(x, dtype=float)
        if x.ndim == 0:
            return np.full(n, float(x))
        if x.shape != (n,):
            raise InputError(f"pd_hold {name} must be a scalar or a ({n},) array (one per "
                             f"system joint), got shape {x.shape}")
        return x

    kp_v, kd_v = vec(kp, "kp"), vec(kd, "kd")
    if np.any(kp_v <= 0) or np.any(kd_v <= 0):
        raise InputError(f"pd_hold gains must be positive, got kp={kp}, kd={kd}")
    if q_ref is not None:
        q_ref = np.asarray(q_ref, dtype=float)
        if q_ref.shape != (n,):
            raise InputError(f"pd_hold q_ref must have shape ({n},), got {q_ref.shape}")
    if tau_ff is not None:
        tau_ff = np.asarray(tau_ff, dtype=float)
        if tau_ff.shape != (n,):
            raise InputError(f"pd_hold tau_ff must have shape ({n},), got {tau_ff.shape}")
    nu = system.mj_model.nu
    if actuation is not None:
        actuation = np.asarray(actuation, dtype=float)
        if actuation.shape != (nu, n):
            raise InputError(f"pd_hold actuation must have shape ({nu}, {n}), got "
                             f"{actuation.shape}")
    if ctrl_ff is not None:
        ctrl_ff = np.asarray(ctrl_ff, dtype=float)
        if ctrl_ff.shape != (nu,):
            raise InputError(f"pd_hold ctrl_ff must have shape ({nu},), got {ctrl_ff.shape}")
    dt = float(system.mj_model.opt.timestep) if period is None else float(period)
    if dt <= 0:
        raise InputError(f"pd_hold period must be positive, got {period}")

    def init(params: PdHoldParams, obs: Obs) -> PdHoldState:
        ref = obs.q if q_ref is None else jnp.asarray(q_ref, obs.q.dtype)
        return PdHoldState(q_ref=ref)

    def step(params: PdHoldParams, state: PdHoldState, obs: Obs, t):
        k_p, k_d = gains(params)
        err = state.q_ref - obs.q
        tau = k_p * err - k_d * obs.qd
        if gravity_compensation:
            tau = tau + _gravity(system, obs.q).astype(tau.dtype)
        if tau_ff is not None:
            tau = tau + jnp.asarray(tau_ff, tau.dtype)
        if actuation is None:
            cmd = Command(tau=tau, ctrl=jnp.zeros(nu, tau.dtype))
        else:
            ctrl = jnp.asarray(actuation, tau.dtype) @ tau
            if ctrl_ff is not None:
                ctrl = ctrl + jnp.asarray(ctrl_ff, tau.dtype)
            cmd = Command(tau=jnp.zeros_like(tau), ctrl=ctrl)
        return state, cmd, {"joint_error": err}

    params = PdHoldParams(kp_raw=raw_positive(kp_v), kd_raw=raw_positive(kd_v))
    return Controller(init=init, step=step, period=dt, name="pd_hold"), params
