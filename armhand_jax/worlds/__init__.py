"""The case-study worlds of thesis 3.2, 4.2 and 5.2 as MJCF built by code, plus their System.

``build(world_cfg, sim_cfg) -> World``: ``world_cfg`` is the ``world`` section of a config
(``name``, ``object``, ``params``), ``sim_cfg`` its ``sim`` section (the solver settings
``timestep``, ``integrator``, ``solver``, ``iterations``, ``ls_iterations``, ``tolerance``,
``cone``, ``eulerdamp`` are written into the MJCF ``<option>``, so MJX and MuJoCo read the same
values). ``nominal_model(world, mismatch_cfg)`` gives the controller's nominal MuJoCo model.

Worlds:
  ``planar``: the dual-arm/hand system of 3.2 and 4.2 (objects ``box``, ``ellipse``),
  ``wam``: the 7-DOF arm with a BarrettHand-like hand of 5.2 (object ``handle_box``).
"""

from __future__ import annotations

import dataclasses
import types
import warnings
from collections.abc import Mapping
from typing import Any

import mujoco
import numpy as np

from armhand_jax._util import plain
from armhand_jax.errors import ConfigError, closest_first
from armhand_jax.system import System
from armhand_jax.worlds import _mjcf, planar
from armhand_jax.worlds._schema import check_tree

_REGISTRY: dict[str, Any] = {"planar": planar}

from armhand_jax.worlds import wam  # noqa: E402
from armhand_jax.worlds.wam import human_force, human_wrench  # noqa: E402

_REGISTRY["wam"] = wam


# The mismatch of 4.2 between the plant and the controller's nominal model (config ``nominal``).
DEFAULT_NOMINAL = {
    "enabled": True,
    "link_mass": 0.9,        # nominal link masses = 90 % of the real ones
    "link_inertia": None,    # None: link inertias scaled like the masses (same shape, less mass)
    "object_mass": 0.95,
    "object_inertia": 0.95,
    # per link of each manipulator (planar: links 1..7 of arm/hand 1, the same for 8..14):
    # "the third and seventh link lengths ... 95 % and 105 %" -> links 3 and 10 (the first
    # phalanx of fingers 1 and 3) and links 7 and 14 (the distal phalanx of fingers 2 and 4).
    # Read here as nominal = factor x real, like the masses; the sentence can also be read
    # as real = factor x nominal (nominal = real / 0.95), a 0.3 % difference.
    "link_length": [1.0, 1.0, 0.95, 1.0, 1.0, 1.0, 1.05],
}


def names() -> tuple[str, ...]:
    """Names of the registered worlds."""
    return tuple(_REGISTRY)


def _module(name: str):
    if name not in _REGISTRY:
        opts = ", ".join(repr(v) for v in closest_first(str(name), _REGISTRY))
        raise ConfigError(f"world.name: unknown world {name!r}; valid worlds: {opts}")
    return _REGISTRY[name]


def objects(name: str) -> tuple[str, ...]:
    """The objects world ``name`` can hold."""
    return tuple(_module(name).OBJECTS)


def default_params(name: str, obj: str) -> dict:
    """The full default parameter set (thesis values) of world ``name`` holding ``obj``."""
    mod = _module(name)
    if obj not in mod.OBJECTS:
        opts = ", ".join(repr(v) for v in closest_first(str(obj), mod.OBJECTS))
        raise ConfigError(f"world.object: {obj!r} is not an object of world {name!r}; "
                          f"valid: {opts}")
    return mod.default_params(obj)


def _freeze(x):
    if isinstance(x, Mapping):
        return types.MappingProxyType({k: _freeze(v) for k, v in x.items()})
    if isinstance(x, np.ndarray):
        x = x.copy()
        x.flags.writeable = False
        return x
    if isinstance(x, list):
        return tuple(_freeze(v) for v in x)
    return x


@dataclasses.dataclass(frozen=True, eq=False)
class World:
    """One case-study world.

    Attributes:
      name, object: the world and object names.
      system: the :class:`~armhand_jax.System` (MJX model leaf; thesis joint order).
      xml: the MJCF text (with the ``grasp`` keyframe), loadable in MuJoCo's viewer.
      qpos0, qvel0, ctrl0: the initial state from the keyframe ((nq,), (nv,), (nu,)); ctrl0
        holds the static torques of the initial grasp (gravity plus contact reaction).
      q0: (n,) the system joints of the initial grasp (thesis order).
      params: the resolved world parameters (defaults merged with the config's).
      sim: the solver settings written into the MJCF.
      meta: read-only metadata for controllers (object geometry and chart, the contact points
        ξ, points and normals of the initial grasp, normal forces, pad stiffness, links ...).
    """

    name: str
    object: str
    system: System
    xml: str
    qpos0: np.ndarray
    qvel0: np.ndarray
    ctrl0: np.ndarray
    q0: np.ndarray
    params: Mapping
    sim: Mapping
    meta: Mapping

    @property
    def mj_model(self) -> mujoco.MjModel:
        """The plant's host MuJoCo model."""
        return self.system.mj_model

    def make_data(self) -> mujoco.MjData:
        """A MuJoCo ``MjData`` at the initial keyframe (forward kinematics done)."""
        m = self.mj_model
        d = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, d, 0)
        mujoco.mj_forward(m, d)
        return d

    def __repr__(self) -> str:
        return f"World({self.name!r}, object={self.object!r}, {self.system!r})"


def _get(cfg, key, default=None):
    if cfg is None:
        return default
    if isinstance(cfg, Mapping):
        return cfg.get(key, default)
    return getattr(cfg, key, default)


_plain = plain  # nested mappings/sequences as plain dicts and lists


def resolve_params(name: str, obj: str, params: Mapping | None) -> dict:
    """Defaults of (name, obj) with ``params`` merged in; unknown keys raise ConfigError."""
    base = default_params(name, obj)
    params = _plain(params or {})
    check_tree(params, base, "world.params")
    return planar.merge(base, params)


def build(world_cfg: Mapping, sim_cfg: Mapping | None = None) -> World:
    """Build the world a config's ``world`` section names, with the ``sim`` solver settings."""
    name = _get(world_cfg, "name")
    mod = _module(name)
    obj = _get(world_cfg, "object") or mod.OBJECTS[0]
    p = resolve_params(name, obj, _get(world_cfg, "params"))
    sim = _mjcf.sim_settings(_plain(sim_cfg) if sim_cfg is not None else None)
    xml, spec, meta = mod.build(obj, p, sim)
    try:
        m = mujoco.MjModel.from_xml_string(xml)
    except ValueError as e:  # a parameter MuJoCo refuses (negative mass, ...)
        raise ConfigError(f"world {name!r}: MuJoCo refused the generated model: {e}") from None
    with warnings.catch_warnings():
        # MJX notes that the ellipse prism's caps have more than 20 coplanar vertices; the caps
        # (normal to the plane of motion) are never touched by the in-plane pads.
        warnings.filterwarnings("ignore", message=".*coplanar face with more than 20")
        system = System.from_model(m, spec)
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    return World(
        name=name, object=obj, system=system, xml=xml,
        qpos0=_freeze(d.qpos.copy()), qvel0=_freeze(d.qvel.copy()), ctrl0=_freeze(d.ctrl.copy()),
        q0=_freeze(d.qpos[system.qpos_adr].copy()), params=_freeze(p), sim=_freeze(sim),
        meta=_freeze(meta))


def nominal_model(world: World, mismatch_cfg: Mapping | None = None) -> mujoco.MjModel:
    """The controller's nominal MuJoCo model: the plant with the mismatch of 4.2 applied.

    ``mismatch_cfg`` is the config's ``nominal`` section: ``enabled``, ``link_mass`` (0.9),
    ``link_inertia`` (None: as link_mass), ``object_mass`` (0.95), ``object_inertia`` (0.95),
    ``link_length`` (per-link factors of each manipulator; planar default 1, 1, 0.95, 1, 1, 1,
    1.05). Same structure as the plant (same nq, nv, names, keyframe), so a nominal System is
    ``world.system.with_model(mjx.put_model(nominal_model(...)))``.
    """
    mism = dict(DEFAULT_NOMINAL)
    mism.update({k: _plain(v) for k, v in (mismatch_cfg or {}).items()})
    if not mism.get("enabled", True):
        return mujoco.MjModel.from_xml_string(world.xml)
    mod = _module(world.name)
    p = mod.nominal_params(world.object, _plain(world.params), mism)
    key = _mjcf.keyframe_block(world.qpos0, world.ctrl0)
    return mujoco.MjModel.from_xml_string(mod.mjcf(world.object, p, _plain(world.sim), key))


__all__ = ["DEFAULT_NOMINAL", "World", "build", "default_params", "human_force",
           "human_wrench", "names", "nominal_model", "objects", "resolve_params"]
