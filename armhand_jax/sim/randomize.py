"""Per-world randomization of plant parameters: a batched ``mjx.Model`` and its ``in_axes``.

``randomize(system, key, n_worlds, cfg) -> (model, in_axes)`` in the style of MuJoCo
Playground: only the randomized fields carry a leading world axis (``in_axes`` 0 there,
``None`` elsewhere), so ``jax.vmap(f, in_axes=(..., in_axes, ...))`` maps a one-world function
over the batch. Each factor is drawn uniformly in ``[lo, hi]`` (multiplicative, 1 = nominal
value of the MJCF), independently per world and per body / geom / pad:

==============  =======================================================================
key             fields scaled
==============  =======================================================================
link_mass       ``body_mass`` and ``body_inertia`` of every arm/hand body (same factor:
                density scaling, so the inertia stays consistent)
object_mass     ``body_mass`` and ``body_inertia`` of the object body
friction        sliding friction ``geom_friction[:, 0]`` of every geom, and of explicit
                ``<pair>``s (``pair_friction[:, :2]``)
pad_stiffness   ``jnt_stiffness`` of the pad joints
pad_damping     ``dof_damping`` of the pad joints
joint_damping   ``dof_damping`` of the system joints q
==============  =======================================================================

:func:`world_model` extracts one world's ``mjx.Model`` and :func:`to_mujoco` writes one
world's values into a copy of the ``mujoco.MjModel`` for the CPU validation path.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from armhand_jax.errors import ConfigError, closest_first
from armhand_jax.system import System

Array = jax.Array


class RandomizeConfig(NamedTuple):
    """Uniform multiplicative ranges ``(lo, hi)``; ``(1, 1)`` leaves a parameter alone."""

    link_mass: tuple = (1.0, 1.0)
    object_mass: tuple = (1.0, 1.0)
    friction: tuple = (1.0, 1.0)
    pad_stiffness: tuple = (1.0, 1.0)
    pad_damping: tuple = (1.0, 1.0)
    joint_damping: tuple = (1.0, 1.0)


RANDOMIZE_KEYS = tuple(RandomizeConfig._fields)


def config_from_mapping(cfg: Mapping | None, where: str = "randomize") -> RandomizeConfig:
    """A :class:`RandomizeConfig` from a mapping of ``key: [lo, hi]`` (or a scalar spread
    ``s`` meaning ``[1 - s, 1 + s]``); errors name the key path and the valid keys."""
    if cfg is None:
        return RandomizeConfig()
    if not isinstance(cfg, Mapping):
        raise ConfigError(f"{where} must be a mapping of parameter -> [lo, hi], got "
                          f"{type(cfg).__name__}")
    out = {}
    for k, v in cfg.items():
        if k not in RANDOMIZE_KEYS:
            opts = ", ".join(repr(o) for o in closest_first(str(k), RANDOMIZE_KEYS))
            raise ConfigError(f"{where}.{k}: unknown parameter; valid parameters: {opts}")
        try:
            if np.ndim(v) == 0:
                s = float(v)
                lo, hi = 1.0 - s, 1.0 + s
            else:
                lo, hi = (float(x) for x in v)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}.{k}: expected [lo, hi] or a spread, got {v!r}") from None
        if not (0 < lo <= hi):
            raise ConfigError(f"{where}.{k}: need 0 < lo <= hi, got [{lo}, {hi}]")
        out[k] = (lo, hi)
    return RandomizeConfig(**out)


def _bodies(system: System):
    """(link body ids, object body ids) of the plant."""
    m = system.mj_model
    obj = system.object_body_id
    obj_set = set()
    if obj >= 0:
        obj_set = {b for b in range(m.nbody) if _descends(m, b, obj)}
    roots = set()
    for a in system.arms:
        roots.add(int(m.jnt_bodyid[a.joint_ids[0]]))
    links = sorted({b for b in range(1, m.nbody) if b not in obj_set
                    and any(_descends(m, b, r) for r in roots)})
    return np.array(links, np.int32), np.array(sorted(obj_set), np.int32)


def _descends(m, b: int, root: int) -> bool:
    while b > 0:
        if b == root:
            return True
        b = int(m.body_parentid[b])
    return False


def is_identity(cfg: RandomizeConfig) -> bool:
    return all(tuple(v) == (1.0, 1.0) for v in cfg)


def randomize(system: System, key: Array, n_worlds: int, cfg: RandomizeConfig | Mapping | None
              = None, model: mjx.Model | None = None) -> tuple[mjx.Model, mjx.Model]:
    """``n_worlds`` randomized copies of the plant model (default ``system.model``).

    Returns ``(model, in_axes)``: the batched fields have a leading axis of ``n_worlds``;
    ``in_axes`` has 0 at those fields and ``None`` elsewhere. Same key, same models.
    """
    if not isinstance(cfg, RandomizeConfig):
        cfg = config_from_mapping(cfg)
    n_worlds = int(n_worlds)
    if n_worlds < 1:
        raise ConfigError(f"the number of worlds must be >= 1, got {n_worlds}")
    mx = system.model if model is None else model
    m = system.mj_model
    links, objs = _bodies(system)
    pad_j = np.array([f.pad_joint_id for f in system.fingers if f.pad_joint_id >= 0], np.int32)
    pad_dof = np.array([int(m.jnt_dofadr[j]) for j in pad_j], np.int32)
    q_dof = np.asarray(system.dof_adr, np.int32)

    def draw(k, i, shape, rng):
        lo, hi = rng
        return jax.random.uniform(jax.random.fold_in(k, i), shape, mx.body_mass.dtype, lo, hi)

    def one(k):
        out = {}
        mass, inertia = mx.body_mass, mx.body_inertia
        if tuple(cfg.link_mass) != (1.0, 1.0) and links.size:
            s = draw(k, 0, (links.size,), cfg.link_mass)
            mass = mass.at[links].mul(s)
            inertia = inertia.at[links].mul(s[:, None])
        if tuple(cfg.object_mass) != (1.0, 1.0) and objs.size:
            s = draw(k, 1, (), cfg.object_mass)
            mass = mass.at[objs].mul(s)
            inertia = inertia.at[objs].mul(s)
        if mass is not mx.body_mass:
            out["body_mass"], out["body_inertia"] = mass, inertia
        if tuple(cfg.friction) != (1.0, 1.0):
            s = draw(k, 2, (m.ngeom,), cfg.friction)
            out["geom_friction"] = mx.geom_friction.at[:, 0].mul(s)
            if m.npair:
                sp = draw(k, 3, (m.npair,), cfg.friction)
                out["pair_friction"] = mx.pair_friction.at[:, :2].mul(sp[:, None])
        if tuple(cfg.pad_stiffness) != (1.0, 1.0) and pad_j.size:
            s = draw(k, 4, (pad_j.size,), cfg.pad_stiffness)
            out["jnt_stiffness"] = mx.jnt_stiffness.at[pad_j].mul(s)
        damp = mx.dof_damping
        if tuple(cfg.pad_damping) != (1.0, 1.0) and pad_dof.size:
            damp = damp.at[pad_dof].mul(draw(k, 5, (pad_dof.size,), cfg.pad_damping))
        if tuple(cfg.joint_damping) != (1.0, 1.0):
            damp = damp.at[q_dof].mul(draw(k, 6, (q_dof.size,), cfg.joint_damping))
        if damp is not mx.dof_damping:
            out["dof_damping"] = damp
        return out

    keys = jax.random.split(key, n_worlds)
    fields = jax.vmap(one)(keys)
    if not fields:  # nothing randomized: one field batched so the batch axis exists
        fields = {"body_mass": jnp.broadcast_to(mx.body_mass, (n_worlds,) + mx.body_mass.shape)}
    batched = mx.replace(**fields)
    in_axes = jax.tree_util.tree_map(lambda _: None, mx)
    in_axes = in_axes.replace(**{f: 0 for f in fields})
    return batched, in_axes


def batched_fields(in_axes: mjx.Model) -> list[str]:
    """Names of the Model fields that carry the world axis."""
    leaves, _ = jax.tree_util.tree_flatten_with_path(in_axes)  # None fields have no leaves
    return [path[0].name for path, v in leaves if v == 0]


def world_model(model: mjx.Model, in_axes: mjx.Model, i: int) -> mjx.Model:
    """World ``i``'s ``mjx.Model`` out of a batch from :func:`randomize`."""
    return model.replace(**{f: getattr(model, f)[i] for f in batched_fields(in_axes)})


def to_mujoco(mj_model: mujoco.MjModel, model: mjx.Model, in_axes: mjx.Model | None = None,
              i: int | None = None) -> mujoco.MjModel:
    """A copy of ``mj_model`` carrying world ``i``'s randomized values (all batched fields;
    with ``in_axes=None``, ``model`` is one world and its randomizable fields are copied)."""
    out = copy.deepcopy(mj_model)
    names = batched_fields(in_axes) if in_axes is not None else [
        "body_mass", "body_inertia", "geom_friction", "pair_friction", "jnt_stiffness",
        "dof_damping"]
    for f in names:
        v = np.asarray(getattr(model, f))
        if in_axes is not None:
            v = v[i]
        getattr(out, f)[...] = v
    # MuJoCo C reads dof_M0 (the diagonal of M at qpos0, a compile-time constant) where MJX
    # computes from the current masses: refresh it so both engines see the same plant. The
    # other derived constants (invweight0, ...) stay as MJX has them.
    scratch = copy.deepcopy(out)
    mujoco.mj_setConst(scratch, mujoco.MjData(scratch))
    out.dof_M0[:] = scratch.dof_M0
    return out
