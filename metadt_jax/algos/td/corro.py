"""CORRO (Yuan & Lu 2022, "Robust Task Representations for Offline Meta-Reinforcement Learning
via Contrastive Learning") on the project's datasets.

Stages, each a pure `make_xxx_train(cfg, ...) -> (init, run)` of one seed (vmap over seeds):
1. (negative_source="model") the generative model: a conditional VAE of (r, s') given (s, a),
   fitted on the transitions of all training tasks (CORRO Sec. 4.3; the original's
   train_generative_model.py): loss = MSE(s') + MSE(r) + beta * KL(q(u | s, a, r, s') || N(0, I)).
2. The transition encoder q(z | s, a, r, s'), an MLP with L2-normalised output, trained with
   InfoNCE (CORRO Eq. 5 and 7): for an anchor transition x = (s, a, r, s') of task i, the
   positive is another transition of task i, and the negatives share the anchor's (s, a) with
   (r, s') of other tasks, made by the generative model (decoder(s, a, u), u ~ N(0, I)) or by
   randomisation (r + N(0, sigma_r^2), s' + N(0, sigma_s^2); the original's
   relabel_type=reward_randomize). Similarities are dot products of the normalised encodings
   over a temperature.
3. The actor-critic (TD3+BC on [s, z], metadt_jax.algos.td.td_agent) with the encoder FROZEN,
   as in the original (train_offpolicy_with_trained_encoder.py encodes under torch.no_grad):
   z of a context is the mean of its transitions' encodings (CORRO's mean aggregator; the
   original also offers a learned attention pooling).
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from metadt_jax.algos.td.config import CORROConfig, TDConfig
from metadt_jax.algos.td.networks import MLP, GaussianHead, TransitionEncoder
from metadt_jax.algos.td.td_agent import (TDState, TransitionStats, context_mask, features,
                                          gather, make_td3bc, masked_mean, sample_batch_tasks,
                                          sample_in_tasks, split_features, td_batch)


def info_nce(query: jax.Array, key: jax.Array, negatives: jax.Array,
             temperature: float) -> jax.Array:
    """InfoNCE (CORRO Eq. 5; van den Oord et al. 2018): query, key [B, d], negatives [B, K, d]
    -> mean over anchors of -log( exp(q.k / tau) / (exp(q.k / tau) + sum_j exp(q.n_j / tau)) ),
    the cross-entropy of the positive among the K + 1 candidates."""
    positive = jnp.sum(query * key, -1)                        # [B]
    negative = jnp.einsum("bd,bkd->bk", query, negatives)      # [B, K]
    logits = jnp.concatenate([positive[:, None], negative], 1) / temperature
    return jnp.mean(jax.nn.logsumexp(logits, 1) - logits[:, 0])


def randomised_negatives(rng, anchor: jax.Array, n: int, obs_dim: int, act_dim: int,
                         reward_std: float, state_std: float) -> jax.Array:
    """Negatives by reward / transition randomisation: the anchor's (s, a) with r + N(0,
    reward_std^2) and s' + N(0, state_std^2), in standardised feature units. anchor [B, F] ->
    [B, n, F]."""
    s, a, r, s2 = split_features(anchor, obs_dim, act_dim)
    k_r, k_s = jax.random.split(rng)
    shape = r.shape + (n,)
    r_neg = r[:, None] + reward_std * jax.random.normal(k_r, shape)
    s2_neg = s2[:, None] + state_std * jax.random.normal(k_s, shape + (obs_dim,))
    rep = lambda x: jnp.broadcast_to(x[:, None], (x.shape[0], n) + x.shape[1:])
    return jnp.concatenate([rep(s), rep(a), r_neg[..., None], s2_neg], -1)


class CVAE(nn.Module):
    """Conditional VAE of (r, s') given (s, a) over standardised features (the original's
    models/generative.py: encoder and decoder MLPs, latent u)."""
    obs_dim: int
    act_dim: int
    latent: int
    hidden: int
    layers: int

    def setup(self):
        self.encoder = GaussianHead(self.hidden, self.layers, self.latent)
        self.decoder = MLP(self.hidden, self.layers, self.obs_dim + 1)

    def decode(self, s, a, u):
        """-> (s' [..., obs_dim], r [...]) in standardised units."""
        out = self.decoder(jnp.concatenate([s, a, u], -1))
        return out[..., :self.obs_dim], out[..., self.obs_dim]

    def __call__(self, x, rng):
        s, a, _, _ = split_features(x, self.obs_dim, self.act_dim)
        mean, log_var = self.encoder(x)
        u = mean + jnp.exp(0.5 * log_var) * jax.random.normal(rng, mean.shape)
        s2, r = self.decode(s, a, u)
        return s2, r, mean, log_var


def cvae_loss(s2_pred, r_pred, mean, log_var, s2, r, beta: float) -> jax.Array:
    """MSE(s') + MSE(r) + beta * KL(N(mean, var) || N(0, I)), the KL summed over u's dimensions
    and averaged over the batch (the original's train_generative_model.py)."""
    kl = -0.5 * jnp.sum(1.0 + log_var - jnp.square(mean) - jnp.exp(log_var), -1)
    return jnp.mean(jnp.square(s2_pred - s2)) + jnp.mean(jnp.square(r_pred - r)) + \
        beta * jnp.mean(kl)


def model_negatives(model: CVAE, model_params, rng, anchor: jax.Array, n: int, obs_dim: int,
                    act_dim: int) -> jax.Array:
    """Negatives from the generative model: the anchor's (s, a) with (r, s') decoded from
    u ~ N(0, I), i.e. drawn over the training-task distribution. [B, F] -> [B, n, F]."""
    s, a, _, _ = split_features(anchor, obs_dim, act_dim)
    rep = lambda x: jnp.broadcast_to(x[:, None], (x.shape[0], n) + x.shape[1:])
    u = jax.random.normal(rng, (anchor.shape[0], n, model.latent))
    s2, r = model.apply(model_params, rep(s), rep(a), u, method=CVAE.decode)
    return jnp.concatenate([rep(s), rep(a), r[..., None], s2], -1)


class TrainState(NamedTuple):
    params: dict
    opt_state: optax.OptState
    key: jax.Array


def _random_features(key, data, stats: TransitionStats, n: int) -> jax.Array:
    """n transitions drawn uniformly over all training tasks, as features [n, F]."""
    n_tasks = data["rewards"].shape[0]
    k_task, k_rest = jax.random.split(key)
    tasks = jax.random.randint(k_task, (n,), 0, n_tasks)
    obs, act, rew, nxt, _ = gather(data, *(x[:, 0] for x in
                                           sample_in_tasks(k_rest, data, tasks, 1)))
    return features(stats, obs, act, rew, nxt)


def make_corro_model_train(cfg: CORROConfig, obs_dim: int, act_dim: int):
    """Stage 1: the conditional VAE. init(key) -> state; run(state, data, stats, n) ->
    (state, {"model_loss"})."""
    model = CVAE(obs_dim, act_dim, cfg.model_latent, cfg.model_hidden, cfg.model_layers)
    tx = optax.adam(cfg.model_lr)
    n_features = 2 * obs_dim + act_dim + 1

    def init(key) -> TrainState:
        k_init, k_noise, k_run = jax.random.split(key, 3)
        params = model.init(k_init, jnp.zeros((1, n_features)), k_noise)
        return TrainState(params, tx.init(params), k_run)

    def run(state: TrainState, data, stats: TransitionStats, n_steps: int):
        def step(state: TrainState, _):
            key, k_batch, k_noise = jax.random.split(state.key, 3)
            x = _random_features(k_batch, data, stats, cfg.model_batch_size)
            _, _, r, s2 = split_features(x, obs_dim, act_dim)

            def loss_fn(params):
                s2_pred, r_pred, mean, log_var = model.apply(params, x, k_noise)
                return cvae_loss(s2_pred, r_pred, mean, log_var, s2, r, cfg.model_beta)

            loss, grads = jax.value_and_grad(loss_fn)(state.params)
            updates, opt = tx.update(grads, state.opt_state, state.params)
            return TrainState(optax.apply_updates(state.params, updates), opt, key), loss

        state, losses = jax.lax.scan(step, state, None, n_steps)
        return state, {"model_loss": losses.mean()}

    return model, init, run


def make_encoder(cfg: CORROConfig) -> TransitionEncoder:
    return TransitionEncoder(cfg.hidden, cfg.layers, cfg.latent_dim, "l2")


def make_corro_encoder_train(cfg: CORROConfig, obs_dim: int, act_dim: int):
    """Stage 2: the contrastive transition encoder. init(key) -> state;
    run(state, data, stats, model_params, n) -> (state, {"infonce"}); model_params is the CVAE
    of stage 1 (ignored with negative_source="noise")."""
    encoder = make_encoder(cfg)
    model = CVAE(obs_dim, act_dim, cfg.model_latent, cfg.model_hidden, cfg.model_layers)
    tx = optax.adam(cfg.lr)
    n_features = 2 * obs_dim + act_dim + 1

    def init(key) -> TrainState:
        k_init, k_run = jax.random.split(key)
        params = encoder.init(k_init, jnp.zeros(n_features))
        return TrainState(params, tx.init(params), k_run)

    def sample(key, data, stats, model_params):
        """Anchors, positives (same task) and negatives (same (s, a), other tasks' (r, s'))."""
        n_tasks = data["rewards"].shape[0]
        k_task, k_q, k_k, k_neg = jax.random.split(key, 4)
        tasks = jax.random.randint(k_task, (cfg.batch_size,), 0, n_tasks)
        q = gather(data, *(x[:, 0] for x in sample_in_tasks(k_q, data, tasks, 1)))
        k = gather(data, *(x[:, 0] for x in sample_in_tasks(k_k, data, tasks, 1)))
        anchor, positive = features(stats, *q[:4]), features(stats, *k[:4])
        if cfg.negative_source == "model":
            neg = model_negatives(model, model_params, k_neg, anchor, cfg.negatives, obs_dim,
                                  act_dim)
        else:
            neg = randomised_negatives(k_neg, anchor, cfg.negatives, obs_dim, act_dim,
                                       cfg.reward_noise_std, cfg.state_noise_std)
        return anchor, positive, neg

    def loss_fn(params, anchor, positive, negatives):
        enc = lambda x: encoder.apply(params, x)
        return info_nce(enc(anchor), enc(positive), enc(negatives), cfg.temperature)

    def run(state: TrainState, data, stats: TransitionStats, model_params, n_steps: int):
        def step(state: TrainState, _):
            key, k_batch = jax.random.split(state.key)
            batch = sample(k_batch, data, stats, model_params)
            loss, grads = jax.value_and_grad(loss_fn)(state.params, *batch)
            updates, opt = tx.update(grads, state.opt_state, state.params)
            return TrainState(optax.apply_updates(state.params, updates), opt, key), loss

        state, losses = jax.lax.scan(step, state, None, n_steps)
        return state, {"infonce": losses.mean()}

    return encoder, init, run


def encode_dataset(encoder: TransitionEncoder, params, data, stats: TransitionStats):
    """Encodings of every training transition [task, episode, T, latent] (the frozen encoder's
    output, computed once for stage 3)."""
    x = features(stats, data["observations"], data["actions"], data["rewards"],
                 data["next_observations"])
    e = jax.lax.map(lambda row: encoder.apply(params, row), x.reshape(-1, x.shape[-1]),
                    batch_size=4096)
    return e.reshape(x.shape[:-1] + (e.shape[-1],))


class CORROTDState(NamedTuple):
    td: TDState
    key: jax.Array


def make_corro_td_train(td_cfg: TDConfig, cfg: CORROConfig, obs_dim: int, act_dim: int):
    """Stage 3: TD3+BC on [s, z] with the frozen encoder. init(key) -> state;
    run(state, data, stats, encodings, n) -> (state, {"critic_loss", "actor_loss"}) with n
    critic steps (a multiple of policy_freq); encodings from `encode_dataset`."""
    agent = make_td3bc(td_cfg, obs_dim, act_dim, cfg.latent_dim)
    per_task = td_cfg.batch_size // td_cfg.meta_batch
    C = td_cfg.context_size

    def init(key) -> CORROTDState:
        k_init, k_run = jax.random.split(key)
        return CORROTDState(agent.init(k_init), k_run)

    def batch(key, data, stats, encodings):
        n_tasks = data["rewards"].shape[0]
        k_task, k_ctx, k_mask, k_tr = jax.random.split(key, 4)
        tasks = sample_batch_tasks(k_task, n_tasks, td_cfg.meta_batch)
        ctx = sample_in_tasks(k_ctx, data, tasks, C)                         # [M, C]
        z = jax.vmap(masked_mean)(encodings[ctx], context_mask(k_mask, tasks.shape[0], C))
        return td_batch(stats, *gather(data, *sample_in_tasks(k_tr, data, tasks, per_task)), z)

    def run(state: CORROTDState, data, stats: TransitionStats, encodings, n_steps: int):
        def iteration(state: CORROTDState, _):
            key, k_batch, k_td = jax.random.split(state.key, 3)
            batches = jax.vmap(lambda k: batch(k, data, stats, encodings))(
                jax.random.split(k_batch, td_cfg.policy_freq))
            td, (c_loss, a_loss) = agent.iteration(state.td, batches, k_td)
            return CORROTDState(td, key), (c_loss, a_loss)

        state, (c, a) = jax.lax.scan(iteration, state, None, n_steps // td_cfg.policy_freq)
        return state, {"critic_loss": c.mean(), "actor_loss": a.mean()}

    return agent, init, run


def encode_fn(cfg: CORROConfig) -> Callable:
    """(encoder params, features [..., F]) -> encodings, for the evaluator."""
    encoder = make_encoder(cfg)
    return lambda params, x: encoder.apply(params, x)


__all__ = ["CVAE", "cvae_loss", "encode_dataset", "encode_fn", "info_nce",
           "make_corro_encoder_train", "make_corro_model_train", "make_corro_td_train",
           "model_negatives", "randomised_negatives"]
