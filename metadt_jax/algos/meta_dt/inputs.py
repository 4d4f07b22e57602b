"""The transformer's inputs, built by the same functions in training (offline episodes) and at
test time (the episode's buffers filled up to t): the left-padded K-step window ending at step
t (`step_window`), the k-step prompt from a stored trajectory (`prompt_segment`), and their
shapes (`dummy_inputs`)."""
from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp

from metadt_jax.configs import MetaDTConfig
from metadt_jax.data.sampling import gather_window, window_indices
from metadt_jax.models.transformer import Segment


def step_window(rtg, obs, actions, t, length: int, z: Optional[jax.Array] = None) -> Segment:
    """The `length` steps ending at step t of one episode's arrays ([T, ...]: the return slot
    [T] or [T, bins], normalised states, actions / action_high, z [T, latent] or None),
    left-padded with zeros (mask 0) before the episode's start, with each step's timestep."""
    w = window_indices(t, length)
    return Segment(rtg=gather_window(rtg, w), obs=gather_window(obs, w),
                   actions=gather_window(actions, w),
                   timesteps=(w.index * w.mask).astype(jnp.int32), mask=w.mask,
                   z=None if z is None else gather_window(z, w))


def prompt_segment(rtg, obs, actions, start, k: int) -> Segment:
    """k steps from `start` of one trajectory ([T, ...] arrays)."""
    idx = start + jnp.arange(k)
    return Segment(rtg=rtg[idx], obs=obs[idx], actions=actions[idx],
                   timesteps=idx.astype(jnp.int32), mask=jnp.ones(k))


def return_shape(cfg: MetaDTConfig) -> tuple:
    """Per-step shape of the return slot: () for return-to-go, (bins,) for histograms."""
    return (cfg.histogram_bins,) if cfg.return_token == "histogram" else ()


def dummy_inputs(cfg: MetaDTConfig, obs_dim: int, act_dim: int, latent_dim: int):
    """A main window and a prompt of the model's input shapes (for initialisation)."""
    K, k = cfg.seq_len, cfg.prompt_len
    r = return_shape(cfg)
    main = Segment(jnp.zeros((K,) + r), jnp.zeros((K, obs_dim)), jnp.zeros((K, act_dim)),
                   jnp.zeros(K, jnp.int32), jnp.ones(K), jnp.zeros((K, latent_dim)))
    prompt = Segment(jnp.zeros((k,) + r), jnp.zeros((k, obs_dim)), jnp.zeros((k, act_dim)),
                     jnp.zeros(k, jnp.int32), jnp.ones(k))
    return main, prompt
