"""Orbax checkpoints of pytrees, with a sidecar naming the config they belong to.

A checkpoint directory holds `tree/` (orbax), `meta.json` and `digests.json`, the SHA-256 of
every other file, taken before the checkpoint is renamed into place and checked before it is
read: a changed byte anywhere is a DamagedCheckpointError, never a silently wrong tree. It is
assembled under a staging name of its own (process and random suffix, so that concurrent runs
never share one) and renamed into place; a directory without `meta.json` is ignored. Typed
PRNG keys are stored as their key data and rewrapped on restore; empty arrays are rebuilt from
the target.

Long stages save their whole training state to `<final>.partial` at intervals
(`save_tree(..., meta={"done": n})`) and resume from it when restarted with the same command.
"""
from __future__ import annotations

import hashlib
import json
import os
import secrets
import shutil
import sys
from typing import Any, Dict, Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from metadt_jax.core.errors import CheckpointError, DamagedCheckpointError, MetaDTError
from metadt_jax.core.io import storage_error, write_json

DIGESTS = "digests.json"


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


def _file_digests(directory: str) -> Dict[str, str]:
    """SHA-256 of every file below `directory` but the digests file, by relative path."""
    digests = {}
    for root, _, files in os.walk(directory):
        for name in files:
            path = os.path.join(root, name)
            rel = os.path.relpath(path, directory)
            if rel != DIGESTS:
                sha = hashlib.sha256()
                with open(path, "rb") as f:
                    for block in iter(lambda: f.read(1 << 22), b""):
                        sha.update(block)
                digests[rel] = sha.hexdigest()
    return digests


def _staging_name(directory: str, kind: str) -> str:
    return f"{directory}.{kind}-{os.getpid()}-{secrets.token_hex(4)}"


def save_tree(directory: str, tree, meta: dict) -> None:
    """Writes beside `directory` and swaps it in, so a kill mid-save keeps the previous
    checkpoint complete (only the instant between two renames leaves none). A write the file
    system refuses (a full disk) leaves no staging folder and raises StorageError."""
    directory = os.path.abspath(directory)
    staging, previous = _staging_name(directory, "tmp"), _staging_name(directory, "old")
    try:
        os.makedirs(staging)
        checkpointer = ocp.StandardCheckpointer()
        try:
            checkpointer.save(os.path.join(staging, "tree"), _storable(tree))
            checkpointer.wait_until_finished()
        finally:
            checkpointer.close()
        write_json(os.path.join(staging, "meta.json"), meta)
        write_json(os.path.join(staging, DIGESTS), {"sha256": _file_digests(staging)})
        if os.path.exists(directory):
            os.rename(directory, previous)
        os.rename(staging, directory)
    except OSError as err:
        raise storage_error(directory, err) from None
    except (MetaDTError, KeyboardInterrupt):
        raise
    except Exception as err:   # orbax reports a refused write (RESOURCE_EXHAUSTED) its own way
        raise storage_error(directory, OSError(f"{type(err).__name__}: "
                                               f"{str(err).splitlines()[0][:200]}")) from None
    finally:
        for path in (staging, previous):
            shutil.rmtree(path, ignore_errors=True)


def has_checkpoint(directory: str) -> bool:
    return os.path.isfile(os.path.join(directory, "meta.json"))


def verify_checkpoint(directory: str) -> None:
    """Raises DamagedCheckpointError if a file of the checkpoint differs from what was
    written (its digest), is missing, or if the digests themselves cannot be read. A
    checkpoint written before digests existed has none to check."""
    path = os.path.join(directory, DIGESTS)
    if not os.path.exists(path):
        return
    try:
        with open(path) as f:
            recorded = json.load(f)["sha256"]
        assert isinstance(recorded, dict)
    except (OSError, ValueError, KeyError, TypeError, AssertionError):
        raise DamagedCheckpointError(f"checkpoint {directory} is damaged: {DIGESTS} cannot be "
                                     f"read") from None
    actual = _file_digests(directory)
    bad = [rel for rel in sorted(recorded) if actual.get(rel) != recorded[rel]]
    if bad:
        raise DamagedCheckpointError(f"checkpoint {directory} is damaged: {bad[0]} "
                                     f"{'is missing' if bad[0] not in actual else 'changed'} "
                                     f"since it was written")


def load_tree(directory: str, target, expected_hash: str) -> Tuple[Any, dict]:
    """Restores a tree shaped like `target` (arrays or ShapeDtypeStructs, keys included) and
    its meta, after checking every file's digest; raises DamagedCheckpointError if a file
    changed, CheckpointError if it was made for another config or cannot be read."""
    directory = os.path.abspath(directory)
    verify_checkpoint(directory)
    try:
        with open(os.path.join(directory, "meta.json")) as f:
            meta = json.load(f)
    except (OSError, ValueError) as err:
        raise CheckpointError(f"checkpoint {directory} has no readable meta.json ({err})") from None
    if meta.get("config_hash") != expected_hash:
        raise CheckpointError(f"checkpoint {directory} was made for config "
                              f"{meta.get('config_hash')!r}, this run has {expected_hash!r}")
    abstract = jax.tree.map(_abstract, target)
    checkpointer = ocp.StandardCheckpointer()
    try:
        raw = checkpointer.restore(os.path.join(directory, "tree"), abstract)
    except Exception as err:  # orbax raises many types for a damaged or mismatched tree
        raise CheckpointError(f"checkpoint {directory} cannot be restored for this config "
                              f"({type(err).__name__}: {str(err)[:160]})") from None
    finally:
        checkpointer.close()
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
    """The saved training state of an interrupted stage, or None if there is none or it is
    damaged (then it is removed, with a warning, and the stage starts over)."""
    if not has_checkpoint(directory):
        return None
    try:
        return load_tree(directory, target, expected_hash)
    except DamagedCheckpointError as err:
        print(f"[cache] warning: {err}; starting the stage over", file=sys.stderr, flush=True)
        remove(directory)
        return None


def remove(directory: str) -> None:
    if os.path.exists(directory):
        shutil.rmtree(directory)
