"""Policy rollouts as one compiled program: `lax.scan` over time, vmapped over episodes (and,
by the caller, over tasks). Episode jobs (`make_jobs`, `run_jobs`) put episodes of different
policies, tasks and the uniform-random policy through one program of fixed shapes."""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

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


def rollout_episodes(env: Env, policy: Policy, params, task, key, n_episodes: int):
    """n_episodes independent episodes of one task, all at once (vmap): fields
    [n_episodes, T, ...]. Episode i starts from key `split(key, n_episodes)[i]`."""
    keys = jax.random.split(key, n_episodes)
    return jax.vmap(lambda k: rollout_episode(env, policy, params, task, k))(keys)


class EpisodeJobs(NamedTuple):
    """Episodes grouped in jobs of E that share a policy and a task: what one compiled rollout
    program runs, whoever asks for the episodes (checkpoint scores, the random policy's
    returns, the datasets), so that they all share one compile."""
    params: Any         # policy parameters, leaves [J, ...]
    tasks: Any          # task parameters, leaves [J, ...]
    keys: jax.Array     # [J, E] one key per episode
    random: jax.Array   # [J] bool: uniform-random actions instead of the policy's


def make_jobs(params, tasks, keys, random, n_episodes: int, per_job: int) -> EpisodeJobs:
    """A requests of n_episodes each (params and tasks with leaves [A, ...], keys [A], random
    [A]) as A x m jobs of `per_job` episodes, m = ceil(n_episodes / per_job), request-major.
    Episode i of request a starts from `split(keys[a], n_episodes)[i]`, as in
    `rollout_episodes`; the m x per_job - n_episodes extra episodes repeat the last key and
    `episodes_of` drops them."""
    m = -(-n_episodes // per_job)
    episode_keys = jax.vmap(lambda k: jax.random.split(k, n_episodes))(keys)    # [A, n]
    episode_keys = jnp.concatenate(
        [episode_keys, jnp.repeat(episode_keys[:, -1:], m * per_job - n_episodes, 1)], 1)
    repeat = lambda x: jnp.repeat(jnp.asarray(x), m, 0)
    return EpisodeJobs(jax.tree.map(repeat, params), jax.tree.map(repeat, tasks),
                       episode_keys.reshape((-1, per_job)), repeat(random))


def episodes_of(x, n_requests: int, n_episodes: int):
    """Per-episode results of `make_jobs`' jobs, [A x m, E, ...], as [A, n_episodes, ...]."""
    x = x.reshape((n_requests, -1) + x.shape[2:])
    return x[:, :n_episodes]


def concat_jobs(*jobs: EpisodeJobs) -> EpisodeJobs:
    return jax.tree.map(lambda *x: jnp.concatenate(x), *jobs)


def make_job_runner(env: Env, policy: Policy) -> Callable:
    """A compiled program: EpisodeJobs of J jobs -> Trajectories [J, E, T, ...] (J and E fix
    its shapes). Random jobs act with `random_policy` on the step's key, the others with
    `policy(params, obs, key)`, so either gives what `rollout_episodes` gives it."""
    uniform = random_policy(env)

    def act(params, obs, key):
        policy_params, random = params
        return jnp.where(random, uniform(None, obs, key), policy(policy_params, obs, key))

    def job(params, task, keys, random):
        return jax.vmap(lambda k: rollout_episode(env, act, (params, random), task, k))(keys)

    def run_episode_jobs(jobs: EpisodeJobs) -> Trajectories:
        return jax.vmap(job)(*jobs)

    return jax.jit(run_episode_jobs)


def run_jobs(runner: Callable, jobs: EpisodeJobs, per_call: int,
             reduce: Callable = lambda traj: traj):
    """All jobs through `runner` in calls of `per_call` jobs (the last call padded with
    repeats of the last job, whose results are dropped): `reduce(Trajectories [per_call, E,
    ...])` of every call, concatenated along the jobs. Every call has the same shapes, so the
    runner compiles once."""
    n = jobs.keys.shape[0]
    padded = jax.tree.map(lambda x: jnp.concatenate(
        [x, jnp.repeat(x[-1:], -n % per_call, 0)]), jobs)
    parts = [reduce(runner(jax.tree.map(lambda x: x[i:i + per_call], padded)))
             for i in range(0, n, per_call)]
    return jax.tree.map(lambda *x: jnp.concatenate(x)[:n], *parts)


def random_policy(env: Env) -> Policy:
    return lambda params, obs, key: env.random_action(key)
