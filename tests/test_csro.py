"""CSRO: the CLUB bound on a toy Gaussian, the distance-metric loss by hand, training steps (and
no actor-critic gradient into the encoder), the aligned evaluation protocol, and the CLI end to
end on the smoke preset."""
import dataclasses
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np

import envs
from metadt_jax.algos.td import csro
from metadt_jax.algos.td.networks import Actor
from metadt_jax.algos.td.td_agent import TDPolicy, make_td_evaluator, transition_stats
from metadt_jax.configs import resolve
from synthetic_data import write_synthetic_datasets
from td_data import tiny_td_data

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_gaussian_log_likelihood():
    y, m, lv = jnp.array([[1.0, -1.0]]), jnp.array([[0.0, 0.0]]), jnp.array([[0.0, np.log(4.0)]])
    log_2pi = np.log(2 * np.pi)
    expected = -0.5 * (1.0 + log_2pi) - 0.5 * (1.0 / 4.0 + np.log(4.0) + log_2pi)
    np.testing.assert_allclose(csro.gaussian_log_likelihood(y, m, lv), [expected], rtol=1e-6)


def test_club_upper_bounds_the_mutual_information_of_a_toy_gaussian():
    """x, y jointly Gaussian with correlation rho, q the true conditional N(rho x, 1 - rho^2):
    E[CLUB] = rho^2 / (1 - rho^2) >= I(x; y) = -0.5 log(1 - rho^2)."""
    n = 4000
    for rho in (0.3, 0.6, 0.9):
        kx, ke = jax.random.split(jax.random.key(int(rho * 10)))
        x = jax.random.normal(kx, (n, 1))
        y = rho * x + np.sqrt(1 - rho ** 2) * jax.random.normal(ke, (n, 1))
        club = float(csro.club_upper_bound(y, rho * x, jnp.full((n, 1), np.log(1 - rho ** 2))))
        mi = -0.5 * np.log(1 - rho ** 2)
        np.testing.assert_allclose(club, rho ** 2 / (1 - rho ** 2), rtol=0.08)
        assert club >= mi > 0
    # Independent variables: the bound is ~0 (it is exactly 0 in expectation).
    x = jax.random.normal(jax.random.key(1), (n, 1))
    y = jax.random.normal(jax.random.key(2), (n, 1))
    assert abs(float(csro.club_upper_bound(y, 0 * x, jnp.zeros((n, 1))))) < 0.05


def test_club_with_a_constant_q_is_zero():
    """q(y | x) that ignores x: the positive and negative terms are the same."""
    y = jax.random.normal(jax.random.key(0), (50, 3))
    mean, lv = jnp.full((50, 3), 0.3), jnp.full((50, 3), -0.5)
    assert abs(float(csro.club_upper_bound(y, mean, lv))) < 1e-5


def test_distance_metric_loss_by_hand():
    # Two tasks x two contexts, 1-d z: pairs (0,1) same task, (2,3) same, four cross pairs.
    z = jnp.array([[[0.0], [1.0]], [[3.0], [3.0]]])
    eps = 1e-3
    pos = (np.sqrt(1.0 + eps) + np.sqrt(0.0 + eps)) / (2 + eps)
    neg = (1 / (9 + 100 * eps) * 2 + 1 / (4 + 100 * eps) * 2) / (4 + eps)
    np.testing.assert_allclose(float(csro.distance_metric_loss(z, eps)), pos + neg, rtol=1e-6)


def _tiny_data():
    return tiny_td_data(n_tasks=4)


def test_training_steps_and_no_actor_critic_gradient_into_the_encoder():
    cfg = resolve("point_robot", "smoke", algo="csro")
    data = _tiny_data()
    stats = transition_stats({k: np.asarray(v) for k, v in data.items()}, 0.1)
    leaves = lambda t: np.concatenate([np.ravel(x) for x in jax.tree.leaves(t)])
    moved = lambda a, b: np.abs(leaves(a) - leaves(b)).max() > 0
    n = 2 * cfg.td.policy_freq
    for c, encoder_learns in ((cfg.csro, True),
                              (dataclasses.replace(cfg.csro, dml_weight=0.0, club_weight=0.0),
                               False)):
        _, init, run = csro.make_csro_train(cfg.td, c, 2, 2)
        s0 = init(jax.random.key(0))
        s1, metrics = jax.jit(run, static_argnums=3)(s0, data, stats, n)
        assert set(metrics) == {"critic_loss", "actor_loss", "dml", "club", "club_nll"}
        assert all(np.isfinite(float(v)) for v in metrics.values())
        assert moved(s1.td.critic, s0.td.critic) and moved(s1.td.actor, s0.td.actor)
        assert moved(s1.club, s0.club)
        # Without its own losses the encoder stays put: z reaches the actor-critic detached.
        assert moved(s1.encoder, s0.encoder) == encoder_learns


def test_aligned_evaluation_protocol():
    """Few-shot episode 1 is the non-prior exploration (uniform actions); later episodes act
    on z from every earlier transition; zero-shot episodes infer z from their own steps."""
    env = envs.make("point_robot")
    cfg = resolve("point_robot", "smoke", algo="csro")
    ev_cfg = dataclasses.replace(cfg.eval, few_shot_episodes=3, zero_shot_episodes=2)
    encoder = csro.make_encoder(cfg.csro)
    actor = Actor(cfg.td.hidden, cfg.td.layers, env.act_dim)
    policy = TDPolicy(actor.init(jax.random.key(0), jnp.zeros(2 + cfg.csro.latent_dim)),
                      encoder.init(jax.random.key(1), jnp.zeros(7)),
                      transition_stats(_tiny_data(), env.action_high))
    ev = make_td_evaluator(env, ev_cfg, cfg.td, actor, csro.encode_fn(cfg.csro), "uniform")
    tasks = {"goal": jnp.array([[0.5, 0.5], [-0.5, 0.2]])}
    key = jax.random.key(3)
    few = jax.jit(ev.few_shot)(policy, tasks, key).returns
    assert few.shape == (2, 3)
    # Episode 1 = uniform-random actions with the key the protocol gives it.
    k0 = jax.random.split(jax.random.split(key, 2)[0], 3)[0]
    ep = ev.run_episode(policy, jax.tree.map(lambda x: x[0], tasks), k0, jnp.zeros(()),
                        "uniform").transitions
    np.testing.assert_allclose(few[0, 0], ep.rewards.sum(), rtol=1e-6)
    assert float(jnp.abs(ep.actions).max()) <= env.action_high
    # Episode 2 acts on z of episode 1's transitions.
    x = jnp.concatenate([(ep.observations - policy.stats.obs_mean) / policy.stats.obs_std,
                         ep.actions / env.action_high,
                         ((ep.rewards - policy.stats.rew_mean) / policy.stats.rew_std)[:, None],
                         (ep.next_observations - policy.stats.obs_mean) / policy.stats.obs_std],
                        -1)
    z = encoder.apply(policy.encoder, x).mean(0)
    k1 = jax.random.split(jax.random.split(key, 2)[0], 3)[1]
    ep2 = ev.run_episode(policy, jax.tree.map(lambda x: x[0], tasks), k1, z, "fixed").transitions
    np.testing.assert_allclose(few[0, 1], ep2.rewards.sum(), rtol=1e-5)
    zero = jax.jit(ev.zero_shot)(policy, tasks, key).returns
    assert zero.shape == (2, 2) and np.all(np.isfinite(np.asarray(zero)))


def test_cli_end_to_end_smoke(tmp_path):
    """The CLI on data made here (the data stage's own path is test_cli's): CSRO trains and
    evaluates few-shot, and the other mode then reuses its models."""
    out = tmp_path / "out"
    write_synthetic_datasets(resolve("point_robot", "smoke"), envs.make("point_robot"),
                             str(tmp_path / "cache"))
    proc = subprocess.run([sys.executable, "-m", "experiments.run", "--env", "point_robot",
                           "--algo", "csro", "--mode", "few_shot", "--preset", "smoke",
                           "--num-seeds", "2", "--out", str(out), "--cache",
                           str(tmp_path / "cache")],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.load(open(out / "results.json"))
    assert results["algo"] == "csro" and results["mode"] == "few_shot"
    assert np.asarray(results["test_episode_returns"]).shape == (2, 5, 2)
    assert "td" in results["config"] and "csro" in results["config"]
    assert {"csro", "evaluation"} <= set(results["stage_seconds"])
    assert "[csro]" in proc.stderr and "few_shot: test return" in proc.stdout
    # A second run of the other mode trains nothing again.
    proc = subprocess.run([sys.executable, "-m", "experiments.run", "--env", "point_robot",
                           "--algo", "csro", "--preset", "smoke", "--num-seeds", "2",
                           "--out", str(tmp_path / "zero"), "--cache",
                           str(tmp_path / "cache")],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "[csro]" not in proc.stderr and "[sac]" not in proc.stderr
