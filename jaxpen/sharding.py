"""Scale-out of batched runs: shard a batch (velocities, parameter sets) across JAX devices.

``sharded_vmap(fn)`` behaves like ``jax.vmap(fn)`` but lays the batch axis over every device
JAX sees — one GPU, several GPUs, CPU host devices
(``XLA_FLAGS=--xla_force_host_platform_device_count=N``), or the devices of several hosts after
``jax.distributed.initialize()`` (every process passes the same full batch; each device
computes its slice).  A batch that does not divide by the device count is padded by repeating
its last member, and the padding is dropped from the result.
"""

from __future__ import annotations

from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

__all__ = ["sharded_vmap", "batch_mesh"]


def batch_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1D device mesh with the axis name ``"batch"`` over ``devices`` (default: all)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.array(devices), ("batch",))


def _global_array(x, sharding):
    x = np.asarray(x)
    # make_array_from_callback works the same on one host and on several (each process holds
    # the full batch and hands every addressable device its slice).
    return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])


def sharded_vmap(fn: Callable, in_axes: int | None | Sequence[int | None] = 0,
                 devices: Sequence[jax.Device] | None = None) -> Callable:
    """``jax.vmap(fn, in_axes)`` with the batch axis sharded across ``devices``.

    Args:
        fn: the per-member function (e.g. ``lambda v: peak_force(simulate(cfg, params, v))``).
        in_axes: as for ``jax.vmap`` but only ``0`` (batched along the leading axis) or ``None``
            (broadcast, replicated on every device) per positional argument; pytrees allowed.
        devices: devices to use (default: ``jax.devices()``).

    Returns:
        A function of the same arguments returning the batched outputs as NumPy-convertible
        JAX arrays, equal to ``jax.vmap(fn, in_axes)(*args)``.
    """

    def run(*args):
        mesh = batch_mesh(devices)
        n_dev = mesh.devices.size
        axes = in_axes if isinstance(in_axes, (tuple, list)) else (in_axes,) * len(args)
        if len(axes) != len(args):
            raise ValueError(f"in_axes has {len(axes)} entries for {len(args)} arguments")
        sizes = {leaf.shape[0] for a, ax in zip(args, axes) if ax == 0
                 for leaf in jax.tree_util.tree_leaves(a)}
        if len(sizes) != 1:
            raise ValueError(f"batched arguments must share one leading size, got {sorted(sizes)}")
        (n,) = sizes
        n_pad = -n % n_dev
        batch_sharding = NamedSharding(mesh, PartitionSpec("batch"))
        replicated = NamedSharding(mesh, PartitionSpec())

        def place(a, ax):
            if ax == 0:
                def leaf(x):
                    x = np.asarray(x)
                    if n_pad:
                        x = np.concatenate([x, np.repeat(x[-1:], n_pad, axis=0)], axis=0)
                    return _global_array(x, batch_sharding)
            elif ax is None:
                def leaf(x):
                    return _global_array(np.asarray(x), replicated)
            else:
                raise ValueError("sharded_vmap supports in_axes of 0 or None only")
            return jax.tree_util.tree_map(leaf, a)

        placed = [place(a, ax) for a, ax in zip(args, axes)]
        out = jax.jit(jax.vmap(fn, in_axes=tuple(axes)))(*placed)
        return jax.tree_util.tree_map(lambda y: y[:n] if jnp.ndim(y) else y, out)

    return run


