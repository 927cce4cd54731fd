"""Closed-loop rollouts of one world, written once and ``vmap`` ped over worlds.

One control period of one world (:meth:`Engine.period`), at physics step ``tick``::

    measure (sample-and-hold, noise)  ->  controller.step  ->  S x [apply command, step2, step1,
                                                                 (sensors due inside)]

with the data always carried *after* ``step1`` (kinematics and contacts at the current state),
as MuJoCo C's ``mj_step1``/``mj_step2`` split. A rollout is a ``lax.scan`` over log intervals
of a ``lax.scan`` over control periods of a ``lax.scan`` over the physics substeps; each
control period is ``jax.checkpoint`` ed (gradients of long horizons fit in memory) and wrapped
in :func:`~armhand_jax.sim.step.guarded` (a diverged world's NaNs never reach a gradient).

Rates. The controller declares its period (``Controller.period``, a multiple of the physics
timestep); each sensor channel has its own sample period (``SensorModel.periods``; e.g. the
40 Hz tactile channel of 5.2 samples every 25 physics steps of 1 ms even when the controller
runs at 500 Hz) and holds its value in between. Sub-controllers with their own rates are
composed inside the controller (:func:`armhand_jax.control.multirate`). The time and step
counter are not batched over worlds, so the schedule's branches stay branches under ``vmap``.

Divergence. After each control period a world whose state is non-finite or beyond
:class:`~armhand_jax.sim.step.DivergenceLimits` (or whose command is non-finite) is flagged;
its carry is frozen at the last good state (``where`` on the output) and its gradient is cut
(the custom VJP of ``guarded``): the double-``where`` trick in both passes.

Reproducibility. Noise keys are ``fold_in(world_key, tick)``: the same seed gives the same
trajectory bit for bit on one machine, for any chunking of the run.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from armhand_jax.control.base import Command, Controller, Obs
from armhand_jax.errors import ConfigError, InputError
from armhand_jax.sim import sensors as sens
from armhand_jax.sim import step as sstep
from armhand_jax.system import System

Array = jax.Array


class Carry(NamedTuple):
    """State of one world between control periods."""

    data: mjx.Data        # plant data after step1 at the current physics step
    ctrl_state: Any       # the controller's state
    held: Obs             # latest (held, noisy) measurements
    command: Command      # last command issued
    key: Array            # the world's PRNG key (noise keys fold in the physics step)
    diverged: Array       # () bool, sticky


class Log(NamedTuple):
    """Decimated log of one world (leading axis: records). Plant truth, not measurements."""

    t: Array              # () time of the record, s
    q: Array              # (n,) joints
    qd: Array             # (n,)
    object_pos: Array     # (3,) world
    object_quat: Array    # (4,) world, [w, x, y, z]
    object_vel: Array     # (6,) [linear; angular], world
    normal_force: Array   # (N,) k * dl of the pads, N
    tau: Array            # (n,) joint torques commanded at t
    ctrl: Array           # (nu,) actuator controls commanded at t
    diverged: Array       # () bool
    info: dict            # the controller's info at t


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Options of the rollout engine.

    Attributes:
      log_every: control periods between log records.
      iterations: constraint-solver iterations of the differentiable step (default: the
        model's ``opt.iterations``).
      checkpoint: ``jax.checkpoint`` each control period.
      guard: cut the gradient of diverged worlds (custom VJP).
      limits: divergence thresholds.
      gradient_decay: in reverse mode the cotangent of the carried state is multiplied by
        this factor at each control period (:func:`~armhand_jax.sim.step.decay_gradient`):
        the loss's sensitivity to a state k periods back, and to the params through it,
        is damped by ``gradient_decay**k``. 1 (default): the exact gradient. The rollout's
        values are the same bit for bit.
      unroll_substeps: unroll factor of the physics-substep loop (default 1: a loop). Three
        nested XLA loops (log records, control periods, substeps) made XLA's CPU compiler
        need 4.1 GB for a 9-dof test world and more than 12 GB for the chapter 5 world (two
        substeps), against 1.1 GB unrolled; but with the loop unrolled the multi-rate test
        world's held contact-force samples changed where both the 4 ms and the 5 ms channels
        are due (tests/test_sim_rollout.py, sample-and-hold schedule), which is not
        understood, so unrolling is opt-in and not used by the library.
    """

    log_every: int = 1
    iterations: int | None = None
    checkpoint: bool = True
    guard: bool = True
    limits: sstep.DivergenceLimits = sstep.DivergenceLimits()
    unroll_substeps: int | None = None
    gradient_decay: float = 1.0

    def substep_unroll(self, substeps: int) -> int:
        if self.unroll_substeps is not None:
            return max(1, min(int(self.unroll_substeps), substeps))
        return 1


# (t, raw) -> (nbody, 6) xfrc_applied [force; torque] (world frame, at each body's CoM);
# ``raw`` is the sensors.Raw of the current state (e.g. to place a push on a moving handle).
Disturbance = Callable[[Array, Any], Array]


@dataclasses.dataclass(frozen=True, eq=False)
class Engine:
    """Closed-loop engine for one plant structure, one controller and one sensor model.

    Build with :func:`make_engine`. Methods are pure functions of one world (``vmap`` them;
    :meth:`batched` does): the plant's ``model`` is an argument so randomized batches of
    models can be mapped over (see :mod:`armhand_jax.sim.randomize`).
    """

    system: System
    controller: Controller
    sensors: sens.SensorModel
    dt: float
    substeps: int
    cfg: SimConfig
    disturbance: Disturbance | None = None

    # ---- one world -------------------------------------------------------------------------
    def initial_data(self, model: mjx.Model, qpos: Array, qvel: Array | None = None) -> mjx.Data:
        """MJX data at ``qpos``/``qvel`` with ``step1`` done (the carried form)."""
        d = mjx.make_data(model)
        qpos = jnp.asarray(qpos, d.qpos.dtype)
        qvel = jnp.zeros_like(d.qvel) if qvel is None else jnp.asarray(qvel, d.qvel.dtype)
        d = d.replace(qpos=qpos, qvel=qvel)
        return sstep.step1(model, d)

    def init(self, params, model: mjx.Model, qpos: Array, qvel: Array | None, key: Array) -> Carry:
        """Initial carry of one world: data at ``qpos``/``qvel``, a first measurement of every
        channel at t = 0, the controller's ``init`` on it."""
        d = self.initial_data(model, qpos, qvel)
        raw = sens.raw_from_mjx(self.sensors, model, d)
        obs = sens.sense(self.sensors, raw, None, key, jnp.int32(0), self.dt)
        st = self.controller.init(params, obs)
        nu = self.system.mj_model.nu
        cmd = Command(tau=jnp.zeros(self.system.n, d.qpos.dtype), ctrl=jnp.zeros(nu, d.qpos.dtype))
        return Carry(data=d, ctrl_state=st, held=obs, command=cmd, key=key,
                     diverged=jnp.asarray(False))

    def _apply(self, model, d: mjx.Data, cmd: Command, t) -> mjx.Data:
        qfrc = jnp.zeros_like(d.qvel).at[self.system.dof_adr].add(cmd.tau.astype(d.qvel.dtype))
        d = d.replace(qfrc_applied=qfrc, ctrl=cmd.ctrl.astype(d.ctrl.dtype))
        if self.disturbance is not None:
            raw = sens.raw_from_mjx(self.sensors, model, d)
            xf = jnp.asarray(self.disturbance(t, raw), d.xfrc_applied.dtype)
            d = d.replace(xfrc_applied=xf)
        return d

    def _outer_due(self, tick) -> dict:
        """Channels due at a control instant (tick a multiple of substeps)."""
        due = {}
        for c, p in self.sensors.periods.items():
            due[c] = True if self.substeps % p == 0 else (tick % p) == 0
        return due

    def _inner_channels(self) -> list[str]:
        """Channels with sample instants strictly inside a control period."""
        return [c for c, p in self.sensors.periods.items() if p % self.substeps != 0]

    def period(self, params, model: mjx.Model, carry: Carry, tick) -> tuple[Carry, tuple]:
        """One control period of one world starting at physics step ``tick``; returns the new
        carry (not yet masked) and ``(command, info)`` issued."""
        sm, S, dt = self.sensors, self.substeps, self.dt
        t = tick * dt
        raw = sens.raw_from_mjx(sm, model, carry.data)
        held = sens.sense(sm, raw, carry.held, carry.key, tick, dt, self._outer_due(tick))
        st, cmd, info = self.controller.step(params, carry.ctrl_state, held, t)
        inner = self._inner_channels()

        def sub(c, j):
            d, h = c
            tk = tick + j
            d = self._apply(model, d, cmd, tk * dt)
            d = sstep.step2(model, d, self.cfg.iterations)
            d = sstep.step1(model, d)
            if inner:
                tn = tk + 1
                due = {ch: False for ch in sm.periods}
                for ch in inner:
                    due[ch] = ((tn % sm.periods[ch]) == 0) & (j + 1 < S)
                r = sens.raw_from_mjx(sm, model, d)
                h = sens.sense(sm, r, h, carry.key, tn, dt, due)
            return (d, h), None

        (d, held), _ = jax.lax.scan(sub, (carry.data, held), jnp.arange(S, dtype=jnp.int32),
                                    unroll=self.cfg.substep_unroll(S))
        new = Carry(data=d, ctrl_state=st, held=held, command=cmd, key=carry.key,
                    diverged=carry.diverged)
        return new, (cmd, info)

    def _flag(self, carry_in: Carry, out: Carry) -> Array:
        finite = jnp.all(jnp.isfinite(out.command.tau)) & jnp.all(jnp.isfinite(out.command.ctrl))
        leaves = [x for x in jax.tree_util.tree_leaves(out.ctrl_state)
                  if jnp.issubdtype(jnp.asarray(x).dtype, jnp.inexact)]
        for x in leaves:
            finite &= jnp.all(jnp.isfinite(x))
        return carry_in.diverged | sstep.is_diverged(out.data, self.cfg.limits) | ~finite

    def masked_period(self, params, model, carry: Carry, tick) -> tuple[Carry, tuple]:
        """:meth:`period` with divergence flagging, freezing and the gradient guard."""
        def fn(p, m, c, tk):
            out, rec = self.period(p, m, c, tk)
            return (out, rec), self._flag(c, out)

        f = sstep.guarded(fn) if self.cfg.guard else fn
        if self.cfg.checkpoint:
            f = jax.checkpoint(f)
        (out, (cmd, info)), flag = f(params, model, carry, tick)
        sel = lambda a, b: jnp.where(flag, a, b)
        new = jax.tree_util.tree_map(sel, carry._replace(diverged=flag),
                                     out._replace(diverged=flag))
        cmd = jax.tree_util.tree_map(lambda a, b: jnp.where(flag, a, b), carry.command, cmd)
        info = jax.tree_util.tree_map(lambda x: jnp.where(flag, jnp.zeros_like(x), x), info)
        return new, (cmd, info)

    def record(self, model, carry: Carry, tick, cmd: Command | None = None, info=None) -> Log:
        """The log record (plant truth) of a carry at physics step ``tick``."""
        raw = sens.raw_from_mjx(self.sensors, model, carry.data)
        o = sens.truth(self.sensors, raw, tick * self.dt)
        return Log(t=o.t, q=o.q, qd=o.qd, object_pos=o.object_pos, object_quat=o.object_quat,
                   object_vel=o.object_vel, normal_force=o.normal_force,
                   tau=(carry.command if cmd is None else cmd).tau,
                   ctrl=(carry.command if cmd is None else cmd).ctrl, diverged=carry.diverged,
                   info={} if info is None else info)

    def run(self, params, model: mjx.Model, carry: Carry, tick0, n_logs: int
            ) -> tuple[Carry, Log]:
        """``n_logs`` log intervals of ``cfg.log_every`` control periods from physics step
        ``tick0`` (a multiple of ``substeps``). Records are taken at the *start* of each
        interval (state, and the command issued then). ``n_logs`` is static."""
        S, L = self.substeps, self.cfg.log_every
        tick0 = jnp.asarray(tick0, jnp.int32)

        def interval(c, i):
            ts = tick0 + i * (L * S)

            def per(c2, k):
                if self.cfg.gradient_decay != 1.0:
                    c2 = sstep.decay_tree_gradient(c2, self.cfg.gradient_decay)
                return self.masked_period(params, model, c2, ts + k * S)

            c_new, (cmds, infos) = jax.lax.scan(per, c, jnp.arange(L, dtype=jnp.int32))
            first = lambda x: x[0]
            rec = self.record(model, c, ts, jax.tree_util.tree_map(first, cmds),
                              jax.tree_util.tree_map(first, infos))
            return c_new, rec

        return jax.lax.scan(interval, carry, jnp.arange(n_logs, dtype=jnp.int32))

    def rollout(self, params, model: mjx.Model, qpos: Array, qvel: Array | None, key: Array,
                n_logs: int) -> tuple[Carry, Log]:
        """:meth:`init` then :meth:`run` from t = 0."""
        carry = self.init(params, model, qpos, qvel, key)
        return self.run(params, model, carry, 0, n_logs)

    # ---- batches ---------------------------------------------------------------------------
    def batched(self, n_logs: int, model_axes=None, params_axes=None, qpos_axes=None,
                jit: bool = True):
        """``f(params, model, qpos, qvel, keys) -> (Carry, Log)`` over a batch of worlds
        (leading axis of ``keys``); ``model_axes`` as returned by ``randomize`` (``None``:
        one model for all), ``qpos_axes`` 0 for per-world initial states."""
        f = jax.vmap(functools.partial(self.rollout, n_logs=n_logs),
                     in_axes=(params_axes, model_axes, qpos_axes, qpos_axes, 0))
        return jax.jit(f) if jit else f

    def batched_init(self, model_axes=None, params_axes=None, qpos_axes=None, jit: bool = True):
        """``f(params, model, qpos, qvel, keys) -> Carry`` for a batch (see :meth:`batched`)."""
        f = jax.vmap(self.init, in_axes=(params_axes, model_axes, qpos_axes, qpos_axes, 0))
        return jax.jit(f) if jit else f

    def batched_run(self, n_logs: int, model_axes=None, params_axes=None, jit: bool = True):
        """``f(params, model, carry, tick0) -> (Carry, Log)`` for a batch; chunk a long run by
        calling it repeatedly with ``tick0 += n_logs * log_every * substeps``."""
        f = jax.vmap(functools.partial(self.run, n_logs=n_logs),
                     in_axes=(params_axes, model_axes, 0, None))
        return jax.jit(f) if jit else f

    def n_logs_for(self, duration: float) -> int:
        """Number of log records covering ``duration`` seconds (rounded up)."""
        per = self.cfg.log_every * self.substeps * self.dt
        return max(1, int(np.ceil(duration / per - 1e-9)))

    @property
    def control_period(self) -> float:
        return self.substeps * self.dt

    @property
    def ticks_per_log(self) -> int:
        return self.substeps * self.cfg.log_every


def make_engine(plant: System, controller: Controller, sensors: sens.SensorModel | None = None,
                cfg: SimConfig = SimConfig(), disturbance: Disturbance | None = None) -> Engine:
    """An :class:`Engine` for ``plant`` (structure and default model) under ``controller``.

    The control period is ``controller.period``, which must be a positive multiple of the
    plant's timestep; ``sensors`` defaults to exact measurements sampled every control period.
    """
    m = plant.mj_model
    dt = float(m.opt.timestep)
    r = controller.period / dt
    S = int(round(r))
    if S < 1 or abs(r - S) > 1e-6 * max(1.0, r):
        raise ConfigError(f"controller period {controller.period} s is not a positive multiple "
                          f"of the physics timestep {dt} s")
    if sensors is None:
        sensors = sens.sensor_model(plant, sens.Noise(enabled=False), control_period=S * dt)
    if sensors.n != plant.n:
        raise InputError("the sensor model was built for another system")
    if cfg.log_every < 1:
        raise ConfigError(f"log_every must be >= 1, got {cfg.log_every}")
    if int(m.opt.integrator) not in (int(sstep.IntegratorType.EULER),
                                     int(sstep.IntegratorType.IMPLICITFAST)):
        raise ConfigError("the rollout engine needs the Euler or implicitfast integrator "
                          "(sim.integrator); RK4 cannot be split into step1/step2")
    return Engine(system=plant, controller=controller, sensors=sensors, dt=dt, substeps=S,
                  cfg=cfg, disturbance=disturbance)


def world_keys(seed: int, n_worlds: int) -> Array:
    """(n_worlds, 2) per-world PRNG keys from one seed (``split(PRNGKey(seed))``)."""
    return jax.random.split(jax.random.PRNGKey(int(seed)), int(n_worlds))


def masked_mean(values: Array, diverged: Array) -> Array:
    """Mean of ``values`` (leading axis: worlds) over the worlds that did not diverge, with
    the double-``where`` trick so a diverged world's NaN reaches neither value nor gradient."""
    ok = ~diverged
    shape = (-1,) + (1,) * (values.ndim - 1)
    safe = jnp.where(ok.reshape(shape), values, 0.0)
    cnt = jnp.maximum(jnp.sum(ok), 1)
    return jnp.sum(jnp.where(ok.reshape(shape), safe, 0.0), axis=0) / cnt
