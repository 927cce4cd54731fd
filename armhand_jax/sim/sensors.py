"""Sensor models: what the controller measures, with the noise of thesis 4.2, sampled at rates.

The measured quantities are grouped into *channels*, each sampled on its own period and held
between samples (zero-order hold), as on the real set-up of 5.2 (arm joints and wrist F/T
500 Hz, hand joints 100 Hz, tactile 40 Hz):

==============  ==============================================  ===========================
channel         Obs fields                                      noise std (defaults, 4.2)
==============  ==============================================  ===========================
arm_joints      q, qd of the arm joints                         5e-4 rad; qd 0
hand_joints     q, qd of the finger joints                      5e-4 rad; qd 0
object          object_pos, object_quat, object_vel             1e-5 m (0.01 mm), 1e-2 rad
contact_force   normal_force (k * dl of each pad joint),         5e-3 N;
                pad_pos (pad sphere centres, world)              1e-5 m (not in the thesis)
wrist_wrench    wrist_wrench (force/torque sensors, world)      5e-3 N; torque 0
==============  ==============================================  ===========================

The thesis gives no noise for velocities, the object twist or torques: those default to 0.
Orientation noise is a random rotation ``exp(dtheta)`` applied on the left, dtheta ~ N(0,
sigma^2) on the axes of ``object_rot_axes`` (only y for the planar worlds).

The same functions serve both engines: :func:`raw_from_mjx` and :func:`raw_from_mujoco` pull
the same :class:`Raw` arrays out of an ``mjx.Data`` or a ``mujoco.MjData`` (taken right after
``step1`` / ``mj_step1``, i.e. at the control instant), and :func:`sense` does the rest.
Noise is drawn from ``fold_in(fold_in(world_key, tick), channel)``, so the same key gives the
same noise in MJX and in MuJoCo C, whatever the chunking of a run.

Force/torque sensors are acceleration-stage quantities: read after ``step1`` they are those of
the previous physics step (one timestep of lag), in both engines alike.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from armhand_jax.control.base import Obs
from armhand_jax.errors import ConfigError, closest_first
from armhand_jax.spatial import axis_angle_to_quat, quat_mul
from armhand_jax.system import System

Array = jax.Array

CHANNELS = ("arm_joints", "hand_joints", "object", "contact_force", "wrist_wrench")


class Noise(NamedTuple):
    """Standard deviations of the zero-mean Gaussian measurement noise (SI units)."""

    enabled: bool = True
    q: float = 5e-4            # rad, joint positions (4.2)
    qd: float = 0.0            # rad/s (not given in the thesis)
    object_pos: float = 1e-5   # m, 0.01 mm (4.2)
    object_rot: float = 1e-2   # rad (4.2)
    object_vel: float = 0.0    # (not given)
    force: float = 5e-3        # N, contact normal forces (4.2)
    wrench_force: float = 5e-3  # N, wrist force (as the contact forces)
    wrench_torque: float = 0.0  # N m (not given)
    contact_pos: float = 1e-5  # m, pad positions (not given; as the object's position)
    object_rot_axes: tuple = (1.0, 1.0, 1.0)  # world axes the orientation noise acts on


NOISE_KEYS = tuple(Noise._fields)


def noise_from_config(cfg: Mapping | bool | None, planar: bool = False) -> Noise:
    """A :class:`Noise` from a config mapping (keys of :class:`Noise`, ``noise`` as an alias
    of ``enabled``) or a bool; ``planar`` restricts orientation noise to the y axis."""
    base = Noise(object_rot_axes=(0.0, 1.0, 0.0)) if planar else Noise()
    if cfg is None:
        return base
    if isinstance(cfg, bool):
        return base._replace(enabled=cfg)
    if not isinstance(cfg, Mapping):
        raise ConfigError(f"sensors.noise must be a bool or a mapping, got {type(cfg).__name__}")
    out = {}
    for k, v in cfg.items():
        key = "enabled" if k == "noise" else k
        if key not in NOISE_KEYS:
            opts = ", ".join(repr(o) for o in closest_first(str(k), NOISE_KEYS))
            raise ConfigError(f"sensors.{k}: unknown noise option; valid options: {opts}")
        if key == "enabled":
            if not isinstance(v, bool):
                raise ConfigError(f"sensors.{k}: must be true or false, got {v!r}")
        elif key == "object_rot_axes":
            v = tuple(float(a) for a in v)
            if len(v) != 3:
                raise ConfigError(f"sensors.{k}: needs 3 entries, got {len(v)}")
        else:
            try:
                v = float(v)
            except (TypeError, ValueError):
                raise ConfigError(f"sensors.{k}: must be a number, got {v!r}") from None
            if not v >= 0:
                raise ConfigError(f"sensors.{k}: a standard deviation must be >= 0, got {v}")
        out[key] = v
    return base._replace(**out)


class Raw(NamedTuple):
    """Engine-independent arrays a measurement is computed from (one world, at one instant)."""

    qpos: Array          # (nq,)
    qvel: Array          # (nv,)
    obj_xpos: Array      # (3,) object body origin
    obj_xquat: Array     # (4,)
    obj_cvel: Array      # (6,) MuJoCo com-based velocity [rot; lin] at obj_com
    obj_com: Array       # (3,) subtree com of the object's root body (cvel's reference point)
    sensordata: Array    # (nsensordata,)
    wrist_xmat: Array    # (n_arms, 3, 3) orientation of each wrist sensor's site
    pad_k: Array         # (N,) pad stiffness (plant)
    pad_ref: Array       # (N,) pad spring reference position
    pad_xpos: Array      # (N, 3) world position of each pad's sphere geom (zeros: no pad)


@dataclasses.dataclass(frozen=True, eq=False)
class SensorModel:
    """Static description of the measurements of a system (indices are numpy).

    Build with :func:`sensor_model`. ``periods`` are sample periods in physics steps.
    """

    n: int
    n_arms: int
    qpos_adr: np.ndarray
    dof_adr: np.ndarray
    arm_mask: np.ndarray        # (n,) bool: joint belongs to an arm chain (not a finger)
    obj_body: int               # -1: no object
    obj_root: int
    pad_qpos_adr: np.ndarray    # (N,) -1 where a finger has no pad
    pad_jnt: np.ndarray         # (N,) joint ids, -1 where none
    pad_sign: np.ndarray        # (N,) +1: force = k (ref - q); -1: force = k (q - ref)
    pad_geom: np.ndarray        # (N,) sphere geom id of each pad, -1 where none
    wrist_force_adr: np.ndarray  # (n_arms,) sensordata address of the force sensor, -1: none
    wrist_torque_adr: np.ndarray
    wrist_site: np.ndarray      # (n_arms,) site id of the wrist sensor, -1: none
    noise: Noise
    periods: dict               # channel -> sample period in physics steps

    def due(self, tick) -> dict:
        """channel -> whether it samples at physics step ``tick`` (int or traced int)."""
        return {c: (tick % p) == 0 for c, p in self.periods.items()}


def _pad_sign(m: mujoco.MjModel, jid: int) -> int:
    """+1 when the pad's slide axis points out of the finger (toward the object): pressing
    the pad then lowers its coordinate, so the normal force is k (ref - q)."""
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    body = int(m.jnt_bodyid[jid])
    axis = d.xaxis[jid]
    # outward direction: from the pad body's parent origin to the pad's geoms (or body)
    geoms = [g for g in range(m.ngeom) if int(m.geom_bodyid[g]) == body]
    tip = d.geom_xpos[geoms[0]] if geoms else d.xpos[body]
    parent = int(m.body_parentid[body])
    out = tip - d.xpos[parent]
    if np.linalg.norm(out) < 1e-9:
        out = d.xpos[body] - d.xpos[int(m.body_parentid[parent])]
    return 1 if float(axis @ out) >= 0 else -1


def pad_sphere_geom(m: mujoco.MjModel, jid: int) -> int:
    """The sphere geom on the body of pad joint ``jid`` (-1: no pad or no sphere)."""
    if jid < 0:
        return -1
    body = int(m.jnt_bodyid[jid])
    for g in range(m.ngeom):
        if m.geom_bodyid[g] == body and m.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE:
            return g
    return -1


def _descends(m: mujoco.MjModel, b: int, root: int) -> bool:
    while b > 0:
        if b == root:
            return True
        b = int(m.body_parentid[b])
    return root == 0


def _wrist_sensors(system: System, names: Mapping | None):
    m = system.mj_model
    fa, ta, site = [], [], []
    sens = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_SENSOR, i): i for i in range(m.nsensor)}
    for arm in system.arms:
        f_id = t_id = -1
        if names and arm.name in names:
            fn, tn = names[arm.name]
            for nm in (fn, tn):
                if nm not in sens:
                    valid = [s for s in sens if s]
                    opts = ", ".join(repr(o) for o in closest_first(str(nm), valid))
                    raise ConfigError(f"wrist sensor {nm!r} of arm {arm.name!r} is not a sensor "
                                      f"of the model; valid: {opts}")
            f_id, t_id = sens[fn], sens[tn]
        else:
            last = int(m.jnt_bodyid[arm.joint_ids[-1]])
            for i in range(m.nsensor):
                if int(m.sensor_objtype[i]) != int(mujoco.mjtObj.mjOBJ_SITE):
                    continue
                sb = int(m.site_bodyid[int(m.sensor_objid[i])])
                on_wrist = _descends(m, sb, last) and _descends(m, arm.palm_body_id, sb)
                if not on_wrist:
                    continue
                if int(m.sensor_type[i]) == int(mujoco.mjtSensor.mjSENS_FORCE) and f_id < 0:
                    f_id = i
                if int(m.sensor_type[i]) == int(mujoco.mjtSensor.mjSENS_TORQUE) and t_id < 0:
                    t_id = i
        if f_id >= 0 and t_id >= 0:
            fa.append(int(m.sensor_adr[f_id]))
            ta.append(int(m.sensor_adr[t_id]))
            site.append(int(m.sensor_objid[f_id]))
        else:
            fa.append(-1)
            ta.append(-1)
            site.append(-1)
    return np.array(fa, np.int32), np.array(ta, np.int32), np.array(site, np.int32)


def sensor_model(system: System, noise: Noise = Noise(), periods: Mapping | None = None,
                 timestep: float | None = None, control_period: float | None = None,
                 wrist_sensors: Mapping | None = None) -> SensorModel:
    """The measurements of ``system`` (the plant's structure).

    Args:
      noise: noise levels (``Noise(enabled=False)`` for exact measurements).
      periods: channel -> sample period in seconds; a missing channel samples every control
        period. Each period must be a multiple of the physics ``timestep``.
      timestep: physics timestep (default: the model's).
      control_period: the default sample period (default: the timestep).
      wrist_sensors: arm name -> (force sensor name, torque sensor name); default: the
        force/torque sensors on a site between the arm's last joint and its palm.
    """
    m = system.mj_model
    dt = float(m.opt.timestep if timestep is None else timestep)
    cp = dt if control_period is None else float(control_period)
    periods = dict(periods or {})
    ticks = {}
    for c in CHANNELS:
        p = float(periods.pop(c, cp) or cp)
        k = int(round(p / dt))
        if k < 1 or abs(p / dt - k) > 1e-6 * max(1.0, p / dt):
            raise ConfigError(f"sensors.rates.{c}: period {p} s is not a positive multiple of "
                              f"the physics timestep {dt} s")
        ticks[c] = k
    if periods:
        k = next(iter(periods))
        opts = ", ".join(repr(o) for o in closest_first(str(k), CHANNELS))
        raise ConfigError(f"sensors.rates.{k}: unknown sensor channel; valid channels: {opts}")

    arm_mask = np.zeros(system.n, bool)
    for a in system.arms:
        arm_mask[a.q_index] = True
    pads = [f.pad_joint_id for f in system.fingers]
    pad_adr = np.array([int(m.jnt_qposadr[j]) if j >= 0 else -1 for j in pads], np.int32)
    pad_sign = np.array([_pad_sign(m, j) if j >= 0 else 1 for j in pads], np.float64)
    pad_geom = np.array([pad_sphere_geom(m, j) for j in pads], np.int32)
    fa, ta, site = _wrist_sensors(system, wrist_sensors)
    ob = int(system.object_body_id)
    return SensorModel(
        n=system.n, n_arms=len(system.arms), qpos_adr=np.asarray(system.qpos_adr),
        dof_adr=np.asarray(system.dof_adr), arm_mask=arm_mask, obj_body=ob,
        obj_root=int(m.body_rootid[ob]) if ob >= 0 else -1, pad_qpos_adr=pad_adr,
        pad_jnt=np.array(pads, np.int32), pad_sign=pad_sign, pad_geom=pad_geom,
        wrist_force_adr=fa,
        wrist_torque_adr=ta, wrist_site=site, noise=noise, periods=ticks)


# ----------------------------------------------------------------------------------------------
# raw arrays from either engine
# ----------------------------------------------------------------------------------------------
def _pad_params(sm: SensorModel, jnt_stiffness, qpos_spring, xp):
    j = np.maximum(sm.pad_jnt, 0)
    adr = np.maximum(sm.pad_qpos_adr, 0)
    valid = sm.pad_jnt >= 0
    k = xp.where(valid, jnt_stiffness[j], 0.0)
    ref = xp.where(valid, qpos_spring[adr], 0.0)
    return k, ref


def _pad_xpos(sm: SensorModel, geom_xpos, xp):
    if not np.any(sm.pad_geom >= 0):
        return xp.zeros((len(sm.pad_geom), 3))
    g = np.maximum(sm.pad_geom, 0)
    return xp.where(np.asarray(sm.pad_geom >= 0)[:, None], geom_xpos[g], 0.0)


def raw_from_mjx(sm: SensorModel, m, d) -> Raw:
    """:class:`Raw` from MJX model and data (after ``step1``)."""
    ob = max(sm.obj_body, 0)
    root = max(sm.obj_root, 0)
    k, ref = _pad_params(sm, m.jnt_stiffness, m.qpos_spring, jnp)
    site = np.maximum(sm.wrist_site, 0)
    return Raw(qpos=d.qpos, qvel=d.qvel, obj_xpos=d.xpos[ob], obj_xquat=d.xquat[ob],
               obj_cvel=d.cvel[ob], obj_com=d.subtree_com[root], sensordata=d.sensordata,
               wrist_xmat=d.site_xmat[site].reshape(-1, 3, 3), pad_k=k, pad_ref=ref,
               pad_xpos=_pad_xpos(sm, d.geom_xpos, jnp))


def raw_from_mujoco(sm: SensorModel, m: mujoco.MjModel, d: mujoco.MjData) -> Raw:
    """:class:`Raw` (numpy) from a MuJoCo C model and data (after ``mj_step1``)."""
    ob = max(sm.obj_body, 0)
    root = max(sm.obj_root, 0)
    k, ref = _pad_params(sm, m.jnt_stiffness, m.qpos_spring, np)
    site = np.maximum(sm.wrist_site, 0)
    return Raw(qpos=d.qpos.copy(), qvel=d.qvel.copy(), obj_xpos=d.xpos[ob].copy(),
               obj_xquat=d.xquat[ob].copy(), obj_cvel=d.cvel[ob].copy(),
               obj_com=d.subtree_com[root].copy(), sensordata=d.sensordata.copy(),
               wrist_xmat=d.site_xmat[site].reshape(-1, 3, 3).copy(), pad_k=np.asarray(k),
               pad_ref=np.asarray(ref), pad_xpos=_pad_xpos(sm, d.geom_xpos, np))


# ----------------------------------------------------------------------------------------------
# truth, noise, sample-and-hold
# ----------------------------------------------------------------------------------------------
def normal_forces(sm: SensorModel, qpos: Array, pad_k: Array, pad_ref: Array) -> Array:
    """(N,) fingertip normal forces k * dl from the pad slide joints (Assumption 3, (2.13));
    0 for fingers without a pad. Positive when the pad is compressed."""
    adr = np.maximum(sm.pad_qpos_adr, 0)
    dl = sm.pad_sign * (pad_ref - qpos[adr])
    return jnp.where(jnp.asarray(sm.pad_qpos_adr >= 0), pad_k * dl, 0.0)


def truth(sm: SensorModel, raw: Raw, t) -> Obs:
    """The exact measurement (:class:`Obs`) of one world at time ``t``."""
    dtype = raw.qpos.dtype
    q = raw.qpos[sm.qpos_adr]
    qd = raw.qvel[sm.dof_adr]
    if sm.obj_body >= 0:
        w, v_c = raw.obj_cvel[:3], raw.obj_cvel[3:]
        v = v_c + jnp.cross(w, raw.obj_xpos - raw.obj_com)
        pos, quat, twist = raw.obj_xpos, raw.obj_xquat, jnp.concatenate([v, w])
    else:
        pos, quat, twist = (jnp.zeros(3, dtype), jnp.array([1.0, 0, 0, 0], dtype),
                            jnp.zeros(6, dtype))
    fn = normal_forces(sm, raw.qpos, raw.pad_k, raw.pad_ref)
    wr = []
    for a in range(sm.n_arms):
        if sm.wrist_force_adr[a] >= 0:
            R = raw.wrist_xmat[a]
            fa, ta = int(sm.wrist_force_adr[a]), int(sm.wrist_torque_adr[a])
            wr.append(jnp.concatenate([R @ raw.sensordata[fa:fa + 3],
                                       R @ raw.sensordata[ta:ta + 3]]))
        else:
            wr.append(jnp.zeros(6, dtype))
    wrench = jnp.stack(wr) if wr else jnp.zeros((0, 6), dtype)
    return Obs(q=q, qd=qd, object_pos=pos, object_quat=quat, object_vel=twist,
               normal_force=fn.astype(dtype), wrist_wrench=wrench,
               t=jnp.asarray(t, dtype), pad_pos=jnp.asarray(raw.pad_xpos, dtype))


def _gauss(key, i: int, shape, std: float, dtype):
    if std == 0.0:
        return jnp.zeros(shape, dtype)
    return std * jax.random.normal(jax.random.fold_in(key, i), shape, dtype)


def add_noise(sm: SensorModel, obs: Obs, key: Array) -> Obs:
    """``obs`` plus the Gaussian noise of ``sm.noise`` drawn from ``key`` (identity when the
    noise is off). Each channel uses its own sub-key (``fold_in(key, channel index)``)."""
    nz = sm.noise
    if not nz.enabled:
        return obs
    dt = obs.q.dtype
    kc = {c: jax.random.fold_in(key, i) for i, c in enumerate(CHANNELS)}
    n = sm.n
    arm = jnp.asarray(sm.arm_mask)
    q_noise = jnp.where(arm, _gauss(kc["arm_joints"], 0, (n,), nz.q, dt),
                        _gauss(kc["hand_joints"], 0, (n,), nz.q, dt))
    qd_noise = jnp.where(arm, _gauss(kc["arm_joints"], 1, (n,), nz.qd, dt),
                         _gauss(kc["hand_joints"], 1, (n,), nz.qd, dt))
    pos = obs.object_pos + _gauss(kc["object"], 0, (3,), nz.object_pos, dt)
    if nz.object_rot > 0:
        dth = _gauss(kc["object"], 1, (3,), nz.object_rot, dt) * jnp.asarray(
            nz.object_rot_axes, dt)
        quat = quat_mul(axis_angle_to_quat(dth), obs.object_quat)
    else:
        quat = obs.object_quat
    vel = obs.object_vel + _gauss(kc["object"], 2, (6,), nz.object_vel, dt)
    fn = obs.normal_force + _gauss(kc["contact_force"], 0, obs.normal_force.shape, nz.force, dt)
    pad = obs.pad_pos
    if pad is not None:
        pad = pad + _gauss(kc["contact_force"], 1, pad.shape, nz.contact_pos, dt)
    nw = obs.wrist_wrench.shape[0]
    wr = obs.wrist_wrench + jnp.concatenate([
        _gauss(kc["wrist_wrench"], 0, (nw, 3), nz.wrench_force, dt),
        _gauss(kc["wrist_wrench"], 1, (nw, 3), nz.wrench_torque, dt)], axis=-1)
    return obs._replace(q=obs.q + q_noise, qd=obs.qd + qd_noise, object_pos=pos,
                        object_quat=quat, object_vel=vel, normal_force=fn, wrist_wrench=wr,
                        pad_pos=pad)


def hold(sm: SensorModel, held: Obs, fresh: Obs, due: Mapping[str, Any]) -> Obs:
    """Sample-and-hold: each channel of ``fresh`` where it is ``due``, ``held`` elsewhere.
    ``due`` values may be Python bools (resolved at trace time) or traced bools."""
    def pick(c, new, old):
        flag = due[c]
        if flag is True:
            return new
        if flag is False:
            return old
        return jnp.where(flag, new, old)

    arm = jnp.asarray(sm.arm_mask)
    q = jnp.where(arm, pick("arm_joints", fresh.q, held.q), pick("hand_joints", fresh.q, held.q))
    qd = jnp.where(arm, pick("arm_joints", fresh.qd, held.qd),
                   pick("hand_joints", fresh.qd, held.qd))
    return Obs(q=q, qd=qd,
               object_pos=pick("object", fresh.object_pos, held.object_pos),
               object_quat=pick("object", fresh.object_quat, held.object_quat),
               object_vel=pick("object", fresh.object_vel, held.object_vel),
               normal_force=pick("contact_force", fresh.normal_force, held.normal_force),
               wrist_wrench=pick("wrist_wrench", fresh.wrist_wrench, held.wrist_wrench),
               t=fresh.t,
               pad_pos=(fresh.pad_pos if held.pad_pos is None or fresh.pad_pos is None
                        else pick("contact_force", fresh.pad_pos, held.pad_pos)))


def sense(sm: SensorModel, raw: Raw, held: Obs | None, key: Array, tick, dt: float,
          due: Mapping[str, Any] | None = None) -> Obs:
    """Measure at physics step ``tick`` (time ``tick * dt``): truth, noise from
    ``fold_in(key, tick)``, then sample-and-hold against ``held`` (all channels when ``held``
    is None). ``due`` defaults to ``sm.due(tick)``."""
    fresh = add_noise(sm, truth(sm, raw, tick * dt), jax.random.fold_in(key, tick))
    if held is None:
        return fresh
    return hold(sm, held, fresh, sm.due(tick) if due is None else due)
