"""Orbax checkpoints of parameter pytrees, with a sidecar naming the config they belong to.

A checkpoint directory holds `params/` (orbax, written to a temporary name and renamed by
orbax, so a half-written one is never taken as valid) and `meta.json` (written atomically,
last): a directory without `meta.json` is an unfinished save and is ignored.
"""
from __future__ import annotations

import json
import os
import shutil

import orbax.checkpoint as ocp

from metadt_jax.errors import CheckpointError
from metadt_jax.io import write_json


def save_params(directory: str, params, meta: dict) -> None:
    directory = os.path.abspath(directory)
    if os.path.exists(directory):
        shutil.rmtree(directory)
    os.makedirs(directory)
    checkpointer = ocp.StandardCheckpointer()
    checkpointer.save(os.path.join(directory, "params"), params)
    checkpointer.wait_until_finished()
    write_json(os.path.join(directory, "meta.json"), meta)


def has_checkpoint(directory: str) -> bool:
    return os.path.isfile(os.path.join(directory, "meta.json"))


def load_params(directory: str, target, expected_hash: str):
    """Restores params shaped like `target` (arrays or ShapeDtypeStructs); raises CheckpointError if the checkpoint was made
    for another config or cannot be read."""
    directory = os.path.abspath(directory)
    try:
        with open(os.path.join(directory, "meta.json")) as f:
            meta = json.load(f)
    except (OSError, ValueError) as err:
        raise CheckpointError(f"checkpoint {directory} has no readable meta.json ({err})") from None
    if meta.get("config_hash") != expected_hash:
        raise CheckpointError(f"checkpoint {directory} was made for config "
                              f"{meta.get('config_hash')!r}, this run has {expected_hash!r}")
    try:
        return ocp.StandardCheckpointer().restore(os.path.join(directory, "params"), target)
    except Exception as err:  # orbax raises many types for a damaged or mismatched tree
        raise CheckpointError(f"checkpoint {directory} cannot be restored for this config "
                              f"({type(err).__name__}: {str(err)[:160]})") from None
