"""CORRO: InfoNCE and its negatives, the generative model, TD3+BC's target and actor loss by
hand, a few training steps of every stage, and the CLI end to end on the smoke preset."""
import dataclasses
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from metadt_jax.algos.td import corro
from metadt_jax.algos.td.stages import TD_STAGES
from metadt_jax.algos.td.td_agent import (TDBatch, critic_loss, make_td3bc, masked_mean,
                                          smoothed_target_action, split_features, td3bc_actor_loss,
                                          td3bc_target, transition_stats)
from metadt_jax.configs import ALGORITHMS, resolve
from metadt_jax.core.errors import ConfigError
from synthetic_data import write_synthetic_datasets
from td_data import tiny_td_data

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULT_KEYS = {"env", "mode", "dataset", "algo", "preset", "seed", "seeds", "config",
               "test_return_mean", "test_return_se", "test_return_per_seed",
               "test_return_per_task", "test_episode_returns", "train_return_mean",
               "train_return_per_seed", "test_task_ids", "train_task_ids_evaluated",
               "target_return", "sac_unlearned_task_ids", "dataset_return_mean",
               "meta_dt_loss_curve", "test_return_curve", "stage_seconds", "device", "devices",
               "host", "test_tasks"}


def test_info_nce_by_hand():
    q = np.array([[1.0, 0.0], [0.6, 0.8]])
    k = np.array([[0.8, 0.6], [0.6, 0.8]])
    neg = np.array([[[0.0, 1.0], [-1.0, 0.0], [1.0, 0.0]],
                    [[1.0, 0.0], [0.0, -1.0], [0.6, 0.8]]])
    tau = 0.5
    expected = []
    for b in range(2):
        pos = np.exp(q[b] @ k[b] / tau)
        negs = sum(np.exp(q[b] @ n / tau) for n in neg[b])
        expected.append(-np.log(pos / (pos + negs)))
    got = corro.info_nce(jnp.asarray(q), jnp.asarray(k), jnp.asarray(neg), tau)
    np.testing.assert_allclose(float(got), np.mean(expected), rtol=1e-6)
    # A perfect separation drives it to 0, a positive no closer than the negatives to log(K+1).
    far = jnp.asarray(-q)[:, None, :].repeat(3, 1)
    assert float(corro.info_nce(jnp.asarray(q), jnp.asarray(q), far, 0.01)) < 1e-6
    same = jnp.asarray(q)[:, None, :].repeat(3, 1)
    np.testing.assert_allclose(float(corro.info_nce(jnp.asarray(q), jnp.asarray(q), same, 0.1)),
                               np.log(4), rtol=1e-6)


def test_negatives_share_the_anchors_state_and_action():
    obs_dim, act_dim, n = 2, 2, 5
    anchor = jax.random.normal(jax.random.key(0), (3, 2 * obs_dim + act_dim + 1))
    neg = corro.randomised_negatives(jax.random.key(1), anchor, n, obs_dim, act_dim, 1.0, 0.0)
    assert neg.shape == (3, n, anchor.shape[1])
    s, a, r, s2 = split_features(neg, obs_dim, act_dim)
    s0, a0, r0, s20 = split_features(anchor, obs_dim, act_dim)
    np.testing.assert_array_equal(s, jnp.broadcast_to(s0[:, None], s.shape))
    np.testing.assert_array_equal(a, jnp.broadcast_to(a0[:, None], a.shape))
    np.testing.assert_array_equal(s2, jnp.broadcast_to(s20[:, None], s2.shape))  # state_std 0
    assert float(jnp.abs(r - r0[:, None]).min()) > 0       # rewards randomised
    model = corro.CVAE(obs_dim, act_dim, 3, 8, 1)
    params = model.init(jax.random.key(2), anchor, jax.random.key(3))
    neg = corro.model_negatives(model, params, jax.random.key(4), anchor, n, obs_dim, act_dim)
    s, a, r, s2 = split_features(neg, obs_dim, act_dim)
    np.testing.assert_array_equal(s, jnp.broadcast_to(s0[:, None], s.shape))
    np.testing.assert_array_equal(a, jnp.broadcast_to(a0[:, None], a.shape))
    assert float(jnp.std(r, 1).min()) > 0                   # (r, s') vary with u ~ N(0, I)


def test_cvae_loss_by_hand():
    s2_pred, r_pred = jnp.array([[1.0, 2.0]]), jnp.array([0.5])
    s2, r = jnp.array([[0.0, 0.0]]), jnp.array([0.0])
    mean, log_var = jnp.array([[1.0, 0.0]]), jnp.array([[0.0, jnp.log(2.0)]])
    kl = 0.5 * (1.0 + 0.0) + 0.5 * (2.0 - 1.0 - np.log(2.0))   # per dim: (m^2 + v - 1 - log v)/2
    expected = 2.5 + 0.25 + 0.2 * kl
    np.testing.assert_allclose(float(corro.cvae_loss(s2_pred, r_pred, mean, log_var, s2, r, 0.2)),
                               expected, rtol=1e-6)


def test_td3bc_target_and_actor_loss_by_hand():
    cfg = resolve("point_robot", "smoke", algo="corro").td
    # y = r + gamma * (1 - d) * min(Q1', Q2')
    y = td3bc_target(jnp.array([1.0, -2.0]), jnp.array([0.5, -1.0]), jnp.array([0.1, 0.2]),
                     jnp.array([1.0, 0.0]), 0.9)
    np.testing.assert_allclose(y, [0.1 + 0.9 * 0.5, 0.2], rtol=1e-6)
    np.testing.assert_allclose(float(critic_loss(jnp.array([1.0, 0.0]), jnp.array([0.0, 0.0]),
                                                 jnp.array([0.0, 1.0]))), (1 + 1) / 2 + 1 / 2)
    # Target smoothing: noise scaled by policy_noise, clipped to +-noise_clip, action to [-1, 1].
    a = smoothed_target_action(jnp.array([0.9, 0.0, -0.2]), jnp.array([1.0, 10.0, -1.0]), cfg)
    np.testing.assert_allclose(a, [1.0, cfg.noise_clip, -0.2 - cfg.policy_noise], rtol=1e-6)
    # -lambda mean Q + mean (pi - a)^2 with lambda = alpha / mean |Q|.
    q, pi, act = jnp.array([-2.0, -4.0]), jnp.array([[0.5], [0.0]]), jnp.array([[0.0], [1.0]])
    lam = 2.5 / 3.0
    np.testing.assert_allclose(float(td3bc_actor_loss(q, pi, act, 2.5)),
                               -lam * -3.0 + (0.25 + 1.0) / 2, rtol=1e-6)
    # lambda is not differentiated: d loss / d Q = -lambda / B.
    g = jax.grad(lambda qq: td3bc_actor_loss(qq, pi, act, 2.5))(q)
    np.testing.assert_allclose(g, [-lam / 2, -lam / 2], rtol=1e-6)


def test_td3bc_steps_move_the_targets_slowly():
    cfg = resolve("point_robot", "smoke", algo="corro").td
    agent = make_td3bc(cfg, 2, 2, 3)
    state = agent.init(jax.random.key(0))
    r = np.random.default_rng(0)
    batch = TDBatch(*(jnp.asarray(r.normal(size=s), jnp.float32) for s in
                      ((cfg.policy_freq, 8, 5), (cfg.policy_freq, 8, 2), (cfg.policy_freq, 8),
                       (cfg.policy_freq, 8, 5))), jnp.ones((cfg.policy_freq, 8)))
    new, (c_loss, a_loss) = jax.jit(agent.iteration)(state, batch, jax.random.key(1))
    assert np.isfinite(float(c_loss)) and np.isfinite(float(a_loss))
    leaves = lambda t: np.concatenate([np.ravel(x) for x in jax.tree.leaves(t)])
    d_online = np.abs(leaves(new.actor) - leaves(state.actor)).max()
    d_target = np.abs(leaves(new.actor_target) - leaves(state.actor_target)).max()
    assert d_online > 0 and 0 < d_target <= cfg.tau * d_online + 1e-7


def test_masked_mean_of_an_empty_context_is_zero():
    e = jnp.array([[1.0, 2.0], [3.0, 4.0], [9.0, 9.0]])
    np.testing.assert_allclose(masked_mean(e, jnp.array([True, True, False])), [2.0, 3.0])
    np.testing.assert_allclose(masked_mean(e, jnp.zeros(3, bool)), [0.0, 0.0])


def _tiny_data():
    return tiny_td_data(n_tasks=3)


def test_every_stage_trains():
    """The generative model, the encoder, and TD3+BC on the frozen encodings: finite losses,
    parameters that move."""
    cfg = resolve("point_robot", "smoke", algo="corro")
    c, data = cfg.corro, _tiny_data()
    stats = transition_stats({k: np.asarray(v) for k, v in data.items()}, 0.1)
    leaves = lambda t: np.concatenate([np.ravel(x) for x in jax.tree.leaves(t)])

    model, m_init, m_run = corro.make_corro_model_train(c, 2, 2)
    m0 = m_init(jax.random.key(0))
    m1, metrics = jax.jit(m_run, static_argnums=3)(m0, data, stats, 3)
    assert np.isfinite(float(metrics["model_loss"]))
    assert np.abs(leaves(m1.params) - leaves(m0.params)).max() > 0

    # Randomised negatives here; the CLI test trains on the model's (the default).
    encoder, e_init, e_run = corro.make_corro_encoder_train(
        dataclasses.replace(c, negative_source="noise"), 2, 2)
    e0 = e_init(jax.random.key(1))
    e1, metrics = jax.jit(e_run, static_argnums=4)(e0, data, stats, None, 3)
    assert np.isfinite(float(metrics["infonce"]))
    assert np.abs(leaves(e1.params) - leaves(e0.params)).max() > 0
    encodings = corro.encode_dataset(encoder, e1.params, data, stats)
    assert encodings.shape == (3, 2, 5, c.latent_dim)
    np.testing.assert_allclose(np.linalg.norm(encodings, axis=-1), 1.0, rtol=1e-5)  # L2 output

    agent, t_init, t_run = corro.make_corro_td_train(cfg.td, c, 2, 2)
    t0 = t_init(jax.random.key(2))
    n = 2 * cfg.td.policy_freq
    t1, metrics = jax.jit(t_run, static_argnums=4)(t0, data, stats, encodings, n)
    assert all(np.isfinite(float(v)) for v in metrics.values())
    assert np.abs(leaves(t1.td.critic) - leaves(t0.td.critic)).max() > 0
    assert np.abs(leaves(t1.td.actor) - leaves(t0.td.actor)).max() > 0


def test_config_stages_and_errors():
    cfg = resolve("point_robot", "smoke", algo="corro", overrides={"td": {"steps": 80}})
    assert cfg.td.steps == 80 and "corro" in cfg.to_dict() and "csro" not in cfg.to_dict()
    assert [name for name, _ in cfg.own_stages] == ["td", "corro"] and not hasattr(cfg, "csro")
    assert "td" not in resolve("point_robot", "smoke").to_dict()   # DT family unchanged
    with pytest.raises(ConfigError, match="unknown corro field"):
        resolve("point_robot", "smoke", algo="corro", overrides={"corro": {"stepz": 1}})
    with pytest.raises(ConfigError, match="negative_source must be one of noise, model"):
        resolve("point_robot", "smoke", algo="corro",
                overrides={"corro": {"negative_source": "gt"}})
    with pytest.raises(ConfigError, match="td.batch_size must be a multiple of td.meta_batch"):
        resolve("point_robot", "smoke", algo="corro", overrides={"td": {"batch_size": 30}})
    with pytest.raises(ConfigError, match="eval.eval_every"):
        resolve("point_robot", "smoke", algo="corro", overrides={"eval": {"eval_every": 30}})
    with pytest.raises(ConfigError, match="corro.lr must be a finite number; got 'x'"):
        resolve("point_robot", "smoke", algo="corro", overrides={"corro": {"lr": "x"}})
    # Every TD algorithm --algo accepts has the builder of its stages.
    td_algos = [a for a in ALGORITHMS.names() if ALGORITHMS.get(a).family == "td"]
    assert sorted(TD_STAGES.names()) == td_algos == ["corro", "csro"]


def test_cli_end_to_end_smoke(tmp_path):
    """The CLI on data made here (the data stage's own path is test_cli's): CORRO's three
    stages train, log and evaluate, and the report places it beside the paper's figure."""
    out, cache = tmp_path / "out", tmp_path / "cache"
    write_synthetic_datasets(resolve("point_robot", "smoke"), envs.make("point_robot"),
                             str(cache))
    proc = subprocess.run([sys.executable, "-m", "experiments.run", "--env", "point_robot",
                           "--algo", "corro", "--preset", "smoke", "--num-seeds", "2",
                           "--out", str(out), "--cache", str(cache)],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.load(open(out / "results.json"))
    assert set(results) == RESULT_KEYS
    assert results["algo"] == "corro" and results["seeds"] == [0, 1]
    assert np.asarray(results["test_episode_returns"]).shape == (2, 5, 2)
    assert -20 * 3 < results["test_return_mean"] < 0
    assert np.asarray(results["meta_dt_loss_curve"]).shape == (2, 2)      # [n_logs, seeds]
    assert {"corro_model", "corro_encoder", "td_corro", "evaluation"} <= set(
        results["stage_seconds"])
    for stage in ("corro_model", "corro_encoder", "td_corro"):
        assert "[%s]" % stage in proc.stderr
        assert os.path.exists(out / "logs" / f"{stage}.csv")
    # The report tabulates it beside the paper's CORRO figure.
    rep = subprocess.run([sys.executable, "-m", "experiments.report", str(tmp_path)], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert rep.returncode == 0, rep.stderr
    report = open(tmp_path / "report.md").read()
    assert "corro" in report and "(-16.30 ± 1.30)" in report
