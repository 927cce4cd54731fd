"""Validation in CPU MuJoCo: the engine's controller and sensors driving ``mujoco.mj_step``.

:func:`run_mujoco` replays :meth:`armhand_jax.sim.rollout.Engine.run` on MuJoCo C for one
world: the same controller functions (jitted, on the CPU), the same sensor model and noise keys,
the same schedule (``mj_step1`` -> measure -> control -> ``mj_step2`` per physics step, the
controller every control period, sample-and-hold per channel) and the same solver settings
(they live in the MJCF). It returns a :class:`~armhand_jax.sim.rollout.Log` of numpy arrays
with the same records, so :func:`compare` can put the two engines side by side.
"""

from __future__ import annotations

import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from armhand_jax.errors import InputError
from armhand_jax.sim import sensors as sens
from armhand_jax.sim.rollout import Engine, Log


class MujocoRun(NamedTuple):
    log: Log                 # numpy arrays, records as Engine.run
    diverged: bool
    wall_s: float            # wall time of the stepping loop (compilation excluded)
    steps: int               # physics steps taken
    data: Any                # the final mujoco.MjData
    compile_s: float = 0.0   # time to compile (or fetch) the jitted controller and sensors


def _cpu():
    return jax.devices("cpu")[0]


class _Jitted(NamedTuple):
    sense0: Any    # (raw, key) -> obs at t = 0
    sense: Any     # (raw, held, key, tick, due) -> held
    truth: Any     # (raw, t) -> exact obs
    init: Any      # controller.init
    control: Any   # (params, state, raw, held, key, tick, due) -> (held, state, cmd, info)
    disturb: Any   # (raw, t) -> (nbody, 6)


_JIT_CACHE: dict[int, tuple[Engine, _Jitted]] = {}


def _jitted(engine: Engine) -> _Jitted:
    """CPU-jitted controller and sensor functions of an engine (cached per engine)."""
    hit = _JIT_CACHE.get(id(engine))
    if hit is not None and hit[0] is engine:
        return hit[1]
    sm, dt = engine.sensors, engine.dt

    def sense0(raw, key):
        return sens.sense(sm, raw, None, key, jnp.int32(0), dt)

    def sense_due(raw, held, key, tick, due):
        return sens.sense(sm, raw, held, key, tick, dt, due)

    def truth(raw, t):
        return sens.truth(sm, raw, t)

    def control(params, state, raw, held, key, tick, due):
        held = sens.sense(sm, raw, held, key, tick, dt, due)
        state, cmd, info = engine.controller.step(params, state, held, tick * dt)
        return held, state, cmd, info

    def disturb(raw, t):
        return engine.disturbance(t, raw)

    j = _Jitted(sense0=jax.jit(sense0), sense=jax.jit(sense_due), truth=jax.jit(truth),
                init=jax.jit(engine.controller.init), control=jax.jit(control),
                disturb=jax.jit(disturb) if engine.disturbance is not None else None)
    _JIT_CACHE[id(engine)] = (engine, j)
    return j


def run_mujoco(engine: Engine, params, mj_model: mujoco.MjModel | None, qpos, qvel, key,
               n_logs: int, data: mujoco.MjData | None = None) -> MujocoRun:
    """Run ``n_logs`` log intervals of ``engine`` on CPU MuJoCo from ``qpos``/``qvel``.

    Args:
      engine: the engine whose controller, sensors and schedule are replayed.
      params: controller parameters (one world).
      mj_model: the plant's MuJoCo model (default: the engine's; pass
        :func:`armhand_jax.sim.randomize.to_mujoco` of a randomized world to validate it).
      key: the world's PRNG key (as given to ``Engine.init``): the same noise samples.
    """
    m = engine.system.mj_model if mj_model is None else mj_model
    if m.nq != engine.system.mj_model.nq or m.nv != engine.system.mj_model.nv:
        raise InputError("mj_model does not match the engine's plant (nq/nv differ)")
    sm, S, L, dt = engine.sensors, engine.substeps, engine.cfg.log_every, engine.dt
    if abs(float(m.opt.timestep) - dt) > 1e-15:
        raise InputError(f"mj_model timestep {m.opt.timestep} differs from the engine's {dt}")
    jt = _jitted(engine)
    cpu = _cpu()
    dof = np.asarray(engine.system.dof_adr)
    inner = engine._inner_channels()
    lim = engine.cfg.limits

    def diverged_now(d) -> bool:
        for x, lv in ((d.qpos, lim.qpos), (d.qvel, lim.qvel), (d.qacc, lim.qacc)):
            if not np.all(np.isfinite(x)) or np.any(np.abs(x) > lv):
                return True
        return False

    with jax.default_device(cpu):
        key = jax.device_put(jnp.asarray(key), cpu)
        params = jax.device_put(params, cpu)
        d = data if data is not None else mujoco.MjData(m)
        d.qpos[:] = np.asarray(qpos)
        d.qvel[:] = 0.0 if qvel is None else np.asarray(qvel)
        mujoco.mj_step1(m, d)
        held = jt.sense0(sens.raw_from_mujoco(sm, m, d), key)
        state = jt.init(params, held)
        # compile (and warm up) the per-period functions before the timed loop
        tc = time.perf_counter()
        raw0 = sens.raw_from_mujoco(sm, m, d)
        due0 = {c: bool(v) for c, v in engine._outer_due(0).items()}
        h1, s1, _, _ = jt.control(params, state, raw0, held, key, jnp.int32(0), due0)
        # and once more on its own outputs (their avals may differ from init's: weak types)
        jax.block_until_ready(jt.control(params, s1, raw0, h1, key, jnp.int32(0), due0))
        jax.block_until_ready(jt.truth(raw0, jnp.asarray(0.0)))
        if inner:
            jax.block_until_ready(jt.sense(raw0, held, key, jnp.int32(0), due0))
        compile_s = time.perf_counter() - tc
        recs: list[dict] = []
        diverged = False
        tau_last = np.zeros(engine.system.n)
        ctrl_last = np.zeros(m.nu)
        tick = 0
        t0 = time.perf_counter()
        for _i in range(n_logs):
            for k in range(L):
                if not diverged:
                    raw = sens.raw_from_mujoco(sm, m, d)
                    due = engine._outer_due(tick)
                    due = {c: bool(v) for c, v in due.items()}
                    held, state, cmd, info = jt.control(params, state, raw, held, key,
                                                         jnp.int32(tick), due)
                    tau, ctrl = np.asarray(cmd.tau), np.asarray(cmd.ctrl)
                    if not (np.all(np.isfinite(tau)) and np.all(np.isfinite(ctrl))):
                        diverged = True
                if k == 0:
                    o = jt.truth(sens.raw_from_mujoco(sm, m, d), jnp.asarray(tick * dt))
                    recs.append(dict(t=tick * dt, q=np.asarray(o.q), qd=np.asarray(o.qd),
                                     object_pos=np.asarray(o.object_pos),
                                     object_quat=np.asarray(o.object_quat),
                                     object_vel=np.asarray(o.object_vel),
                                     normal_force=np.asarray(o.normal_force),
                                     tau=tau if not diverged else tau_last,
                                     ctrl=ctrl if not diverged else ctrl_last,
                                     diverged=diverged,
                                     info=jax.tree_util.tree_map(np.asarray, info)))
                if diverged:
                    tick += S
                    continue
                tau_last, ctrl_last = tau, ctrl
                d.qfrc_applied[:] = 0.0
                d.qfrc_applied[dof] += tau
                if m.nu:
                    d.ctrl[:] = ctrl
                for j in range(S):
                    if engine.disturbance is not None:
                        d.xfrc_applied[:] = np.asarray(jt.disturb(
                            sens.raw_from_mujoco(sm, m, d), jnp.asarray((tick + j) * dt)))
                    mujoco.mj_step2(m, d)
                    mujoco.mj_step1(m, d)
                    if inner and j + 1 < S:
                        tn = tick + j + 1
                        due = {c: False for c in sm.periods}
                        for c in inner:
                            due[c] = tn % sm.periods[c] == 0
                        if any(due.values()):
                            held = jt.sense(sens.raw_from_mujoco(sm, m, d), held, key,
                                            jnp.int32(tn), due)
                if diverged_now(d):
                    diverged = True
                tick += S
        wall = time.perf_counter() - t0
    keys = recs[0].keys() if recs else Log._fields
    stacked = {k: (np.stack([r[k] for r in recs]) if k != "info" else
                   jax.tree_util.tree_map(lambda *x: np.stack(x), *[r["info"] for r in recs]))
               for k in keys}
    return MujocoRun(log=Log(**stacked), diverged=diverged, wall_s=wall, steps=tick, data=d,
                     compile_s=compile_s)


def _quat_angle(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    dot = np.abs(np.sum(qa * qb, axis=-1))
    return 2.0 * np.arccos(np.clip(dot, 0.0, 1.0))


def compare(log_mjx: Log, log_mujoco: Log, force_floor: float = 0.1) -> dict:
    """Deviation of an MJX log from a MuJoCo C log of the same world (same records).

    Returns a dict of floats: ``object_pos_max`` (m, largest distance between the object
    positions), ``object_angle_max`` (rad), ``q_max`` (rad), ``normal_force_max`` (N, largest
    absolute difference), ``normal_force_rel_max`` (largest ``|df| / |f_mujoco|`` over records
    where ``|f_mujoco| >= force_floor`` N; 0 if none) and ``normal_force_rel_mean``
    (``mean |df| / mean |f_mujoco|``).
    """
    a = jax.tree_util.tree_map(np.asarray, log_mjx)
    b = jax.tree_util.tree_map(np.asarray, log_mujoco)
    if a.t.shape != b.t.shape:
        raise InputError(f"logs differ in length: {a.t.shape} vs {b.t.shape}")
    dp = np.linalg.norm(a.object_pos - b.object_pos, axis=-1)
    ang = _quat_angle(a.object_quat, b.object_quat)
    df = np.abs(a.normal_force - b.normal_force)
    fb = np.abs(b.normal_force)
    mask = fb >= force_floor
    rel_max = float(np.max(df[mask] / fb[mask])) if np.any(mask) else 0.0
    rel_mean = float(np.mean(df) / max(np.mean(fb), 1e-12))
    return {
        "object_pos_max": float(np.max(dp)),
        "object_angle_max": float(np.max(ang)),
        "q_max": float(np.max(np.abs(a.q - b.q))),
        "normal_force_max": float(np.max(df)) if df.size else 0.0,
        "normal_force_rel_max": rel_max,
        "normal_force_rel_mean": rel_mean,
        "records": int(a.t.shape[0]),
    }
