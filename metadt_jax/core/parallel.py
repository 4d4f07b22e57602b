"""Data-parallel training with jax.sharding: the sampled batch is split across devices along
its batch axis and the parameters are replicated, so XLA's SPMD partitioner runs each
device's share of the forward and backward pass and all-reduces the gradients. Every sampled
index is the same as on one device; only the order of float additions differs.

Multi-host: call `jax.distributed.initialize()` (coordinator address, process count and id
from the cluster's environment) in every process before anything else; `jax.devices()` then
lists all hosts' devices and the same mesh spans them (README: CLI, `--devices`).
"""
from __future__ import annotations

import os
from typing import Any, Callable, NamedTuple

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from metadt_jax.core.errors import ConfigError

BATCH_AXIS = "data"


class DataParallel(NamedTuple):
    n_devices: int
    constrain: Callable[[Any], Any]   # pytree of [batch, ...] arrays -> split along batch
    replicate: Callable[[Any], Any]   # pytree -> a copy on every device


def identity(tree):
    return tree


SINGLE_DEVICE = DataParallel(1, identity, identity)


def data_parallel(n_devices: int, batch_sizes=()) -> DataParallel:
    """A batch split over the first `n_devices` devices (0 = all). Every batch size must be a
    multiple of the device count."""
    available = jax.devices()
    n = len(available) if n_devices == 0 else n_devices
    if not 1 <= n <= len(available):
        raise ConfigError(f"--devices must be in [0, {len(available)}] (0 = all "
                          f"{len(available)} {available[0].platform} devices); got {n_devices}")
    if n == 1:
        return SINGLE_DEVICE
    for name, size in batch_sizes:
        if size % n:
            raise ConfigError(f"{name} must be a multiple of the {n} devices; got {size}")
    mesh = Mesh(np.array(available[:n]), (BATCH_AXIS,))

    def constrain(tree):
        split = lambda x: jax.lax.with_sharding_constraint(
            x, NamedSharding(mesh, PartitionSpec(BATCH_AXIS, *([None] * (x.ndim - 1)))))
        return jax.tree.map(split, tree)

    def replicate(tree):
        return jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))

    return DataParallel(n, constrain, replicate)


def device_memory_bytes(device=None) -> float:
    """Memory the device can hold: an accelerator's allocator limit, or the host's physical
    memory for a CPU (whose memory_stats says none)."""
    device = device or jax.devices()[0]
    stats = device.memory_stats() if hasattr(device, "memory_stats") else None
    if stats and stats.get("bytes_limit"):
        return float(stats["bytes_limit"])
    return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
