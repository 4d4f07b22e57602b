"""Policy rollouts as one compiled program: `lax.scan` over time, vmapped over episodes (and,
by the caller, over tasks)."""
from __future__ import annotations

from typing import Any, Callable, NamedTuple, Optional

import jax

from envs.base import Env

# policy(params, obs [obs_dim], key) -> action [act_dim]
Policy = Callable[[Any, jax.Array, jax.Array], jax.Array]


class Trajectories(NamedTuple):
    observations: jax.Array       # [..., T, obs_dim]
    actions: jax.Array            # [..., T, act_dim]
    rewards: jax.Array            # [..., T]
    next_observations: jax.Array  # [..., T, obs_dim]


def rollout_episode(env: Env, policy: Policy, params, task, key) -> Trajectories:
    reset_key, step_key = jax.random.split(key)
    state = env.reset(reset_key, task)

    def step(state, key):
        action = policy(params, state.obs, key)
        next_state = env.step(state, action)
        return next_state, (state.obs, action, next_state.reward, next_state.obs)

    _, (obs, actions, rewards, next_obs) = jax.lax.scan(
        step, state, jax.random.split(step_key, env.episode_len))
    return Trajectories(obs, actions, rewards, next_obs)


def rollout_episodes(env: Env, policy: Policy, params, task, key, n_episodes: int,
                     at_once: Optional[int] = None):
    """n_episodes independent episodes of one task: fields [n_episodes, T, ...]. All run at
    once (vmap), or groups of `at_once` one after another (the same episodes: each keeps its
    key)."""
    keys = jax.random.split(key, n_episodes)
    one = lambda k: rollout_episode(env, policy, params, task, k)
    if at_once is None or at_once >= n_episodes:
        return jax.vmap(one)(keys)
    return jax.lax.map(one, keys, batch_size=at_once)


def episodes_at_once(env: Env, copies: int, n_episodes: int) -> Optional[int]:
    """How many of n_episodes may run at once when the rollout runs `copies` times side by side
    (vmapped over tasks, checkpoints...): all (None) unless that exceeds the env's cap on
    running episodes (Env.max_parallel_episodes)."""
    cap = env.max_parallel_episodes
    if cap is None or copies * n_episodes <= cap:
        return None
    return max(1, cap // copies)


def random_policy(env: Env) -> Policy:
    return lambda params, obs, key: env.random_action(key)
