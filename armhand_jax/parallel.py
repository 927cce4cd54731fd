"""The world batch over several devices, with JAX's own sharding.

A 1-D device mesh with axis ``"worlds"``; batched inputs are ``NamedSharding``-ed along it and a
one-world function is ``vmap``-ed inside ``jax.shard_map`` (which, unlike plain ``vmap`` over
sharded inputs, keeps the sharding through MJX's factorizations). Reductions over the world
axis (a mean loss, its gradient) are left to XLA outside the mapped function.

Several hosts: call :func:`initialize_distributed` once per host before any other JAX work; it
calls ``jax.distributed.initialize()`` with the usual environment (``JAX_COORDINATOR_ADDRESS``,
``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID``, or what a cluster launcher JAX detects sets: SLURM,
Open MPI, ...). ``jax.devices()`` then lists every host's devices and the mesh spans them.

The commands (``armhand simulate`` on MJX, ``armhand tune``, ``armhand validate``,
``benchmarks/throughput.py``) take ``--devices N|all`` (default all): the world batch is padded to
a multiple of the device count with copies of its last world (:func:`pad_worlds`), which are run
and dropped from every output and loss (:func:`map_worlds_padded`), so results do not depend on
the device count beyond rounding.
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

    Runs ``jax.distributed.initialize(**kwargs)`` if ``kwargs`` are given,
    ``JAX_COORDINATOR_ADDRESS`` is set, or ``ARMHAND_DISTRIBUTED=1`` (a cluster launcher JAX
    detects: SLURM, Open MPI, ...). ``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID`` fill
    ``num_processes`` and ``process_id`` when given (jax itself reads only the address and
    otherwise asks the cluster launcher). Call it once per process, before any other JAX call.
    """
    wanted = bool(kwargs) or "JAX_COORDINATOR_ADDRESS" in os.environ or (
        os.environ.get("ARMHAND_DISTRIBUTED") == "1")
    if wanted:
        for key, env in (("num_processes", "JAX_NUM_PROCESSES"), ("process_id", "JAX_PROCESS_ID")):
            if key not in kwargs and os.environ.get(env, "").strip():
                try:
                    kwargs[key] = int(os.environ[env])
                except ValueError:
                    raise InputError(f"{env}={os.environ[env]!r}: expected an integer") from None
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


def _per_arg(in_axes: Any, args: tuple) -> tuple:
    return tuple(in_axes) if isinstance(in_axes, tuple | list) else (in_axes,) * len(args)


def _batched_leaves(args: tuple, in_axes: Any) -> list:
    """The leaves of ``args`` that ``in_axes`` (a prefix tree of 0/None) batches."""
    out: list = []

    def visit(ax, sub):
        if ax is not None:
            if ax != 0:
                raise InputError(f"the world axis must be axis 0, got in_axes={ax}")
            out.extend(jax.tree.leaves(sub))

    jax.tree.map(visit, _per_arg(in_axes, args), tuple(args), is_leaf=lambda x: x is None)
    return out


def batch_size(args: tuple, in_axes: Any = 0) -> int:
    """The world count of ``args``: the common leading size of the leaves ``in_axes`` batches."""
    sizes = {int(np.shape(lf)[0]) for lf in _batched_leaves(args, in_axes)}
    if len(sizes) != 1:
        raise InputError(f"batched inputs disagree on the number of worlds: {sorted(sizes)}")
    return sizes.pop()


def padded_size(n_worlds: int, n_devices: int) -> int:
    """``n_worlds`` rounded up to a multiple of ``n_devices``."""
    return -(-int(n_worlds) // int(n_devices)) * int(n_devices)


def pad_worlds(args: tuple, in_axes: Any, n_devices: int) -> tuple:
    """``args`` with every batched leaf padded along axis 0 to a multiple of ``n_devices`` by
    repeating its last world (copies of a real world: finite, like it). Drop the extra worlds
    from the outputs with ``x[:n_worlds]`` (see :func:`batch_size`)."""
    W = batch_size(args, in_axes)
    extra = padded_size(W, n_devices) - W
    if extra == 0:
        return tuple(args)

    def pad_leaf(x):
        x = jax.numpy.asarray(x)
        return jax.numpy.concatenate([x, jax.numpy.repeat(x[-1:], extra, axis=0)], axis=0)

    def visit(ax, sub):
        return sub if ax is None else jax.tree.map(pad_leaf, sub)

    return jax.tree.map(visit, _per_arg(in_axes, args), tuple(args), is_leaf=lambda x: x is None)


def _check_divisible(args, in_axes, n_dev: int) -> None:
    b = batch_size(args, in_axes)
    if b % n_dev:
        raise InputError(f"the world batch ({b}) must be a multiple of the number of "
                         f"devices ({n_dev}); use {padded_size(b, n_dev)} worlds, or pad with "
                         f"armhand_jax.parallel.pad_worlds")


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


def parse_devices(value: str | int | None) -> int | None:
    """``--devices`` as given (``N``, ``"all"`` or None) -> a device count (None: all)."""
    if value is None or (isinstance(value, str) and value.strip().lower() == "all"):
        return None
    try:
        n = int(value)
    except (TypeError, ValueError):
        raise InputError(f"--devices {value!r}: expected a positive integer or 'all'") from None
    if n < 1:
        raise InputError(f"--devices {value!r}: expected a positive integer or 'all'")
    return n


def device_mesh(value: str | int | None = "all") -> Mesh:
    """The world mesh of a ``--devices`` value (``"all"``/None: every device JAX sees, i.e.
    every local device, and every host's after :func:`initialize_distributed`)."""
    return world_mesh(parse_devices(value))


def map_worlds_padded(f: Callable, mesh: Mesh | None, in_axes: Any = 0) -> Callable:
    """:func:`map_worlds` for any world count: the batch is padded to a multiple of the mesh
    size (copies of the last world, :func:`pad_worlds`) and every output cut back to the
    ``W`` real worlds, so a reduction over the outputs sees exactly the unpadded batch."""
    mapped = map_worlds(f, mesh, in_axes)
    if mesh is None or mesh.size == 1:
        return mapped

    def run(*args):
        W = batch_size(args, in_axes)
        out = mapped(*pad_worlds(args, in_axes, mesh.size))
        return jax.tree.map(lambda x: x[:W], out)

    return run


def to_host(tree: Any) -> Any:
    """A (sharded) pytree as numpy arrays on this host; a global array spread over several
    hosts is gathered first (``multihost_utils.process_allgather``)."""
    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            from jax.experimental import multihost_utils

            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return np.asarray(x)

    return jax.tree.map(one, tree)


def place(args: tuple, in_axes: Any, mesh: Mesh | None) -> tuple:
    """``args`` put on ``mesh``: the leaves ``in_axes`` batches sharded along the world axis,
    the others replicated. Committed arrays (an ``mjx.Model`` lives on one device) must be
    placed so before they enter a jitted :func:`map_worlds` over several devices."""
    if mesh is None:
        return tuple(args)
    batched, rep = NamedSharding(mesh, P(AXIS)), NamedSharding(mesh, P())

    def visit(ax, sub):
        return jax.device_put(sub, rep if ax is None else batched)

    return jax.tree.map(visit, _per_arg(in_axes, args), tuple(args), is_leaf=lambda x: x is None)
