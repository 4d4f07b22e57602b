"""Orbax checkpoints of pytrees, with a sidecar naming the config they belong to.

A checkpoint directory holds `tree/` (orbax) and `meta.json`; it is assembled under a staging
name and renamed into place, and a directory without `meta.json` is ignored. Typed PRNG keys
are stored as their key data and rewrapped on restore; empty arrays are rebuilt from the
target.

Long stages save their whole training state to `<final>.partial` at intervals
(`save_tree(..., meta={"done": n})`) and resume from it when restarted with the same command.
"""
from __future__ import annotations

import json
import os
import shutil
from typing import Any, Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from metadt_jax.core.errors import CheckpointError
from metadt_jax.core.io import write_json


def _is_key(x) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _storable(tree):
    """Keys as key data; empty arrays (orbax refuses them, and mjx.Data has some) as a scalar
    placeholder, rebuilt from the target's shape on restore."""
    def one(x):
        if _is_key(x):
            return jax.random.key_data(x)
        return jnp.zeros((), x.dtype) if x.size == 0 else x
    return jax.tree.map(one, tree)


def _abstract(x):
    """The restore target of one leaf: a host (numpy) array, so a tree restores on any machine
    whatever device its checkpoint names (a GPU run's tree on a CPU); `_placement` then puts
    it on a device."""
    if _is_key(x):
        return np.empty(x.shape + (2,), np.uint32)
    return np.empty(() if x.size == 0 else x.shape, x.dtype)


def _placement(target):
    """Where a restored leaf goes: onto the target's sharding where that is fixed (a committed
    array, or a ShapeDtypeStruct naming one, as in data-parallel runs), else onto the default
    device uncommitted, as a freshly computed array is. jit tells the two apart, so only then
    do programs compiled for the fresh inputs (compile_ahead, the persistent XLA cache) serve
    restored ones: a resumed stage or a run whose models come from disk compiles nothing
    again."""
    sharding = getattr(target, "sharding", None)
    if sharding is None or not getattr(target, "committed", True):
        return jnp.asarray
    return lambda x: jax.device_put(x, sharding)


def _rebuild(target, x):
    if target.size == 0 and not _is_key(target):
        return jnp.zeros(target.shape, target.dtype)
    x = _placement(target)(x)
    return jax.random.wrap_key_data(x) if _is_key(target) else x


def save_tree(directory: str, tree, meta: dict) -> None:
    """Writes beside `directory` and swaps it in, so a kill mid-save keeps the previous
    checkpoint complete (only the instant between two renames leaves none)."""
    directory = os.path.abspath(directory)
    staging, previous = directory + ".tmp", directory + ".old"
    for path in (staging, previous):
        if os.path.exists(path):
            shutil.rmtree(path)
    os.makedirs(staging)
    checkpointer = ocp.StandardCheckpointer()
    checkpointer.save(os.path.join(staging, "tree"), _storable(tree))
    checkpointer.wait_until_finished()
    write_json(os.path.join(staging, "meta.json"), meta)
    if os.path.exists(directory):
        os.rename(directory, previous)
    os.rename(staging, directory)
    if os.path.exists(previous):
        shutil.rmtree(previous)


def has_checkpoint(directory: str) -> bool:
    return os.path.isfile(os.path.join(directory, "meta.json"))


def load_tree(directory: str, target, expected_hash: str) -> Tuple[Any, dict]:
    """Restores a tree shaped like `target` (arrays or ShapeDtypeStructs, keys included) and
    its meta; raises CheckpointError if it was made for another config or cannot be read."""
    directory = os.path.abspath(directory)
    try:
        with open(os.path.join(directory, "meta.json")) as f:
            meta = json.load(f)
    except (OSError, ValueError) as err:
        raise CheckpointError(f"checkpoint {directory} has no readable meta.json ({err})") from None
    if meta.get("config_hash") != expected_hash:
        raise CheckpointError(f"checkpoint {directory} was made for config "
                              f"{meta.get('config_hash')!r}, this run has {expected_hash!r}")
    abstract = jax.tree.map(_abstract, target)
    try:
        raw = ocp.StandardCheckpointer().restore(os.path.join(directory, "tree"), abstract)
    except Exception as err:  # orbax raises many types for a damaged or mismatched tree
        raise CheckpointError(f"checkpoint {directory} cannot be restored for this config "
                              f"({type(err).__name__}: {str(err)[:160]})") from None
    # Host targets take the saved shapes as they are: compare them with this config's.
    for (path, want), got in zip(jax.tree_util.tree_leaves_with_path(abstract),
                                 jax.tree.leaves(raw)):
        if np.shape(got) != want.shape:
            raise CheckpointError(f"checkpoint {directory} cannot be restored for this config "
                                  f"({jax.tree_util.keystr(path)} is saved with shape "
                                  f"{np.shape(got)}, this config needs {want.shape})")
    tree = jax.tree.map(_rebuild, target, raw)
    return tree, meta


def load_partial(directory: str, target, expected_hash: str) -> Optional[Tuple[Any, dict]]:
    """The saved training state of an interrupted stage, or None if there is none."""
    if not has_checkpoint(directory):
        return None
    return load_tree(directory, target, expected_hash)


def remove(directory: str) -> None:
    if os.path.exists(directory):
        shutil.rmtree(directory)
