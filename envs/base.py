"""The env protocol: pure `reset(key, task) -> State` and `step(state, action) -> State`.

A task is data: a pytree of parameters with a leading task axis when batched, sampled by the pure
`sample_tasks(key, n)`, so a rollout over many tasks is a `jax.vmap` over (task, key).
All benchmark envs have a fixed horizon: `done` marks the horizon (a truncation, never a
terminal state), which is why value learning bootstraps through it.
"""
from __future__ import annotations

import abc
import dataclasses
import functools
from typing import Any, Callable, Dict, Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

# Seed of the fixed train/test task split (documented in the README): tasks are
# `env.sample_tasks(jax.random.key(TASK_SPLIT_SEED), n_train + n_test)`, ids [0, n_train) train.
TASK_SPLIT_SEED = 2024


def on_cpu(draw: Callable[[], Any]) -> Any:
    """`draw()`'s arrays as numpy, computed on the CPU backend whatever the default device: a
    benchmark's tasks must not depend on the accelerator (a GPU's fused multiply-adds moved
    Cheetah-Vel's goal velocities by one float32 ulp)."""
    with jax.default_device(jax.devices("cpu")[0]):
        return jax.tree.map(np.asarray, draw())


@struct.dataclass
class State:
    obs: jax.Array      # [obs_dim] what the agent sees
    reward: jax.Array   # [] reward of the step that led here (0 after reset)
    done: jax.Array     # [] bool, True once t == episode_len
    t: jax.Array        # [] int32 steps taken in this episode
    physics: Any        # env-specific simulator state
    task: Any           # the task pytree this episode runs in


@dataclasses.dataclass(frozen=True)
class TaskSplit:
    """All tasks of a benchmark and which ids are held out."""
    tasks: Any               # pytree, leading axis n_train + n_test
    train_ids: np.ndarray    # [n_train] int
    test_ids: np.ndarray     # [n_test] int
    seed: int

    def select(self, ids) -> Any:
        ids = np.asarray(ids)
        return jax.tree.map(lambda x: x[ids], self.tasks)

    def to_json(self) -> dict:
        return {
            "seed": self.seed,
            "train_ids": [int(i) for i in self.train_ids],
            "test_ids": [int(i) for i in self.test_ids],
            "tasks": jax.tree.map(lambda x: np.asarray(x).tolist(), self.tasks),
        }

    def matches(self, recorded: Any) -> bool:
        """Whether a split recorded by `to_json` is this one: the same seed and ids, and task
        parameters equal up to float32 rounding (a split drawn on a GPU before `on_cpu` differs
        from the CPU's in the last bit)."""
        mine = self.to_json()
        if not isinstance(recorded, dict) or any(recorded.get(k) != mine[k]
                                                 for k in ("seed", "train_ids", "test_ids")):
            return False
        (a, a_tree), (b, b_tree) = (jax.tree.flatten(t) for t in (mine["tasks"],
                                                                  recorded.get("tasks")))
        return a_tree == b_tree and np.allclose(np.asarray(a, float), np.asarray(b, float),
                                                rtol=1e-6, atol=0)


class Env(abc.ABC):
    """Subclasses set the class attributes and implement the three pure functions."""
    name: str
    obs_dim: int
    act_dim: int
    episode_len: int
    n_train_tasks: int
    n_test_tasks: int
    action_high: float   # actions live in [-action_high, action_high]^act_dim
    # Return-to-go scale of the transformer input (original: 10 Point-Robot, 500 otherwise).
    rtg_scale: float = 500.0
    # Episodes that may run at once: None for pure-JAX envs; host-simulated envs (Meta-World)
    # hold one simulator per running episode, and the data stage stays below their cap.
    max_parallel_episodes: Optional[int] = None
    # The constructor's simulator settings, by keyword, with the values each accepts (`{}`: no
    # simulator to set, as Point-Robot). `simulator_settings()` returns one value of each.
    simulator_choices: Dict[str, Tuple[str, ...]] = {}

    @abc.abstractmethod
    def sample_tasks(self, key: jax.Array, n: int) -> Any:
        """Pytree of task parameters with leading axis n."""

    @abc.abstractmethod
    def reset(self, key: jax.Array, task: Any) -> State:
        ...

    @abc.abstractmethod
    def step(self, state: State, action: jax.Array) -> State:
        ...

    @functools.cached_property
    def _task_template(self):
        """One task as `sample_tasks` draws it: (its tree structure, its leaves' shapes)."""
        batch = jax.eval_shape(lambda: self.sample_tasks(jax.random.key(0), 1))
        return jax.tree.structure(batch), [x.shape[1:] for x in jax.tree.leaves(batch)]

    def check_task(self, task: Any) -> None:
        """Raises ValueError unless `task` is one task of this env, the pytree of one draw of
        `sample_tasks` (shapes are static, so inside jit this costs nothing)."""
        structure, shapes = self._task_template
        if jax.tree.structure(task) != structure or \
                [np.shape(x) for x in jax.tree.leaves(task)] != shapes:
            raise ValueError(f"task must be one {self.name} task, shaped "
                             f"{_shape_text(structure.unflatten(shapes))}; got "
                             f"{_shape_text(jax.tree.map(np.shape, task))}")

    def check_action(self, action: Any) -> None:
        """Raises ValueError unless `action` is one action: shape (act_dim,)."""
        if np.shape(action) != (self.act_dim,):
            raise ValueError(f"action must have shape ({self.act_dim},) for {self.name}; got "
                             f"{np.shape(action)}")

    def frame(self, state: State) -> jax.Array:
        """What a picture of the state needs, [F] (pure; evaluation records it per step of the
        episodes it shows): the observation here; MJX envs give qpos, so that a trajectory can
        be rendered."""
        return state.obs

    def trace(self, observations: np.ndarray, task: Any) -> Dict[str, np.ndarray]:
        """Quantities a report plots over an episode, from its observations [T + 1, obs_dim]
        (the reset's, then after each step) and its task (numpy): name -> [T + 1] series or
        [T + 1, 2] planar path. The same function reads the agent's episodes and the
        datasets' (none here)."""
        del observations, task
        return {}

    def trace_targets(self, task: Any) -> Dict[str, np.ndarray]:
        """What a trace series aims at in this task, by the series' name: [] for a [T + 1]
        series (a target value), [2] for a path (a goal point); none here."""
        del task
        return {}

    def simulator_settings(self) -> dict:
        """Constructor settings that change the simulated dynamics (none here). The data stage
        hashes them with its configs, so a cache never serves data simulated otherwise."""
        return {}

    def task_split(self, seed: int = TASK_SPLIT_SEED) -> TaskSplit:
        n = self.n_train_tasks + self.n_test_tasks
        tasks = on_cpu(lambda: self.sample_tasks(jax.random.key(seed), n))
        return TaskSplit(tasks=tasks, train_ids=np.arange(self.n_train_tasks),
                         test_ids=np.arange(self.n_train_tasks, n), seed=seed)

    def random_action(self, key: jax.Array) -> jax.Array:
        return jax.random.uniform(key, (self.act_dim,), minval=-self.action_high,
                                  maxval=self.action_high)


def check_task_count(n: Any) -> int:
    """`sample_tasks`' n: an integer >= 0 (ValueError naming it otherwise)."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise ValueError(f"n (the number of tasks) must be an integer >= 0; got {n!r}")
    return int(n)


def _shape_text(shapes: Any) -> str:
    """A task's leaves' shapes in words, e.g. {'goal': (2,)}."""
    return str(jax.tree.map(tuple, shapes, is_leaf=lambda x: isinstance(x, tuple)))


def clip_action(action: jax.Array, high: float) -> jax.Array:
    return jnp.clip(action, -high, high)
