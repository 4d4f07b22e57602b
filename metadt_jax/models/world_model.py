"""Context-aware world model (paper Sec. 4.1, App. D): a GRU context encoder E_psi over the h
transitions before step t gives z_t; the transition decoder T_varphi predicts s_{t+1} from
(s_t, a_t, z_t), and the reward decoder R_phi predicts r_t from (s_t, a_t, s_{t+1}, z_t) as in
App. D and the original (from (s_t, a_t, z_t) with reward_uses_next_state=False)."""
from __future__ import annotations

from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from metadt_jax.configs import WorldModelConfig
from metadt_jax.data.sampling import Context


class ContextEncoder(nn.Module):
    cfg: WorldModelConfig

    @nn.compact
    def __call__(self, ctx: Context) -> jax.Array:
        """ctx fields [h, ...] (any leading batch axes), already normalised -> z [latent_dim]."""
        e = self.cfg.input_embed_dim
        parts = [nn.relu(nn.Dense(e, name="embed_obs")(ctx.obs)),
                 nn.relu(nn.Dense(e, name="embed_action")(ctx.actions)),
                 nn.relu(nn.Dense(e, name="embed_reward")(ctx.rewards[..., None])),
                 nn.relu(nn.Dense(e, name="embed_next_obs")(ctx.next_obs))]
        tokens = jnp.concatenate(parts, -1)                          # [..., h, 4e]
        # Unrolled over the h (a handful of) context steps: a GPU runs a scan as a device
        # loop whose every iteration is a host round trip, here inside each training step and
        # each evaluation step. The parameters and outputs are those of the rolled scan.
        rnn = nn.RNN(nn.GRUCell(self.cfg.gru_hidden, name="gru"), unroll=tokens.shape[-2],
                     name="rnn")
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
    reward: jax.Array       # [...] raw units
    next_obs: jax.Array     # [..., obs_dim] raw units
    reward_scale: jax.Array  # [] the error unit of rewards (1 without normalisation)
    obs_scale: jax.Array    # [obs_dim] the error unit of each state dim


NORMALIZER = "normalizer"   # variable collection of the input statistics (not trained)


class WorldModel(nn.Module):
    """Takes and returns raw-unit arrays. With cfg.normalize, states and rewards are
    standardised inside with training-task statistics (the `normalizer` collection, set by
    `with_statistics`), so that on MuJoCo, where velocities reach ~10, the reward term of Eq. 3
    is not drowned by the transition term; the errors of Eq. 3 are then in standard units."""
    cfg: WorldModelConfig
    obs_dim: int

    def setup(self):
        c = self.cfg
        self.context_encoder = ContextEncoder(c)
        self.reward_decoder = MLP(c.decoder_hidden, c.decoder_layers, 1)
        self.transition_decoder = MLP(c.decoder_hidden, c.decoder_layers, self.obs_dim)
        d = self.obs_dim
        self.obs_mean = self.variable(NORMALIZER, "obs_mean", jnp.zeros, (d,))
        self.obs_std = self.variable(NORMALIZER, "obs_std", jnp.ones, (d,))
        self.reward_mean = self.variable(NORMALIZER, "reward_mean", jnp.zeros, ())
        self.reward_std = self.variable(NORMALIZER, "reward_std", jnp.ones, ())

    def _stats(self):
        # Statistics are data, not weights: no gradient reaches them (Adam leaves them as set).
        return jax.tree.map(jax.lax.stop_gradient, (self.obs_mean.value, self.obs_std.value,
                                                    self.reward_mean.value, self.reward_std.value))

    def _norm_obs(self, obs):
        mean, std, _, _ = self._stats()
        return (obs - mean) / std

    def _norm_reward(self, reward):
        _, _, mean, std = self._stats()
        return (reward - mean) / std

    def encode(self, ctx: Context) -> jax.Array:
        # Zero padding before the episode start (all-zero steps) stays zero. A real step is
        # never all zeros (Point-Robot starts at s = 0, but its action and reward are not 0).
        valid = (jnp.any(ctx.obs != 0, -1) | jnp.any(ctx.actions != 0, -1) |
                 (ctx.rewards != 0) | jnp.any(ctx.next_obs != 0, -1))   # [..., h]
        keep = lambda x: jnp.where(valid[..., None], x, 0.0)
        return self.context_encoder(Context(
            keep(self._norm_obs(ctx.obs)), ctx.actions,
            jnp.where(valid, self._norm_reward(ctx.rewards), 0.0),
            keep(self._norm_obs(ctx.next_obs))))

    def decode(self, obs, action, next_obs, z) -> Prediction:
        obs_n, next_n = self._norm_obs(obs), self._norm_obs(next_obs)
        reward_in = [obs_n, action, next_n, z] if self.cfg.reward_uses_next_state else \
            [obs_n, action, z]
        reward_n = self.reward_decoder(jnp.concatenate(reward_in, -1))[..., 0]
        next_pred_n = self.transition_decoder(jnp.concatenate([obs_n, action, z], -1))
        obs_mean, obs_std, reward_mean, reward_std = self._stats()
        return Prediction(reward_n * reward_std + reward_mean, next_pred_n * obs_std + obs_mean,
                          reward_std, obs_std)

    def __call__(self, ctx, obs, action, next_obs):
        return self.decode(obs, action, next_obs, self.encode(ctx))


def with_statistics(cfg: WorldModelConfig, variables: dict, observations, rewards) -> dict:
    """The model's variables with the normaliser set from TRAINING-task arrays
    ([task, episode, time, ...]); identity statistics when cfg.normalize is off."""
    if not cfg.normalize:
        return variables
    obs = observations.reshape(-1, observations.shape[-1])
    stats = {"obs_mean": obs.mean(0), "obs_std": obs.std(0) + 1e-6,
             "reward_mean": rewards.mean(), "reward_std": rewards.std() + 1e-6}
    return {**variables, NORMALIZER: stats}


def prediction_error(cfg: WorldModelConfig, pred: Prediction, reward, next_obs) -> jax.Array:
    """Per-sample error of paper Eq. 3: (r - R)^2 + ||s' - T||^2, with the decoders in use,
    each term in the units of `pred` (standard units with normalisation)."""
    reward_err = jnp.square((reward - pred.reward) / pred.reward_scale)
    transition_err = jnp.sum(jnp.square((next_obs - pred.next_obs) / pred.obs_scale), -1)
    return {"both": reward_err + transition_err, "reward": reward_err,
            "transition": transition_err}[cfg.decoders]
