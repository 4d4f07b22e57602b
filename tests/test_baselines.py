"""The DT-family baselines and ablations: one backbone, variants only where the paper says."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from metadt_jax.configs import ALGORITHMS, EvalConfig, WorldModelConfig, resolve
from metadt_jax.data.sampling import future_reward_histograms, past_reward_histogram
from metadt_jax.algos.meta_dt.evaluate import PolicyParams, make_evaluator, needs_expert_demos
from metadt_jax.algos.meta_dt.prompt import select_prompt_start
from metadt_jax.algos.meta_dt.inputs import dummy_inputs, return_shape
from metadt_jax.algos.meta_dt.train_transformer import DTData, make_meta_dt_train, make_transformer


def test_reward_histograms_by_hand():
    rewards = jnp.array([0.0, 1.0, 1.0, 2.0])
    edges = jnp.array([0.0, 1.0, 2.0, 3.0])          # bins [0,1) [1,2) [2,3)
    np.testing.assert_allclose(future_reward_histograms(rewards, edges),
                               [[0.25, 0.5, 0.25], [0, 2 / 3, 1 / 3], [0, 0.5, 0.5], [0, 0, 1]],
                               rtol=1e-6)
    np.testing.assert_allclose(past_reward_histogram(rewards, 2, edges), [0.5, 0.5, 0.0])
    np.testing.assert_allclose(past_reward_histogram(rewards, 0, edges), [0.0, 0.0, 0.0])
    # Out-of-range rewards land in the end bins.
    np.testing.assert_allclose(future_reward_histograms(jnp.array([-5.0, 9.0]), edges)[0],
                               [0.5, 0.0, 0.5])


def _tiny(algo):
    cfg = resolve("point_robot", "smoke", algo=algo)
    return cfg.meta_dt


def _data(cfg, n_tasks=3, n_episodes=4, T=20, latent=16):
    r = np.random.default_rng(0)
    rtg_shape = (n_tasks, n_episodes, T) + return_shape(cfg)
    rtg = r.uniform(size=rtg_shape)
    return DTData(jnp.asarray(r.normal(size=(n_tasks, n_episodes, T, 2)), jnp.float32),
                  jnp.asarray(r.uniform(-1, 1, (n_tasks, n_episodes, T, 2)), jnp.float32),
                  jnp.asarray(rtg, jnp.float32),
                  jnp.asarray(r.normal(size=(n_tasks, n_episodes, T, latent)), jnp.float32),
                  jnp.tile(jnp.arange(2), (n_tasks, 1)),
                  jnp.asarray(r.uniform(size=(n_tasks, 2, T - cfg.prompt_len + 1)),
                              jnp.float32))


@pytest.mark.parametrize("algo", [a for a in ALGORITHMS.names()
                                  if ALGORITHMS.get(a).family == "meta_dt"])
def test_every_variant_builds_and_trains(algo):
    cfg = _tiny(algo)
    model, init, run = make_meta_dt_train(cfg, 2, 2, 16, 20)
    state = init(jax.random.key(0))
    state, loss = jax.jit(run, static_argnums=2)(state, _data(cfg), 3)
    assert np.isfinite(float(loss)) and int(state.step) == 3
    names = set(state.params["params"])
    # Where the variants differ, and only there (paper Sec. 5.3 and App. C).
    assert ("embed_z" in names) == (algo in ("meta_dt", "wo_com", "wo_prompt"))
    assert any(n.startswith("prompt_") for n in names) == (
        algo in ("meta_dt", "wo_com", "wo_context", "prompt_dt"))
    rtg_in = state.params["params"]["embed_rtg"]["kernel"].shape[0]
    assert rtg_in == (30 if algo == "generalized_dt" else 1)
    assert needs_expert_demos(cfg) == (algo in ("prompt_dt", "generalized_dt"))
    blocks = sorted(n for n in names if n.startswith("block_"))
    assert blocks == ["block_0"]       # the same backbone everywhere


def test_wo_com_picks_windows_other_than_the_argmax():
    sums = jnp.array([0.1, 0.2, 5.0, 0.3, 0.1])
    keys = jax.random.split(jax.random.key(0), 20)
    argmax = {int(select_prompt_start(sums, k, "argmax", 0)) for k in keys}
    random = {int(select_prompt_start(sums, k, "random", 0)) for k in keys}
    assert argmax == {2} and len(random) > 1 and random - {2}
    assert _tiny("wo_com").prompt_selection == "random"
    assert _tiny("meta_dt").prompt_selection == "argmax"


@pytest.fixture(scope="module")
def evaluators():
    env = envs.make("point_robot")
    wm_cfg = WorldModelConfig(gru_hidden=8, decoder_hidden=8)
    out = {}
    for algo in ("prompt_dt", "generalized_dt"):
        cfg = _tiny(algo)
        dt = make_transformer(cfg, env.act_dim, env.episode_len)
        main, prompt = dummy_inputs(cfg, env.obs_dim, env.act_dim, wm_cfg.latent_dim)
        params = PolicyParams(dt.init(jax.random.key(1), main, prompt if cfg.use_prompt
                                      else None), None, jnp.zeros(2), jnp.ones(2),
                              jnp.asarray(-5.0), jnp.linspace(-2.0, 0.0, 31))
        ev = make_evaluator(env, wm_cfg, cfg, EvalConfig(zero_shot_episodes=2,
                                                         few_shot_episodes=2), dt, None)
        out[algo] = (env, params, ev)
    return out


@pytest.mark.parametrize("algo", ["prompt_dt", "generalized_dt"])
def test_demo_baselines_use_demos_few_shot_and_never_zero_shot(evaluators, algo):
    env, params, ev = evaluators[algo]
    tasks = env.sample_tasks(jax.random.key(3), 2)
    r = np.random.default_rng(1)
    demos = lambda s: (jnp.asarray(r.normal(size=(2, 3, 20, 2)) * s, jnp.float32),
                       jnp.asarray(r.uniform(-0.1, 0.1, (2, 3, 20, 2)), jnp.float32),
                       jnp.asarray(-r.uniform(0, 2 * s, (2, 3, 20)), jnp.float32))
    a, b = demos(1.0), demos(3.0)
    key = jax.random.key(4)
    few = jax.jit(lambda *args: ev.few_shot(*args).returns)
    zero = jax.jit(lambda *args: ev.zero_shot(*args).returns)
    assert few(params, tasks, key, a).shape == (2, 2)
    assert not np.allclose(few(params, tasks, key, a), few(params, tasks, key, b))
    # Aligned zero-shot: no demonstrations reach the policy.
    np.testing.assert_array_equal(zero(params, tasks, key, a), zero(params, tasks, key, b))
