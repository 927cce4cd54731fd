"""The world batch over several devices, with JAX's own sharding.

A 1-D device mesh with axis ``"worlds"``; batched inputs are ``NamedSharding``-ed along it and a
one-world function is ``vmap``-ed inside ``jax.shard_map`` (which, unlike plain ``vmap`` over
sharded inputs, keeps the sharding through MJX's factorizations). Reductions over the world
axis (a mean loss, its gradient) are left to XLA outside the mapped function.

Several hosts: call :func:`initialize_distributed` once per host before any other JAX work; it
calls ``jax.distributed.initialize()``, which reads the usual environment (on clusters it detects
SLURM / Open MPI / Kubernetes, else ``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES``,
``JAX_PROCESS_ID``). ``jax.devices()`` then lists every host's devices and the mesh spans them.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from armhand_jax.errors import InputError

AXIS = "worlds"


def initialize_distributed(**kwargs) -> bool:
    """Start multi-host JAX when the environment asks for it; returns whether it did.

    Runs ``jax.distributed.initialize(**kwargs)`` if ``kwargs`` are given or
    ``JAX_COORDINATOR_ADDRESS`` is set (or a cluster launcher JAX detects is present, signalled by
    ``ARMHAND_DISTRIBUTED=1``). Call it once per host, before any other JAX call.
    """
    wanted = bool(kwargs) or "JAX_COORDINATOR_ADDRESS" in os.environ or (
        os.environ.get("ARMHAND_DISTRIBUTED") == "1")
    if wanted:
        jax.distributed.initialize(**kwargs)
    return wanted


def world_mesh(devices: int | Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh over ``devices`` (all of them by default, or the first ``devices`` of them)
    with the single axis ``"worlds"`` (auto axis type, so MJX's ``.at[].set`` works)."""
    all_devs = jax.devices()
    if devices is None:
        devs = all_devs
    elif isinstance(devices, int):
        if not 1 <= devices <= len(all_devs):
            raise InputError(f"--devices {devices}: this process sees {len(all_devs)} device(s) "
                             f"({all_devs[0].platform}); choose 1 to {len(all_devs)}")
        devs = all_devs[:devices]
    else:
        devs = list(devices)
    return Mesh(np.array(devs), (AXIS,), axis_types=(jax.sharding.AxisType.Auto,))


def _specs(in_axes: Any, args: tuple) -> Any:
    if not isinstance(in_axes, tuple | list):
        in_axes = (in_axes,) * len(args)

    def spec(ax):
        if ax is None:
            return P()
        if ax != 0:
            raise InputError(f"map_worlds batches along axis 0 only, got in_axes={ax}")
        return P(AXIS)

    return tuple(jax.tree.map(spec, ax, is_leaf=lambda x: x is None) for ax in in_axes)


def _check_divisible(args, in_axes, n_dev: int) -> None:
    if not isinstance(in_axes, tuple | list):
        in_axes = (in_axes,) * len(args)
    for a, ax in zip(args, in_axes, strict=True):
        if ax is None:
            continue
        for leaf in jax.tree.leaves(a):
            b = np.shape(leaf)[0]
            if b % n_dev:
                raise InputError(f"the world batch ({b}) must be a multiple of the number of "
                                 f"devices ({n_dev}); use {((b + n_dev - 1) // n_dev) * n_dev}")
            return


def map_worlds(f: Callable, mesh: Mesh | None, in_axes: Any = 0) -> Callable:
    """``vmap(f, in_axes)`` with the world axis split over ``mesh`` (``None``: plain vmap).

    ``f`` is a one-world function; ``in_axes`` is as for ``vmap`` but only ``0`` (batched) or
    ``None`` (replicated) per leaf. The outputs are batched along axis 0 and sharded over the
    mesh. The result is not jitted: wrap it (or the loss that reduces it) in ``jax.jit``.
    """
    vf = jax.vmap(f, in_axes=in_axes)
    if mesh is None or mesh.size == 1:
        return vf

    def mapped(*args):
        _check_divisible(args, in_axes, mesh.size)
        sm = jax.shard_map(vf, mesh=mesh, in_specs=_specs(in_axes, args), out_specs=P(AXIS),
                           check_vma=False)
        return sm(*args)

    return mapped


def shard_worlds(tree: Any, mesh: Mesh | None) -> Any:
    """Place a batched pytree (world axis 0 on every leaf) sharded over ``mesh``."""
    if mesh is None:
        return tree
    sharding = NamedSharding(mesh, P(AXIS))
    return jax.device_put(tree, sharding)


def replicate(tree: Any, mesh: Mesh | None) -> Any:
    """Place a pytree replicated on every device of ``mesh``."""
    if mesh is None:
        return tree
    return jax.device_put(tree, NamedSharding(mesh, P()))
