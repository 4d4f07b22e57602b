"""Export to, and import from, Minari (https://minari.farama.org), so other offline-RL tools
read our datasets and ours can be rebuilt from a Minari copy.

One Minari dataset holds every episode of every task, task-major: episode i is task
i // episodes_per_task. Each step's `infos["task_id"]` names its task, the last step of every
episode is a truncation (fixed horizons never terminate), and the Minari metadata key
`metadt_jax` keeps our metadata (env, split, task parameters, generator), from which
`import_minari` rebuilds and re-validates the [task, episode, time, dim] arrays.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
import warnings
from contextlib import contextmanager

import numpy as np

from metadt_jax.data.dataset import ARRAY_NAMES, DTYPES, OfflineDataset, validate_dataset
from metadt_jax.core.errors import DatasetError

METADATA_KEY = "metadt_jax"


@contextmanager
def _minari_root(root: str):
    """Minari reads its root from MINARI_DATASETS_PATH; set it for the call only."""
    previous = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = root
    try:
        yield
    finally:
        if previous is None:
            del os.environ["MINARI_DATASETS_PATH"]
        else:
            os.environ["MINARI_DATASETS_PATH"] = previous


def _spaces(metadata: dict):
    import gymnasium
    obs = gymnasium.spaces.Box(-np.inf, np.inf, (metadata["obs_dim"],), np.float32)
    act = gymnasium.spaces.Box(-1.0, 1.0, (metadata["act_dim"],), np.float32)
    return obs, act


def export_minari(dataset: OfflineDataset, dataset_id: str, root: str) -> str:
    """Writes `dataset` as Minari dataset `dataset_id` under `root`; returns its directory.
    The directory appears whole or not at all (built in a scratch root, then renamed)."""
    import minari
    from minari.data_collector import EpisodeBuffer
    n_tasks, n_episodes, horizon = dataset.rewards.shape
    final = os.path.join(root, dataset_id)
    if os.path.exists(final):
        raise DatasetError(f"Minari dataset {dataset_id} already exists under {root}; choose "
                           "another --id or remove it")
    if not np.array_equal(dataset.next_observations[:, :, :-1], dataset.observations[:, :, 1:]):
        raise DatasetError("Minari stores T + 1 observations per episode: next_observations[t] "
                           "must equal observations[t + 1], and in this dataset they differ")
    os.makedirs(root, exist_ok=True)
    buffers = []
    for task in range(n_tasks):
        for episode in range(n_episodes):
            obs = dataset.observations[task, episode]
            observations = np.concatenate([obs, dataset.next_observations[task, episode, -1:]])
            truncations = np.zeros(horizon, bool)
            truncations[-1] = True
            buffers.append(EpisodeBuffer(
                id=task * n_episodes + episode, observations=observations,
                actions=dataset.actions[task, episode],
                rewards=dataset.rewards[task, episode],
                terminations=dataset.terminals[task, episode], truncations=truncations,
                infos={"task_id": np.full(horizon + 1, task, np.int64)}))
    obs_space, act_space = _spaces(dataset.metadata)
    scratch = tempfile.mkdtemp(prefix=".minari-", dir=root)
    try:
        with _minari_root(scratch), warnings.catch_warnings():
            # Minari warns about every optional field left empty (eval env, permalink, ...).
            warnings.simplefilter("ignore", UserWarning)
            created = minari.create_dataset_from_buffers(
                dataset_id, buffers, observation_space=obs_space, action_space=act_space,
                algorithm_name=f"SAC ({dataset.metadata['dataset_type']})", author="metadt-jax",
                description=f"{dataset.metadata['env']} {dataset.metadata['dataset_type']}: "
                            f"{n_tasks} tasks x {n_episodes} episodes (task-major)",
                data_format="hdf5")
            created.storage.update_metadata({METADATA_KEY: json.dumps(dataset.metadata,
                                                                      sort_keys=True)})
        os.makedirs(os.path.dirname(final), exist_ok=True)
        os.replace(os.path.join(scratch, dataset_id), final)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return final


def import_minari(dataset_id: str, root: str) -> OfflineDataset:
    """Rebuilds an OfflineDataset from a Minari dataset written by `export_minari`; any
    defect raises DatasetError naming the dataset and the defect."""
    import minari
    if not os.path.isdir(os.path.join(root, dataset_id)):
        raise DatasetError(f"no Minari dataset {dataset_id} under {root}")
    try:
        with _minari_root(root):
            source = minari.load_dataset(dataset_id)
            raw = source.storage.metadata.get(METADATA_KEY)
            episodes = list(source.iterate_episodes())
    except Exception as err:  # h5py and minari raise many types on damaged files
        raise DatasetError(f"Minari dataset {dataset_id} under {root} cannot be read "
                           f"({type(err).__name__}: {str(err)[:120]})") from None
    if raw is None:
        raise DatasetError(f"Minari dataset {dataset_id} was not written by metadt-jax (no "
                           f"{METADATA_KEY!r} metadata): import needs its env and task split")
    metadata = json.loads(raw)
    n_tasks = len(metadata["split"]["train_ids"]) + len(metadata["split"]["test_ids"])
    if not episodes or len(episodes) % n_tasks:
        raise DatasetError(f"Minari dataset {dataset_id} has {len(episodes)} episodes; expected "
                           f"a positive multiple of its {n_tasks} tasks")
    per_task = len(episodes) // n_tasks
    columns = {name: [] for name in ARRAY_NAMES}
    for i, ep in enumerate(sorted(episodes, key=lambda e: e.id)):
        task_ids = np.asarray(ep.infos["task_id"])
        if not np.all(task_ids == i // per_task):
            raise DatasetError(f"Minari dataset {dataset_id}: episode {ep.id} is not task-major "
                               f"(task_id {task_ids[0]}, expected {i // per_task})")
        columns["observations"].append(ep.observations[:-1])
        columns["next_observations"].append(ep.observations[1:])
        columns["actions"].append(ep.actions)
        columns["rewards"].append(ep.rewards)
        columns["terminals"].append(ep.terminations)
    arrays = {}
    for name, parts in columns.items():
        if len({np.shape(p) for p in parts}) != 1:
            raise DatasetError(f"Minari dataset {dataset_id}: episodes differ in length")
        stacked = np.stack(parts)
        arrays[name] = stacked.reshape((n_tasks, per_task) + stacked.shape[1:])
    dataset = OfflineDataset(metadata=metadata,
                             **{n: np.asarray(a, DTYPES[n]) for n, a in arrays.items()})
    validate_dataset(f"Minari dataset {dataset_id}", dataset)
    return dataset

