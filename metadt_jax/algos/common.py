"""What every algorithm family shares: the family registry, the job a family is given, seed
streams, the reported scores, the finite-loss check, the training-task statistics, and the
load-or-train-then-save of a model stage."""
from __future__ import annotations

import dataclasses
import os
import sys
from typing import Any, Callable, Dict, List, NamedTuple, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from envs.registry import Registry
from metadt_jax.configs import MODES, RunConfig
from metadt_jax.core.checkpoint import has_checkpoint, load_tree, remove, save_tree
from metadt_jax.core.errors import DamagedCheckpointError, NonFiniteError
from metadt_jax.core.locks import exclusive
from metadt_jax.core.parallel import DataParallel
from metadt_jax.core.resumable import LoopOptions, run_resumable
from metadt_jax.data.dataset import OfflineDataset
from metadt_jax.data.sampling import (Normalizer, reward_bin_edges, state_normalizer,
                                      target_return, task_best_returns)

# Seed streams: each seed's key of a stage is fold_in(key(seed), stream). The evaluation's
# stream is every family's, so their test episodes start from the same resets.
WORLD_MODEL_STREAM, TRANSFORMER_STREAM, EVAL_STREAM = 1, 2, 3


def run_seeds(cfg: RunConfig) -> List[int]:
    """The seeds a run trains and evaluates side by side: cfg.seed, cfg.seed + 1, ..."""
    return [cfg.seed + i for i in range(cfg.num_seeds)]


def seed_keys(seeds: List[int], stream: int) -> jax.Array:
    """One key per seed of the stage drawing from `stream`: [S]."""
    return jnp.stack([jax.random.fold_in(jax.random.key(s), stream) for s in seeds])


def few_shot_score(returns: jax.Array) -> jax.Array:
    """Reported few-shot return: the mean over the episodes that had a prompt (all but the
    first), or the only episode if there is one. returns [..., N] -> [...]."""
    return returns[..., 1:].mean(-1) if returns.shape[-1] > 1 else returns[..., 0]


# A run's score per (seed, task) from its episode returns [..., episode]: zero-shot averages
# independent episodes; few-shot scores its sequential episodes (`few_shot_score`).
SCORES = {"zero_shot": lambda r: r.mean(-1), "few_shot": few_shot_score}


def shown_episode(mode: str, episodes: int) -> int:
    """Which evaluation episode of each task a report shows: the first one its score counts
    (zero-shot: episode 0; few-shot: episode 1, the first with a prompt, when there is one)."""
    return 1 if mode == "few_shot" and episodes > 1 else 0


class ShownEpisode(NamedTuple):
    """`shown_episode`'s episode of every evaluated task, what the report draws from."""
    observations: jax.Array   # [task, T + 1, obs_dim] the reset's, then after each step
    frames: jax.Array         # [task, T + 1, F] env.frame of the same states (MJX: qpos)
    rewards: jax.Array        # [task, T]
    # The G* each step's return token came from [task, T] (return-conditioned families whose
    # return slot is a return-to-go); None otherwise.
    target_returns: Optional[jax.Array] = None


class Evaluation(NamedTuple):
    """What a family's zero- or few-shot evaluation of one seed returns."""
    returns: jax.Array        # [task, episode]
    shown: ShownEpisode


def check_finite(stage: str, step: int, losses) -> None:
    """Raises NonFiniteError naming the stage and step if any of `losses` is NaN or inf."""
    losses = np.asarray(losses)
    if not np.all(np.isfinite(losses)):
        raise NonFiniteError(f"{stage} loss became {losses[~np.isfinite(losses)][0]} at step "
                             f"{step}; lower the learning rate or check the dataset")


class TaskData(NamedTuple):
    """A run's view of its dataset: the task split and the statistics the policy takes from
    training tasks only."""
    train_ids: np.ndarray
    test_ids: np.ndarray
    train_data: Dict[str, jax.Array]   # the training tasks' episodes, [task, episode, T, ...]
    normalizer: Normalizer             # state normalizer (mean, std [obs_dim])
    target_return: float               # G*
    reward_edges: jax.Array            # [bins + 1]
    task_best_returns: np.ndarray      # [train task] each one's best offline return


def task_data(cfg: RunConfig, dataset: OfflineDataset) -> TaskData:
    train_ids, test_ids = dataset.train_ids, dataset.test_ids
    if cfg.split.train_tasks:
        train_ids = train_ids[:cfg.split.train_tasks]
    train_data = {k: jnp.asarray(v) for k, v in dataset.tasks_view(train_ids).items()}
    return TaskData(train_ids, test_ids, train_data, state_normalizer(train_data["observations"]),
                    target_return(train_data["rewards"], cfg.eval.target_return),
                    reward_bin_edges(train_data["rewards"], cfg.meta_dt.histogram_bins),
                    task_best_returns(train_data["rewards"]))


@dataclasses.dataclass(frozen=True)
class FamilyJob:
    """What a family trains and evaluates a run from, after the data stage."""
    cfg: RunConfig
    env: Any
    cache: str
    dataset: OfflineDataset
    data: TaskData
    data_hash: str                  # the dataset's generator hash
    model_dir: str                  # `cache.model_dir` of the run's dataset
    seeds: List[int]
    eval_ids: np.ndarray            # the test tasks, then the evaluated training tasks
    eval_tasks: Any                 # their task parameters, leaves [len(eval_ids), ...]
    opts: LoopOptions               # checkpoint cadence, progress and log folder (no partial)
    seconds: Dict[str, float]       # each stage's wall time, filled by the family
    dp: DataParallel
    later_modes: Sequence[str]      # the modes this config runs in next (a sweep's cells)

    @property
    def n_test(self) -> int:
        return len(self.data.test_ids)


class Family(NamedTuple):
    """An algorithm family, as `FAMILIES` holds it (its algorithms name it:
    `configs.algorithms.Algorithm.family`)."""
    # (job) -> (every seed's Evaluation, leaves [S, eval task, ...] as numpy, training-loss
    # curve [n_logs][S], test-return curve [n_evals][2][S]).
    train_and_evaluate: Callable[[FamilyJob], Tuple[Evaluation, list, list]]
    # (cfg, env) -> {what: (bytes it holds at once, the config values that set it)}: a rough
    # upper estimate of its largest stages' memory, checked before any work.
    peak_bytes: Callable[[RunConfig, Any], Dict[str, Tuple[float, str]]]


FAMILIES = Registry("algorithm family")

# Bytes of a float32 value.
FLOAT_BYTES = 4


def parameter_count(init: Callable, *args) -> int:
    """The number of parameters `init(*args)` makes, from its shapes alone (nothing runs)."""
    return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(jax.eval_shape(init, *args)))


def cached_stage(directory: str, config_hash: str, target, train: Callable[[LoopOptions], Any],
                 opts: LoopOptions) -> Tuple[Any, dict]:
    """A model stage's (tree, meta): loaded from `directory` when it holds this config's
    (`target`: the tree's shapes), else `train(loop options)` -> (tree, meta), resumable from
    directory.partial, then saved there with the config hash in its meta. A damaged
    checkpoint (a file changed since it was written) is trained again, never used. Runs
    sharing the cache wait for the one making the stage (`core.locks.exclusive`)."""
    with exclusive(directory, os.path.basename(directory), opts.progress):
        if has_checkpoint(directory):
            try:
                return load_tree(directory, target, config_hash)
            except DamagedCheckpointError as err:
                print(f"[cache] warning: {err}; training it again", file=sys.stderr,
                      flush=True)
                remove(directory)
        partial = directory + ".partial"
        tree, meta = train(dataclasses.replace(opts, partial_dir=partial,
                                               config_hash=config_hash))
        meta = {"config_hash": config_hash, **meta}
        save_tree(directory, tree, meta)
        remove(partial)
        return tree, meta


def mean_test_returns(run_eval: Dict[str, Callable], *args) -> np.ndarray:
    """Each mode's score averaged over the test tasks, for every seed: [2, S] (modes in MODES
    order). run_eval: mode -> the compiled evaluation, called with `args`."""
    return np.stack([np.asarray(SCORES[m](run_eval[m](*args).returns)).mean(-1)
                     for m in MODES])


def train_with_curves(stage: str, steps: int, log_every: int, eval_every: int, state,
                      run_chunk: Callable, evaluate_test: Callable | None, n_seeds: int,
                      opts: LoopOptions):
    """A model stage's training loop, resumable (`run_resumable`), recording each log
    interval's loss and, with eval_every > 0 and `evaluate_test`, the test return in both
    modes every eval_every steps (the paper's curves). run_chunk(state, done, n) -> (state,
    loss [S], progress metrics); evaluate_test(state) -> [2, S]. Returns (state, losses
    [n_logs, S], curve [n_evals, 2, S])."""
    n_evals = steps // eval_every if (eval_every and evaluate_test is not None) else 0
    losses = jnp.full((steps // log_every, n_seeds), jnp.nan)
    curve = jnp.full((n_evals, len(MODES), n_seeds), jnp.nan)

    def advance(carry, done, n):
        state, losses, curve = carry
        state, loss, metrics = run_chunk(state, done, n)
        if n_evals and (done + n) % eval_every == 0:
            test_return = evaluate_test(state)
            curve = curve.at[(done + n) // eval_every - 1].set(test_return)
            metrics.update({f"test_{m}": float(np.mean(r)) for m, r in zip(MODES, test_return)})
        return (state, losses.at[done // log_every].set(loss), curve), metrics

    state, losses, curve = run_resumable(stage, steps, log_every, (state, losses, curve),
                                         advance, opts)
    return state, np.asarray(losses), np.asarray(curve)
