"""Soft actor-critic (Haarnoja et al. 2018) with a fixed entropy coefficient, one agent per
task, every task trained in one compiled program (the caller vmaps `make_sac`'s pure functions
over tasks). Actor checkpoints are taken every `save_every` env steps (paper Table 4)."""
from __future__ import annotations

from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from envs.base import Env
from metadt_jax.config import SACConfig

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


class Actor(nn.Module):
    hidden: int
    act_dim: int

    @nn.compact
    def __call__(self, obs):
        x = nn.relu(nn.Dense(self.hidden)(obs))
        x = nn.relu(nn.Dense(self.hidden)(x))
        mean = nn.Dense(self.act_dim)(x)
        log_std = jnp.clip(nn.Dense(self.act_dim)(x), LOG_STD_MIN, LOG_STD_MAX)
        return mean, log_std


class TwinCritic(nn.Module):
    hidden: int

    @nn.compact
    def __call__(self, obs, action):
        x = jnp.concatenate([obs, action], -1)
        qs = []
        for i in range(2):
            h = nn.relu(nn.Dense(self.hidden, name=f"q{i}_0")(x))
            h = nn.relu(nn.Dense(self.hidden, name=f"q{i}_1")(h))
            qs.append(nn.Dense(1, name=f"q{i}_out")(h)[..., 0])
        return qs[0], qs[1]


def sample_action(actor: Actor, params, obs, key, action_high: float):
    """tanh-squashed Gaussian scaled to [-action_high, action_high]; returns (action, log_prob)."""
    mean, log_std = actor.apply(params, obs)
    std = jnp.exp(log_std)
    u = mean + std * jax.random.normal(key, mean.shape)
    log_prob = jnp.sum(-0.5 * jnp.square((u - mean) / std) - log_std - 0.5 * jnp.log(2 * jnp.pi)
                       - jnp.log(1 - jnp.square(jnp.tanh(u)) + 1e-6), -1)
    return action_high * jnp.tanh(u), log_prob


def make_policy(env: Env, cfg: SACConfig):
    """The stochastic SAC policy in the rollout `Policy` signature."""
    actor = Actor(cfg.hidden, env.act_dim)
    return lambda params, obs, key: sample_action(actor, params, obs, key, env.action_high)[0]


class Buffer(NamedTuple):
    obs: jax.Array        # [capacity, obs_dim]
    actions: jax.Array    # [capacity, act_dim]
    rewards: jax.Array    # [capacity]
    next_obs: jax.Array   # [capacity, obs_dim]


class Agent(NamedTuple):
    actor: dict
    critic: dict
    target_critic: dict
    actor_opt: optax.OptState
    critic_opt: optax.OptState


def make_sac(env: Env, cfg: SACConfig):
    """(init(key, task) -> carry, run_segments(carry, n) -> (carry, actor checkpoints, returns)),
    pure functions of one task; vmap both over tasks.

    Each task runs `envs_per_task` envs in lock step (every benchmark has a fixed horizon, so
    their episodes start and end together and one reset per episode round suffices); after
    each step of them come `updates_per_iteration` gradient updates. envs_per_task =
    updates_per_iteration = 1 is the paper's one-env, one-update-per-step SAC; on MJX, where a
    sequential step costs milliseconds whatever the batch, many envs per task and fewer
    updates per env step reach the same return in far fewer sequential steps."""
    actor, critic = Actor(cfg.hidden, env.act_dim), TwinCritic(cfg.hidden)
    actor_tx, critic_tx = optax.adam(cfg.lr), optax.adam(cfg.lr)
    scale = env.action_high

    def update(agent: Agent, batch: Buffer, key):
        k_next, k_pi = jax.random.split(key)
        # Critic: y = r + gamma (min Q'(s', a') - alpha log pi(a'|s')); fixed horizons never
        # terminate, so the target always bootstraps.
        next_a, next_logp = sample_action(actor, agent.actor, batch.next_obs, k_next, scale)
        tq1, tq2 = critic.apply(agent.target_critic, batch.next_obs, next_a / scale)
        target = batch.rewards + cfg.gamma * (jnp.minimum(tq1, tq2) - cfg.alpha * next_logp)
        target = jax.lax.stop_gradient(target)

        def critic_loss(p):
            q1, q2 = critic.apply(p, batch.obs, batch.actions / scale)
            return jnp.mean(jnp.square(q1 - target) + jnp.square(q2 - target))

        c_grads = jax.grad(critic_loss)(agent.critic)
        c_updates, critic_opt = critic_tx.update(c_grads, agent.critic_opt)
        critic_params = optax.apply_updates(agent.critic, c_updates)

        def actor_loss(p):
            a, logp = sample_action(actor, p, batch.obs, k_pi, scale)
            q1, q2 = critic.apply(critic_params, batch.obs, a / scale)
            return jnp.mean(cfg.alpha * logp - jnp.minimum(q1, q2))

        a_grads = jax.grad(actor_loss)(agent.actor)
        a_updates, actor_opt = actor_tx.update(a_grads, agent.actor_opt)
        target_critic = optax.incremental_update(critic_params, agent.target_critic, cfg.tau)
        return Agent(optax.apply_updates(agent.actor, a_updates), critic_params, target_critic,
                     actor_opt, critic_opt)

    n_envs, n_updates, horizon = cfg.envs_per_task, cfg.updates_per_iteration, env.episode_len
    rounds_per_segment = cfg.save_every // (n_envs * horizon)

    class Carry(NamedTuple):
        agent: Agent
        buffer: Buffer       # every one of the cfg.total_steps transitions of this task
        task: object
        step: jax.Array      # env steps taken on this task (all n_envs envs together)
        key: jax.Array

    def init(key, task) -> Carry:
        k_actor, k_critic, k_run = jax.random.split(key, 3)
        dummy_obs, dummy_act = jnp.zeros(env.obs_dim), jnp.zeros(env.act_dim)
        actor_params = actor.init(k_actor, dummy_obs)
        critic_params = critic.init(k_critic, dummy_obs, dummy_act)
        agent = Agent(actor_params, critic_params, critic_params, actor_tx.init(actor_params),
                      critic_tx.init(critic_params))
        n = cfg.total_steps
        buffer = Buffer(jnp.zeros((n, env.obs_dim)), jnp.zeros((n, env.act_dim)), jnp.zeros(n),
                        jnp.zeros((n, env.obs_dim)))
        return Carry(agent, buffer, task, jnp.zeros((), jnp.int32), k_run)

    def iteration(inner, _):
        """One step of all n_envs envs of the task, then n_updates gradient updates."""
        carry, states = inner
        agent, buffer, task, step, key = carry
        key, k_act, k_rand, k_batch, k_update = jax.random.split(key, 5)
        policy_actions, _ = sample_action(actor, agent.actor, states.obs, k_act, scale)
        random_actions = jax.vmap(env.random_action)(jax.random.split(k_rand, n_envs))
        actions = jnp.where(step < cfg.warmup_steps, random_actions, policy_actions)
        next_states = jax.vmap(env.step)(states, actions)
        # step is a multiple of n_envs and total_steps of n_envs * horizon: no wrap-around
        # inside one write.
        write = lambda buf, rows: jax.lax.dynamic_update_slice_in_dim(buf, rows, step, 0)
        buffer = Buffer(write(buffer.obs, states.obs), write(buffer.actions, actions),
                        write(buffer.rewards, next_states.reward),
                        write(buffer.next_obs, next_states.obs))
        step = step + n_envs

        def updates(agent):
            def one(agent, keys):
                ids = jax.random.randint(keys[0], (cfg.batch_size,), 0, step)
                return update(agent, jax.tree.map(lambda x: x[ids], buffer), keys[1]), None
            keys = jax.random.split(k_batch, (n_updates, 2))
            return jax.lax.scan(one, agent, keys)[0]

        agent = jax.lax.cond(step > cfg.warmup_steps, updates, lambda a: a, agent)
        return (Carry(agent, buffer, task, step, key), next_states), next_states.reward

    def episode_round(carry: Carry, _):
        """Reset the task's n_envs envs and run them for one (fixed-length) episode:
        returns the carry and the n_envs episode returns."""
        key, k_reset = jax.random.split(carry.key)
        states = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, n_envs),
                                                          carry.task)
        (carry, _), rewards = jax.lax.scan(iteration, (carry._replace(key=key), states), None,
                                           horizon)
        return carry, rewards.sum(0)

    def run_segments(carry: Carry, n_segments: int):
        """n_segments x save_every env steps; returns the carry, the actor after each segment
        ([n_segments, ...]) and the training episode returns
        ([n_segments * save_every / horizon], in order)."""
        def segment(carry, _):
            carry, returns = jax.lax.scan(episode_round, carry, None, rounds_per_segment)
            return carry, (carry.agent.actor, returns.reshape(-1))

        carry, (checkpoints, returns) = jax.lax.scan(segment, carry, None, n_segments)
        return carry, checkpoints, returns.reshape(-1)

    return init, run_segments
