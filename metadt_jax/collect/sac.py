"""Soft actor-critic (Haarnoja et al. 2018) with a fixed entropy coefficient, one agent per
task, every task trained in one compiled program (the caller vmaps `make_sac`'s pure functions
over tasks). Actor checkpoints are taken every `save_every` env steps (paper Table 4)."""
from __future__ import annotations

from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from envs.base import Env
from metadt_jax.configs.stages import ROLLOUT_ACTIONS, SACConfig, checkpoint_layout
from metadt_jax.core.flat import FlatLayout, flat_layout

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


def make_policy(env: Env, cfg: SACConfig, actions: str = "stochastic"):
    """The SAC policy in the rollout `Policy` signature: "stochastic" samples the squashed
    Gaussian (the original code's dataset rollouts), "deterministic" takes its mode
    action_high * tanh(mean)."""
    if actions not in ROLLOUT_ACTIONS:
        raise ValueError(f"actions must be one of {', '.join(ROLLOUT_ACTIONS)}; got {actions!r}")
    actor = Actor(cfg.hidden, env.act_dim)
    if actions == "deterministic":
        return lambda params, obs, key: env.action_high * jnp.tanh(actor.apply(params, obs)[0])
    return lambda params, obs, key: sample_action(actor, params, obs, key, env.action_high)[0]


class Buffer(NamedTuple):
    obs: jax.Array        # [capacity, obs_dim]
    actions: jax.Array    # [capacity, act_dim]
    rewards: jax.Array    # [capacity]
    next_obs: jax.Array   # [capacity, obs_dim]


def stack_twin_critic(params) -> dict:
    """TwinCritic's variables -> its two critics stacked layer by layer: {"layer_i": {"kernel"
    [2, in, out], "bias" [2, out]}}, so that `twin_q_values` runs both in one batched matrix
    product per layer (half the kernels of two separate critics)."""
    p = params["params"]
    return {f"layer_{j}": {name: jnp.stack([p[f"q{i}_{suffix}"][name] for i in range(2)])
                           for name in ("kernel", "bias")}
            for j, suffix in enumerate(("0", "1", "out"))}


def twin_q_values(stacked: dict, obs, action) -> jax.Array:
    """Both critics' Q(s, a) from `stack_twin_critic` parameters: obs [..., obs_dim], action
    [..., act_dim] -> [2, ...]: TwinCritic.apply's two outputs, stacked."""
    x = jnp.concatenate([obs, action], -1)                            # [..., in], shared
    n_layers = len(stacked)
    for j in range(n_layers):
        layer = stacked[f"layer_{j}"]
        # The first layer reads the shared input (no copy per critic); later ones [2, ..., h].
        spec = "...i,cio->c...o" if j == 0 else "c...i,cio->c...o"
        x = jnp.einsum(spec, x, layer["kernel"])                     # [2, ..., out]
        x = x + layer["bias"].reshape((2,) + (1,) * (x.ndim - 2) + (-1,))
        x = nn.relu(x) if j < n_layers - 1 else x
    return x[..., 0]


class Agent(struct.PyTreeNode):
    """One task's SAC state. The actor and both critics are flat [P] vectors (core/flat.py),
    so that each Adam step and the target update are one element-wise fusion, not one or
    more kernels per parameter array. XLA:CPU compiles the update of 50 Cheetah-Vel agents to
    110 fusions (in its entry computation) and 30 matrix products this way, against 189 and 45
    for the same update on parameter pytrees with two separate critics (tests/test_sac.py's
    reference)."""
    actor: jax.Array            # [P_actor] the Actor's variables, flat
    critic: jax.Array           # [P_critic] stack_twin_critic(TwinCritic variables), flat
    target_critic: jax.Array    # [P_critic]
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    actor_layout: FlatLayout = struct.field(pytree_node=False)
    critic_layout: FlatLayout = struct.field(pytree_node=False)

    @property
    def actor_params(self):
        """The actor's variables as Actor.apply takes them (leading axes kept)."""
        return self.actor_layout.unravel(self.actor)


def make_sac_agent(env: Env, cfg: SACConfig):
    """(init_agent(k_actor, k_critic) -> Agent, update(agent, batch, key) -> Agent): one
    task's SAC agent and its gradient update on a replay batch (Buffer of [batch, ...])."""
    actor, critic = Actor(cfg.hidden, env.act_dim), TwinCritic(cfg.hidden)
    actor_tx, critic_tx = optax.adam(cfg.lr), optax.adam(cfg.lr)
    scale = env.action_high

    def init_agent(k_actor, k_critic) -> Agent:
        dummy_obs, dummy_act = jnp.zeros(env.obs_dim), jnp.zeros(env.act_dim)
        actor_params = actor.init(k_actor, dummy_obs)
        critic_params = stack_twin_critic(critic.init(k_critic, dummy_obs, dummy_act))
        actor_layout, critic_layout = flat_layout(actor_params), flat_layout(critic_params)
        actor_flat, critic_flat = actor_layout.ravel(actor_params), critic_layout.ravel(
            critic_params)
        return Agent(actor_flat, critic_flat, critic_flat, actor_tx.init(actor_flat),
                     critic_tx.init(critic_flat), actor_layout, critic_layout)

    def update(agent: Agent, batch: Buffer, key):
        k_next, k_pi = jax.random.split(key)
        actor_params = agent.actor_params
        q_values = lambda flat, obs, a: twin_q_values(agent.critic_layout.unravel(flat), obs,
                                                      a / scale)   # [2, batch]
        # Critic: y = r + gamma (min Q'(s', a') - alpha log pi(a'|s')); fixed horizons never
        # terminate, so the target always bootstraps.
        next_a, next_logp = sample_action(actor, actor_params, batch.next_obs, k_next, scale)
        target_q = q_values(agent.target_critic, batch.next_obs, next_a).min(0)
        target = jax.lax.stop_gradient(batch.rewards +
                                       cfg.gamma * (target_q - cfg.alpha * next_logp))

        def critic_loss(flat):
            q = q_values(flat, batch.obs, batch.actions)
            return jnp.mean(jnp.sum(jnp.square(q - target), 0))

        c_grads = jax.grad(critic_loss)(agent.critic)
        c_updates, critic_opt = critic_tx.update(c_grads, agent.critic_opt)
        critic_params = optax.apply_updates(agent.critic, c_updates)

        def actor_loss(flat):
            a, logp = sample_action(actor, agent.actor_layout.unravel(flat), batch.obs, k_pi,
                                    scale)
            return jnp.mean(cfg.alpha * logp - q_values(critic_params, batch.obs, a).min(0))

        a_grads = jax.grad(actor_loss)(agent.actor)
        a_updates, actor_opt = actor_tx.update(a_grads, agent.actor_opt)
        target_critic = optax.incremental_update(critic_params, agent.target_critic, cfg.tau)
        return agent.replace(actor=optax.apply_updates(agent.actor, a_updates),
                             critic=critic_params, target_critic=target_critic,
                             actor_opt=actor_opt, critic_opt=critic_opt)

    return init_agent, update


def make_sac(env: Env, cfg: SACConfig):
    """(init(key, task) -> carry, run_segments(carry, n) -> (carry, actor checkpoints, returns)),
    pure functions of one task; vmap both over tasks. `n` must be a multiple of
    `checkpoint_layout(cfg, env.episode_len).per_round`.

    Each task runs `envs_per_task` envs in lock step (every benchmark has a fixed horizon, so
    their episodes start and end together and one reset per episode round suffices); after
    each step of them come `updates_per_iteration` gradient updates. envs_per_task =
    updates_per_iteration = 1 is the paper's one-env, one-update-per-step SAC; on MJX, where a
    sequential step costs milliseconds whatever the batch, many envs per task and fewer
    updates per env step reach the same return in far fewer sequential steps."""
    actor = Actor(cfg.hidden, env.act_dim)
    scale = env.action_high
    init_agent, update = make_sac_agent(env, cfg)
    n_envs, n_updates, horizon = cfg.envs_per_task, cfg.updates_per_iteration, env.episode_len
    layout = checkpoint_layout(cfg, horizon)

    class Carry(NamedTuple):
        agent: Agent
        buffer: Buffer       # every one of the cfg.total_steps transitions of this task
        task: object
        step: jax.Array      # env steps taken on this task (all n_envs envs together)
        key: jax.Array

    def init(key, task) -> Carry:
        k_actor, k_critic, k_run = jax.random.split(key, 3)
        agent = init_agent(k_actor, k_critic)
        n = cfg.total_steps
        buffer = Buffer(jnp.zeros((n, env.obs_dim)), jnp.zeros((n, env.act_dim)), jnp.zeros(n),
                        jnp.zeros((n, env.obs_dim)))
        return Carry(agent, buffer, task, jnp.zeros((), jnp.int32), k_run)

    def iteration(inner, _):
        """One step of all n_envs envs of the task, then n_updates gradient updates."""
        carry, states = inner
        agent, buffer, task, step, key = carry
        key, k_act, k_rand, k_batch, k_update = jax.random.split(key, 5)
        policy_actions, _ = sample_action(actor, agent.actor_params, states.obs, k_act, scale)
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
            return jax.lax.scan(one, agent, keys, unroll=cfg.update_unroll)[0]

        agent = jax.lax.cond(step > cfg.warmup_steps, updates, lambda a: a, agent)
        return (Carry(agent, buffer, task, step, key), next_states), next_states.reward

    def episode_round(carry: Carry, _):
        """Reset the task's n_envs envs and run them for one (fixed-length) episode, taking
        `layout.per_round` actor snapshots at equal intervals inside it: returns the carry,
        the snapshots ([per_round, ...]) and the n_envs episode returns."""
        key, k_reset = jax.random.split(carry.key)
        states = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, n_envs),
                                                          carry.task)

        def chunk(inner, _):
            inner, rewards = jax.lax.scan(iteration, inner, None, horizon // layout.per_round)
            return inner, (inner[0].agent.actor_params, rewards.sum(0))

        (carry, _), (actors, rewards) = jax.lax.scan(
            chunk, (carry._replace(key=key), states), None, layout.per_round)
        return carry, (actors, rewards.sum(0))

    def run_segments(carry: Carry, n_checkpoints: int):
        """n_checkpoints x save_every env steps (a multiple of `layout.per_round`); returns the
        carry, the actor at each checkpoint ([n_checkpoints, ...]) and the training episode
        returns ([n_checkpoints * save_every / horizon], in order)."""
        if layout.rounds_per_checkpoint:
            def segment(carry, _):
                carry, (_, returns) = jax.lax.scan(episode_round, carry, None,
                                                   layout.rounds_per_checkpoint)
                return carry, (carry.agent.actor_params, returns.reshape(-1))

            carry, (checkpoints, returns) = jax.lax.scan(segment, carry, None, n_checkpoints)
        else:
            carry, (actors, returns) = jax.lax.scan(episode_round, carry, None,
                                                    n_checkpoints // layout.per_round)
            checkpoints = jax.tree.map(lambda x: x.reshape((n_checkpoints,) + x.shape[2:]),
                                       actors)
        return carry, checkpoints, returns.reshape(-1)

    return init, run_segments
