"""What a run's report draws per test task, read from episodes without re-running a model:
the env's trace series (`Env.trace`: a velocity, a height, a planar path) of the agent's shown
evaluation episodes and of one data episode per task, the series' targets, and the task's
reference returns (its data's, its Expert's and the uniform-random policy's)."""
from __future__ import annotations

from typing import Any, Dict, Optional

import jax
import numpy as np

from metadt_jax.data.dataset import OfflineDataset

# Significant digits kept of a trace value in results.json (far below what a picture resolves).
TRACE_DIGITS = 5


def rounded(values: np.ndarray) -> list:
    """`values` as nested lists of floats rounded to TRACE_DIGITS significant digits."""
    values = np.asarray(values, np.float64)
    return np.vectorize(lambda v: float(f"{v:.{TRACE_DIGITS}g}"), otypes=[float])(values).tolist() \
        if values.size else values.tolist()


def task_at(tasks: Any, i: int) -> Any:
    """Task i of a task pytree with a leading task axis, as numpy."""
    return jax.tree.map(lambda x: np.asarray(x)[i], tasks)


def episode_traces(env, observations: np.ndarray, tasks: Any) -> Dict[str, np.ndarray]:
    """`env.trace` of episodes observations [..., task, T + 1, obs_dim] (any leading axes,
    the task axis last of them) -> name -> [..., task, T + 1(, 2)]."""
    observations = np.asarray(observations)
    lead, n_tasks = observations.shape[:-3], observations.shape[-3]
    flat = observations.reshape((-1, n_tasks) + observations.shape[-2:])
    per = [[env.trace(flat[j, i], task_at(tasks, i)) for i in range(n_tasks)]
           for j in range(flat.shape[0])]
    names = list(per[0][0]) if per and per[0] else []
    return {name: np.stack([np.stack([p[name] for p in row]) for row in per]).reshape(
        lead + (n_tasks,) + per[0][0][name].shape) for name in names}


def median_episode(dataset: OfflineDataset, task_ids: np.ndarray) -> np.ndarray:
    """Per task, the index of the dataset episode whose return is the task's median (the lower
    middle of an even count): [task]."""
    returns = dataset.episode_returns()[task_ids]                       # [task, episode]
    order = np.argsort(returns, axis=1, kind="stable")
    return order[:, (returns.shape[1] - 1) // 2]


def dataset_traces(env, dataset: OfflineDataset, task_ids: np.ndarray, tasks: Any
                   ) -> Dict[str, np.ndarray]:
    """The trace of each task's median-return episode of `dataset`: name -> [task, T + 1, ...]."""
    episodes = median_episode(dataset, task_ids)
    obs = dataset.observations[task_ids, episodes]                      # [task, T, obs_dim]
    last = dataset.next_observations[task_ids, episodes, -1:]           # [task, 1, obs_dim]
    return episode_traces(env, np.concatenate([obs, last], axis=1), tasks)


def per_task_record(env, shown_observations: np.ndarray, shown_rewards: np.ndarray,
                     shown_index: int, tasks: Any, task_ids: np.ndarray, data: OfflineDataset,
                     expert: Optional[OfflineDataset],
                     shown_target_returns: Optional[np.ndarray] = None) -> Dict[str, Any]:
    """results.json's per-test-task record for the report. shown_observations [S, task, T + 1,
    obs_dim] and shown_rewards [S, task, T]: every seed's shown episode (its index among the
    task's evaluation episodes: shown_index) of the test tasks `task_ids` (parameters `tasks`,
    leading axis task), and the G* of each of its steps [S, task, T] where the family has one.
    `data`: the run's dataset; `expert`: the Expert dataset, if made."""
    sac = data.metadata.get("sac") or {}
    per_task = lambda name: ([float(v) for v in np.asarray(sac[name])[task_ids]]
                             if sac.get(name) is not None else None)
    targets: Dict[str, list] = {}
    for i in range(len(task_ids)):
        for name, value in env.trace_targets(task_at(tasks, i)).items():
            targets.setdefault(name, []).append(np.asarray(value, np.float64).tolist())
    traces = {"episode": shown_index,
              "agent": {name: rounded(v) for name, v in
                        episode_traces(env, shown_observations, tasks).items()},
              "agent_reward": rounded(shown_rewards),
              "agent_target_return": (rounded(shown_target_returns)
                                      if shown_target_returns is not None else None),
              "targets": targets,
              "data": {name: rounded(v) for name, v in
                       dataset_traces(env, data, task_ids, tasks).items()},
              "expert": ({name: rounded(v) for name, v in
                          dataset_traces(env, expert, task_ids, tasks).items()}
                         if expert is not None else None)}
    return {"tasks": {name: v.tolist() for name, v in _named_leaves(tasks).items()},
            "data_return": [float(v) for v in data.episode_returns()[task_ids].mean(1)],
            "expert_return": ([float(v) for v in expert.episode_returns()[task_ids].mean(1)]
                              if expert is not None else None),
            "expert_score": per_task("expert_return"),
            "random_return": per_task("random_return"),
            "traces": traces}


def _named_leaves(tasks: Any) -> Dict[str, np.ndarray]:
    """A task pytree's leaves by their path ('velocity', 'goal', 'body_mass', ...)."""
    leaves = jax.tree_util.tree_flatten_with_path(tasks)[0]
    return {jax.tree_util.keystr(path, simple=True, separator="."): np.asarray(leaf)
            for path, leaf in leaves}
