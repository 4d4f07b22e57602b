"""Flax modules of the TD-based baselines: MLPs, transition encoders, Gaussian heads, the
deterministic actor and the twin critics of TD3+BC."""
from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from metadt_jax.models.world_model import MLP   # the world model's decoder MLP, reused


class TransitionEncoder(nn.Module):
    """One transition's features (s, a, r, s') -> its encoding. CORRO: L2-normalised output
    (MLPEncoder with normalize_z); CSRO: tanh output (MlpEncoder, output_activation=tanh)."""
    hidden: int
    layers: int
    latent: int
    output: str   # "l2" | "tanh"

    @nn.compact
    def __call__(self, x):
        e = MLP(self.hidden, self.layers, self.latent)(x)
        if self.output == "l2":
            return e / jnp.maximum(jnp.linalg.norm(e, axis=-1, keepdims=True), 1e-12)
        return jnp.tanh(e)


class GaussianHead(nn.Module):
    """x -> (mean, log variance) of a diagonal Gaussian over `out` dimensions."""
    hidden: int
    layers: int
    out: int

    @nn.compact
    def __call__(self, x):
        h = MLP(self.hidden, self.layers, 2 * self.out)(x)
        mean, log_var = jnp.split(h, 2, axis=-1)
        return mean, jnp.clip(log_var, -10.0, 10.0)


class Actor(nn.Module):
    """pi(s, z) in [-1, 1]^act_dim."""
    hidden: int
    layers: int
    act_dim: int

    @nn.compact
    def __call__(self, obs_z):
        return jnp.tanh(MLP(self.hidden, self.layers, self.act_dim)(obs_z))


class TwinCritic(nn.Module):
    """(Q1, Q2)(s, z, a), each [...]."""
    hidden: int
    layers: int

    @nn.compact
    def __call__(self, obs_z, action):
        x = jnp.concatenate([obs_z, action], -1)
        q1 = MLP(self.hidden, self.layers, 1, name="q1")(x)[..., 0]
        q2 = MLP(self.hidden, self.layers, 1, name="q2")(x)[..., 0]
        return q1, q2
