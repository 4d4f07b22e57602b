"""Offline datasets from per-task SAC (paper App. B.2): Medium = a checkpoint whose normalised
return (R - R_random) / (R_expert - R_random) lies in [medium_low, medium_high], Expert = the
final (converged) policy, Mixed = the first (1 - f) of the medium and the first f of the expert
episodes of each task. Trajectories sample the stochastic policy (the original code), or take
its mode with `data.rollout_actions="deterministic"`.

Two stages: `train_dataset_policies` (SAC, scoring, selection: minutes on a GPU) gives a small
`DatasetPolicies` (the chosen actors), and `rollout_datasets` rolls the datasets out of it
(seconds). The policies file travels where the datasets are too large to."""
from __future__ import annotations

import io
import json
import time
import zipfile
from typing import Dict, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax.traverse_util import flatten_dict, unflatten_dict

from envs.base import Env, TaskSplit
from metadt_jax.checkpoint import remove
from metadt_jax.collect.rollout import episodes_at_once, random_policy, rollout_episodes
from metadt_jax.collect.sac import checkpoint_layout, make_policy, make_sac
from metadt_jax.config import DatasetConfig, SACConfig, stage_hash
from metadt_jax.data.dataset import OfflineDataset, make_dataset
from metadt_jax.errors import DatasetError
from metadt_jax.io import atomic_path
from metadt_jax.resumable import LoopOptions, run_resumable


def train_sac(env: Env, tasks, cfg: SACConfig, key, opts: LoopOptions = LoopOptions()):
    """SAC on every task at once, resumable from `opts.partial_dir`. Returns (actor checkpoints
    [task, n_ckpt, ...], training-episode returns [task, n_episodes])."""
    init, run_segments = make_sac(env, cfg)
    n_tasks = jax.tree.leaves(tasks)[0].shape[0]
    n_ckpt = cfg.total_steps // cfg.save_every
    sac = jax.jit(jax.vmap(init))(jax.random.split(key, n_tasks), tasks)
    checkpoints = jax.tree.map(lambda x: jnp.zeros((n_tasks, n_ckpt) + x.shape[1:], x.dtype),
                               sac.agent.actor)
    returns = jnp.zeros((n_tasks, cfg.total_steps // env.episode_len))
    # Each call runs whole episode rounds: a multiple of the checkpoints inside one round.
    per_round = checkpoint_layout(cfg, env.episode_len).per_round
    # Donated: the carry holds every task's replay buffer (4.7 GB for 50 Cheetah-Vel tasks at
    # 500k steps), which is updated in place instead of copied at every call.
    run = jax.jit(jax.vmap(run_segments, in_axes=(0, None)), static_argnums=1, donate_argnums=0)
    write = jax.jit(lambda buf, new, at: jax.lax.dynamic_update_slice_in_dim(buf, new, at, 1),
                    donate_argnums=0)

    def advance(carry, done, n):
        sac, checkpoints, returns = carry
        sac, ckpt, ret = run(sac, n)
        checkpoints = jax.tree.map(lambda b, c: write(b, c, done), checkpoints, ckpt)
        returns = write(returns, ret, done * cfg.save_every // env.episode_len)
        return (sac, checkpoints, returns), {"episode_return": float(np.mean(np.asarray(ret)))}

    _, checkpoints, returns = run_resumable(
        "sac", n_ckpt, max(1, n_ckpt // 10 // per_round) * per_round,
        (sac, checkpoints, returns), advance, opts,
        unit="checkpoints")
    return checkpoints, np.asarray(returns)


def score_checkpoints(env: Env, tasks, checkpoints, cfg: SACConfig, key,
                      actions: str = "stochastic") -> np.ndarray:
    """Mean return of every checkpoint on its own task, acting as the dataset rollouts do
    (`actions`, see make_policy): [task, n_ckpt]."""
    policy = make_policy(env, cfg, actions)
    n_tasks = jax.tree.leaves(tasks)[0].shape[0]
    # Checkpoints in vmapped groups of 25 (memory stays bounded with hundreds of them), fewer
    # where the env caps the episodes running at once (each checkpoint runs
    # n_tasks x score_episodes of them).
    group = episodes_at_once(env, n_tasks * cfg.score_episodes, 25) or 25
    at_once = episodes_at_once(env, n_tasks * group, cfg.score_episodes)

    def score_one(params, task, key):
        return rollout_episodes(env, policy, params, task, key, cfg.score_episodes,
                                at_once).rewards.sum(-1).mean()

    def score_task(ckpts, task, key):
        n_ckpt = jax.tree.leaves(ckpts)[0].shape[0]
        return jax.lax.map(lambda c: score_one(c[0], task, c[1]),
                           (ckpts, jax.random.split(key, n_ckpt)), batch_size=group)

    return np.asarray(jax.jit(jax.vmap(score_task))(checkpoints, tasks,
                                                    jax.random.split(key, n_tasks)))


def random_returns(env: Env, tasks, key, n_episodes: int) -> np.ndarray:
    """Mean return of the uniform-random policy per task: [task]."""
    n_tasks = jax.tree.leaves(tasks)[0].shape[0]
    at_once = episodes_at_once(env, n_tasks, n_episodes)
    run = jax.vmap(lambda task, k: rollout_episodes(env, random_policy(env), None, task, k,
                                                    n_episodes, at_once).rewards.sum(-1).mean())
    return np.asarray(jax.jit(run)(tasks, jax.random.split(key, n_tasks)))


def select_medium(scores: np.ndarray, r_random: np.ndarray, low: float, high: float):
    """Per task, the checkpoint whose normalised score is closest to the middle of [low, high].
    scores [task, n_ckpt], r_random [task] -> (ids [task], normalised [task, n_ckpt])."""
    r_expert = scores[:, -1:]
    normalised = (scores - r_random[:, None]) / np.maximum(r_expert - r_random[:, None], 1e-8)
    distance = np.abs(normalised - (low + high) / 2)
    in_range = (normalised >= low) & (normalised <= high)
    # Prefer in-range checkpoints; fall back to the nearest one (recorded in the metadata).
    return np.argmin(np.where(in_range, distance, distance + 1e6), 1), normalised


def mix_episodes(medium, expert, expert_fraction: float, seed: int):
    """The Mixed dataset: per task, round(fraction x n) expert episodes and the rest medium,
    in a fixed random order per task (fields [task, episode, ...]). Shuffled so that every
    contiguous range of episodes, such as the world model's held-out last 10%, holds both
    kinds in proportion rather than only the expert ones."""
    n_tasks, n_episodes = jax.tree.leaves(medium)[0].shape[:2]
    n_expert = int(round(expert_fraction * n_episodes))
    joined = jax.tree.map(lambda m, e: np.concatenate([np.asarray(m[:, :n_episodes - n_expert]),
                                                       np.asarray(e[:, :n_expert])], 1),
                          medium, expert)
    rng = np.random.default_rng([seed, 1])
    order = np.stack([rng.permutation(n_episodes) for _ in range(n_tasks)])    # [task, episode]
    return jax.tree.map(lambda x: np.take_along_axis(
        x, order.reshape(order.shape + (1,) * (x.ndim - 2)), 1), joined)


class _DataKeys(NamedTuple):
    sac: jax.Array
    score: jax.Array
    random: jax.Array
    medium: jax.Array
    expert: jax.Array


def _data_keys(seed: int) -> _DataKeys:
    """The data seed's key of each stage (the two halves below must agree on them)."""
    return _DataKeys(*jax.random.split(jax.random.key(seed), 5))


class DatasetPolicies(NamedTuple):
    """What the three datasets are rolled out from: per task, the Medium and the Expert SAC
    actor (params with a leading task axis) and the record of how they were chosen (JSON-able:
    checkpoint scores, R_random, the Medium checkpoint, SAC's wall time). A few MB where the
    datasets are hundreds, and `rollout_datasets` turns it back into the same datasets."""
    medium: dict
    expert: dict
    summary: dict


def train_dataset_policies(env: Env, split: TaskSplit, sac_cfg: SACConfig,
                           data_cfg: DatasetConfig, progress: bool = True,
                           partial_dir: str | None = None, checkpoint_every_s: float = 30.0,
                           log_dir: str | None = None) -> DatasetPolicies:
    """SAC on every task, checkpoint scoring and the Medium selection (paper App. B.2).
    With `partial_dir`, SAC's state is saved there every `checkpoint_every_s` and an
    interrupted run resumes from it; it is removed once the checkpoints are scored, so a run
    killed while scoring redoes at most the SAC steps after the last save."""
    keys = _data_keys(data_cfg.seed)
    tasks = jax.tree.map(jnp.asarray, split.tasks)
    n_tasks = jax.tree.leaves(tasks)[0].shape[0]
    t0 = time.perf_counter()
    config_hash = stage_hash(sac_cfg, data_cfg)
    checkpoints, train_returns = train_sac(env, tasks, sac_cfg, keys.sac, LoopOptions(
        partial_dir, config_hash, checkpoint_every_s, progress, log_dir))
    t_sac = time.perf_counter() - t0
    # Wall-clock of each part after SAC (compiles included): where the data stage's time goes.
    seconds, t0 = {}, time.perf_counter()
    scores = score_checkpoints(env, tasks, checkpoints, sac_cfg, keys.score,
                                data_cfg.rollout_actions)
    seconds["checkpoint_scoring"], t0 = time.perf_counter() - t0, time.perf_counter()
    r_random = random_returns(env, tasks, keys.random, sac_cfg.random_episodes)
    seconds["random_policy"] = time.perf_counter() - t0
    if partial_dir is not None:
        remove(partial_dir)
    medium_ids, normalised = select_medium(scores, r_random, data_cfg.medium_low,
                                           data_cfg.medium_high)
    chosen = normalised[np.arange(n_tasks), medium_ids]
    pick = lambda ids: jax.tree.map(lambda x: np.asarray(x[jnp.arange(n_tasks), ids]),
                                    checkpoints)
    summary = {
        "sac_seconds": t_sac, "after_sac_seconds": seconds,
        "random_return": r_random.tolist(), "expert_return": scores[:, -1].tolist(),
        "medium_checkpoint": medium_ids.tolist(),
        "medium_checkpoint_step": ((medium_ids + 1) * sac_cfg.save_every).tolist(),
        "medium_normalised_return": chosen.tolist(),
        "medium_in_range": bool(np.all((chosen >= data_cfg.medium_low) &
                                       (chosen <= data_cfg.medium_high))),
        "checkpoint_scores": scores.tolist(),
        "final_training_episode_return": train_returns[:, -1].tolist(),
    }
    return DatasetPolicies(pick(jnp.asarray(medium_ids)),
                           pick(jnp.full(n_tasks, scores.shape[1] - 1)), summary)


def rollout_datasets(env: Env, split: TaskSplit, sac_cfg: SACConfig, data_cfg: DatasetConfig,
                     policies: DatasetPolicies) -> Dict[str, OfflineDataset]:
    """The medium, expert and mixed datasets: `data_cfg.episodes_per_task` episodes of each
    task's Medium and Expert actor (one compiled program for both), Mixed drawn from them."""
    keys = _data_keys(data_cfg.seed)
    tasks = jax.tree.map(jnp.asarray, split.tasks)
    n_tasks = jax.tree.leaves(tasks)[0].shape[0]
    policy = make_policy(env, sac_cfg, data_cfg.rollout_actions)
    both = jax.tree.map(lambda m, e: jnp.concatenate([m, e]), policies.medium, policies.expert)
    both_tasks = jax.tree.map(lambda x: jnp.concatenate([x, x]), tasks)
    both_keys = jnp.concatenate([jax.random.split(keys.medium, n_tasks),
                                 jax.random.split(keys.expert, n_tasks)])
    at_once = episodes_at_once(env, 2 * n_tasks, data_cfg.episodes_per_task)
    traj = jax.jit(jax.vmap(lambda p, task, k: rollout_episodes(
        env, policy, p, task, k, data_cfg.episodes_per_task, at_once)))(both, both_tasks,
                                                                         both_keys)
    trajectories = {"medium": jax.tree.map(lambda x: x[:n_tasks], traj),
                    "expert": jax.tree.map(lambda x: x[n_tasks:], traj)}
    trajectories["mixed"] = mix_episodes(trajectories["medium"], trajectories["expert"],
                                         data_cfg.mixed_expert_fraction, data_cfg.seed)
    summary = dict(policies.summary)
    generator = {"sac": sac_cfg.__dict__, "data": data_cfg.__dict__,
                 "hash": stage_hash(sac_cfg, data_cfg), "sac_seconds": summary.pop("sac_seconds")}
    datasets = {}
    for name, traj in trajectories.items():
        arrays = {"observations": traj.observations, "actions": traj.actions,
                  "rewards": traj.rewards, "next_observations": traj.next_observations,
                  "terminals": np.zeros(traj.rewards.shape, bool)}
        datasets[name] = make_dataset(jax.tree.map(np.asarray, arrays), env=env,
                                      dataset_type=name, split_json=split.to_json(),
                                      generator=generator, extra={"sac": summary})
    return datasets


def collect_datasets(env: Env, split: TaskSplit, sac_cfg: SACConfig, data_cfg: DatasetConfig,
                     progress: bool = True, partial_dir: str | None = None,
                     checkpoint_every_s: float = 30.0, log_dir: str | None = None
                     ) -> Dict[str, OfflineDataset]:
    """SAC on every task, checkpoint scoring, and the medium / expert / mixed datasets:
    `rollout_datasets` of `train_dataset_policies`."""
    policies = train_dataset_policies(env, split, sac_cfg, data_cfg, progress, partial_dir,
                                      checkpoint_every_s, log_dir)
    return rollout_datasets(env, split, sac_cfg, data_cfg, policies)


_POLICY_FORMAT = "metadt-jax dataset policies 1"


def save_dataset_policies(path: str, policies: DatasetPolicies, config_hash: str,
                          split: TaskSplit) -> None:
    """One zip archive (atomic write): every actor leaf as `<medium|expert>/<param path>.npy`
    and metadata.json with the config hash, the task split and the selection summary."""
    with atomic_path(path) as tmp:
        with zipfile.ZipFile(tmp, "w") as archive:
            for kind in ("medium", "expert"):
                for name, leaf in flatten_dict(getattr(policies, kind), sep="/").items():
                    buffer = io.BytesIO()
                    np.save(buffer, np.asarray(leaf), allow_pickle=False)
                    archive.writestr(f"{kind}/{name}.npy", buffer.getvalue())
            archive.writestr("metadata.json", json.dumps(
                {"format": _POLICY_FORMAT, "config_hash": config_hash,
                 "split": split.to_json(), "summary": policies.summary}, sort_keys=True))


def load_dataset_policies(path: str, config_hash: str, split: TaskSplit) -> DatasetPolicies:
    """Reads `save_dataset_policies`' archive; raises DatasetError if it cannot be read or was
    made for another SAC / dataset config or task split."""
    try:
        with zipfile.ZipFile(path) as archive:
            meta = json.loads(archive.read("metadata.json"))
            trees = {"medium": {}, "expert": {}}
            for member in archive.namelist():
                kind, _, name = member.partition("/")
                if kind in trees and name.endswith(".npy"):
                    trees[kind][name[:-4]] = np.load(io.BytesIO(archive.read(member)),
                                                     allow_pickle=False)
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as err:
        raise DatasetError(f"dataset policies {path} cannot be read ({type(err).__name__}: "
                           f"{str(err)[:160]})") from None
    if meta.get("format") != _POLICY_FORMAT or not trees["medium"] or not trees["expert"]:
        raise DatasetError(f"dataset policies {path} is not a metadt-jax policy archive")
    if meta.get("config_hash") != config_hash:
        raise DatasetError(f"dataset policies {path} were made for config "
                           f"{meta.get('config_hash')!r}, this run has {config_hash!r}")
    if not split.matches(meta.get("split")):
        raise DatasetError(f"dataset policies {path} were made for another task split "
                           f"(tasks or train/test ids) than this env's; delete the file to "
                           f"retrain SAC")
    return DatasetPolicies(unflatten_dict(trees["medium"], sep="/"),
                           unflatten_dict(trees["expert"], sep="/"), meta["summary"])
