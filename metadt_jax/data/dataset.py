"""The offline dataset format (FORMAT_VERSION) and its atomic save / validated load.

One `.npz` file (a zip archive) holds, for all tasks of a benchmark (train and test; training
code reads only `train_ids`):
    observations       float32 [task, episode, time, obs_dim]   s_t
    actions            float32 [task, episode, time, act_dim]   a_t
    rewards            float32 [task, episode, time]            r_t
    next_observations  float32 [task, episode, time, obs_dim]   s_{t+1}
    terminals          bool    [task, episode, time]            all False (fixed horizons)
and `metadata.json`: format_version, env, dataset_type, obs_dim, act_dim, episode_len,
task split (seed, train_ids, test_ids, task parameters), per-task return statistics, the
generator config, and a sha256 of every array. Loading checks all of it.
"""
from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import zipfile
from typing import Any, Dict, Optional

import numpy as np

from metadt_jax.core.errors import DatasetError
from metadt_jax.core.io import atomic_path

FORMAT_VERSION = 1
ARRAY_NAMES = ("observations", "actions", "rewards", "next_observations", "terminals")
DTYPES = {"observations": np.float32, "actions": np.float32, "rewards": np.float32,
           "next_observations": np.float32, "terminals": np.bool_}
_REQUIRED_METADATA = ("format_version", "env", "dataset_type", "obs_dim", "act_dim",
                      "episode_len", "split", "return_stats", "generator", "sha256")


@dataclasses.dataclass(frozen=True)
class OfflineDataset:
    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    terminals: np.ndarray
    metadata: Dict[str, Any]

    @property
    def train_ids(self) -> np.ndarray:
        return np.asarray(self.metadata["split"]["train_ids"])

    @property
    def test_ids(self) -> np.ndarray:
        return np.asarray(self.metadata["split"]["test_ids"])

    def tasks_view(self, ids) -> Dict[str, np.ndarray]:
        """Arrays of the given task ids only, e.g. `tasks_view(train_ids)` for training."""
        ids = np.asarray(ids)
        return {name: getattr(self, name)[ids] for name in ARRAY_NAMES}

    def episode_returns(self) -> np.ndarray:
        return self.rewards.sum(-1)   # [task, episode]


def return_stats(rewards: np.ndarray) -> Dict[str, list]:
    returns = rewards.sum(-1)
    return {"mean": returns.mean(1).tolist(), "std": returns.std(1).tolist(),
            "min": returns.min(1).tolist(), "max": returns.max(1).tolist()}


def _sha256(array: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(array).tobytes()).hexdigest()


def make_dataset(arrays: Dict[str, np.ndarray], *, env, dataset_type: str, split_json: dict,
                 generator: dict, extra: Optional[dict] = None) -> OfflineDataset:
    arrays = {name: np.asarray(arrays[name], dtype=DTYPES[name]) for name in ARRAY_NAMES}
    metadata = {
        "format_version": FORMAT_VERSION, "env": env.name, "dataset_type": dataset_type,
        "obs_dim": env.obs_dim, "act_dim": env.act_dim, "episode_len": env.episode_len,
        "split": split_json, "return_stats": return_stats(arrays["rewards"]),
        "generator": generator, "sha256": {n: _sha256(a) for n, a in arrays.items()},
        **(extra or {}),
    }
    return OfflineDataset(metadata=metadata, **arrays)


def save_dataset(path: str, dataset: OfflineDataset) -> None:
    """Writes the archive atomically: under `path` there is either the old file or the new.
    Stored, not deflated: Cheetah-Vel MJX trajectories deflate only to 0.89-0.92 of their size,
    and deflating costs twenty times the write (docs/performance.md)."""
    with atomic_path(path) as tmp:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as archive:
            for name in ARRAY_NAMES:
                buffer = io.BytesIO()
                np.save(buffer, getattr(dataset, name), allow_pickle=False)
                archive.writestr(f"{name}.npy", buffer.getvalue())
            archive.writestr("metadata.json", json.dumps(dataset.metadata, sort_keys=True))


def load_dataset(path: str, *, env=None, dataset_type: Optional[str] = None) -> OfflineDataset:
    """Reads and checks a dataset; any defect raises DatasetError naming the file and the defect.

    With `env`, also checks the env name, dims and horizon; with `dataset_type`, the type.
    """
    try:
        with zipfile.ZipFile(path) as archive:
            members = set(archive.namelist())
            missing = {"metadata.json", *(f"{n}.npy" for n in ARRAY_NAMES)} - members
            if missing:
                raise DatasetError(f"dataset {path} is not a metadt-jax dataset: missing "
                                   f"{', '.join(sorted(missing))}")
            metadata = json.loads(archive.read("metadata.json"))
            arrays = {name: np.load(io.BytesIO(archive.read(f"{name}.npy")), allow_pickle=False)
                      for name in ARRAY_NAMES}
    except DatasetError:
        raise
    except FileNotFoundError:
        raise DatasetError(f"dataset {path} does not exist") from None
    except IsADirectoryError:
        raise DatasetError(f"dataset {path} is a directory, expected a .npz file") from None
    except Exception as err:  # zip, zlib, json and npy decoders raise many types on bad bytes
        raise DatasetError(f"dataset {path} is corrupt or truncated ({type(err).__name__}: "
                           f"{str(err)[:120]})") from None
    validate_dataset(path, OfflineDataset(metadata=metadata, **arrays))
    if env is not None:
        expected = (env.name, env.obs_dim, env.act_dim, env.episode_len)
        found = (metadata["env"], metadata["obs_dim"], metadata["act_dim"],
                 metadata["episode_len"])
        if expected != found:
            raise DatasetError(f"dataset {path} is for env {found[0]!r} (obs {found[1]}, act "
                               f"{found[2]}, T {found[3]}); this run needs {expected[0]!r} (obs "
                               f"{expected[1]}, act {expected[2]}, T {expected[3]})")
        n_tasks = env.n_train_tasks + env.n_test_tasks
        if arrays["rewards"].shape[0] != n_tasks:
            raise DatasetError(f"dataset {path} has {arrays['rewards'].shape[0]} tasks; "
                               f"{env.name} has {n_tasks}")
    if dataset_type is not None and metadata["dataset_type"] != dataset_type:
        raise DatasetError(f"dataset {path} is of type {metadata['dataset_type']!r}; this run "
                           f"needs {dataset_type!r}")
    return OfflineDataset(metadata=metadata, **arrays)


def validate_dataset(path: str, dataset: OfflineDataset) -> None:
    """Metadata, format version, shapes, dtypes, checksums and the split; raises DatasetError
    naming `path` (a file, or any label of where the dataset came from)."""
    metadata = dataset.metadata
    _check_metadata(path, metadata)
    if metadata["format_version"] != FORMAT_VERSION:
        raise DatasetError(f"dataset {path} has format version {metadata['format_version']!r}; "
                           f"this metadt-jax reads version {FORMAT_VERSION}: regenerate it")
    _check_arrays(path, metadata, {name: getattr(dataset, name) for name in ARRAY_NAMES})


def _check_metadata(path: str, metadata: Any) -> None:
    if not isinstance(metadata, dict):
        raise DatasetError(f"dataset {path} has malformed metadata (not a JSON object)")
    missing = [k for k in _REQUIRED_METADATA if k not in metadata]
    if missing:
        raise DatasetError(f"dataset {path} metadata lacks {', '.join(missing)}")
    split = metadata["split"]
    if not (isinstance(split, dict) and "train_ids" in split and "test_ids" in split):
        raise DatasetError(f"dataset {path} metadata has no train/test split")
    for key in ("obs_dim", "act_dim", "episode_len"):
        if not isinstance(metadata[key], int) or metadata[key] < 1:
            raise DatasetError(f"dataset {path} metadata {key} must be a positive integer; got "
                               f"{metadata[key]!r}")


def _check_arrays(path: str, metadata: dict, arrays: Dict[str, np.ndarray]) -> None:
    obs_dim, act_dim, horizon = metadata["obs_dim"], metadata["act_dim"], metadata["episode_len"]
    rewards = arrays["rewards"]
    if rewards.ndim != 3 or rewards.shape[2] != horizon:
        raise DatasetError(f"dataset {path}: rewards must be [task, episode, {horizon}]; got "
                           f"shape {rewards.shape}")
    n_tasks, n_episodes = rewards.shape[:2]
    expected = {"observations": (n_tasks, n_episodes, horizon, obs_dim),
                "actions": (n_tasks, n_episodes, horizon, act_dim),
                "rewards": (n_tasks, n_episodes, horizon),
                "next_observations": (n_tasks, n_episodes, horizon, obs_dim),
                "terminals": (n_tasks, n_episodes, horizon)}
    for name, shape in expected.items():
        array = arrays[name]
        if array.shape != shape:
            raise DatasetError(f"dataset {path}: {name} must have shape {shape}; got "
                               f"{array.shape}")
        if array.dtype != DTYPES[name]:
            raise DatasetError(f"dataset {path}: {name} must be {np.dtype(DTYPES[name])}; got "
                               f"{array.dtype}")
        if metadata["sha256"].get(name) != _sha256(array):
            raise DatasetError(f"dataset {path}: {name} does not match its recorded checksum")
        if array.dtype != np.bool_ and not np.isfinite(array).all():
            raise DatasetError(f"dataset {path}: {name} holds NaN or inf")
    ids = list(metadata["split"]["train_ids"]) + list(metadata["split"]["test_ids"])
    if sorted(ids) != list(range(n_tasks)):
        raise DatasetError(f"dataset {path}: train_ids + test_ids must cover tasks 0..{n_tasks - 1}"
                           " exactly once")
