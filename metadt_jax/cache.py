"""The cache's layout: every path under `--cache` and the hash of every stage it is keyed by.

    cache/sac/<env>-<sac hash>/checkpoints.npz       SAC's run: every checkpoint's actor
    cache/sac/<env>-<sac hash>/scores[-every<n>].json  their scores and the random policy's
    cache/sac/<env>-<sac hash>/sac.partial           SAC's state while it trains
    <entry>.lock                                     held by the run making the entry
    cache/datasets/<env>-<data hash>/<type>.npz      the medium, expert and mixed datasets
    cache/datasets/<env>-<data hash>/policies.npz    the actors they are rolled out of
    cache/models/<env>-<dataset>-<data hash>/<stage>-<hash>[.partial]
                                                     the models trained on one dataset
    cache/xla/                                       compiled programs (pipeline)

A stage's output is reused only under an equal hash of what it depends on; an algorithm family
names its own model stages' hashes (`model_stage_dir`)."""
from __future__ import annotations

import dataclasses
import os

from envs.base import Env
from metadt_jax.configs import DatasetConfig, MetaDTConfig, RunConfig, SACConfig, stage_hash


def data_stage_hash(env: Env, sac_cfg: SACConfig, data_cfg: DatasetConfig) -> str:
    """The data stage's output hash: its configs and the env's simulator settings (an env
    without any, such as Point-Robot, hashes its configs alone)."""
    settings = env.simulator_settings()
    return stage_hash(sac_cfg, data_cfg, *([settings] if settings else []))


def sac_stage_hash(env: Env, sac_cfg: SACConfig, data_cfg: DatasetConfig) -> str:
    """The hash of a SAC run and its checkpoint scores: the SAC config, the data seed (the keys
    of SAC and of the scores), how the scores act, and the env's simulator settings; not the
    Medium rule or the datasets' sizes, which only choose from and roll out of its checkpoints,
    nor which checkpoints are scored (`sac_scores_path` names that)."""
    settings = env.simulator_settings()
    scored = {"seed": data_cfg.seed, "rollout_actions": data_cfg.rollout_actions}
    return stage_hash(dataclasses.replace(sac_cfg, score_every=1), scored,
                      *([settings] if settings else []))


def dataset_path(cache: str, cfg: RunConfig, dataset_type: str, env: Env) -> str:
    """env: `configs.make_env(cfg)`, whose simulator settings are part of the data's hash."""
    folder = f"{cfg.env}-{data_stage_hash(env, cfg.sac, cfg.data)}"
    return os.path.join(cache, "datasets", folder, f"{dataset_type}.npz")


def policies_file(dataset_folder: str) -> str:
    """The dataset policies beside the datasets of `dataset_folder`."""
    return os.path.join(dataset_folder, "policies.npz")


def sac_record_path(cache: str, cfg: RunConfig, env: Env) -> str:
    """Where the SAC run behind `cfg`'s datasets is kept (every checkpoint's actor and the
    scores): by the SAC stage's hash, which the Medium rule and the datasets' sizes are not
    part of, so that datasets of another rule reuse it."""
    folder = f"{cfg.env}-{sac_stage_hash(env, cfg.sac, cfg.data)}"
    return os.path.join(cache, "sac", folder, "checkpoints.npz")


def sac_scores_path(record_path: str, sac_cfg: SACConfig) -> str:
    """The scores of the record's checkpoints, beside it (written after them): scores.json
    with every checkpoint scored, scores-every<n>.json with sac.score_every = n."""
    n = sac_cfg.score_every
    return os.path.join(os.path.dirname(record_path),
                        "scores.json" if n == 1 else f"scores-every{n}.json")


def sac_partial_dir(record_path: str) -> str:
    """SAC's saved state while it trains, beside its record."""
    return os.path.join(os.path.dirname(record_path), "sac.partial")


def model_dir(cache: str, cfg: RunConfig, data_hash: str) -> str:
    """Where a config's models of the dataset with generator hash `data_hash` are saved."""
    return os.path.join(cache, "models", f"{cfg.env}-{cfg.dataset}-{data_hash}")


def model_stage_dir(folder: str, stage: str, config_hash: str) -> str:
    """One model stage's checkpoint in `model_dir`; its `.partial` beside it while it trains."""
    return os.path.join(folder, f"{stage}-{config_hash}")


def world_model_hash(data_hash: str, cfg: RunConfig, seeds: list) -> str:
    """The world model's (Alg. 1): the data, the dataset type, its config, the task split and
    the seeds."""
    return stage_hash(data_hash, cfg.dataset, cfg.world_model, cfg.split, seeds)


def transformer_hash(wm_hash: str, cfg: RunConfig) -> str:
    """The transformer's (Alg. 2): its world model's hash, its config, the algorithm and the
    evaluation cadence (its curve is saved with it). Not `zero_shot_model`: what it decides
    (`configs.zero_shot_transformer`) is already in the config, so a few-shot run and a
    prompted zero-shot run share one model whatever that field says."""
    trained = dataclasses.replace(cfg.meta_dt, zero_shot_model=MetaDTConfig.zero_shot_model)
    return stage_hash(wm_hash, trained, cfg.algo, cfg.eval.eval_every)


def baseline_hash(data_hash: str, cfg: RunConfig, seeds: list) -> str:
    """What every model stage of an algorithm family without a world model starts from: the
    data, the dataset type, the task split and the seeds."""
    return stage_hash(data_hash, cfg.dataset, cfg.split, seeds)
