"""Pure array functions shared by training and evaluation, so both build inputs identically:
return-to-go, zero-padded h-step contexts, left-padded K-step windows, statistics from
training tasks only, and batch sampling inside jit."""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


def return_to_go(rewards: jax.Array) -> jax.Array:
    """R̂_t = sum_{i >= t} r_i (undiscounted, DT Sec. 3.2) on the last axis: [..., T] -> [..., T]."""
    return jnp.flip(jnp.cumsum(jnp.flip(rewards, -1), -1), -1)


def reward_bin_edges(train_rewards: np.ndarray, n_bins: int) -> jax.Array:
    """n_bins equal-width bins over the TRAINING-task reward range: edges [n_bins + 1]."""
    low, high = float(np.min(train_rewards)), float(np.max(train_rewards))
    return jnp.linspace(low, high + 1e-6 * max(1.0, abs(high)), n_bins + 1)


def reward_one_hot(rewards: jax.Array, edges: jax.Array) -> jax.Array:
    """[..., T] -> [..., T, n_bins]; rewards outside the edges fall in the end bins."""
    n_bins = edges.shape[0] - 1
    ids = jnp.clip(jnp.searchsorted(edges, rewards, side="right") - 1, 0, n_bins - 1)
    return jax.nn.one_hot(ids, n_bins)


def future_reward_histograms(rewards: jax.Array, edges: jax.Array) -> jax.Array:
    """Generalized DT's (Categorical DT) hindsight statistic: at step t the normalised
    histogram of r_t .. r_{T-1}. [..., T] -> [..., T, n_bins], each row sums to 1."""
    counts = jnp.flip(jnp.cumsum(jnp.flip(reward_one_hot(rewards, edges), -2), -2), -2)
    return counts / counts.sum(-1, keepdims=True)


def past_reward_histogram(rewards: jax.Array, t, edges: jax.Array) -> jax.Array:
    """The aligned zero-shot stand-in: the normalised histogram of the rewards r_0 .. r_{t-1}
    received so far in this episode ([T] buffer, zeros at t = 0) -> [n_bins]."""
    seen = (jnp.arange(rewards.shape[0]) < t).astype(jnp.float32)[:, None]
    counts = (reward_one_hot(rewards, edges) * seen).sum(0)
    return counts / jnp.maximum(counts.sum(), 1.0)


class Context(NamedTuple):
    """The h transitions before step t, oldest first (paper Eq. 2: mu_t ends with s_t, which is
    the next state of the last transition). Steps before the episode start are zeros."""
    obs: jax.Array        # [h, obs_dim]
    actions: jax.Array    # [h, act_dim]
    rewards: jax.Array    # [h]
    next_obs: jax.Array   # [h, obs_dim]


def context_window(obs, actions, rewards, next_obs, t, h: int) -> Context:
    """Context mu_t from one episode's arrays ([T, dim]; only indices < t are read).

    The same function serves training (full offline episodes) and evaluation (the episode's
    buffers filled up to t), so padding at episode starts is identical in both.
    """
    idx = t - h + jnp.arange(h)                  # [h] steps t-h .. t-1
    valid = idx >= 0
    safe = jnp.clip(idx, 0, obs.shape[0] - 1)

    def take(x):
        picked = x[safe]
        mask = valid.reshape((h,) + (1,) * (picked.ndim - 1))
        return jnp.where(mask, picked, 0.0)

    return Context(take(obs), take(actions), take(rewards), take(next_obs))


def all_contexts(obs, actions, rewards, next_obs, h: int) -> Context:
    """Contexts of every step of one episode: fields [T, h, ...]."""
    steps = jnp.arange(obs.shape[0])
    return jax.vmap(lambda t: context_window(obs, actions, rewards, next_obs, t, h))(steps)


class Window(NamedTuple):
    """K steps ending at step t, left-padded where t < K-1 (mask 0, values 0)."""
    index: jax.Array      # [K] step index (clipped to 0 on padding)
    mask: jax.Array       # [K] 1 for real steps


def window_indices(t, length: int) -> Window:
    idx = t - length + 1 + jnp.arange(length)
    return Window(jnp.maximum(idx, 0), (idx >= 0).astype(jnp.float32))


def gather_window(x: jax.Array, window: Window) -> jax.Array:
    """x [T, ...] -> [K, ...] with padded steps zeroed."""
    picked = x[window.index]
    return picked * window.mask.reshape((-1,) + (1,) * (picked.ndim - 1))


class Normalizer(NamedTuple):
    mean: jax.Array   # [obs_dim]
    std: jax.Array    # [obs_dim]

    def __call__(self, obs):
        return (obs - self.mean) / self.std


def state_normalizer(train_observations: np.ndarray) -> Normalizer:
    """Mean/std over all TRAINING-task observations ([task, episode, time, dim])."""
    flat = np.asarray(train_observations).reshape(-1, train_observations.shape[-1])
    return Normalizer(jnp.asarray(flat.mean(0)), jnp.asarray(flat.std(0) + 1e-6))


def target_return(train_rewards: np.ndarray, statistic: str) -> float:
    """G* from training tasks only ([task, episode, time] rewards): the mean (or max) over
    training tasks of each task's best offline return (the mean also stands for the per-step
    rules that read z where one number is reported, and is the floor of
    "max_mean_nearest_train_task_best"). The original used the test task's best return, which
    leaks test-task knowledge."""
    best = task_best_returns(train_rewards)
    return float(best.max() if statistic == "train_task_best_max" else best.mean())


def task_best_returns(train_rewards: np.ndarray) -> np.ndarray:
    """Each training task's best offline return: [task, episode, time] rewards -> [task]."""
    return np.asarray(train_rewards).sum(-1).max(1)


def top_return_episodes(rewards: jax.Array, n: int) -> jax.Array:
    """Ids of the n highest-return episodes per task: [task, episode, T] -> [task, n]."""
    return jax.lax.top_k(rewards.sum(-1), n)[1]
