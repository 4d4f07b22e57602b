"""Stage 1 of every run, the data stage: the medium, expert and mixed datasets from the cache,
or rolled out of the dataset policies, which the Medium rule picks from SAC's scored
checkpoints, which SAC trains only when the cache holds none of them (paper App. B.2); and its
report (`experiments.run --datasets-only`)."""
from __future__ import annotations

import os
import sys
import time
from typing import List

import jax
import numpy as np

from metadt_jax.cache import (data_stage_hash, dataset_path, policies_file, sac_partial_dir,
                              sac_record_path, sac_scores_path, sac_stage_hash)
from metadt_jax.collect.build_datasets import (load_dataset_policies, load_sac_record,
                                               load_sac_scores, rollout_datasets,
                                               save_dataset_policies, save_sac_record,
                                               save_sac_scores, score_sac_record,
                                               select_dataset_policies,
                                               tasks_expert_not_above_random, train_sac_record)
from metadt_jax.configs import RunConfig
from metadt_jax.core.checkpoint import remove
from metadt_jax.core.errors import NonFiniteError
from metadt_jax.core.locks import exclusive
from metadt_jax.data.dataset import OfflineDataset, load_dataset, save_dataset


def ensure_sac_record(cfg: RunConfig, env, cache: str, progress: bool,
                      checkpoint_every_s: float = 30.0, log_dir: str | None = None
                      ) -> tuple:
    """SAC and its checkpoint scores, unless kept in the cache: (SACRecord, trained now).
    SAC's state is saved beside the record while it trains (an interrupted run resumes); its
    checkpoints are written before they are scored and its state removed then, so a run
    stopped while scoring scores them again without SAC. Runs sharing the cache wait for the
    one making the record."""
    path = sac_record_path(cache, cfg, env)
    scores_path = sac_scores_path(path, cfg.sac)
    sac_hash, split = sac_stage_hash(env, cfg.sac, cfg.data), env.task_split()

    def keep(trained):
        save_sac_record(path, trained, sac_hash, split)
        remove(sac_partial_dir(path))

    with exclusive(path, "SAC's checkpoints", progress):
        if not os.path.exists(path):
            record = train_sac_record(env, split, cfg.sac, cfg.data, progress,
                                      sac_partial_dir(path), checkpoint_every_s, log_dir, keep)
            save_sac_scores(scores_path, record, sac_hash)
            return record, True
        trained = load_sac_record(path, sac_hash, split)
        if os.path.exists(scores_path):
            return load_sac_scores(scores_path, trained, sac_hash), False
        record = score_sac_record(env, split, cfg.sac, cfg.data, trained)
        save_sac_scores(scores_path, record, sac_hash)
        return record, False


def ensure_datasets(cfg: RunConfig, env, cache: str, progress: bool,
                    checkpoint_every_s: float = 30.0, log_dir: str | None = None
                    ) -> OfflineDataset:
    """Stage 1: the medium, expert and mixed datasets, unless already on disk. They are rolled
    out of the dataset policies (`policies.npz` beside them: each task's Medium and Expert SAC
    actor), so a cache that holds the few-MB policies file alone regenerates the datasets in
    seconds. Without it the Medium rule picks them from the SAC run's checkpoints
    (`ensure_sac_record`), which SAC trains only when the cache does not hold them: datasets
    of another Medium rule cost no SAC."""
    paths = {t: dataset_path(cache, cfg, t, env) for t in ("medium", "expert", "mixed")}
    with exclusive(os.path.dirname(paths["medium"]), "the datasets", progress):
        _make_datasets(cfg, env, cache, progress, checkpoint_every_s, log_dir, paths)
    dataset = load_dataset(paths[cfg.dataset], env=env, dataset_type=cfg.dataset)
    unlearned = sac_unlearned_tasks(dataset)
    if unlearned:
        # A warning about the data themselves, so also under --quiet and for cached datasets.
        print(f"[datasets] warning: SAC's last checkpoint scored no better than the random "
              f"policy on {len(unlearned)} of {len(dataset.rewards)} tasks (ids {unlearned}): "
              "their Medium and Expert data are not those of a learned policy; train SAC "
              "longer (sac.total_steps)", file=sys.stderr, flush=True)
    return dataset


def _make_datasets(cfg: RunConfig, env, cache: str, progress: bool, checkpoint_every_s: float,
                   log_dir: str | None, paths: dict) -> None:
    """The three datasets at `paths` (type -> file), unless all are there."""
    if all(os.path.exists(p) for p in paths.values()):
        return
    policies_path = policies_file(os.path.dirname(paths["medium"]))
    data_hash = data_stage_hash(env, cfg.sac, cfg.data)
    split = env.task_split()
    if os.path.exists(policies_path):
        policies = load_dataset_policies(policies_path, data_hash, split)
        source = f"policies from {policies_path}"
    else:
        record, trained = ensure_sac_record(cfg, env, cache, progress, checkpoint_every_s,
                                            log_dir)
        policies = select_dataset_policies(record, cfg.sac, cfg.data)
        save_dataset_policies(policies_path, policies, data_hash, split)
        source = (_sac_parts(record.summary) if trained else
                  f"SAC checkpoints from {sac_record_path(cache, cfg, env)} (no SAC)")
    t0 = time.perf_counter()
    datasets = rollout_datasets(env, split, cfg.sac, cfg.data, policies)
    t_rollouts, t0 = time.perf_counter() - t0, time.perf_counter()
    for name, path in paths.items():
        save_dataset(path, datasets[name])
    if progress:
        print(f"[datasets] {source}, rollouts {t_rollouts:.1f} s, writes "
              f"{time.perf_counter() - t0:.1f} s; Medium: "
              f"{policies.summary.get('medium_rule', 'as recorded')}", file=sys.stderr,
              flush=True)


def sac_unlearned_tasks(dataset: OfflineDataset) -> List[int]:
    """Task ids whose SAC Expert scored no better than the random policy, from the data
    stage's record in the dataset's metadata (none for data made elsewhere, which lack it)."""
    summary = dataset.metadata.get("sac")
    return tasks_expert_not_above_random(summary) if summary else []


def dataset_report(cfg: RunConfig, env, cache: str, progress: bool,
                   checkpoint_every_s: float = 30.0, log_dir: str | None = None) -> dict:
    """The data stage on its own (`experiments.run --datasets-only`): makes the medium, expert
    and mixed datasets unless cached (`ensure_datasets`) and returns what they hold: the mean
    episode return of each type per task and over the training and test tasks, beside the
    data stage's record of R_random, the Expert's score and the Medium pick per task."""
    t0 = time.perf_counter()
    loaded = {cfg.dataset: ensure_datasets(cfg, env, cache, progress, checkpoint_every_s, log_dir)}
    seconds = time.perf_counter() - t0
    sac = loaded[cfg.dataset].metadata.get("sac", {})
    per_type = {}
    for kind in ("medium", "expert", "mixed"):
        path = dataset_path(cache, cfg, kind, env)
        dataset = loaded.get(kind) or load_dataset(path, env=env, dataset_type=kind)
        returns = dataset.episode_returns()                          # [task, episode]
        per_task = returns.mean(1)                                    # [task]
        # How alike a task's episodes are: with the policy's mode action and a small reset
        # noise they can be nearly one trajectory.
        spread = returns.std(1)                                       # [task]
        per_type[kind] = {"return_mean": float(per_task.mean()),
                          "return_train_tasks": float(per_task[dataset.train_ids].mean()),
                          "return_test_tasks": float(per_task[dataset.test_ids].mean()),
                          "return_per_task": per_task.tolist(),
                          "return_sd_within_task_mean": float(spread.mean()),
                          "return_sd_per_task": spread.tolist(), "path": path}
        if sac:
            per_type[kind].update(_normalised_returns(per_task, sac, dataset))
    record = sac_record_path(cache, cfg, env)
    return {"env": cfg.env, "preset": cfg.preset,
            "data_hash": data_stage_hash(env, cfg.sac, cfg.data),
            "sac_hash": sac_stage_hash(env, cfg.sac, cfg.data),
            "medium_rule": sac.get("medium_rule"),
            "sac_checkpoints": ({"path": record, "bytes": os.path.getsize(record)}
                                if os.path.exists(record) else None),
            "datasets": per_type, "seconds": seconds,
            # The time of the SAC run that made these data (kept by a reused cache); `seconds`
            # is this call's, the whole stage when nothing was cached.
            "sac_seconds": dataset.metadata["generator"].get("sac_seconds"),
            "after_sac_seconds": sac.get("after_sac_seconds"),
            "random_return_per_task": sac.get("random_return"),
            "expert_score_per_task": sac.get("expert_return"),
            "medium_checkpoint_step": sac.get("medium_checkpoint_step"),
            "medium_normalised_return": sac.get("medium_normalised_return"),
            "sac_unlearned_task_ids": sac_unlearned_tasks(dataset),
            "finite_episodes": finite_episode_counts(cfg, env, sac, loaded[cfg.dataset]),
            "device": f"{jax.devices()[0].platform}:{jax.devices()[0].device_kind}"}


def finite_episode_counts(cfg: RunConfig, env, sac: dict, dataset: OfflineDataset) -> dict:
    """How many episodes of each part of the data stage were finite. Each part stops the stage
    at its first NaN or inf (SAC's training episodes: `train_sac`; checkpoint scoring and the
    random policy: `score_sac_record`; datasets: `load_dataset`), so a finished stage's counts
    are its episodes; the scores in the record are checked again here. `sac`: the data
    stage's record (empty for data made elsewhere: datasets only)."""
    n_tasks, n_episodes = dataset.rewards.shape[:2]
    counts = {"datasets": 2 * n_tasks * n_episodes}           # medium and expert; mixed of them
    if sac:
        # Unscored checkpoints (sac.score_every > 1) are None; strict JSON holds no NaN.
        scores = np.asarray([v for row in sac["checkpoint_scores"] for v in row if v is not None],
                            float)
        r_random = np.asarray(sac["random_return"], float)
        if not (np.isfinite(scores).all() and np.isfinite(r_random).all()):
            raise NonFiniteError("the data stage's record holds NaN or inf checkpoint scores")
        counts.update(sac_training=n_tasks * (cfg.sac.total_steps // env.episode_len),
                      checkpoint_scoring=scores.size * cfg.sac.score_episodes,
                      random_policy=n_tasks * cfg.sac.random_episodes)
    return counts


def _normalised_returns(per_task: np.ndarray, sac: dict, dataset: OfflineDataset) -> dict:
    """A dataset's mean return per task [task] on the data stage's own scale, (R - R_random) /
    (R_expert - R_random) with that task's R_random and Expert score (SAC's last checkpoint),
    and its means over all, the training and the test tasks. Tasks SAC did not learn have no
    such scale: None per task, and left out of the means (None if none is left)."""
    r_random, r_expert = np.asarray(sac["random_return"]), np.asarray(sac["expert_return"])
    learned = r_expert > r_random
    normalised = (per_task - r_random) / np.where(learned, r_expert - r_random, 1.0)
    mean = lambda ids: (float(normalised[ids][learned[ids]].mean())
                        if learned[ids].any() else None)
    everything = np.arange(len(per_task))
    return {"normalised_mean": mean(everything),
            "normalised_train_tasks": mean(dataset.train_ids),
            "normalised_test_tasks": mean(dataset.test_ids),
            "normalised_per_task": [float(v) if ok else None
                                    for v, ok in zip(normalised, learned)]}


def _sac_parts(summary: dict) -> str:
    """SAC's part of the data stage's time (train_sac_record's record)."""
    return ", ".join([f"SAC {summary['sac_seconds']:.1f} s"] +
                     [f"{k.replace('_', ' ')} {v:.1f} s"
                      for k, v in summary["after_sac_seconds"].items()])
