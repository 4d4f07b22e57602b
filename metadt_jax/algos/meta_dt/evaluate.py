"""Algorithms 4 and 5: few-shot and zero-shot evaluation on held-out tasks, each one compiled
rollout (`lax.scan` over time with a fixed K-step window and mask) vmapped over tasks: the
zero-shot episodes (and those prompted from demonstrations) are vmapped too, the few-shot
episodes of a task run in sequence (a `lax.scan`, each one joining D_demo). Inputs are built
by the same functions as in training (context windows, `inputs.step_window`, normalisation),
and the target return G* and the state statistics come from training tasks.
"""
from __future__ import annotations

from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp

from envs.base import Env
from metadt_jax.algos.common import Evaluation, ShownEpisode, shown_episode
from metadt_jax.algos.meta_dt.inputs import prompt_segment, return_shape, step_window
from metadt_jax.algos.meta_dt.prompt import prompt_window_sums, select_prompt_start
from metadt_jax.configs import EvalConfig, MetaDTConfig, WorldModelConfig
from metadt_jax.data.sampling import (context_window, future_reward_histograms,
                                      past_reward_histogram, return_to_go)


class PolicyParams(NamedTuple):
    """Everything one seed's agent needs at test time (a pytree: vmap over seeds)."""
    transformer: dict
    world_model: Optional[dict]
    obs_mean: jax.Array       # [obs_dim] from training tasks
    obs_std: jax.Array        # [obs_dim]
    target_return: jax.Array  # [] G*, from training tasks
    reward_edges: jax.Array   # [bins + 1] histogram bins over training-task rewards
    # eval.target_return in LATENT_TARGET_RETURNS: each training task's mean z over its data
    # [n_train, latent] and its best offline return [n_train]; None for one G*.
    task_latents: Optional[jax.Array] = None
    task_best_returns: Optional[jax.Array] = None


class DemoBank(NamedTuple):
    """Trajectories a test task's prompts (or Generalized DT's reference statistics) come
    from: the agent's own finished episodes (Alg. 4 line 11) or, for Prompt-DT and
    Generalized DT few-shot, the task's expert demonstrations."""
    rtg: jax.Array        # [N, T] scaled return-to-go, or [N, T, bins] future-reward histograms
    obs: jax.Array        # [N, T, obs_dim] normalised
    actions: jax.Array    # [N, T, act_dim] in [-1, 1]
    window_sums: jax.Array  # [N, T - k + 1] world-model error of every prompt window
    returns: jax.Array    # [N] each trajectory's return (unscaled)
    count: jax.Array      # [] trajectories stored


class Episode(NamedTuple):
    observations: jax.Array       # [T, obs_dim]
    actions: jax.Array            # [T, act_dim]
    rewards: jax.Array            # [T]
    next_observations: jax.Array  # [T, obs_dim]
    z: jax.Array                  # [T, latent] the task representation used at each step
    frames: jax.Array             # [T + 1, F] env.frame after the reset and after each step
    # Each step's prompt: the bank entry and window start it was cut from, -1 without one
    # (empty bank, no prompt, or Prompt-DT's own last steps).
    prompt_ids: jax.Array         # [T] int32
    prompt_starts: jax.Array      # [T] int32
    # G* the return token was computed from at each step [T]; None with histogram tokens.
    target_returns: Optional[jax.Array] = None

    def shown(self) -> ShownEpisode:
        return ShownEpisode(jnp.concatenate([self.observations[:1], self.next_observations]),
                            self.frames, self.rewards, self.target_returns)


class Evaluator(NamedTuple):
    zero_shot: Callable      # (params, tasks, key, demos) -> Evaluation ([n_tasks, ...])
    few_shot: Callable       # (params, tasks, key, demos) -> Evaluation ([n_tasks, ...])
    run_episode: Callable    # (params, task, key, bank) -> Episode
    empty_bank: Callable     # (n) -> DemoBank with room for n episodes
    demo_bank: Callable      # (params, observations, actions, rewards) -> DemoBank
    add_to_bank: Callable    # (params, bank, episode) -> DemoBank with the episode stored


def make_evaluator(env: Env, wm_cfg: WorldModelConfig, dt_cfg: MetaDTConfig,
                   eval_cfg: EvalConfig, transformer, world_model):
    T, K, k, h = env.episode_len, dt_cfg.seq_len, dt_cfg.prompt_len, wm_cfg.context_horizon
    latent = wm_cfg.latent_dim
    high, scale = env.action_high, env.rtg_scale
    histogram = dt_cfg.return_token == "histogram"
    demo_prompts = dt_cfg.prompt_source == "expert_demos"
    top_episodes = eval_cfg.prompt_top_episodes
    prompt_per_episode = eval_cfg.prompt_draw == "per_episode"
    at_least_mean = eval_cfg.target_return == "max_mean_nearest_train_task_best"

    def returns_of(params: PolicyParams, rewards):
        """The return slot of a finished trajectory: [T] -> [T] or [T, bins]."""
        if histogram:
            return future_reward_histograms(rewards, params.reward_edges)
        return return_to_go(rewards) / scale

    def run_episode(params: PolicyParams, task, key, bank: DemoBank) -> Episode:
        k_reset, k_reference, k_steps = jax.random.split(key, 3)
        state = env.reset(k_reset, task)
        bufs = dict(obs=jnp.zeros((T + 1, env.obs_dim)), act=jnp.zeros((T, env.act_dim)),
                    rew=jnp.zeros(T), rtg=jnp.zeros((T,) + return_shape(dt_cfg)),
                    z=jnp.zeros((T, latent)), g_star=jnp.zeros(T),
                    prompt_ids=jnp.full(T, -1, jnp.int32),
                    prompt_starts=jnp.full(T, -1, jnp.int32),
                    frames=jnp.zeros((T + 1,) + env.frame(state).shape).at[0].set(
                        env.frame(state)))
        has_bank = bank.count > 0
        # Generalized DT: one reference trajectory per episode.
        reference = jax.random.randint(k_reference, (), 0, jnp.maximum(bank.count, 1))

        def step(carry, inputs):
            state, bufs, achieved = carry
            t, key = inputs
            k_demo, k_start = jax.random.split(key)
            obs = bufs["obs"].at[t].set(state.obs)
            if dt_cfg.use_context:
                # z_t from the agent's own last h steps, zero-padded at the episode start.
                ctx = context_window(obs[:T], bufs["act"], bufs["rew"], obs[1:], t, h)
                z_t = world_model.apply(params.world_model, ctx, method=world_model.encode)
            else:
                z_t = jnp.zeros(latent)
            z = bufs["z"].at[t].set(z_t)
            g_star = bufs["g_star"]
            if histogram:
                # The reference's future-reward histogram at t (few-shot), or, with no
                # reference (aligned zero-shot), the histogram of the rewards so far.
                r_t = jnp.where(has_bank, bank.rtg[reference, t],
                                past_reward_histogram(bufs["rew"], t, params.reward_edges))
            else:
                # R̂_t = G* - sum_{i<t} r_i (Alg. 4 line 8), scaled as in training.
                g_star = g_star.at[t].set(target_return_at(params, z, t, at_least_mean))
                r_t = (g_star[t] - achieved) / scale
            rtg = bufs["rtg"].at[t].set(r_t)
            norm_obs = (obs[:T] - params.obs_mean) / params.obs_std
            main = step_window(rtg, norm_obs, bufs["act"] / high, t, K, z)
            prompt, prompt_on = None, has_bank.astype(jnp.float32)
            prompt_id = prompt_start = jnp.full((), -1, jnp.int32)
            if dt_cfg.use_prompt:
                # Alg. 4 line 7 / Alg. 3: a stored trajectory, then its window by the rule.
                d = prompt_trajectory(bank, k_demo)
                start = select_prompt_start(bank.window_sums[d], k_start,
                                            dt_cfg.prompt_selection, dt_cfg.prompt_min_start)
                prompt = prompt_segment(bank.rtg[d], bank.obs[d], bank.actions[d], start, k)
                prompt_id = jnp.where(has_bank, d, -1).astype(jnp.int32)
                prompt_start = jnp.where(has_bank, start, -1).astype(jnp.int32)
                if demo_prompts:
                    # Prompt-DT, aligned zero-shot (no demonstrations): its own last k steps.
                    own_prompt = step_window(rtg, norm_obs, bufs["act"] / high, t - 1, k)
                    prompt = jax.tree.map(lambda b, o: jnp.where(has_bank, b, o), prompt,
                                          own_prompt)
                    prompt_on = jnp.ones(())
            action = transformer.apply(params.transformer, main, prompt, prompt_on)[-1] * high
            next_state = env.step(state, action)
            bufs = dict(obs=obs.at[t + 1].set(next_state.obs), act=bufs["act"].at[t].set(action),
                        rew=bufs["rew"].at[t].set(next_state.reward), rtg=rtg, z=z,
                        g_star=g_star,
                        prompt_ids=bufs["prompt_ids"].at[t].set(prompt_id),
                        prompt_starts=bufs["prompt_starts"].at[t].set(prompt_start),
                        frames=bufs["frames"].at[t + 1].set(env.frame(next_state)))
            return (next_state, bufs, achieved + next_state.reward), None

        step_keys = jax.random.split(k_steps, T)
        if prompt_per_episode:
            # Every step draws with step 0's key: the same trajectory and window throughout
            # (the bank does not change within an episode).
            step_keys = step_keys[jnp.zeros(T, jnp.int32)]
        (_, bufs, _), _ = jax.lax.scan(step, (state, bufs, 0.0), (jnp.arange(T), step_keys))
        return Episode(bufs["obs"][:T], bufs["act"], bufs["rew"], bufs["obs"][1:], bufs["z"],
                       bufs["frames"], bufs["prompt_ids"], bufs["prompt_starts"],
                       None if histogram else bufs["g_star"])

    def prompt_trajectory(bank: DemoBank, key) -> jax.Array:
        """Index of the stored trajectory a prompt comes from: uniform over the bank's
        expert demonstrations (Prompt-DT's protocol; they are the task's top ones already),
        or over the agent's eval.prompt_top_episodes highest-return finished episodes
        (all of them with 0)."""
        if demo_prompts or top_episodes == 0:
            return jax.random.randint(key, (), 0, jnp.maximum(bank.count, 1))
        stored = jnp.arange(bank.returns.shape[0]) < bank.count
        ranked = jnp.argsort(-jnp.where(stored, bank.returns, -jnp.inf))   # best first
        pool = jnp.clip(bank.count, 1, top_episodes)
        return ranked[jax.random.randint(key, (), 0, pool)]

    def empty_bank(n: int) -> DemoBank:
        return DemoBank(jnp.zeros((n, T) + return_shape(dt_cfg)),
                        jnp.zeros((n, T, env.obs_dim)), jnp.zeros((n, T, env.act_dim)),
                        jnp.zeros((n, T - k + 1)), jnp.zeros(n), jnp.zeros((), jnp.int32))

    def demo_bank(params: PolicyParams, observations, actions, rewards) -> DemoBank:
        """A full bank of given trajectories ([N, T, ...]): the test task's expert demos."""
        n = rewards.shape[0]
        return DemoBank(jax.vmap(lambda r: returns_of(params, r))(rewards),
                        (observations - params.obs_mean) / params.obs_std, actions / high,
                        jnp.zeros((n, T - k + 1)), rewards.sum(-1), jnp.asarray(n, jnp.int32))

    def add_to_bank(params: PolicyParams, bank: DemoBank, ep: Episode) -> DemoBank:
        if dt_cfg.use_prompt and dt_cfg.prompt_selection != "random":
            sums = prompt_window_sums(world_model, params.world_model, wm_cfg, dt_cfg,
                                      ep.observations, ep.actions, ep.rewards,
                                      ep.next_observations, eval_cfg.prompt_error_span)
        else:
            sums = jnp.zeros(T - k + 1)
        i = bank.count
        return DemoBank(bank.rtg.at[i].set(returns_of(params, ep.rewards)),
                        bank.obs.at[i].set((ep.observations - params.obs_mean) / params.obs_std),
                        bank.actions.at[i].set(ep.actions / high),
                        bank.window_sums.at[i].set(sums),
                        bank.returns.at[i].set(ep.rewards.sum()), i + 1)

    def independent_episodes(params, tasks, key, n, banks, mode: str) -> Evaluation:
        n_tasks = jax.tree.leaves(tasks)[0].shape[0]
        keys = jax.random.split(key, (n_tasks, n))
        shown = shown_episode(mode, n)

        def per_task(task, ks, bank):
            # The shown episode is one of the vmapped ones, not a rerun.
            episodes = jax.vmap(lambda kk: run_episode(params, task, kk, bank))(ks)
            return (episodes.rewards.sum(-1),
                    jax.tree.map(lambda x: x[shown], episodes).shown())
        return Evaluation(*jax.vmap(per_task)(tasks, keys, banks))

    def zero_shot(params: PolicyParams, tasks, key, demos=None) -> Evaluation:
        """Alg. 5: nothing from the test task beforehand (demos are ignored); returns
        [n_tasks, zero_shot_episodes] returns and each task's episode 0."""
        del demos
        n_tasks = jax.tree.leaves(tasks)[0].shape[0]
        banks = jax.tree.map(lambda x: jnp.broadcast_to(x, (n_tasks,) + x.shape), empty_bank(1))
        return independent_episodes(params, tasks, key, eval_cfg.zero_shot_episodes, banks,
                                    "zero_shot")

    def few_shot(params: PolicyParams, tasks, key, demos=None) -> Evaluation:
        """Alg. 4: episodes in sequence, each finished one joins D_demo; returns
        [n_tasks, few_shot_episodes] returns (episode 0 runs with an empty D_demo, i.e. no
        prompt) and each task's `shown_episode`.
        With `demos` (Prompt-DT, Generalized DT: each task's expert trajectories as
        observations/actions/rewards [n_tasks, N, T, ...]) the episodes are independent and
        every one is prompted from (or references) the demonstrations."""
        n = eval_cfg.few_shot_episodes
        if demos is not None:
            banks = jax.vmap(lambda o, a, r: demo_bank(params, o, a, r))(*demos)
            return independent_episodes(params, tasks, key, n, banks, "few_shot")
        n_tasks = jax.tree.leaves(tasks)[0].shape[0]
        shown = shown_episode("few_shot", n)

        def per_task(task, key):
            def episode(bank, kk):
                ep = run_episode(params, task, kk, bank)
                return add_to_bank(params, bank, ep), (ep.rewards.sum(), ep.shown())
            _, (returns, episodes) = jax.lax.scan(episode, empty_bank(n),
                                                  jax.random.split(key, n))
            return returns, jax.tree.map(lambda x: x[shown], episodes)

        return Evaluation(*jax.vmap(per_task)(tasks, jax.random.split(key, n_tasks)))

    return Evaluator(zero_shot, few_shot, run_episode, empty_bank, demo_bank, add_to_bank)


def target_return_at(params: PolicyParams, z: jax.Array, t,
                     at_least_mean: bool = False) -> jax.Array:
    """G* at step t: params.target_return, or with task latents the best offline return of
    the training task whose mean z is nearest (squared distance) the mean of the agent's
    z_1..z_t (z_0, of an all-zero context, at t = 0), raised to params.target_return (the
    training tasks' mean best) where `at_least_mean`. z: [T, latent], filled up to t."""
    if params.task_latents is None:
        return params.target_return
    steps = jnp.arange(z.shape[0])
    own = jnp.where(t == 0, z[0], jnp.sum(z * ((steps >= 1) & (steps <= t))[:, None], 0) /
                    jnp.maximum(t, 1))
    nearest = jnp.argmin(jnp.sum(jnp.square(params.task_latents - own), -1))
    best = params.task_best_returns[nearest]
    return jnp.maximum(best, params.target_return) if at_least_mean else best


def needs_expert_demos(dt_cfg: MetaDTConfig) -> bool:
    """Prompt-DT and Generalized DT few-shot read each test task's expert trajectories."""
    return dt_cfg.prompt_source == "expert_demos" or dt_cfg.return_token == "histogram"
