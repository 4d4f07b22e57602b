"""Complementary prompt (paper Sec. 4.2, Eq. 4, Algorithm 3): of all k-step windows of a demo
trajectory, take the one on which the pretrained world model errs most.

The paper writes the window sum as t = j .. j+k (k+1 terms) for a k-step prompt; we sum the k
steps the prompt holds, t = j .. j+k-1.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from metadt_jax.configs import MetaDTConfig, WorldModelConfig
from metadt_jax.data.sampling import all_contexts, return_to_go
from metadt_jax.models.world_model import WorldModel, prediction_error


def window_count(errors: jax.Array, k: int) -> int:
    """Number of k-step windows of errors [..., T]: T - k + 1. Raises ValueError unless k is
    an integer in [1, T]."""
    T = jnp.shape(errors)[-1] if jnp.ndim(errors) else 0
    if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= T:
        raise ValueError(f"k (the prompt length) must be an integer in [1, {T}], the length of "
                         f"`errors` (shape {jnp.shape(errors)}); got {k!r}")
    return T - k + 1


def window_error_sums(errors: jax.Array, k: int) -> jax.Array:
    """errors [..., T] -> sums over every k-step window [..., T - k + 1] (entry j: t = j..j+k-1).
    Raises ValueError unless k is an integer in [1, T]."""
    window_count(errors, k)
    csum = jnp.cumsum(errors, -1)
    csum = jnp.concatenate([jnp.zeros_like(csum[..., :1]), csum], -1)
    return csum[..., k:] - csum[..., :-k]


def error_sums_to_episode_end(errors: jax.Array, k: int) -> jax.Array:
    """errors [..., T] -> [..., T - k + 1], entry j: the sum over t = j..T-1, the score the
    original's evaluation gives the window starting at j (it sums errors[j : j + max_ep_len],
    train_meta_dt.py:418-419), which favours early windows. Same k check as
    `window_error_sums`."""
    n = window_count(errors, k)
    return return_to_go(errors)[..., :n]   # the suffix sums, as of rewards


# eval.prompt_error_span -> (errors [..., T], k) -> score of every window [..., T - k + 1].
WINDOW_SCORES = {"window": window_error_sums, "to_episode_end": error_sums_to_episode_end}


def select_complementary_prompt(window_sums: jax.Array) -> jax.Array:
    """Start j of the window with the largest world-model error (paper Eq. 4): argmax.
    Raises ValueError on an empty last axis (no window)."""
    if not jnp.ndim(window_sums) or jnp.shape(window_sums)[-1] == 0:
        raise ValueError(f"window_sums must hold at least one window on its last axis; got "
                         f"shape {jnp.shape(window_sums)}")
    return jnp.argmax(window_sums, -1)


def select_prompt_start(window_sums: jax.Array, key: jax.Array, selection: str,
                        min_start: int) -> jax.Array:
    """Start of the prompt window of one trajectory ([T - k + 1] sums) by the configured rule,
    among the windows that start at step `min_start` or later: "argmax" (paper), "proportional"
    (original code: probability proportional to the error), "random" (uniform: the w/o_com
    ablation)."""
    n = window_sums.shape[-1]
    allowed = jnp.arange(n) >= min_start
    if selection == "argmax":
        return select_complementary_prompt(jnp.where(allowed, window_sums, -jnp.inf))
    if selection == "proportional":
        logits = jnp.log(jnp.maximum(window_sums, 1e-12))
        return jax.random.categorical(key, jnp.where(allowed, logits, -jnp.inf))
    return jax.random.randint(key, (), min_start, n)


def trajectory_errors(wm: WorldModel, wm_params, wm_cfg: WorldModelConfig, obs, actions,
                      rewards, next_obs) -> jax.Array:
    """World-model error of every step of one trajectory ([T, ...] arrays) -> [T], with z_t
    from the trajectory's own h-step contexts."""
    ctx = all_contexts(obs, actions, rewards, next_obs, wm_cfg.context_horizon)
    pred = wm.apply(wm_params, ctx, obs, actions, next_obs)
    return prediction_error(wm_cfg, pred, rewards, next_obs)


def prompt_window_sums(wm, wm_params, wm_cfg: WorldModelConfig, dt_cfg: MetaDTConfig, obs,
                       actions, rewards, next_obs, span: str = "window") -> jax.Array:
    """Error score of every prompt window of one trajectory: [T - k + 1], summed over the k
    steps the window holds (span "window", Eq. 4) or from its start to the episode's end
    ("to_episode_end", the original's evaluation)."""
    errors = trajectory_errors(wm, wm_params, wm_cfg, obs, actions, rewards, next_obs)
    return WINDOW_SCORES[span](errors, dt_cfg.prompt_len)
