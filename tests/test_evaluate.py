import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from metadt_jax.configs import EvalConfig, MetaDTConfig, WorldModelConfig
from metadt_jax.data.sampling import all_contexts
from metadt_jax.algos.common import few_shot_score
from metadt_jax.algos.meta_dt.evaluate import PolicyParams, make_evaluator
from metadt_jax.algos.meta_dt.inputs import dummy_inputs, prompt_segment
from metadt_jax.algos.meta_dt.train_transformer import DTData, main_segment, make_transformer
from metadt_jax.algos.meta_dt.train_world_model import make_world_model

WM = WorldModelConfig(gru_hidden=8, decoder_hidden=8)
DT = MetaDTConfig(seq_len=4, prompt_len=2, n_layers=1, d_model=16, mlp_dim=16, dropout=0.0)
EV = EvalConfig(zero_shot_episodes=2, few_shot_episodes=3)


@pytest.fixture(scope="module")
def setup():
    env = envs.make("point_robot")
    wm = make_world_model(WM, env.obs_dim)
    wm_params = wm.init(jax.random.key(0), *_wm_dummy(env))
    dt = make_transformer(DT, env.act_dim, env.episode_len)
    main, prompt = dummy_inputs(DT, env.obs_dim, env.act_dim, WM.latent_dim)
    dt_params = dt.init(jax.random.key(1), main, prompt)
    params = PolicyParams(dt_params, wm_params, jnp.zeros(2), jnp.ones(2), jnp.asarray(-5.0),
                          jnp.linspace(-2.0, 0.0, DT.histogram_bins + 1))
    return env, wm, dt, params, make_evaluator(env, WM, DT, EV, dt, wm)


def _wm_dummy(env):
    from metadt_jax.data.sampling import Context
    h = WM.context_horizon
    ctx = Context(jnp.zeros((h, 2)), jnp.zeros((h, 2)), jnp.zeros(h), jnp.zeros((h, 2)))
    return ctx, jnp.zeros(2), jnp.zeros(2), jnp.zeros(2)


def test_eval_context_equals_training_context(setup):
    """z used at test time at each step == z the training code computes from the same
    finished episode (same zero padding at the start)."""
    env, wm, _, params, ev = setup
    task = {"goal": jnp.array([0.5, 0.5])}
    ep = jax.jit(ev.run_episode)(params, task, jax.random.key(2), ev.empty_bank(1))
    ctx = all_contexts(ep.observations, ep.actions, ep.rewards, ep.next_observations,
                       WM.context_horizon)
    z_train = wm.apply(params.world_model, ctx, method=wm.encode)
    np.testing.assert_allclose(ep.z, z_train, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ep.rewards, -jnp.linalg.norm(ep.next_observations - 0.5, axis=-1),
                               rtol=1e-5)


def test_zero_and_few_shot_shapes(setup):
    env, _, _, params, ev = setup
    tasks = env.sample_tasks(jax.random.key(3), 3)
    zs = jax.jit(ev.zero_shot)(params, tasks, jax.random.key(4)).returns
    fs = jax.jit(ev.few_shot)(params, tasks, jax.random.key(4)).returns
    assert zs.shape == (3, 2) and fs.shape == (3, 3)
    np.testing.assert_allclose(few_shot_score(fs), fs[:, 1:].mean(1))


def test_first_few_shot_episode_has_no_prompt(setup):
    """Episode 0 of few-shot runs with an empty D_demo: its return is that of `run_episode`
    with an empty bank under the same key (whatever the bank's size), while a bank holding
    one trajectory (a prompt) changes the episode."""
    env, _, _, params, ev = setup
    n = EV.few_shot_episodes
    tasks = env.sample_tasks(jax.random.key(6), 2)
    key = jax.random.key(5)
    returns = jax.jit(ev.few_shot)(params, tasks, key).returns         # [2, n]
    for i, task_key in enumerate(jax.random.split(key, 2)):            # few_shot's key split
        task = jax.tree.map(lambda x: x[i], tasks)
        first_key = jax.random.split(task_key, n)[0]
        for bank in (ev.empty_bank(n), ev.empty_bank(1)):
            episode = ev.run_episode(params, task, first_key, bank)
            assert float(episode.rewards.sum()) == pytest.approx(float(returns[i, 0]), rel=1e-5)
    prompted = ev.run_episode(params, task, first_key, ev.demo_bank(
        params, episode.observations[None], episode.actions[None], episode.rewards[None]))
    assert np.abs(np.asarray(prompted.actions - episode.actions)).max() > 1e-4


def test_eval_window_matches_training_window(setup):
    """The action taken at step t of an episode is the transformer's output on the window that
    training's `main_segment` cuts at t from the finished episode (same padding, timesteps,
    normalisation and z), with the return slot as the evaluation sets it: (G* - sum_{i<t}
    r_i) / rtg_scale (Alg. 4 line 8)."""
    env, _, dt, params, ev = setup
    task = {"goal": jnp.array([0.3, -0.6])}
    episode = jax.jit(ev.run_episode)(params, task, jax.random.key(7), ev.empty_bank(1))
    achieved = jnp.concatenate([jnp.zeros(1), jnp.cumsum(episode.rewards)[:-1]])
    lift = lambda x: x[None, None]                                     # [1, 1, T, ...]
    data = DTData(obs=lift((episode.observations - params.obs_mean) / params.obs_std),
                  actions=lift(episode.actions / env.action_high),
                  rtg=lift((params.target_return - achieved) / env.rtg_scale),
                  z=lift(episode.z), demo_ids=None, demo_sums=None)
    empty = ev.empty_bank(1)
    no_prompt = prompt_segment(empty.rtg[0], empty.obs[0], empty.actions[0], 0, DT.prompt_len)
    for t in (0, 2, DT.seq_len, env.episode_len - 1):    # padded, padded, full, last windows
        segment = main_segment(data, 0, 0, t, DT.seq_len)
        action = dt.apply(params.transformer, segment, no_prompt, 0.0)[-1] * env.action_high
        np.testing.assert_allclose(action, episode.actions[t], rtol=1e-4, atol=1e-6)


def test_few_shot_prompts_come_from_the_best_finished_episodes(setup):
    """With eval.prompt_top_episodes = 1 every prompt is a window of the highest-return
    finished episode: the episode run with a bank of a worse and the best trajectory is the
    one run with the best alone. With 0 (every finished episode) the worse one is drawn too
    and the episode changes."""
    env, wm, dt, params, _ = setup
    task = {"goal": jnp.array([0.4, -0.2])}
    best = make_evaluator(env, WM, DT, EvalConfig(prompt_top_episodes=1), dt, wm)
    every = make_evaluator(env, WM, DT, EvalConfig(prompt_top_episodes=0), dt, wm)
    good = jax.jit(best.run_episode)(params, task, jax.random.key(8), best.empty_bank(1))
    worse = good._replace(observations=good.observations + 0.3, rewards=good.rewards - 1.0)

    def bank(ev, episodes):
        fields = ("observations", "actions", "rewards")
        return ev.demo_bank(params, *[jnp.stack([getattr(e, f) for e in episodes])
                                      for f in fields])

    both = bank(best, [worse, good])
    assert both.returns.tolist() == pytest.approx([float(worse.rewards.sum()),
                                                   float(good.rewards.sum())])
    key = jax.random.key(9)
    alone = best.run_episode(params, task, key, bank(best, [good]))
    np.testing.assert_array_equal(best.run_episode(params, task, key, both).actions,
                                  alone.actions)
    mixed = every.run_episode(params, task, key, bank(every, [worse, good]))
    assert np.abs(np.asarray(mixed.actions - alone.actions)).max() > 1e-4


def test_prompt_drawn_at_every_step_or_held_for_the_episode(setup):
    """eval.prompt_draw: per step (Alg. 4 line 7) each step draws its bank entry and window
    anew; per episode (the original's protocol) every step holds the draw per step makes at
    step 0 under the same key, so step 0 acts the same. An empty bank gives no prompt."""
    env, wm, dt, params, ev = setup
    uniform = dataclasses.replace(DT, prompt_selection="random")   # windows drawn uniformly
    evaluators = {draw: make_evaluator(env, WM, uniform, EvalConfig(prompt_top_episodes=0,
                                                                    prompt_draw=draw), dt, wm)
                  for draw in ("per_step", "per_episode")}
    task = {"goal": jnp.array([-0.5, 0.1])}
    episodes = [ev.run_episode(params, task, jax.random.key(i), ev.empty_bank(1))
                for i in (10, 11)]
    assert (np.asarray(episodes[0].prompt_ids) == -1).all()
    assert (np.asarray(episodes[0].prompt_starts) == -1).all()
    bank = ev.demo_bank(params, *[jnp.stack([getattr(e, f) for e in episodes])
                                  for f in ("observations", "actions", "rewards")])
    key = jax.random.key(12)
    got = {draw: jax.jit(e.run_episode)(params, task, key, bank)
           for draw, e in evaluators.items()}
    ids, starts = np.asarray(got["per_step"].prompt_ids), np.asarray(got["per_step"].prompt_starts)
    assert set(ids) == {0, 1} and len(set(starts)) > 5
    assert starts.min() >= 0 and starts.max() <= env.episode_len - DT.prompt_len
    np.testing.assert_array_equal(got["per_episode"].prompt_ids, np.full_like(ids, ids[0]))
    np.testing.assert_array_equal(got["per_episode"].prompt_starts,
                                  np.full_like(starts, starts[0]))
    np.testing.assert_allclose(got["per_episode"].actions[0], got["per_step"].actions[0],
                               rtol=1e-6)


def test_few_shot_window_scores_over_the_window_or_to_the_episode_end(setup):
    """eval.prompt_error_span: a finished episode joins D_demo with its windows scored by the
    world-model error of their k steps (Eq. 4) or from their start to the episode's end (the
    original's evaluation), whose argmax is then the first window."""
    from metadt_jax.algos.meta_dt.prompt import (error_sums_to_episode_end, trajectory_errors,
                                                 window_error_sums)
    env, wm, dt, params, ev = setup
    task = {"goal": jnp.array([0.4, -0.2])}
    ep = jax.jit(ev.run_episode)(params, task, jax.random.key(20), ev.empty_bank(1))
    errors = trajectory_errors(wm, params.world_model, WM, ep.observations, ep.actions,
                               ep.rewards, ep.next_observations)
    to_end = make_evaluator(env, WM, DT,
                            dataclasses.replace(EV, prompt_error_span="to_episode_end"), dt, wm)
    for evaluator, by_hand in ((ev, window_error_sums(errors, DT.prompt_len)),
                               (to_end, error_sums_to_episode_end(errors, DT.prompt_len))):
        bank = evaluator.add_to_bank(params, evaluator.empty_bank(2), ep)
        assert int(bank.count) == 1
        np.testing.assert_allclose(bank.window_sums[0], by_hand, rtol=1e-5)
        np.testing.assert_allclose(bank.window_sums[1], 0.0)
    assert int(window_error_sums(errors, DT.prompt_len).argmax()) != 0
    bank = to_end.add_to_bank(params, to_end.empty_bank(1), ep)
    starts = jax.jit(to_end.run_episode)(params, task, jax.random.key(21), bank).prompt_starts
    assert (np.asarray(starts) == 0).all()


def test_target_return_at_nearest_training_task_by_hand(setup):
    """G* per step: the best return of the training task whose mean z is nearest the mean
    of the agent's z_1..z_t; z_0 alone at t = 0; one G* without task latents."""
    from metadt_jax.algos.meta_dt.evaluate import target_return_at
    _, _, _, params, _ = setup
    assert float(target_return_at(params, jnp.zeros((4, 2)), 3)) == -5.0
    lookup = params._replace(task_latents=jnp.array([[0.0, 0.0], [1.0, 1.0], [3.0, 3.0]]),
                             task_best_returns=jnp.array([-10.0, -20.0, -30.0]))
    z = jnp.array([[2.9, 3.1], [0.9, 1.2], [2.0, 1.6], [9.0, 9.0]])
    assert float(target_return_at(lookup, z, 0)) == -30.0    # z_0 = (2.9, 3.1): task 2
    assert float(target_return_at(lookup, z, 1)) == -20.0    # (0.9, 1.2): task 1
    assert float(target_return_at(lookup, z, 2)) == -20.0    # mean (1.45, 1.4): task 1
    assert float(target_return_at(lookup, z, 3)) == -30.0    # mean (3.97, 3.93): task 2
    # Raised to the training tasks' mean best (params.target_return, -5 here; -25 below).
    assert float(target_return_at(lookup, z, 3, at_least_mean=True)) == -5.0
    floor = lookup._replace(target_return=jnp.float32(-25.0))
    assert float(target_return_at(floor, z, 1, at_least_mean=True)) == -20.0  # task 1 above
    assert float(target_return_at(floor, z, 3, at_least_mean=True)) == -25.0  # task 2 below


def test_one_training_task_latent_gives_its_return_as_g_star(setup):
    """With a single training task the per-step rule is that task's best return as one G*:
    the same episode to the bit as target_return set to it."""
    env, _, _, params, ev = setup
    task = {"goal": jnp.array([0.3, -0.6])}
    lookup = params._replace(task_latents=jnp.ones((1, WM.latent_dim)),
                             task_best_returns=jnp.array([-7.5]))
    fixed = params._replace(target_return=jnp.asarray(-7.5))
    run = jax.jit(ev.run_episode)
    a = run(lookup, task, jax.random.key(5), ev.empty_bank(1))
    b = run(fixed, task, jax.random.key(5), ev.empty_bank(1))
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.target_returns, np.full(a.rewards.shape, -7.5))
    c = run(params, task, jax.random.key(5), ev.empty_bank(1))   # G* = -5: another episode
    assert not np.array_equal(np.asarray(a.actions), np.asarray(c.actions))
