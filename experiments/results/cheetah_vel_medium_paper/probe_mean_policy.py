"""python probe_mean_policy.py CACHE (the run's --cache with its policies.npz).

Roll out each test task's Medium SAC actor three ways: sampled actions (the dataset), the
mode tanh(mean), and the conditional mean E[a|s] over the squashed Gaussian (what a perfect
MSE fit of sampled actions converges to)."""
import os, sys, numpy as np, jax, jax.numpy as jnp
import envs
from metadt_jax.config import resolve
from metadt_jax.pipeline import dataset_path, policies_file
from metadt_jax.collect.build_datasets import data_stage_hash, load_dataset_policies
from metadt_jax.collect.sac import Actor, make_policy
from metadt_jax.collect.rollout import rollout_episodes
C = sys.argv[1]
# The run's data: --preset paper, sampled actions (the preset's default is now the mode).
cfg = resolve("cheetah_vel", "paper", algo="meta_dt", mode="zero_shot",
              overrides={"data": {"rollout_actions": "stochastic"}})
env = envs.make("cheetah_vel"); split = env.task_split()
pol = load_dataset_policies(policies_file(os.path.dirname(dataset_path(C, cfg, "medium", env))),
                            data_stage_hash(env, cfg.sac, cfg.data), split)
actor = Actor(cfg.sac.hidden, env.act_dim)
def mean_policy(params, obs, key):
    mean, log_std = actor.apply(params, obs)
    u = mean + jnp.exp(log_std) * jax.random.normal(key, (256,) + mean.shape)
    return env.action_high * jnp.tanh(u).mean(0)
policies = {"sampled": make_policy(env, cfg.sac), "mode": make_policy(env, cfg.sac, "deterministic"),
            "E[a|s]": mean_policy}
vel = np.asarray(split.tasks["velocity"])
for name, policy in policies.items():
    rows = []
    for t in range(45, 50):
        params = jax.tree.map(lambda x: jnp.asarray(x[t]), pol.medium)
        task = jax.tree.map(lambda x: jnp.asarray(x)[t], split.tasks)
        tr = jax.jit(lambda p, k: rollout_episodes(env, policy, p, task, k, 4))(params, jax.random.key(t))
        obs = np.asarray(tr.observations)
        rows.append((float(np.asarray(tr.rewards).sum(-1).mean()), obs[:, 50:, 8].mean(), np.abs(np.asarray(tr.actions)).mean()))
    r = np.array(rows)
    print(f"{name:8s}: return per task {np.round(r[:, 0], 1)} mean {r[:, 0].mean():.1f} | vx {np.round(r[:, 1], 2)} | |a| {np.round(r[:, 2], 2)}", flush=True)
print("v*", np.round(vel[45:], 2))
