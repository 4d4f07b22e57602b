"""Point-Robot (paper App. B.1): a point starts at the origin, moves by the clipped action and is
rewarded by minus its distance to a hidden goal, goals uniform in [-1, 1]^2, horizon 20."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs.base import Env, State, check_task_count, clip_action


class PointRobot(Env):
    name = "point_robot"
    obs_dim = 2
    act_dim = 2
    episode_len = 20
    n_train_tasks = 45
    n_test_tasks = 5
    action_high = 0.1
    rtg_scale = 10.0

    def sample_tasks(self, key, n):
        return {"goal": jax.random.uniform(key, (check_task_count(n), 2), minval=-1.0,
                                           maxval=1.0)}

    def reset(self, key, task):
        del key  # every episode starts at the origin
        self.check_task(task)
        position = jnp.zeros(2)
        return State(obs=position, reward=jnp.zeros(()), done=jnp.array(False),
                     t=jnp.zeros((), jnp.int32), physics=position, task=task)

    def step(self, state, action):
        self.check_action(action)
        position = state.physics + clip_action(action, self.action_high)
        reward = -jnp.linalg.norm(position - state.task["goal"])  # distance after the move
        t = state.t + 1
        return State(obs=position, reward=reward, done=t >= self.episode_len, t=t,
                     physics=position, task=state.task)

    def trace(self, observations, task):
        return {"position": np.asarray(observations)[:, :2]}   # [T + 1, 2], from the origin

    def trace_targets(self, task):
        return {"position": np.asarray(task["goal"])}
