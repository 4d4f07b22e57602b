"""The z-conditioned offline actor-critic shared by CORRO and CSRO, the batches it learns from,
and their aligned few- and zero-shot evaluation.

The learner is TD3+BC (Fujimoto & Gu 2021, "A Minimalist Approach to Offline Reinforcement
Learning") on the state concatenated with the task representation z: the original CORRO
trains SAC and CSRO a BRAC-style SAC; TD3+BC is the simplest offline actor-critic with a
behaviour-cloning term, which is enough for a baseline conditioned on z. Everything is a pure
function of one seed (vmap over seeds); batches are sampled inside jit from the on-device
[task, episode, time, ...] training arrays.

Test time (Meta-DT paper Sec. 5.2, aligned settings): contexts come only from the agent's own
transitions in the test task. Zero-shot: z_t is the mean encoding of the agent's last h
transitions of the current episode (`TDConfig.context_horizon`, as Meta-DT's h-step context;
z_0 = 0, the empty context). Few-shot: episodes in sequence; episode 1 explores (the
algorithm's `exploration`: its own policy with in-episode context, or uniform-random actions,
CSRO's non-prior collection), and episode k > 1 acts with z from every transition of episodes
1 .. k-1 (fixed through the episode). Few-shot is scored like Meta-DT's: the mean over
episodes 2..N (`metadt_jax.algos.common.few_shot_score`).
"""
from __future__ import annotations

from typing import Callable, Dict, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from envs.base import Env
from metadt_jax.algos.common import Evaluation, ShownEpisode, shown_episode
from metadt_jax.algos.td.config import TDConfig
from metadt_jax.algos.td.networks import Actor, TwinCritic
from metadt_jax.configs import EvalConfig


# ----------------------------------------------------------------------------- transitions
class TransitionStats(NamedTuple):
    """Training-task statistics every encoder and the policy standardise their inputs with."""
    obs_mean: jax.Array   # [obs_dim]
    obs_std: jax.Array    # [obs_dim]
    rew_mean: jax.Array   # []
    rew_std: jax.Array    # []
    act_high: jax.Array   # [] actions are divided by it (to [-1, 1])


def transition_stats(data: Dict[str, np.ndarray], action_high: float) -> TransitionStats:
    """From TRAINING-task arrays only ([task, episode, time, ...])."""
    obs = np.asarray(data["observations"]).reshape(-1, np.shape(data["observations"])[-1])
    rew = np.asarray(data["rewards"]).reshape(-1)
    return TransitionStats(jnp.asarray(obs.mean(0)), jnp.asarray(obs.std(0) + 1e-6),
                           jnp.asarray(rew.mean()), jnp.asarray(rew.std() + 1e-6),
                           jnp.asarray(action_high, jnp.float32))


def features(stats: TransitionStats, obs, act, rew, nxt) -> jax.Array:
    """(s, a, r, s') in env units [..., dim] -> standardised [..., 2 obs_dim + act_dim + 1]."""
    norm = lambda o: (o - stats.obs_mean) / stats.obs_std
    return jnp.concatenate([norm(obs), act / stats.act_high,
                            ((rew - stats.rew_mean) / stats.rew_std)[..., None], norm(nxt)], -1)


def split_features(x: jax.Array, obs_dim: int, act_dim: int):
    """Inverse of the concatenation in `features`: (s, a, r [...], s')."""
    s, a = x[..., :obs_dim], x[..., obs_dim:obs_dim + act_dim]
    r = x[..., obs_dim + act_dim]
    return s, a, r, x[..., obs_dim + act_dim + 1:]


def masked_mean(encodings: jax.Array, mask: jax.Array) -> jax.Array:
    """The task representation of a context: the mean of its transitions' encodings (CORRO's
    mean aggregator, CSRO / PEARL's deterministic posterior mean). [C, d], [C] -> [d]; an
    empty context gives z = 0 (PEARL's prior mean)."""
    w = mask.astype(encodings.dtype)
    return (encodings * w[:, None]).sum(0) / jnp.maximum(w.sum(), 1.0)


def gather(data: Dict[str, jax.Array], task, episode, t):
    """Transitions at index arrays of equal shape -> (s, a, r, s', terminal)."""
    return tuple(data[k][task, episode, t] for k in
                 ("observations", "actions", "rewards", "next_observations", "terminals"))


def sample_batch_tasks(key, n_tasks: int, meta_batch: int) -> jax.Array:
    """meta_batch distinct training tasks (all of them, shuffled, when there are fewer)."""
    return jax.random.permutation(key, n_tasks)[:meta_batch] if meta_batch <= n_tasks else \
        jax.random.randint(key, (meta_batch,), 0, n_tasks)


def sample_in_tasks(key, data, tasks: jax.Array, n: int):
    """n random transitions of each given task: index arrays [M, n]."""
    n_episodes, horizon = data["rewards"].shape[1:]
    k_ep, k_t = jax.random.split(key)
    shape = tasks.shape + (n,)
    return (jnp.broadcast_to(tasks[:, None], shape),
            jax.random.randint(k_ep, shape, 0, n_episodes),
            jax.random.randint(k_t, shape, 0, horizon))


def context_mask(key, m: int, size: int) -> jax.Array:
    """[m, size] prefixes of random length, uniform in [0, size] (length 0: the empty
    context)."""
    counts = jax.random.randint(key, (m,), 0, size + 1)
    return jnp.arange(size)[None, :] < counts[:, None]


# ----------------------------------------------------------------------------- TD3+BC
class TDBatch(NamedTuple):
    obs_z: jax.Array       # [B, obs_dim + latent] standardised s with z
    actions: jax.Array     # [B, act_dim] in [-1, 1]
    rewards: jax.Array     # [B]
    next_obs_z: jax.Array  # [B, obs_dim + latent]
    not_done: jax.Array    # [B] 0 at terminal states (never: fixed horizons bootstrap)


class TDState(NamedTuple):
    actor: dict
    critic: dict
    actor_target: dict
    critic_target: dict
    actor_opt: optax.OptState
    critic_opt: optax.OptState


def td3bc_target(q1_next, q2_next, rewards, not_done, gamma: float) -> jax.Array:
    """Clipped double-Q target (TD3, Fujimoto et al. 2018, Eq. 10):
    y = r + gamma * (1 - d) * min(Q1', Q2')(s', a~'), a~' the smoothed target action."""
    return rewards + gamma * not_done * jnp.minimum(q1_next, q2_next)


def smoothed_target_action(pi_next, noise, cfg: TDConfig) -> jax.Array:
    """a~' = clip(pi'(s') + clip(sigma * eps, -c, c), -1, 1), eps ~ N(0, I) (TD3 Eq. 14)."""
    eps = jnp.clip(cfg.policy_noise * noise, -cfg.noise_clip, cfg.noise_clip)
    return jnp.clip(pi_next + eps, -1.0, 1.0)


def critic_loss(q1, q2, target) -> jax.Array:
    """Sum of both critics' mean squared TD errors."""
    return jnp.mean(jnp.square(q1 - target)) + jnp.mean(jnp.square(q2 - target))


def td3bc_actor_loss(q_pi, pi, actions, alpha: float) -> jax.Array:
    """TD3+BC (Fujimoto & Gu 2021, Eq. 3): -lambda * mean Q1(s, pi(s)) + mean (pi(s) - a)^2,
    lambda = alpha / mean |Q1(s, pi(s))| with the normaliser not differentiated."""
    lam = alpha / jnp.maximum(jax.lax.stop_gradient(jnp.mean(jnp.abs(q_pi))), 1e-6)
    return -lam * jnp.mean(q_pi) + jnp.mean(jnp.square(pi - actions))


def polyak(target, online, tau: float):
    return jax.tree.map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


class TD3BC(NamedTuple):
    actor: Actor
    critic: TwinCritic
    init: Callable          # (key) -> TDState
    critic_step: Callable   # (state, batch, key) -> (state, loss)
    actor_step: Callable    # (state, batch) -> (state, loss); also moves the targets
    iteration: Callable     # (state, batches [policy_freq, ...], key) -> (state, (critic, actor))


def make_td3bc(cfg: TDConfig, obs_dim: int, act_dim: int, latent: int) -> TD3BC:
    actor = Actor(cfg.hidden, cfg.layers, act_dim)
    critic = TwinCritic(cfg.hidden, cfg.layers)
    actor_tx, critic_tx = optax.adam(cfg.actor_lr), optax.adam(cfg.critic_lr)

    def init(key) -> TDState:
        k_actor, k_critic = jax.random.split(key)
        obs_z = jnp.zeros(obs_dim + latent)
        a = actor.init(k_actor, obs_z)
        c = critic.init(k_critic, obs_z, jnp.zeros(act_dim))
        return TDState(a, c, a, c, actor_tx.init(a), critic_tx.init(c))

    def critic_step(state: TDState, batch: TDBatch, key):
        pi_next = actor.apply(state.actor_target, batch.next_obs_z)
        a_next = smoothed_target_action(pi_next, jax.random.normal(key, pi_next.shape), cfg)
        q1n, q2n = critic.apply(state.critic_target, batch.next_obs_z, a_next)
        y = jax.lax.stop_gradient(td3bc_target(q1n, q2n, batch.rewards, batch.not_done,
                                               cfg.gamma))

        def loss_fn(params):
            q1, q2 = critic.apply(params, batch.obs_z, batch.actions)
            return critic_loss(q1, q2, y)

        loss, grads = jax.value_and_grad(loss_fn)(state.critic)
        updates, opt = critic_tx.update(grads, state.critic_opt, state.critic)
        return state._replace(critic=optax.apply_updates(state.critic, updates),
                              critic_opt=opt), loss

    def actor_step(state: TDState, batch: TDBatch):
        def loss_fn(params):
            pi = actor.apply(params, batch.obs_z)
            q1, _ = critic.apply(state.critic, batch.obs_z, pi)
            return td3bc_actor_loss(q1, pi, batch.actions, cfg.alpha)

        loss, grads = jax.value_and_grad(loss_fn)(state.actor)
        updates, opt = actor_tx.update(grads, state.actor_opt, state.actor)
        new_actor = optax.apply_updates(state.actor, updates)
        return state._replace(actor=new_actor, actor_opt=opt,
                              actor_target=polyak(state.actor_target, new_actor, cfg.tau),
                              critic_target=polyak(state.critic_target, state.critic,
                                                   cfg.tau)), loss

    def iteration(state: TDState, batches: TDBatch, key):
        """policy_freq critic steps, one per batch, then the delayed actor and target update
        on the last batch (TD3's d)."""
        def one(state, inputs):
            batch, k = inputs
            return critic_step(state, batch, k)
        state, losses = jax.lax.scan(one, state, (batches, jax.random.split(key, cfg.policy_freq)))
        last = jax.tree.map(lambda x: x[-1], batches)
        state, a_loss = actor_step(state, last)
        return state, (losses.mean(), a_loss)

    return TD3BC(actor, critic, init, critic_step, actor_step, iteration)


def td_batch(stats: TransitionStats, obs, act, rew, nxt, term, z) -> TDBatch:
    """Transitions [M, b, ...] of M tasks with their tasks' z [M, d] -> a flat TDBatch."""
    norm = lambda o: (o - stats.obs_mean) / stats.obs_std
    zz = jnp.broadcast_to(z[:, None, :], obs.shape[:2] + z.shape[-1:])
    flat = lambda x: x.reshape((-1,) + x.shape[2:])
    return TDBatch(flat(jnp.concatenate([norm(obs), zz], -1)), flat(act / stats.act_high),
                   flat(rew), flat(jnp.concatenate([norm(nxt), zz], -1)),
                   flat(1.0 - term.astype(jnp.float32)))


# ----------------------------------------------------------------------------- evaluation
class TDPolicy(NamedTuple):
    """One seed's test-time agent (a pytree: vmap over seeds)."""
    actor: dict
    encoder: dict
    stats: TransitionStats


class TDEpisode(NamedTuple):
    observations: jax.Array       # [T, obs_dim]
    actions: jax.Array            # [T, act_dim]
    rewards: jax.Array            # [T]
    next_observations: jax.Array  # [T, obs_dim]


class TDRollout(NamedTuple):
    transitions: TDEpisode        # what the encoder reads
    frames: jax.Array             # [T + 1, F] env.frame after the reset and after each step

    def shown(self) -> ShownEpisode:
        t = self.transitions
        return ShownEpisode(jnp.concatenate([t.observations[:1], t.next_observations]),
                            self.frames, t.rewards)


class TDEvaluator(NamedTuple):
    zero_shot: Callable     # (policy, tasks, key, demos=None) -> Evaluation ([n_tasks, ...])
    few_shot: Callable      # (policy, tasks, key, demos=None) -> Evaluation ([n_tasks, ...])
    run_episode: Callable   # (policy, task, key, z, mode) -> TDRollout


def make_td_evaluator(env: Env, eval_cfg: EvalConfig, td_cfg: TDConfig, actor: Actor,
                      encode: Callable, exploration: str) -> TDEvaluator:
    """`encode(encoder_params, features [..., F]) -> encodings [..., d]`: the algorithm's
    transition encoder; `exploration` ("policy" | "uniform"): few-shot episode 1."""
    T, high = env.episode_len, env.action_high
    h = td_cfg.context_horizon or T

    def z_of(policy: TDPolicy, obs, act, rew, nxt, mask):
        e = encode(policy.encoder, features(policy.stats, obs, act, rew, nxt))
        return masked_mean(e, mask)

    def run_episode(policy: TDPolicy, task, key, z_fixed, mode: str) -> TDRollout:
        """mode "own": z_t from the last h transitions of this episode; "fixed": z_fixed
        throughout; "uniform": uniform-random actions (z unused)."""
        k_reset, k_steps = jax.random.split(key)
        state = env.reset(k_reset, task)
        bufs = TDEpisode(jnp.zeros((T, env.obs_dim)), jnp.zeros((T, env.act_dim)),
                         jnp.zeros(T), jnp.zeros((T, env.obs_dim)))
        frames = jnp.zeros((T + 1,) + env.frame(state).shape).at[0].set(env.frame(state))

        def step(carry, inputs):
            state, bufs, frames = carry
            t, k = inputs
            if mode == "own":
                idx = t - h + jnp.arange(h)          # steps t-h .. t-1 of this episode
                valid = idx >= 0
                safe = jnp.clip(idx, 0, T - 1)
                z = z_of(policy, bufs.observations[safe], bufs.actions[safe],
                         bufs.rewards[safe], bufs.next_observations[safe], valid)
            else:
                z = z_fixed
            if mode == "uniform":
                action = jax.random.uniform(k, (env.act_dim,), minval=-high, maxval=high)
            else:
                obs = (state.obs - policy.stats.obs_mean) / policy.stats.obs_std
                action = actor.apply(policy.actor, jnp.concatenate([obs, z])) * high
            nxt = env.step(state, action)
            bufs = TDEpisode(bufs.observations.at[t].set(state.obs),
                             bufs.actions.at[t].set(action), bufs.rewards.at[t].set(nxt.reward),
                             bufs.next_observations.at[t].set(nxt.obs))
            return (nxt, bufs, frames.at[t + 1].set(env.frame(nxt))), None

        (_, bufs, frames), _ = jax.lax.scan(step, (state, bufs, frames),
                                            (jnp.arange(T), jax.random.split(k_steps, T)))
        return TDRollout(bufs, frames)

    def zero_shot(policy: TDPolicy, tasks, key, demos=None) -> Evaluation:
        del demos
        n = eval_cfg.zero_shot_episodes
        n_tasks = jax.tree.leaves(tasks)[0].shape[0]
        keys = jax.random.split(key, (n_tasks, n))
        z0 = jnp.zeros(())   # unused in mode "own"
        shown = shown_episode("zero_shot", n)

        def per_task(task, ks):
            episodes = jax.vmap(lambda kk: run_episode(policy, task, kk, z0, "own"))(ks)
            return (episodes.transitions.rewards.sum(-1),
                    jax.tree.map(lambda x: x[shown], episodes).shown())
        return Evaluation(*jax.vmap(per_task)(tasks, keys))

    def few_shot(policy: TDPolicy, tasks, key, demos=None) -> Evaluation:
        del demos
        n = eval_cfg.few_shot_episodes
        n_tasks = jax.tree.leaves(tasks)[0].shape[0]
        first = "uniform" if exploration == "uniform" else "own"
        shown = shown_episode("few_shot", n)

        def per_task(task, key):
            keys = jax.random.split(key, n)
            rollout = run_episode(policy, task, keys[0], jnp.zeros(()), first)
            ep = rollout.transitions
            # Every transition of the finished episodes, [n * T, ...] with a mask.
            bank = jax.tree.map(lambda x: jnp.zeros((n * T,) + x.shape[1:]).at[:T].set(x), ep)
            mask = jnp.arange(n * T) < T

            def episode(carry, inputs):
                bank, mask = carry
                i, kk = inputs
                z = z_of(policy, *bank, mask)
                r = run_episode(policy, task, kk, z, "fixed")
                e = r.transitions
                bank = jax.tree.map(
                    lambda b, x: jax.lax.dynamic_update_slice_in_dim(b, x, i * T, 0), bank, e)
                mask = mask | ((jnp.arange(n * T) >= i * T) & (jnp.arange(n * T) < (i + 1) * T))
                return (bank, mask), (e.rewards.sum(), r.shown())

            _, (later, episodes) = jax.lax.scan(episode, (bank, mask),
                                                (jnp.arange(1, n), keys[1:]))
            every = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), rollout.shown(),
                                 episodes)
            return (jnp.concatenate([ep.rewards.sum()[None], later]),
                    jax.tree.map(lambda x: x[shown], every))

        return Evaluation(*jax.vmap(per_task)(tasks, jax.random.split(key, n_tasks)))

    return TDEvaluator(zero_shot, few_shot, run_episode)
