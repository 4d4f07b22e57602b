"""Offline datasets from per-task SAC (paper App. B.2): Medium = a checkpoint chosen by the
Medium rule (`medium_checkpoints`: fixed env steps per task, the original's rule and the paper
presets', or the normalised return (R - R_random) / (R_expert - R_random) nearest the middle of
[medium_low, medium_high], the paper's text), Expert = the final (converged) policy, Mixed =
the first (1 - f) of the medium and the first f of the expert episodes of each task.
Trajectories sample the stochastic policy (`data.rollout_actions="stochastic"`, the original's
Point-Robot data) or take its mode ("deterministic", the original's MuJoCo and Meta-World data
and the presets of those envs).

Three steps: `train_sac_record` (SAC and the scores of all its checkpoints: minutes on a GPU)
gives a `SACRecord` holding every checkpoint's actor; `select_dataset_policies` applies a
Medium rule to it (no SAC: a new rule costs seconds) and gives a small `DatasetPolicies` (the
chosen actors); `rollout_datasets` rolls the datasets out of that (seconds). The policies file
travels where the datasets, and the checkpoints' file, are too large to."""
from __future__ import annotations

import functools
import io
import json
import time
import zipfile
from typing import Any, Callable, Dict, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax.traverse_util import flatten_dict, unflatten_dict

from envs.base import Env, TaskSplit
from metadt_jax.core.checkpoint import remove
from metadt_jax.collect.rollout import (EpisodeJobs, concat_jobs, episodes_of, make_job_runner,
                                        make_jobs, run_jobs)
from metadt_jax.collect.sac import Actor, make_policy, make_sac
from metadt_jax.configs.stages import checkpoint_layout, scored_checkpoints
from metadt_jax.core.compile_ahead import compile_ahead
from metadt_jax.cache import data_stage_hash, sac_stage_hash
from metadt_jax.configs import DatasetConfig, SACConfig
from metadt_jax.data.dataset import OfflineDataset, make_dataset
from metadt_jax.core.errors import DatasetError, NonFiniteError
from metadt_jax.core.io import atomic_path, write_json
from metadt_jax.core.resumable import LoopOptions, run_resumable


def sac_peak_bytes(env: Env, cfg: SACConfig) -> float:
    """A rough upper estimate of what SAC on every task holds at once: each task's replay
    buffer of all its transitions and every checkpoint's actor (float32)."""
    n_tasks, h = env.n_train_tasks + env.n_test_tasks, cfg.hidden
    actor = (env.obs_dim + 1) * h + (h + 1) * h + 2 * (h + 1) * env.act_dim   # `Actor`'s layers
    buffer = cfg.total_steps * (2 * env.obs_dim + env.act_dim + 1)
    return 4.0 * n_tasks * (buffer + cfg.total_steps // cfg.save_every * actor)


def train_sac(env: Env, tasks, cfg: SACConfig, key, opts: LoopOptions = LoopOptions()):
    """SAC on every task at once, resumable from `opts.partial_dir`. Returns (actor checkpoints
    [task, n_ckpt, ...], training-episode returns [task, n_episodes])."""
    init, run_segments = make_sac(env, cfg)
    n_tasks = jax.tree.leaves(tasks)[0].shape[0]
    n_ckpt = cfg.total_steps // cfg.save_every
    sac = jax.jit(jax.vmap(init))(jax.random.split(key, n_tasks), tasks)
    checkpoints = jax.tree.map(lambda x: jnp.zeros((n_tasks, n_ckpt) + x.shape[1:], x.dtype),
                               sac.agent.actor_params)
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
        host_ret = np.asarray(ret)                            # [task, episodes of this call]
        diverged = np.where(~np.isfinite(host_ret).all(1))[0]
        if diverged.size:
            # A NaN state or update poisons that task's replay buffer and actor for good: stop
            # here rather than score and roll out the rest of the stage on it.
            raise NonFiniteError(
                f"SAC's training episodes became NaN or inf by env step "
                f"{(done + n) * cfg.save_every} on {diverged.size} of {n_tasks} tasks (ids "
                f"{diverged.tolist()}): the simulation or the SAC update diverged")
        checkpoints = jax.tree.map(lambda b, c: write(b, c, done), checkpoints, ckpt)
        returns = write(returns, ret, done * cfg.save_every // env.episode_len)
        return (sac, checkpoints, returns), {"episode_return": float(host_ret.mean())}

    _, checkpoints, returns = run_resumable(
        "sac", n_ckpt, max(1, n_ckpt // 10 // per_round) * per_round,
        (sac, checkpoints, returns), advance, opts,
        unit="checkpoints")
    return checkpoints, np.asarray(returns)


# Episodes that one call of the rollout program runs side by side: bounds its memory (the
# paper preset's Cheetah-Vel scoring, 50 tasks x 25 checkpoints x 10 episodes, peaked at 4.7 GB
# on an H100 with SAC's replay buffers still held). On CPU at most 256: XLA:CPU (jax 0.10.2,
# 2 cores) deadlocked running one program of 1,000 Cheetah-Vel or 512 Ant-Dir episodes of 200
# steps, every thread idle and no error, with or without multi-threaded Eigen; 768 and 256
# finished.
MAX_EPISODES_PER_CALL = {"cpu": 256, "accelerator": 12_500}


def _max_episodes_per_call() -> int:
    return MAX_EPISODES_PER_CALL.get(jax.default_backend(), MAX_EPISODES_PER_CALL["accelerator"])


@functools.lru_cache(maxsize=8)
def _episode_program(env: Env, cfg: SACConfig, actions: str):
    """One compiled rollout program per (env, SAC actor, action mode), kept across calls: the
    checkpoint scores, the random policy's returns and the datasets all run through it, so
    that the data stage compiles one MJX rollout instead of three (docs/performance.md)."""
    return make_job_runner(env, make_policy(env, cfg, actions))


def _job_batch(env: Env, cfg: SACConfig, n_jobs: int) -> tuple:
    """(episodes per job E, jobs per call J) for job lists of up to n_jobs jobs of
    cfg.score_episodes episodes: J x E stays within MAX_EPISODES_PER_CALL (per backend) and
    the env's cap on running episodes (Env.max_parallel_episodes)."""
    most = _max_episodes_per_call()
    cap = min(env.max_parallel_episodes or most, most)
    per_job = min(cfg.score_episodes, cap)
    return per_job, max(1, min(cap // per_job, n_jobs))


def stage_batch(env: Env, sac_cfg: SACConfig, data_cfg: DatasetConfig, n_tasks: int) -> tuple:
    """The (E, J) of the data stage: one size for its two job lists (the checkpoints with the
    random policy, then the datasets), so that they share one compiled program."""
    per_job = _job_batch(env, sac_cfg, 1)[0]
    jobs = lambda n: -(-n // per_job)
    n_ckpt = len(scored_checkpoints(sac_cfg.total_steps // sac_cfg.save_every,
                                    sac_cfg.score_every))
    largest = n_tasks * max(n_ckpt * jobs(sac_cfg.score_episodes) +
                            jobs(sac_cfg.random_episodes), 2 * jobs(data_cfg.episodes_per_task))
    return _job_batch(env, sac_cfg, largest)


def _actor_shapes(env: Env, cfg: SACConfig):
    """The SAC actor's parameters as jax.ShapeDtypeStruct (one actor, no leading axes)."""
    return jax.eval_shape(Actor(cfg.hidden, env.act_dim).init, jax.random.key(0),
                          jnp.zeros(env.obs_dim))


def _call_shapes(env: Env, cfg: SACConfig, tasks, batch: tuple) -> EpisodeJobs:
    """The inputs' shapes of one call of the rollout program at `batch` = (E, J): J jobs of E
    episodes (what `run_jobs` passes it)."""
    per_job, per_call = batch
    calls = lambda shape, dtype: jax.ShapeDtypeStruct((per_call,) + shape, dtype)
    return EpisodeJobs(jax.tree.map(lambda x: calls(x.shape, x.dtype), _actor_shapes(env, cfg)),
                       jax.tree.map(lambda x: calls(x.shape[1:], x.dtype), tasks),
                       calls((per_job,), jax.random.key(0).dtype), calls((), jnp.bool_))


class _Requests(NamedTuple):
    """A rollouts of n_episodes each: `make_jobs`' arguments."""
    params: Any         # leaves [A, ...]
    tasks: Any          # leaves [A, ...]
    keys: jax.Array     # [A]
    random: jax.Array   # [A] bool
    n_episodes: int


def _checkpoint_requests(tasks, checkpoints, key, n_episodes: int) -> _Requests:
    """Every checkpoint ([task, n_ckpt, ...] actors) on its own task, task-major. Keys: one
    per task, then one per checkpoint of it."""
    n_tasks, n_ckpt = jax.tree.leaves(checkpoints)[0].shape[:2]
    keys = jax.vmap(lambda k: jax.random.split(k, n_ckpt))(jax.random.split(key, n_tasks))
    flat = lambda x: x.reshape((n_tasks * n_ckpt,) + x.shape[2:])
    per_checkpoint = lambda x: jnp.repeat(jnp.asarray(x), n_ckpt, 0)
    return _Requests(jax.tree.map(flat, checkpoints), jax.tree.map(per_checkpoint, tasks),
                     keys.reshape(-1), jnp.zeros(n_tasks * n_ckpt, bool), n_episodes)


def _random_requests(env: Env, cfg: SACConfig, tasks, key) -> _Requests:
    """The uniform-random policy on every task. Its jobs carry zero actors of the SAC actor's
    shape (the program's input; the random jobs never act with them)."""
    n_tasks = jax.tree.leaves(tasks)[0].shape[0]
    unused = jax.tree.map(lambda x: jnp.zeros((n_tasks,) + x.shape, x.dtype),
                          _actor_shapes(env, cfg))
    return _Requests(unused, tasks, jax.random.split(key, n_tasks), jnp.ones(n_tasks, bool),
                     cfg.random_episodes)


def _mean_returns(env: Env, cfg: SACConfig, actions: str, requests, batch) -> list:
    """Mean episode return of every rollout of each `_Requests` ([A] each), all of them one
    job list through the cached program. `batch` = (E, J), by default sized for this list."""
    per_job = (batch or _job_batch(env, cfg, 1))[0]
    jobs = [make_jobs(*r[:4], r.n_episodes, per_job) for r in requests]
    counts = np.cumsum([0] + [j.keys.shape[0] for j in jobs])
    per_call = batch[1] if batch else _job_batch(env, cfg, int(counts[-1]))[1]
    returns = run_jobs(_episode_program(env, cfg, actions), concat_jobs(*jobs), per_call,
                       lambda traj: traj.rewards.sum(-1))                      # [jobs, E]
    return [np.asarray(episodes_of(returns[a:b], r.keys.shape[0], r.n_episodes).mean(-1))
            for r, a, b in zip(requests, counts[:-1], counts[1:])]


def score_checkpoints(env: Env, tasks, checkpoints, cfg: SACConfig, key,
                      actions: str = "stochastic") -> np.ndarray:
    """Mean return over cfg.score_episodes episodes of every checkpoint ([task, n_ckpt, ...]
    actors) on its own task, acting as the dataset rollouts do (`actions`, see make_policy):
    [task, n_ckpt]."""
    n_tasks, n_ckpt = jax.tree.leaves(checkpoints)[0].shape[:2]
    requests = _checkpoint_requests(tasks, checkpoints, key, cfg.score_episodes)
    return _mean_returns(env, cfg, actions, [requests], None)[0].reshape(n_tasks, n_ckpt)


def checkpoint_and_random_returns(env: Env, tasks, checkpoints, cfg: SACConfig, score_key,
                                  random_key, actions: str = "stochastic",
                                  batch: tuple | None = None) -> tuple:
    """`score_checkpoints` and the uniform-random policy's mean return over
    cfg.random_episodes episodes per task (R_random of App. B.2), as one job list:
    ([task, n_ckpt], [task]). `batch`: the data stage's (E, J) (`stage_batch`)."""
    n_tasks, n_ckpt = jax.tree.leaves(checkpoints)[0].shape[:2]
    scores, r_random = _mean_returns(
        env, cfg, actions, [_checkpoint_requests(tasks, checkpoints, score_key,
                                                 cfg.score_episodes),
                            _random_requests(env, cfg, tasks, random_key)], batch)
    return scores.reshape(n_tasks, n_ckpt), r_random


def select_medium(scores: np.ndarray, r_random: np.ndarray, low: float, high: float,
                  fixed_checkpoints=None):
    """Per task, the checkpoint whose normalised score is closest to the middle of [low, high]
    (an in-range one first), or the checkpoints `fixed_checkpoints` when given: one index for
    every task or one per task [task] (the original's rule). scores [task, n_ckpt], r_random
    [task] -> (ids [task], normalised [task, n_ckpt])."""
    r_expert = scores[:, -1:]
    normalised = (scores - r_random[:, None]) / np.maximum(r_expert - r_random[:, None], 1e-8)
    if fixed_checkpoints is not None:
        return np.broadcast_to(np.asarray(fixed_checkpoints), (len(scores),)).copy(), normalised
    # Unscored checkpoints (NaN, sac.score_every > 1) are never picked.
    distance = np.where(np.isnan(normalised), np.inf, np.abs(normalised - (low + high) / 2))
    in_range = (normalised >= low) & (normalised <= high)
    # Prefer in-range checkpoints; fall back to the nearest one (recorded in the metadata).
    return np.argmin(np.where(in_range, distance, distance + 1e6), 1), normalised


def medium_checkpoints(scores: np.ndarray, r_random: np.ndarray, data_cfg: DatasetConfig,
                       save_every: int):
    """`data_cfg`'s Medium rule on one SAC run's checkpoint scores [task, n_ckpt]: the fixed
    env steps of `medium_checkpoint_steps` if it names any (checkpoint i holds the actor after
    (i + 1) x save_every env steps), else the normalised-return window. -> (ids [task],
    normalised [task, n_ckpt])."""
    steps = data_cfg.medium_checkpoint_steps
    fixed = np.asarray(steps) // save_every - 1 if steps else None
    return select_medium(scores, r_random, data_cfg.medium_low, data_cfg.medium_high, fixed)


def medium_rule_text(data_cfg: DatasetConfig) -> str:
    """The Medium rule of `data_cfg` in words (the data report's and the progress line's)."""
    steps = data_cfg.medium_checkpoint_steps
    if len(steps) == 1:
        return f"the checkpoint at {steps[0]} env steps on every task"
    if steps:
        return f"per-task checkpoints at {min(steps)}-{max(steps)} env steps"
    low, high = data_cfg.medium_low, data_cfg.medium_high
    if low == high:
        return f"the checkpoint whose normalised return is nearest {low:.3g}"
    return (f"the checkpoint whose normalised return is nearest {(low + high) / 2:.3g} within "
            f"[{low:.3g}, {high:.3g}]")


def tasks_expert_not_above_random(summary: dict) -> list:
    """Ids of the tasks whose Expert (SAC's last checkpoint) scored no better than the
    uniform-random policy: SAC did not learn them, their normalised scores divide by a
    clamped ~0, and their Medium pick is arbitrary. summary: DatasetPolicies.summary."""
    expert, r_random = np.asarray(summary["expert_return"]), np.asarray(summary["random_return"])
    return np.flatnonzero(expert <= r_random).tolist()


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


class SACRecord(NamedTuple):
    """One SAC run on every task, scored: every checkpoint's actor (params [task, n_ckpt,
    ...]) and a JSON-able record (`checkpoint_scores` [task][n_ckpt], `random_return` [task],
    the last training episodes' returns, the stage's seconds). Every Medium rule picks from
    it (`select_dataset_policies`), so a new rule costs no SAC run."""
    checkpoints: dict
    summary: dict


def train_sac_record(env: Env, split: TaskSplit, sac_cfg: SACConfig, data_cfg: DatasetConfig,
                     progress: bool = True, partial_dir: str | None = None,
                     checkpoint_every_s: float = 30.0, log_dir: str | None = None,
                     keep_trained: Callable[[SACRecord], None] | None = None) -> SACRecord:
    """SAC on every task and the scores of all its checkpoints and of the uniform-random
    policy (paper App. B.2). With `partial_dir`, SAC's state is saved there every
    `checkpoint_every_s` and an interrupted run resumes from it. `keep_trained(record)` is
    given the checkpoints before they are scored (the data stage writes them then, so a run
    stopped while scoring trains no SAC again: `score_sac_record` finishes it)."""
    tasks = jax.tree.map(jnp.asarray, split.tasks)
    n_tasks = jax.tree.leaves(tasks)[0].shape[0]
    t0 = time.perf_counter()
    # The rollout program of the scoring and the datasets compiles while SAC trains.
    rollout_program = compile_ahead(_episode_program(env, sac_cfg, data_cfg.rollout_actions),
                                    _call_shapes(env, sac_cfg, tasks,
                                                 stage_batch(env, sac_cfg, data_cfg, n_tasks)))
    checkpoints, train_returns = train_sac(env, tasks, sac_cfg, _data_keys(data_cfg.seed).sac,
                                           LoopOptions(partial_dir,
                                                       sac_stage_hash(env, sac_cfg, data_cfg),
                                                       checkpoint_every_s, progress, log_dir))
    trained = SACRecord(jax.tree.map(np.asarray, checkpoints), {
        "sac_seconds": time.perf_counter() - t0,
        "final_training_episode_return": train_returns[:, -1].tolist()})
    if keep_trained is not None:
        keep_trained(trained)
    return score_sac_record(env, split, sac_cfg, data_cfg, trained, rollout_program.result)


def score_sac_record(env: Env, split: TaskSplit, sac_cfg: SACConfig, data_cfg: DatasetConfig,
                     trained: SACRecord, compiled: Callable = lambda: None) -> SACRecord:
    """`trained` (SAC's checkpoints and training record) with the scores of every checkpoint
    and of the uniform-random policy, acting as the datasets will (`data.rollout_actions`).
    `compiled()` waits for the rollout program compiled ahead, if any. With
    sac.score_every > 1 only `scored_checkpoints` are scored; the others' scores are None."""
    keys = _data_keys(data_cfg.seed)
    tasks = jax.tree.map(jnp.asarray, split.tasks)
    n_tasks = jax.tree.leaves(tasks)[0].shape[0]
    n_ckpt = jax.tree.leaves(trained.checkpoints)[0].shape[1]
    ids = np.asarray(scored_checkpoints(n_ckpt, sac_cfg.score_every))
    # All of them: the archive itself, not a copy of it (1 GB on Cheetah-Vel's paper preset).
    scored = trained.checkpoints if len(ids) == n_ckpt else jax.tree.map(lambda x: x[:, ids],
                                                                         trained.checkpoints)
    # "scoring" includes any wait for the rollout program's compile.
    t0 = time.perf_counter()
    compiled()
    scores, r_random = checkpoint_and_random_returns(
        env, tasks, scored, sac_cfg, keys.score, keys.random,
        data_cfg.rollout_actions, stage_batch(env, sac_cfg, data_cfg, n_tasks))
    # A mean is finite only if every episode in it is: one NaN episode names its task here.
    for name, means in (("checkpoint scoring", scores), ("random policy", r_random[:, None])):
        diverged = np.flatnonzero(~np.isfinite(means).all(1))
        if diverged.size:
            raise NonFiniteError(f"{name} episodes became NaN or inf on {diverged.size} of "
                                 f"{n_tasks} tasks (ids {diverged.tolist()}): the simulation "
                                 f"diverged")
    table = np.full((n_tasks, n_ckpt), np.nan)    # [task, n_ckpt], NaN: not scored
    table[:, ids] = scores
    return SACRecord(trained.checkpoints, {
        **trained.summary, "after_sac_seconds": {"scoring": time.perf_counter() - t0},
        "random_return": r_random.tolist(), "checkpoint_scores": _nan_as_none(table)})


def _nan_as_none(values: np.ndarray) -> list:
    """values as (nested) lists for the record's strict JSON, a NaN (not scored) as None."""
    return np.where(np.isnan(values), None, values).tolist()


# The record's entries that `score_sac_record` adds to a trained record's.
SCORE_KEYS = ("after_sac_seconds", "random_return", "checkpoint_scores")


def select_dataset_policies(record: SACRecord, sac_cfg: SACConfig,
                            data_cfg: DatasetConfig) -> DatasetPolicies:
    """Each task's Medium actor by `data_cfg`'s rule (`medium_checkpoints`) and its Expert, the
    last checkpoint, with the record of the choice."""
    scores = np.asarray(record.summary["checkpoint_scores"], float)   # None (unscored): NaN
    r_random = np.asarray(record.summary["random_return"])
    n_tasks = len(scores)
    medium_ids, normalised = medium_checkpoints(scores, r_random, data_cfg, sac_cfg.save_every)
    chosen = normalised[np.arange(n_tasks), medium_ids]
    pick = lambda ids: jax.tree.map(lambda x: x[np.arange(n_tasks), ids], record.checkpoints)
    summary = {
        **record.summary, "expert_return": scores[:, -1].tolist(),
        "medium_rule": medium_rule_text(data_cfg),
        "medium_checkpoint": medium_ids.tolist(),
        "medium_checkpoint_step": ((medium_ids + 1) * sac_cfg.save_every).tolist(),
        # None where a fixed Medium step was not scored (sac.score_every > 1).
        "medium_normalised_return": _nan_as_none(chosen),
        "medium_in_range": None if np.isnan(chosen).any() else bool(
            np.all((chosen >= data_cfg.medium_low) & (chosen <= data_cfg.medium_high))),
    }
    return DatasetPolicies(pick(medium_ids), pick(np.full(n_tasks, scores.shape[1] - 1)),
                           summary)


def train_dataset_policies(env: Env, split: TaskSplit, sac_cfg: SACConfig,
                           data_cfg: DatasetConfig, progress: bool = True,
                           partial_dir: str | None = None, checkpoint_every_s: float = 30.0,
                           log_dir: str | None = None) -> DatasetPolicies:
    """SAC on every task, checkpoint scoring and the Medium selection (paper App. B.2):
    `select_dataset_policies` of `train_sac_record`. With `partial_dir`, SAC's state is saved
    there and an interrupted run resumes from it; it is removed once the checkpoints are
    scored."""
    record = train_sac_record(env, split, sac_cfg, data_cfg, progress, partial_dir,
                              checkpoint_every_s, log_dir)
    if partial_dir is not None:
        remove(partial_dir)
    return select_dataset_policies(record, sac_cfg, data_cfg)


def rollout_datasets(env: Env, split: TaskSplit, sac_cfg: SACConfig, data_cfg: DatasetConfig,
                     policies: DatasetPolicies) -> Dict[str, OfflineDataset]:
    """The medium, expert and mixed datasets: `data_cfg.episodes_per_task` episodes of each
    task's Medium and Expert actor (through the program that scored the checkpoints), Mixed
    drawn from them."""
    keys = _data_keys(data_cfg.seed)
    tasks = jax.tree.map(jnp.asarray, split.tasks)
    n_tasks = jax.tree.leaves(tasks)[0].shape[0]
    both = jax.tree.map(lambda m, e: jnp.concatenate([m, e]), policies.medium, policies.expert)
    both_tasks = jax.tree.map(lambda x: jnp.concatenate([x, x]), tasks)
    both_keys = jnp.concatenate([jax.random.split(keys.medium, n_tasks),
                                 jax.random.split(keys.expert, n_tasks)])
    # The program (and call size) that scored the checkpoints, when this runs after them.
    per_job, per_call = stage_batch(env, sac_cfg, data_cfg, n_tasks)
    n = data_cfg.episodes_per_task
    jobs = make_jobs(both, both_tasks, both_keys, jnp.zeros(2 * n_tasks, bool), n, per_job)
    traj = run_jobs(_episode_program(env, sac_cfg, data_cfg.rollout_actions), jobs, per_call)
    traj = jax.tree.map(lambda x: episodes_of(x, 2 * n_tasks, n), traj)
    trajectories = {"medium": jax.tree.map(lambda x: x[:n_tasks], traj),
                    "expert": jax.tree.map(lambda x: x[n_tasks:], traj)}
    trajectories["mixed"] = mix_episodes(trajectories["medium"], trajectories["expert"],
                                         data_cfg.mixed_expert_fraction, data_cfg.seed)
    summary = dict(policies.summary)
    generator = {"sac": sac_cfg.__dict__, "data": data_cfg.__dict__,
                 "hash": data_stage_hash(env, sac_cfg, data_cfg),
                 "sac_seconds": summary.pop("sac_seconds")}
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
_RECORD_FORMAT = "metadt-jax SAC checkpoints 1"


def _write_archive(path: str, trees: Dict[str, dict], meta: dict) -> None:
    """One zip archive (atomic write): every leaf of each tree as `<tree>/<param path>.npy`,
    streamed into the archive, and metadata.json."""
    with atomic_path(path) as tmp:
        with zipfile.ZipFile(tmp, "w") as archive:
            for kind, tree in trees.items():
                for name, leaf in flatten_dict(tree, sep="/").items():
                    with archive.open(f"{kind}/{name}.npy", "w", force_zip64=True) as member:
                        np.save(member, np.asarray(leaf), allow_pickle=False)
            archive.writestr("metadata.json", json.dumps(meta, sort_keys=True))


def _read_archive(path: str, what: str, archive_format: str, kinds: tuple, config_hash: str,
                  split: TaskSplit) -> tuple:
    """`_write_archive`'s (metadata, {tree: params}); raises DatasetError if it cannot be read,
    is not `archive_format`, or was made for another config or task split."""
    try:
        with zipfile.ZipFile(path) as archive:
            meta = json.loads(archive.read("metadata.json"))
            trees = {kind: {} for kind in kinds}
            for member in archive.namelist():
                kind, _, name = member.partition("/")
                if kind in trees and name.endswith(".npy"):
                    trees[kind][name[:-4]] = np.load(io.BytesIO(archive.read(member)),
                                                     allow_pickle=False)
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as err:
        raise DatasetError(f"{what} {path} cannot be read ({type(err).__name__}: "
                           f"{str(err)[:160]})") from None
    if meta.get("format") != archive_format or not all(trees.values()):
        raise DatasetError(f"{what} {path} is not a metadt-jax {what} archive")
    if meta.get("config_hash") != config_hash:
        raise DatasetError(f"{what} {path} were made for config "
                           f"{meta.get('config_hash')!r}, this run has {config_hash!r}")
    if not split.matches(meta.get("split")):
        raise DatasetError(f"{what} {path} were made for another task split "
                           f"(tasks or train/test ids) than this env's; delete the file to "
                           f"retrain SAC")
    return meta, {kind: unflatten_dict(tree, sep="/") for kind, tree in trees.items()}


def save_dataset_policies(path: str, policies: DatasetPolicies, config_hash: str,
                          split: TaskSplit) -> None:
    """One zip archive (atomic write): every actor leaf as `<medium|expert>/<param path>.npy`
    and metadata.json with the config hash, the task split and the selection summary."""
    _write_archive(path, {"medium": policies.medium, "expert": policies.expert},
                   {"format": _POLICY_FORMAT, "config_hash": config_hash,
                    "split": split.to_json(), "summary": policies.summary})


def load_dataset_policies(path: str, config_hash: str, split: TaskSplit) -> DatasetPolicies:
    """Reads `save_dataset_policies`' archive; raises DatasetError if it cannot be read or was
    made for another SAC / dataset config or task split."""
    meta, trees = _read_archive(path, "dataset policies", _POLICY_FORMAT, ("medium", "expert"),
                                config_hash, split)
    return DatasetPolicies(trees["medium"], trees["expert"], meta["summary"])


def save_sac_record(path: str, record: SACRecord, config_hash: str, split: TaskSplit) -> None:
    """One zip archive (atomic write) of every checkpoint's actor, `actors/<param path>.npy`
    [task, n_ckpt, ...], and metadata.json with the SAC stage's hash, the task split and the
    training record (without the scores: `save_sac_scores`). Its size is tasks x checkpoints
    x the actor's parameters x 4 bytes."""
    trained = {k: v for k, v in record.summary.items() if k not in SCORE_KEYS}
    _write_archive(path, {"actors": record.checkpoints},
                   {"format": _RECORD_FORMAT, "config_hash": config_hash,
                    "split": split.to_json(), "summary": trained})


def load_sac_record(path: str, config_hash: str, split: TaskSplit) -> SACRecord:
    """Reads `save_sac_record`'s archive (a record without scores); raises DatasetError if it
    cannot be read or was made for another SAC run or task split."""
    meta, trees = _read_archive(path, "SAC checkpoints", _RECORD_FORMAT, ("actors",),
                                config_hash, split)
    return SACRecord(trees["actors"], meta["summary"])


def save_sac_scores(path: str, record: SACRecord, config_hash: str) -> None:
    """The scores of a record's checkpoints (JSON, atomic), beside its archive."""
    write_json(path, {"config_hash": config_hash,
                      "scores": {k: record.summary[k] for k in SCORE_KEYS}})


def load_sac_scores(path: str, trained: SACRecord, config_hash: str) -> SACRecord:
    """`trained` with the scores `save_sac_scores` wrote; raises DatasetError if they cannot be
    read or belong to another SAC run."""
    try:
        with open(path) as f:
            saved = json.load(f)
        scores = {k: saved["scores"][k] for k in SCORE_KEYS}
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise DatasetError(f"SAC scores {path} cannot be read ({type(err).__name__}: "
                           f"{str(err)[:160]})") from None
    if saved.get("config_hash") != config_hash:
        raise DatasetError(f"SAC scores {path} were made for config "
                           f"{saved.get('config_hash')!r}, this run has {config_hash!r}")
    return SACRecord(trained.checkpoints, {**trained.summary, **scores})
