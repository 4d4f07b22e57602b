"""CSRO (Gao et al. 2023, "Context Shift Reduction for Offline Meta-Reinforcement Learning") on
the project's datasets.

One stage, `make_csro_train(td_cfg, cfg, ...) -> (init, run)` of one seed (vmap over seeds);
every step, as in the original's CSROSoftActorCritic._take_step:
1. A meta-batch of training tasks, two contexts of random transitions per task; the context
   encoder (MLP, tanh output) encodes every transition, z of a context = the mean (PEARL's
   deterministic posterior mean).
2. The variational network q(z | s, a) (a diagonal Gaussian) is fitted by maximum likelihood
   to the (detached) transition encodings.
3. The encoder minimises  dml_weight * L_DML + club_weight * I_CLUB:
   L_DML: FOCAL's distance-metric loss over the contexts' z (Li et al. 2021; the original's
   FOCAL_z_loss): sqrt(mean (z_i - z_j)^2 + eps) for two contexts of the same task,
   1 / (mean (z_i - z_j)^2 + 100 eps) for contexts of different tasks;
   I_CLUB: the CLUB upper bound of I(z; (s, a)) (Cheng et al. 2020, Eq. 6; CSRO Eq. 6-8) with
   q fixed, over the transitions of each task: (1/N) sum_i log q(z_i | x_i)
   - (1/N^2) sum_i sum_j log q(z_j | x_i), x = (s, a): minimising it removes what the behaviour
   policy's (s, a) tells about z (max-min: q maximises the likelihood, the encoder minimises
   the bound).
4. TD3+BC on [s, z] (metadt_jax.algos.td.td_agent) with z detached: as in the original
   (allow_backward_z=False) the encoder gets no gradient from the actor-critic.
At test time CSRO's non-prior context collection explores with uniform-random actions (the
original's np_online_rollout with probability-1 random actions in the first half of its
evaluation budget), so the first context does not depend on a prior z; see td_agent's
few-shot protocol.
"""
from __future__ import annotations

import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax

from metadt_jax.algos.td.config import CSROConfig, TDConfig
from metadt_jax.algos.td.networks import GaussianHead, TransitionEncoder
from metadt_jax.algos.td.td_agent import (TDState, TransitionStats, features, gather,
                                          make_td3bc, masked_mean, sample_batch_tasks,
                                          sample_in_tasks, td_batch)

LOG_2PI = math.log(2.0 * math.pi)   # a Python float: importing starts no backend


def gaussian_log_likelihood(y, mean, log_var) -> jax.Array:
    """log N(y; mean, diag(exp(log_var))), summed over the last axis."""
    return -0.5 * jnp.sum(jnp.square(y - mean) * jnp.exp(-log_var) + log_var + LOG_2PI, -1)


def club_upper_bound(y: jax.Array, mean: jax.Array, log_var: jax.Array) -> jax.Array:
    """CLUB (Cheng et al. 2020, Eq. 6) of I(x; y) with q(y | x) = N(mean(x), var(x)), from N
    samples (x_i, y_i): y, mean, log_var [N, d] ->
        (1/N) sum_i log q(y_i | x_i) - (1/N^2) sum_i sum_j log q(y_j | x_i).
    An upper bound of I(x; y) when q is the true conditional."""
    positive = jnp.mean(gaussian_log_likelihood(y, mean, log_var))
    pairs = gaussian_log_likelihood(y[None, :, :], mean[:, None, :], log_var[:, None, :])
    return positive - jnp.mean(pairs)


def distance_metric_loss(z: jax.Array, eps: float = 1e-3) -> jax.Array:
    """FOCAL's distance-metric loss as in CSRO's FOCAL_z_loss over all pairs p < q of the
    contexts z [M, n, d] (M tasks, n contexts each): positives (same task)
    sqrt(mean_d (z_p - z_q)^2 + eps), negatives 1 / (mean_d (z_p - z_q)^2 + 100 eps); the sum
    of the positives' mean and the negatives' mean."""
    m, n, d = z.shape
    flat = z.reshape(m * n, d)
    label = jnp.repeat(jnp.arange(m), n)
    d2 = jnp.mean(jnp.square(flat[:, None, :] - flat[None, :, :]), -1)
    upper = jnp.triu(jnp.ones((m * n, m * n), bool), 1)
    same = (label[:, None] == label[None, :]) & upper
    diff = (label[:, None] != label[None, :]) & upper
    pos = jnp.sum(jnp.where(same, jnp.sqrt(d2 + eps), 0.0)) / (same.sum() + eps)
    neg = jnp.sum(jnp.where(diff, 1.0 / (d2 + 100 * eps), 0.0)) / (diff.sum() + eps)
    return pos + neg


def make_encoder(cfg: CSROConfig) -> TransitionEncoder:
    return TransitionEncoder(cfg.hidden, cfg.layers, cfg.latent_dim, "tanh")


def encode_fn(cfg: CSROConfig) -> Callable:
    encoder = make_encoder(cfg)
    return lambda params, x: encoder.apply(params, x)


class CSROState(NamedTuple):
    td: TDState
    encoder: dict
    encoder_opt: optax.OptState
    club: dict
    club_opt: optax.OptState
    key: jax.Array


N_CONTEXTS = 2   # contexts per task and step: the distance-metric loss's positive pairs


def make_csro_train(td_cfg: TDConfig, cfg: CSROConfig, obs_dim: int, act_dim: int):
    """init(key) -> state; run(state, data, stats, n) -> (state, metrics) with n critic steps
    (a multiple of td.policy_freq), each with one encoder and one q(z | s, a) update."""
    agent = make_td3bc(td_cfg, obs_dim, act_dim, cfg.latent_dim)
    encoder = make_encoder(cfg)
    club = GaussianHead(cfg.club_hidden, cfg.club_layers, cfg.latent_dim)
    enc_tx, club_tx = optax.adam(cfg.lr), optax.adam(cfg.club_lr)
    per_task, C = td_cfg.batch_size // td_cfg.meta_batch, td_cfg.context_size
    n_features = 2 * obs_dim + act_dim + 1
    sa = lambda x: x[..., :obs_dim + act_dim]     # (s, a) of standardised features

    def init(key) -> CSROState:
        k_td, k_enc, k_club, k_run = jax.random.split(key, 4)
        enc = encoder.init(k_enc, jnp.zeros(n_features))
        q = club.init(k_club, jnp.zeros(obs_dim + act_dim))
        return CSROState(agent.init(k_td), enc, enc_tx.init(enc), q, club_tx.init(q), k_run)

    def encoder_losses(enc_params, club_params, x):
        """x [M, N_CONTEXTS, C, F] -> (total, (dml, club), encodings)."""
        e = encoder.apply(enc_params, x)                              # [M, n, C, d]
        z = e.mean(2)                                                 # [M, n, d]
        mean, log_var = club.apply(club_params, sa(x))              # q fixed here
        flat = lambda a: a.reshape(x.shape[0], -1, a.shape[-1])      # [M, n C, .]
        # The bound over each task's transitions (CSRO pairs transitions within a task).
        club_bound = jnp.mean(jax.vmap(club_upper_bound)(
            flat(e), flat(jax.lax.stop_gradient(mean)), flat(jax.lax.stop_gradient(log_var))))
        dml = distance_metric_loss(z)
        return cfg.dml_weight * dml + cfg.club_weight * club_bound, (dml, club_bound, e)

    def step(state: CSROState, key, data, stats):
        """One encoder + q update and the TD batch it yields (z of the pre-update encoder,
        detached)."""
        n_tasks = data["rewards"].shape[0]
        k_task, k_ctx, k_mask, k_tr = jax.random.split(key, 4)
        tasks = sample_batch_tasks(k_task, n_tasks, td_cfg.meta_batch)
        m = tasks.shape[0]
        ctx_tasks = jnp.repeat(tasks, N_CONTEXTS)
        x = features(stats, *gather(data, *sample_in_tasks(k_ctx, data, ctx_tasks, C))[:4])
        x = x.reshape(m, N_CONTEXTS, C, -1)

        # q(z | s, a) by maximum likelihood of the detached encodings.
        e_fixed = jax.lax.stop_gradient(encoder.apply(state.encoder, x))

        def club_nll(params):
            mean, log_var = club.apply(params, sa(x))
            return -jnp.mean(gaussian_log_likelihood(e_fixed, mean, log_var))

        nll, g = jax.value_and_grad(club_nll)(state.club)
        upd, club_opt = club_tx.update(g, state.club_opt, state.club)
        club_params = optax.apply_updates(state.club, upd)

        # Encoder: distance-metric loss + CLUB bound against the updated q.
        (_, (dml, bound, e)), g = jax.value_and_grad(encoder_losses, has_aux=True)(
            state.encoder, club_params, x)
        upd, enc_opt = enc_tx.update(g, state.encoder_opt, state.encoder)
        enc_params = optax.apply_updates(state.encoder, upd)

        # z for the actor-critic: the first context of each task, a random-length prefix.
        counts = jax.random.randint(k_mask, (m,), 0, C + 1)
        mask = jnp.arange(C)[None, :] < counts[:, None]
        z = jax.lax.stop_gradient(jax.vmap(masked_mean)(e[:, 0], mask))
        batch = td_batch(stats, *gather(data, *sample_in_tasks(k_tr, data, tasks, per_task)), z)
        state = state._replace(encoder=enc_params, encoder_opt=enc_opt, club=club_params,
                               club_opt=club_opt)
        return state, batch, (dml, bound, nll)

    def run(state: CSROState, data, stats: TransitionStats, n_steps: int):
        def iteration(state: CSROState, _):
            key, k_steps, k_td = jax.random.split(state.key, 3)

            def one(carry, k):   # the TD state travels beside `st` (whose td is stale)
                st, td = carry
                k_batch, k_critic = jax.random.split(k)
                st, batch, enc_metrics = step(st, k_batch, data, stats)
                td, c_loss = agent.critic_step(td, batch, k_critic)
                return (st, td), (batch, c_loss, enc_metrics)

            (state, td), (batches, c_loss, enc_metrics) = jax.lax.scan(
                one, (state, state.td), jax.random.split(k_steps, td_cfg.policy_freq))
            td, a_loss = agent.actor_step(td, jax.tree.map(lambda b: b[-1], batches))
            return state._replace(td=td, key=key), (c_loss.mean(), a_loss, enc_metrics)

        state, (c, a, (dml, bound, nll)) = jax.lax.scan(iteration, state, None,
                                                        n_steps // td_cfg.policy_freq)
        return state, {"critic_loss": c.mean(), "actor_loss": a.mean(), "dml": dml.mean(),
                       "club": bound.mean(), "club_nll": nll.mean()}

    return agent, init, run
