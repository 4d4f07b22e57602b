"""A Gymnasium `Env` over any registered JAX env, so a user can drive it with a standard
`reset`/`step` loop. Each `reset` runs in a task: a fixed one given at construction, or else a
task drawn from the benchmark's training tasks with the reset's seed."""
from __future__ import annotations

from typing import Any, Optional

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np

import envs


class GymnasiumEnv(gymnasium.Env):
    metadata = {"render_modes": []}

    def __init__(self, name: str, task: Optional[Any] = None, **env_kwargs):
        self.jax_env = envs.make(name, **env_kwargs)
        self._split = self.jax_env.task_split()
        self._fixed_task = task
        e = self.jax_env
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (e.obs_dim,), np.float32)
        self.action_space = gymnasium.spaces.Box(-e.action_high, e.action_high, (e.act_dim,),
                                                 np.float32)
        self._reset = jax.jit(e.reset)
        self._step = jax.jit(e.step)
        self._key = jax.random.key(0)
        self._state = None

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        super().reset(seed=seed)
        if seed is not None:
            self._key = jax.random.key(seed)
        self._key, k_task, k_reset = jax.random.split(self._key, 3)
        if self._fixed_task is not None:
            task = self._fixed_task
        else:
            i = jax.random.randint(k_task, (), 0, len(self._split.train_ids))
            task = self._split.select(self._split.train_ids[int(i)])
        self._state = self._reset(k_reset, jax.tree.map(jnp.asarray, task))
        return np.asarray(self._state.obs, np.float32), {"task": task}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        self._state = self._step(self._state, jnp.asarray(action, jnp.float32))
        obs = np.asarray(self._state.obs, np.float32)
        # Fixed horizons: the end of an episode is a truncation, never a terminal state.
        return obs, float(self._state.reward), False, bool(self._state.done), {}
