"""From a config to a ready engine: world, nominal model, controller, sensors, randomization.

:func:`from_config` reads the sections of an :mod:`armhand_jax.config` config (``world``,
``sim``, ``sensors``, ``nominal``, ``randomize``, ``controller``, ``output``) and returns a
:class:`Setup` holding the plant world, the controller's *nominal* system (built from
``worlds.nominal_model``, never the plant), the controller and its parameters, the sensor
model and the :class:`~armhand_jax.sim.rollout.Engine`. The ``simulate`` command, the
tuner and the benchmarks build their runs this way.

Mapping of the config onto the engine:

* control period = ``sim.substeps * sim.timestep``;
* ``sim.rates`` (Hz) name sensor channels by their 5.2 names -- ``arm`` (arm joints),
  ``hand`` (finger joints), ``tactile`` (contact forces), ``wrist_ft`` (wrist wrench),
  ``object`` -- or by the channel names of :mod:`armhand_jax.sim.sensors`; other names are
  left to multi-rate controllers;
* ``sensors``: ``noise`` switches noise on/off; ``joint_std``, ``force_std`` (contact and wrist
  forces), ``object_pos_std``, ``object_rot_std`` set the standard deviations (4.2); in a planar
  world (``meta["plane"]``) orientation noise turns about the plane normal only;
* ``output.log_every`` control periods between log records.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from armhand_jax import control, worlds
from armhand_jax._util import plain
from armhand_jax.control.base import Controller
from armhand_jax.errors import ConfigError
from armhand_jax.sim import randomize as rnd
from armhand_jax.sim import sensors as sens
from armhand_jax.sim.rollout import Engine, SimConfig, make_engine
from armhand_jax.spatial import quat_to_mat
from armhand_jax.system import System

RATE_ALIASES = {"arm": "arm_joints", "hand": "hand_joints", "tactile": "contact_force",
                "wrist_ft": "wrist_wrench", "object": "object"}


@dataclasses.dataclass(frozen=True, eq=False)
class Setup:
    """Everything a run of one config needs."""

    cfg: Any
    world: worlds.World
    nominal: System          # the controller's model (mismatch of 4.2 applied)
    controller: Controller
    params: Any
    sensors: sens.SensorModel
    engine: Engine
    randomize: rnd.RandomizeConfig | None  # None: every world is the nominal plant

    @property
    def plant(self) -> System:
        return self.world.system

    def models(self, n_worlds: int, seed: int) -> tuple[mjx.Model, Any]:
        """(batched plant model, in_axes) for ``n_worlds`` worlds: randomized when the config
        says so (key ``fold_in(PRNGKey(seed), 1)``), otherwise the plant for all (in_axes
        None)."""
        if self.randomize is None:
            return self.plant.model, None
        key = jax.random.fold_in(jax.random.PRNGKey(int(seed)), 1)
        return rnd.randomize(self.plant, key, n_worlds, self.randomize)


def _get(cfg, path: str, default=None):
    node = cfg
    for p in path.split("."):
        if not isinstance(node, Mapping) or p not in node:
            return default
        node = node[p]
    return node


_plain = plain  # nested mappings/sequences as plain dicts and lists


def sensor_periods(rates: Mapping | None) -> dict:
    """Channel -> sample period (s) from ``sim.rates`` (Hz; names as in the module doc)."""
    out = {}
    for k, hz in (rates or {}).items():
        ch = RATE_ALIASES.get(k, k if k in sens.CHANNELS else None)
        if ch is None:
            continue  # a controller's rate
        if isinstance(hz, bool) or not isinstance(hz, int | float) or hz <= 0:
            raise ConfigError(f"sim.rates.{k}: expected a positive rate in Hz, got {hz!r}")
        out[ch] = 1.0 / float(hz)
    return out


def noise_from_sensors(section: Mapping | None, planar: bool) -> sens.Noise:
    """A :class:`~armhand_jax.sim.sensors.Noise` from a config's ``sensors`` section."""
    s = dict(section or {})
    base = sens.Noise(object_rot_axes=(0.0, 1.0, 0.0)) if planar else sens.Noise()
    keymap = {"joint_std": "q", "force_std": "force", "object_pos_std": "object_pos",
              "object_rot_std": "object_rot", "contact_pos_std": "contact_pos"}
    kw = {}
    for k, v in s.items():
        if k == "noise":
            if not isinstance(v, bool):
                raise ConfigError(f"sensors.noise: expected true or false, got {v!r}")
            kw["enabled"] = v
        elif k in keymap:
            kw[keymap[k]] = float(v)
            if k == "force_std":
                kw["wrench_force"] = float(v)
        else:
            opts = ", ".join(repr(o) for o in ["noise", *keymap])
            raise ConfigError(f"sensors.{k}: unknown key; valid keys: {opts}")
    return base._replace(**kw)


def _wrist_sensors(world) -> dict | None:
    ws = _get(world.meta, "wrist_sensor")
    if not ws:
        return None
    arms = world.system.arms
    return {arms[0].name: (ws["force"], ws["torque"])} if len(arms) == 1 else None


def human_disturbance(world) -> Any:
    """The chapter 5 push/pull on the handle as an engine disturbance ``(t, raw) -> xfrc``, or
    None when the world has no human."""
    human = _get(world.meta, "human")
    handle = _get(world.meta, "object.handle_object")
    if human is None or world.system.object_body_id < 0:
        return None
    from armhand_jax.worlds import human_wrench

    params = _plain(human)
    body = int(world.system.object_body_id)
    nbody = int(world.mj_model.nbody)
    r_obj = None if handle is None else np.asarray(handle, dtype=float)

    def disturbance(t, raw):
        r = None if r_obj is None else quat_to_mat(raw.obj_xquat) @ jnp.asarray(r_obj)
        w = jnp.asarray(human_wrench(t, params, r), raw.qpos.dtype)
        return jnp.zeros((nbody, 6), raw.qpos.dtype).at[body].set(w)

    return disturbance


def from_config(cfg, nominal: bool = True) -> Setup:
    """Build the :class:`Setup` of a loaded config (``armhand_jax.config.load_config``).

    ``nominal=False`` gives the controller the plant model itself (no mismatch), e.g. for
    checks that isolate the engine.
    """
    world = worlds.build(cfg["world"], cfg["sim"])
    plant = world.system
    nom_cfg = _plain(cfg.get("nominal", {}) or {})
    if not nominal:
        nom_cfg["enabled"] = False
    nom_mj = worlds.nominal_model(world, nom_cfg)
    nominal_sys = plant.with_model(mjx.put_model(nom_mj, impl="jax"))
    dt = float(plant.mj_model.opt.timestep)
    substeps = int(_get(cfg, "sim.substeps", 1))
    period = substeps * dt
    c = cfg["controller"]
    name = c if isinstance(c, str) else c["name"]
    cparams = {} if isinstance(c, str) else _plain(c.get("params", {}) or {})
    ctrl, params = control.make(name, nominal_sys, world, cparams, period=period)
    if abs(ctrl.period - period) > 1e-12:
        raise ConfigError(f"controller {name!r} runs every {ctrl.period} s but sim.substeps * "
                          f"sim.timestep = {period} s; make them agree")
    planar = bool(_get(world.meta, "plane"))
    noise = noise_from_sensors(cfg.get("sensors"), planar)
    sm = sens.sensor_model(plant, noise, sensor_periods(_get(cfg, "sim.rates")),
                           control_period=period, wrist_sensors=_wrist_sensors(world))
    log_every = int(_get(cfg, "output.log_every", 1))
    eng = make_engine(plant, ctrl, sm,
                      SimConfig(log_every=log_every, iterations=int(plant.mj_model.opt.iterations)),
                      disturbance=human_disturbance(world))
    rcfg = None
    r = _get(cfg, "randomize")
    if r is not None and r.get("enabled", False):
        rcfg = rnd.config_from_mapping({k: v for k, v in _plain(r).items() if k != "enabled"})
    return Setup(cfg=cfg, world=world, nominal=nominal_sys, controller=ctrl, params=params,
                 sensors=sm, engine=eng, randomize=rcfg)
