"""Datasets made in the test (random states, per-kind rewards) where a test needs a run's data
but not SAC's: the data stage finds them in the cache and trains nothing."""
import os

import numpy as np

from metadt_jax.cache import data_stage_hash, dataset_path
from metadt_jax.data.dataset import make_dataset, save_dataset


def write_synthetic_datasets(cfg, env, cache, seed=0):
    """The three datasets of cfg in `cache`, made here (random states, rewards per task), with
    the data stage's record of R_random and the Expert's score: the run skips SAC."""
    rng = np.random.default_rng(seed)
    n_tasks, n_ep, T = env.n_train_tasks + env.n_test_tasks, cfg.data.episodes_per_task, \
        env.episode_len
    sac = {"random_return": rng.uniform(-400, -300, n_tasks).tolist(),
           "expert_return": rng.uniform(-60, -20, n_tasks).tolist()}
    for i, kind in enumerate(("medium", "expert", "mixed")):
        states = rng.normal(size=(n_tasks, n_ep, T + 1, env.obs_dim)).astype(np.float32)
        arrays = {"observations": states[:, :, :-1], "next_observations": states[:, :, 1:],
                  "actions": rng.uniform(-1, 1, (n_tasks, n_ep, T, env.act_dim)),
                  "rewards": rng.normal(-1.0 + 0.5 * i, 0.3, (n_tasks, n_ep, T)),
                  "terminals": np.zeros((n_tasks, n_ep, T), bool)}
        data = make_dataset(arrays, env=env, dataset_type=kind,
                            split_json=env.task_split().to_json(),
                            generator={"hash": data_stage_hash(env, cfg.sac, cfg.data)},
                            extra={"sac": sac})
        path = dataset_path(cache, cfg, kind, env)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        save_dataset(path, data)
