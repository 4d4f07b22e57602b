import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import envs
from metadt_jax.collect.build_datasets import (DatasetPolicies, load_dataset_policies,
                                               mix_episodes, save_dataset_policies,
                                               select_medium, tasks_expert_not_above_random,
                                               train_sac)
from metadt_jax.collect.rollout import random_policy, rollout_episodes
from metadt_jax.collect.sac import (Actor, Buffer, TwinCritic, make_policy, make_sac,
                                    make_sac_agent, sample_action, stack_twin_critic,
                                    twin_q_values)
from metadt_jax.configs import SACConfig, resolve, stage_hash
from metadt_jax.configs.stages import checkpoint_layout
from metadt_jax.core.errors import ConfigError, DatasetError, NonFiniteError
from metadt_jax.core.resumable import LoopOptions


def _reference_sac_update(env, cfg, actor_params, critic_params, target_params, actor_opt,
                          critic_opt, batch, key):
    """SAC's update written plainly on the parameter pytrees (per-leaf Adam, TwinCritic.apply),
    the reference for the flat, stacked-critic update."""
    actor, critic = Actor(cfg.hidden, env.act_dim), TwinCritic(cfg.hidden)
    tx, scale = optax.adam(cfg.lr), env.action_high
    k_next, k_pi = jax.random.split(key)
    next_a, next_logp = sample_action(actor, actor_params, batch.next_obs, k_next, scale)
    tq1, tq2 = critic.apply(target_params, batch.next_obs, next_a / scale)
    target = batch.rewards + cfg.gamma * (jnp.minimum(tq1, tq2) - cfg.alpha * next_logp)

    def critic_loss(p):
        q1, q2 = critic.apply(p, batch.obs, batch.actions / scale)
        return jnp.mean(jnp.square(q1 - target) + jnp.square(q2 - target))

    updates, critic_opt = tx.update(jax.grad(critic_loss)(critic_params), critic_opt)
    critic_params = optax.apply_updates(critic_params, updates)

    def actor_loss(p):
        a, logp = sample_action(actor, p, batch.obs, k_pi, scale)
        q1, q2 = critic.apply(critic_params, batch.obs, a / scale)
        return jnp.mean(cfg.alpha * logp - jnp.minimum(q1, q2))

    updates, actor_opt = tx.update(jax.grad(actor_loss)(actor_params), actor_opt)
    return (optax.apply_updates(actor_params, updates), critic_params,
            optax.incremental_update(critic_params, target_params, cfg.tau), actor_opt,
            critic_opt)


def test_flat_stacked_sac_update_matches_the_pytree_reference():
    """Five updates of the flat agent (both critics stacked, Adam on [P] vectors) against the
    same updates on the parameter pytrees: the same actor, critics and target critic."""
    env = envs.make("point_robot")
    cfg = SACConfig(hidden=16, batch_size=8)
    init_agent, update = make_sac_agent(env, cfg)
    k_actor, k_critic, k_data = jax.random.split(jax.random.key(0), 3)
    agent = init_agent(k_actor, k_critic)
    actor_p = Actor(cfg.hidden, env.act_dim).init(k_actor, jnp.zeros(env.obs_dim))
    critic_p = TwinCritic(cfg.hidden).init(k_critic, jnp.zeros(env.obs_dim),
                                           jnp.zeros(env.act_dim))
    tx = optax.adam(cfg.lr)
    ref = (actor_p, critic_p, critic_p, tx.init(actor_p), tx.init(critic_p))
    np.testing.assert_array_equal(agent.actor, agent.actor_layout.ravel(actor_p))
    obs = jax.random.normal(k_data, (cfg.batch_size, env.obs_dim))
    qs = twin_q_values(stack_twin_critic(critic_p), obs, jnp.ones((cfg.batch_size, 2)))
    np.testing.assert_allclose(qs, jnp.stack(TwinCritic(cfg.hidden).apply(
        critic_p, obs, jnp.ones((cfg.batch_size, 2)))), rtol=1e-6, atol=1e-7)
    step, reference = jax.jit(update), jax.jit(
        lambda ref, batch, key: _reference_sac_update(env, cfg, *ref, batch, key))
    for i in range(5):
        keys = jax.random.split(jax.random.fold_in(k_data, i), 4)
        batch = Buffer(jax.random.normal(keys[0], (cfg.batch_size, env.obs_dim)),
                       jax.random.uniform(keys[1], (cfg.batch_size, env.act_dim), minval=-1,
                                          maxval=1),
                       jax.random.normal(keys[2], (cfg.batch_size,)),
                       jax.random.normal(keys[0], (cfg.batch_size, env.obs_dim)) * 0.5)
        agent, ref = step(agent, batch, keys[3]), reference(ref, batch, keys[3])
    np.testing.assert_allclose(agent.actor, agent.actor_layout.ravel(ref[0]), rtol=1e-5,
                               atol=1e-6)
    for flat, tree in ((agent.critic, ref[1]), (agent.target_critic, ref[2])):
        np.testing.assert_allclose(flat, agent.critic_layout.ravel(stack_twin_critic(tree)),
                                   rtol=1e-5, atol=1e-6)
    assert not np.allclose(agent.actor, agent.actor_layout.ravel(actor_p))


def test_select_medium_by_hand():
    # random -10, expert 0: normalised = (s + 10) / 10
    scores = np.array([[-10.0, -6.0, -5.5, -3.0, 0.0],     # 0.0 0.4 0.45 0.7 1.0
                       [-10.0, -9.0, -2.0, -1.0, 0.0]])    # none in [1/3, 1/2]: nearest
    ids, normalised = select_medium(scores, np.array([-10.0, -10.0]), 1 / 3, 1 / 2)
    np.testing.assert_allclose(normalised[0], [0.0, 0.4, 0.45, 0.7, 1.0])
    assert ids.tolist() == [1, 1]    # 0.4 is nearest 5/12 in range; task 1 falls back to 0.1


def test_tasks_whose_expert_is_no_better_than_random():
    summary = {"expert_return": [5.0, -3.0, 2.0, 7.5], "random_return": [1.0, -3.0, 4.0, 7.0]}
    assert tasks_expert_not_above_random(summary) == [1, 2]


def test_mixed_holds_the_expert_fraction_in_a_shuffled_order():
    # Medium episodes carry 0, expert episodes 1; each episode's value also encodes its own
    # index (value + index / 100) so the test sees which episodes were taken.
    n_tasks, n_eps, T = 4, 20, 3
    idx = np.arange(n_eps)[None, :, None] / 100
    medium = {"rewards": np.zeros((n_tasks, n_eps, T)) + idx}
    expert = {"rewards": np.ones((n_tasks, n_eps, T)) + idx}
    mixed = mix_episodes(medium, expert, 0.3, seed=0)["rewards"]
    assert mixed.shape == (n_tasks, n_eps, T)
    kind = np.floor(mixed[:, :, 0])                        # 1 = expert
    assert (kind.sum(1) == 6).all()                        # round(0.3 x 20) per task
    taken = np.round((mixed[:, :, 0] - kind) * 100).astype(int)
    for i in range(n_tasks):                               # medium 0..13 and expert 0..5
        assert sorted(taken[i][kind[i] == 0]) == list(range(14))
        assert sorted(taken[i][kind[i] == 1]) == list(range(6))
    assert (mixed == mixed[:, :, :1]).all()                # whole episodes move together
    assert kind[:, :14].sum() > 0                          # experts not all at the end
    assert len({tuple(k) for k in kind}) > 1               # an order per task
    np.testing.assert_array_equal(mixed, mix_episodes(medium, expert, 0.3, seed=0)["rewards"])


def test_sac_vmapped_over_tasks_runs_and_checkpoints():
    env = envs.make("point_robot")
    cfg = SACConfig(total_steps=80, warmup_steps=20, save_every=20, hidden=16, batch_size=16)
    init, run_segments = make_sac(env, cfg)
    tasks = env.sample_tasks(jax.random.key(0), 3)
    carry = jax.vmap(init)(jax.random.split(jax.random.key(1), 3), tasks)
    carry, ckpts, returns = jax.jit(jax.vmap(run_segments, in_axes=(0, None)),
                                    static_argnums=1)(carry, 4)
    leaf = jax.tree.leaves(ckpts)[0]
    assert leaf.shape[:2] == (3, 4)
    assert int(carry.step[0]) == 80
    assert returns.shape == (3, 4) and np.isfinite(np.asarray(returns)).all()  # 4 episodes
    # The policy changes after updates start.
    first = jax.tree.map(lambda x: x[:, 0], ckpts)
    last = jax.tree.map(lambda x: x[:, -1], ckpts)
    assert not np.allclose(jax.tree.leaves(first)[0], jax.tree.leaves(last)[0])
    # Rollouts of the stochastic policy: shapes [task, episode, T, dim], actions in bounds.
    policy = make_policy(env, cfg)
    traj = jax.vmap(lambda p, task, k: rollout_episodes(env, policy, p, task, k, 2))(
        last, tasks, jax.random.split(jax.random.key(2), 3))
    assert traj.observations.shape == (3, 2, 20, 2) and traj.rewards.shape == (3, 2, 20)
    assert float(jnp.abs(traj.actions).max()) <= 0.1 + 1e-6
    np.testing.assert_allclose(traj.next_observations[:, :, :-1], traj.observations[:, :, 1:])


def test_sac_stops_at_the_first_call_whose_episodes_are_not_finite():
    """A task whose simulation gives NaN (here a NaN goal, so a NaN reward from the first step)
    ends the stage after SAC's first call, naming that task, instead of scoring it."""
    env = envs.make("point_robot")
    cfg = SACConfig(total_steps=200, warmup_steps=20, save_every=20, hidden=16, batch_size=16)
    tasks = env.sample_tasks(jax.random.key(0), 3)
    tasks = {"goal": tasks["goal"].at[1].set(jnp.nan)}
    with pytest.raises(NonFiniteError, match=r"by env step 20 on 1 of 3 tasks \(ids \[1\]\)"):
        train_sac(env, tasks, cfg, jax.random.key(1), LoopOptions(progress=False))


def test_deterministic_rollout_actions_take_the_mode():
    env = envs.make("point_robot")
    cfg = SACConfig(hidden=16)
    params = Actor(16, env.act_dim).init(jax.random.key(0), jnp.zeros(env.obs_dim))
    obs = jnp.array([0.2, -0.4])
    mean, _ = Actor(16, env.act_dim).apply(params, obs)
    mode = make_policy(env, cfg, "deterministic")
    sample = make_policy(env, cfg, "stochastic")
    k1, k2 = jax.random.key(1), jax.random.key(2)
    np.testing.assert_allclose(mode(params, obs, k1), env.action_high * np.tanh(mean), rtol=1e-6)
    np.testing.assert_array_equal(mode(params, obs, k1), mode(params, obs, k2))
    assert not np.allclose(sample(params, obs, k1), sample(params, obs, k2))
    with pytest.raises(ValueError, match="actions must be one of stochastic, deterministic"):
        make_policy(env, cfg, "greedy")
    with pytest.raises(ConfigError, match="data.rollout_actions must be one of"):
        resolve("point_robot", "smoke", overrides={"data": {"rollout_actions": "greedy"}})


def test_dataset_policies_file_round_trip_and_refusals(tmp_path):
    actor = Actor(8, 2)
    params = jax.vmap(lambda k: actor.init(k, jnp.zeros(2)))(jax.random.split(jax.random.key(0), 3))
    expert = jax.tree.map(lambda x: x + 1.0, params)
    policies = DatasetPolicies(params, expert, {"medium_checkpoint": [0, 2, 1], "sac_seconds": 1.5})
    path = str(tmp_path / "policies.npz")
    split = envs.make("point_robot").task_split()
    save_dataset_policies(path, policies, "abc", split)
    loaded = load_dataset_policies(path, "abc", split)
    assert loaded.summary == policies.summary
    for got, want in ((loaded.medium, params), (loaded.expert, expert)):
        assert jax.tree.structure(got) == jax.tree.structure(want)
        jax.tree.map(np.testing.assert_array_equal, got, want)
    with pytest.raises(DatasetError, match="made for config 'abc', this run has 'xyz'"):
        load_dataset_policies(path, "xyz", split)
    other = dataclasses.replace(split, test_ids=split.test_ids[:-1])
    with pytest.raises(DatasetError, match="made for another task split"):
        load_dataset_policies(path, "abc", other)
    # Tasks one float32 ulp away (another platform's rounding of the same draw) are the same
    # split; tasks moved by 1e-3 are not.
    ulp = dataclasses.replace(split, tasks=jax.tree.map(
        lambda x: np.nextafter(x, np.float32(np.inf)), split.tasks))
    assert load_dataset_policies(path, "abc", ulp).summary == policies.summary
    moved = dataclasses.replace(split, tasks=jax.tree.map(lambda x: x + 1e-3, split.tasks))
    with pytest.raises(DatasetError, match="made for another task split"):
        load_dataset_policies(path, "abc", moved)
    open(path, "wb").write(b"not a zip")
    with pytest.raises(DatasetError, match="cannot be read"):
        load_dataset_policies(path, "abc", split)
    with pytest.raises(DatasetError, match="cannot be read"):
        load_dataset_policies(str(tmp_path / "missing.npz"), "abc", split)


def test_random_policy_rollout_matches_reward_formula():
    env = envs.make("point_robot")
    task = {"goal": jnp.array([0.3, 0.3])}
    traj = rollout_episodes(env, random_policy(env), None, task, jax.random.key(0), 2)
    np.testing.assert_allclose(traj.rewards, -jnp.linalg.norm(traj.next_observations - 0.3,
                                                              axis=-1), rtol=1e-5)


def test_parallel_envs_per_task_fill_the_buffer_in_lock_step():
    """2 envs per task, 3 updates per iteration: 80 env steps = 2 rounds of 2 x 20-step
    episodes; every buffer row is a real transition of the task (reward = -|s' - goal|)."""
    env = envs.make("point_robot")
    cfg = SACConfig(total_steps=80, warmup_steps=40, save_every=40, hidden=16, batch_size=16,
                    envs_per_task=2, updates_per_iteration=3)
    init, run_segments = make_sac(env, cfg)
    tasks = env.sample_tasks(jax.random.key(0), 2)
    carry = jax.vmap(init)(jax.random.split(jax.random.key(1), 2), tasks)
    first_actor = carry.agent.actor_params
    carry, ckpts, returns = jax.jit(jax.vmap(run_segments, in_axes=(0, None)),
                                    static_argnums=1)(carry, 2)
    assert int(carry.step[0]) == 80 and returns.shape == (2, 4)
    goal = np.asarray(tasks["goal"])[:, None]
    np.testing.assert_allclose(carry.buffer.rewards,
                               -np.linalg.norm(np.asarray(carry.buffer.next_obs) - goal, axis=-1),
                               rtol=1e-5)
    # Two envs write alternate rows: row 2t is env 0 at time t, row 2t + 1 env 1; the next
    # observation of env 0 at t is its observation at t + 1 within an episode.
    obs, next_obs = np.asarray(carry.buffer.obs), np.asarray(carry.buffer.next_obs)
    np.testing.assert_allclose(next_obs[:, 0:38:2], obs[:, 2:40:2])
    # The first round (warm-up) did not update; the second did.
    np.testing.assert_allclose(jax.tree.leaves(ckpts)[0][:, 0], jax.tree.leaves(first_actor)[0])
    assert not np.allclose(jax.tree.leaves(ckpts)[0][:, 1], jax.tree.leaves(first_actor)[0])


def test_checkpoints_inside_episode_rounds_match_round_checkpoints():
    """save_every shorter than a lock-step round (2 envs x 20 steps = 40): checkpoints every
    10 env steps (5 iterations, 4 per round) on the same random stream as checkpoints every
    round, so every 4th fine checkpoint is the coarse one and the episode returns agree."""
    env = envs.make("point_robot")
    tasks = env.sample_tasks(jax.random.key(0), 2)
    out = {}
    for save_every in (10, 40):
        cfg = SACConfig(total_steps=80, warmup_steps=20, save_every=save_every, hidden=16,
                        batch_size=16, envs_per_task=2, updates_per_iteration=2)
        assert checkpoint_layout(cfg, env.episode_len) == ((0, 4) if save_every == 10
                                                           else (1, 1))
        init, run_segments = make_sac(env, cfg)
        carry = jax.vmap(init)(jax.random.split(jax.random.key(1), 2), tasks)
        out[save_every] = jax.jit(jax.vmap(run_segments, in_axes=(0, None)), static_argnums=1)(
            carry, 80 // save_every)
    fine, coarse = jax.tree.leaves(out[10][1])[0], jax.tree.leaves(out[40][1])[0]
    assert fine.shape[:2] == (2, 8) and coarse.shape[:2] == (2, 2)
    np.testing.assert_allclose(fine[:, 3::4], coarse, rtol=1e-6)
    # The fine checkpoints inside a round differ from each other (updates between them).
    assert not np.allclose(fine[:, 4], fine[:, 5])
    np.testing.assert_allclose(out[10][2], out[40][2], rtol=1e-5)   # [task, 4 episodes]


def test_unrolled_updates_are_the_same_updates():
    """sac.update_unroll runs the same 3 updates per env step in fewer loop iterations (2, so
    one iteration holds the third alone): the same checkpoints and episode returns, and the
    config's hash moves only off its default."""
    env = envs.make("point_robot")
    tasks = env.sample_tasks(jax.random.key(0), 2)
    out = []
    for unroll in (1, 2):
        cfg = SACConfig(total_steps=80, warmup_steps=20, save_every=40, hidden=16,
                        batch_size=16, envs_per_task=2, updates_per_iteration=3,
                        update_unroll=unroll)
        init, run_segments = make_sac(env, cfg)
        carry = jax.vmap(init)(jax.random.split(jax.random.key(1), 2), tasks)
        out.append(jax.jit(jax.vmap(run_segments, in_axes=(0, None)), static_argnums=1)(
            carry, 2))
    for a, b in zip(jax.tree.leaves(out[0][1:]), jax.tree.leaves(out[1][1:])):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    assert stage_hash(SACConfig(update_unroll=1)) == stage_hash(SACConfig())
    assert stage_hash(SACConfig(update_unroll=2)) != stage_hash(SACConfig())


def test_checkpoint_interval_must_fit_the_rounds():
    cfg = SACConfig(save_every=14, envs_per_task=2)
    with pytest.raises(ValueError, match="divisor or multiple of the episode length"):
        checkpoint_layout(cfg, 20)


def test_capped_envs_run_the_same_episodes_in_groups():
    """An env that caps its running episodes (Meta-World: one simulator each) gets the same
    scores, random returns and datasets, rolled out in calls below the cap."""
    from metadt_jax.collect import build_datasets as stage
    free, capped = envs.make("point_robot"), envs.make("point_robot")
    capped.max_parallel_episodes = 7
    cfg = resolve("point_robot", "smoke")
    sac = dataclasses.replace(cfg.sac, score_episodes=3, random_episodes=5)
    data = dataclasses.replace(cfg.data, episodes_per_task=5)
    # (episodes per job, jobs per call): 3 episodes a job; 2 jobs (6 episodes) under the cap
    # of 7, else every job at once; a cap below score_episodes shortens the jobs.
    assert stage._job_batch(free, sac, 10) == (3, 10)
    assert stage._job_batch(capped, sac, 10) == (3, 2)
    assert stage._job_batch(capped, dataclasses.replace(sac, score_episodes=9), 10) == (7, 1)
    # The stage's one size: the larger job list of 2 tasks, scoring (n_ckpt jobs of 3
    # episodes and 2 random-policy jobs per task) or datasets (2 x 2 jobs per task).
    n_ckpt = sac.total_steps // sac.save_every
    assert stage.stage_batch(free, sac, data, 2) == (3, 2 * max(n_ckpt + 2, 4))
    assert stage.stage_batch(capped, sac, data, 2) == (3, 2)
    split = free.task_split()
    split = type(split)(jax.tree.map(lambda x: x[:2], split.tasks), np.arange(1),
                        np.arange(1, 2), split.seed)
    tasks = jax.tree.map(jnp.asarray, split.tasks)
    actors = jax.vmap(lambda k: Actor(sac.hidden, 2).init(k, jnp.zeros(2)))(
        jax.random.split(jax.random.key(0), 2 * 4))
    checkpoints = jax.tree.map(lambda x: x.reshape((2, 4) + x.shape[1:]), actors)
    (scores, r_random), (free_scores, free_random) = (stage.checkpoint_and_random_returns(
        e, tasks, checkpoints, sac, jax.random.key(1), jax.random.key(2))
        for e in (capped, free))
    np.testing.assert_allclose(scores, free_scores, rtol=1e-6)
    np.testing.assert_allclose(r_random, free_random, rtol=1e-6)
    final = jax.tree.map(lambda x: np.asarray(x[:, -1]), checkpoints)
    policies = DatasetPolicies(final, final, {"sac_seconds": 0.0})
    grouped, whole = (stage.rollout_datasets(e, split, sac, data, policies)
                      for e in (capped, free))
    for kind in ("medium", "expert", "mixed"):
        # Batched matmuls of other sizes round differently: float32 error only.
        np.testing.assert_allclose(grouped[kind].observations, whole[kind].observations,
                                   rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(grouped[kind].rewards, whole[kind].rewards, rtol=1e-5,
                                   atol=1e-6)


def test_scoring_and_datasets_share_one_compiled_rollout():
    """At the stage's batch (`stage_batch`) the checkpoint and random-policy scores and the
    dataset rollouts run one program, with the numbers of each part run alone."""
    from metadt_jax.collect import build_datasets as stage
    env = envs.make("point_robot")
    cfg = resolve("point_robot", "smoke")
    sac = dataclasses.replace(cfg.sac, score_episodes=2, random_episodes=3)
    data = dataclasses.replace(cfg.data, episodes_per_task=5)
    split = env.task_split()
    tasks = jax.tree.map(jnp.asarray, split.tasks)
    n_tasks, n_ckpt = 50, sac.total_steps // sac.save_every
    actors = jax.vmap(lambda k: Actor(sac.hidden, 2).init(k, jnp.zeros(2)))(
        jax.random.split(jax.random.key(0), n_tasks * n_ckpt))
    checkpoints = jax.tree.map(lambda x: x.reshape((n_tasks, n_ckpt) + x.shape[1:]), actors)
    scores, r_random = stage.checkpoint_and_random_returns(
        env, tasks, checkpoints, sac, jax.random.key(1), jax.random.key(2),
        batch=stage.stage_batch(env, sac, data, n_tasks))
    final = jax.tree.map(lambda x: np.asarray(x[:, -1]), checkpoints)
    datasets = stage.rollout_datasets(env, split, sac, data, DatasetPolicies(final, final, {
        "sac_seconds": 0.0}))
    assert stage._episode_program(env, sac, "stochastic")._cache_size() == 1
    assert scores.shape == (n_tasks, n_ckpt) and r_random.shape == (n_tasks,)
    assert datasets["expert"].rewards.shape == (n_tasks, 5, env.episode_len)
    # Checkpoint 3 of task 7 and task 7's random policy, each rolled out alone from its keys.
    task = jax.tree.map(lambda x: x[7], tasks)
    key = jax.random.split(jax.random.split(jax.random.key(1), n_tasks)[7], n_ckpt)[3]
    alone = rollout_episodes(env, make_policy(env, sac), jax.tree.map(
        lambda x: x[7, 3], checkpoints), task, key, 2)
    np.testing.assert_allclose(scores[7, 3], alone.rewards.sum(-1).mean(), rtol=1e-5)
    key = jax.random.split(jax.random.key(2), n_tasks)[7]
    alone = rollout_episodes(env, random_policy(env), None, task, key, 3)
    np.testing.assert_allclose(r_random[7], alone.rewards.sum(-1).mean(), rtol=1e-5)
    np.testing.assert_allclose(scores, stage.score_checkpoints(env, tasks, checkpoints, sac,
                                                               jax.random.key(1)), rtol=1e-6)
