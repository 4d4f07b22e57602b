"""experiments.policy_quality: the dataset policies' returns with sampled and mode actions."""
import json

import jax
import jax.numpy as jnp
import numpy as np

import envs
from experiments.policy_quality import main, policy_returns
from metadt_jax.cache import data_stage_hash
from metadt_jax.collect.build_datasets import DatasetPolicies, save_dataset_policies
from metadt_jax.collect.rollout import rollout_episodes
from metadt_jax.collect.sac import Actor, make_policy
from metadt_jax.configs import resolve


def _policies_file(tmp_path):
    cfg = resolve("point_robot", "smoke")
    env = envs.make("point_robot")
    split = env.task_split()
    n = len(split.train_ids) + len(split.test_ids)
    actor = Actor(cfg.sac.hidden, env.act_dim)
    init = jax.vmap(lambda k: actor.init(k, jnp.zeros(env.obs_dim)))
    policies = DatasetPolicies(init(jax.random.split(jax.random.key(0), n)),
                               init(jax.random.split(jax.random.key(1), n)), {})
    path = str(tmp_path / "policies.npz")
    save_dataset_policies(path, policies, data_stage_hash(env, cfg.sac, cfg.data), split)
    return path, cfg, env, split, policies


def test_rows_per_policy_and_action_mode(tmp_path, capsys):
    path, cfg, env, split, policies = _policies_file(tmp_path)
    assert main(["--env", "point_robot", "--preset", "smoke", "--policies", path,
                 "--episodes", "2", "--bar=-1e9"]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert lines[0]["episodes_per_task"] == 2 and lines[0]["simulator"] == {}
    rows = {(r["policy"], r["actions"]): r for r in lines[1:]}
    assert set(rows) == {(k, a) for k in ("expert", "medium")
                         for a in ("stochastic", "deterministic")}
    for row in rows.values():
        assert row["tasks"] == row["tasks_above_bar"] == 50
        assert row["worst_task"] <= row["median_task"] <= row["best_task"]
    # The mode action of task 3's expert, by hand: one episode from its own reset.
    task = jax.tree.map(lambda x: jnp.asarray(x[3]), split.tasks)
    params = jax.tree.map(lambda x: x[3], policies.expert)
    mode = make_policy(env, cfg.sac, "deterministic")
    # score_checkpoints' keys: one per task, then one per checkpoint (here the only one).
    key = jax.random.split(jax.random.split(jax.random.key(1), 50)[3], 1)[0]
    by_hand = float(rollout_episodes(env, mode, params, task, key, 2).rewards.sum(-1).mean())
    returns = policy_returns(env, cfg.sac, policies, jax.tree.map(jnp.asarray, split.tasks),
                             "deterministic", "expert", 2, jax.random.key(1))
    np.testing.assert_allclose(returns[3], by_hand, rtol=1e-5)
    assert rows[("expert", "deterministic")]["mean"] == round(float(returns.mean()), 2)


def test_bad_input_one_clear_line(tmp_path, capsys):
    path, *_ = _policies_file(tmp_path)
    assert main(["--env", "point_robot", "--preset", "smoke",
                 "--policies", str(tmp_path / "missing.npz")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing.npz" in err[0]
    # Point-Robot has no physics to roll out under.
    assert main(["--env", "point_robot", "--preset", "smoke", "--policies", path,
                 "--physics", "exact"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sim.physics must be 'fast'" in err[0]
    # The file was made with the smoke preset's config, not the paper's.
    assert main(["--env", "point_robot", "--policies", path]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "were made for config" in err[0]
