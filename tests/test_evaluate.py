import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from metadt_jax.config import EvalConfig, MetaDTConfig, WorldModelConfig
from metadt_jax.data.sampling import all_contexts, gather_window, window_indices
from metadt_jax.evaluate import PolicyParams, few_shot_score, make_evaluator
from metadt_jax.train.meta_dt import dummy_inputs, make_transformer
from metadt_jax.train.world_model import make_world_model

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
    zs = jax.jit(ev.zero_shot)(params, tasks, jax.random.key(4))
    fs = jax.jit(ev.few_shot)(params, tasks, jax.random.key(4))
    assert zs.shape == (3, 2) and fs.shape == (3, 3)
    np.testing.assert_allclose(few_shot_score(fs), fs[:, 1:].mean(1))


def test_first_few_shot_episode_has_no_prompt(setup):
    """With an empty D_demo the prompt is masked: episode 0 of few-shot equals a zero-shot
    episode with the same key."""
    env, _, _, params, ev = setup
    task = {"goal": jnp.array([-0.4, 0.2])}
    key = jax.random.key(5)
    bank = ev.empty_bank(3)
    a = ev.run_episode(params, task, key, bank)
    b = ev.run_episode(params, task, key, ev.empty_bank(1))
    np.testing.assert_allclose(a.rewards, b.rewards, rtol=1e-6)


def test_eval_window_matches_training_window():
    w = window_indices(jnp.asarray(2), 4)
    x = jnp.arange(1.0, 21.0)
    np.testing.assert_allclose(gather_window(x, w), [0, 1, 2, 3])
