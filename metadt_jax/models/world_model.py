"""Context-aware world model (paper Sec. 4.1, App. D): a GRU context encoder E_psi over the h
transitions before step t gives z_t; reward decoder R_phi and transition decoder T_varphi
predict r_t and s_{t+1} from (s_t, a_t, z_t)."""
from __future__ import annotations

from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from metadt_jax.config import WorldModelConfig
from metadt_jax.data.sampling import Context


class ContextEncoder(nn.Module):
    cfg: WorldModelConfig

    @nn.compact
    def __call__(self, ctx: Context) -> jax.Array:
        """ctx fields [h, ...] (any leading batch axes) -> z [latent_dim]."""
        e = self.cfg.input_embed_dim
        parts = [nn.relu(nn.Dense(e, name="embed_obs")(ctx.obs)),
                 nn.relu(nn.Dense(e, name="embed_action")(ctx.actions)),
                 nn.relu(nn.Dense(e, name="embed_reward")(ctx.rewards[..., None])),
                 nn.relu(nn.Dense(e, name="embed_next_obs")(ctx.next_obs))]
        tokens = jnp.concatenate(parts, -1)                          # [..., h, 4e]
        rnn = nn.RNN(nn.GRUCell(self.cfg.gru_hidden, name="gru"), name="rnn")
        hidden = rnn(tokens)                                         # [..., h, gru_hidden]
        return nn.Dense(self.cfg.latent_dim, name="to_latent")(hidden[..., -1, :])


class MLP(nn.Module):
    hidden: int
    layers: int
    out: int

    @nn.compact
    def __call__(self, x):
        for i in range(self.layers):
            x = nn.relu(nn.Dense(self.hidden, name=f"hidden_{i}")(x))
        return nn.Dense(self.out, name="out")(x)


class Prediction(NamedTuple):
    reward: jax.Array     # [...]
    next_obs: jax.Array   # [..., obs_dim]


class WorldModel(nn.Module):
    cfg: WorldModelConfig
    obs_dim: int

    def setup(self):
        c = self.cfg
        self.context_encoder = ContextEncoder(c)
        self.reward_decoder = MLP(c.decoder_hidden, c.decoder_layers, 1)
        self.transition_decoder = MLP(c.decoder_hidden, c.decoder_layers, self.obs_dim)

    def encode(self, ctx: Context) -> jax.Array:
        return self.context_encoder(ctx)

    def decode(self, obs, action, next_obs, z) -> Prediction:
        reward_in = [obs, action, next_obs, z] if self.cfg.reward_uses_next_state else \
            [obs, action, z]
        reward = self.reward_decoder(jnp.concatenate(reward_in, -1))[..., 0]
        next_obs_pred = self.transition_decoder(jnp.concatenate([obs, action, z], -1))
        return Prediction(reward, next_obs_pred)

    def __call__(self, ctx, obs, action, next_obs):
        return self.decode(obs, action, next_obs, self.encode(ctx))


def prediction_error(cfg: WorldModelConfig, pred: Prediction, reward, next_obs) -> jax.Array:
    """Per-sample error of paper Eq. 3: (r - R)^2 + ||s' - T||^2, with the decoders in use."""
    reward_err = jnp.square(reward - pred.reward)
    transition_err = jnp.sum(jnp.square(next_obs - pred.next_obs), -1)
    return {"both": reward_err + transition_err, "reward": reward_err,
            "transition": transition_err}[cfg.decoders]
