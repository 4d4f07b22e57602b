"""Probes of the Cheetah-Vel Meta-DT run (README): python probe_policy.py CACHE

CACHE holds the run's medium dataset and its world-model and transformer checkpoints (the
sweep's --cache). Where it holds only the policies.npz of the datasets, the run's command
regenerates them (and reuses the models): python -m experiments.run --env cheetah_vel
--preset paper --num-seeds 5 --set data.rollout_actions=stochastic --cache CACHE.

Prints: (1) a linear probe of the target velocity from z, (2) zero-shot test returns under
three targets G*, (3) the agent's forward velocity and action size in one zero-shot episode
per task beside the data's, (4) how well the transformer fits the data's actions on training
windows."""
import sys, time
import jax, jax.numpy as jnp, numpy as np
from metadt_jax import load_trained, resolve
from metadt_jax.data.dataset import load_dataset
from metadt_jax.data.sampling import Normalizer
from metadt_jax.pipeline import dataset_path
from metadt_jax.train.meta_dt import (dummy_inputs, encode_episodes, main_segment,
                                      make_transformer, prepare_training_data)
from metadt_jax.train.world_model import make_world_model_train

C = sys.argv[1]   # a --cache holding the run's datasets and models
# The run's config: --preset paper, 5 seeds, on the sampled-action data it was made with.
cfg = resolve("cheetah_vel", "paper", algo="meta_dt", mode="zero_shot", num_seeds=5,
              overrides={"data": {"rollout_actions": "stochastic"}})
trained = load_trained(cfg, C)
env, split = trained.env, trained.env.task_split()
ds = load_dataset(dataset_path(C, cfg, "medium", env), env=env, dataset_type="medium")
train_ids, test_ids = trained.train_ids, trained.test_ids
train = {k: jnp.asarray(v) for k, v in ds.tasks_view(train_ids).items()}
wm_model = make_world_model_train(cfg.world_model, env.obs_dim).model
dt_model = make_transformer(cfg.meta_dt, env.act_dim, env.episode_len)
ev = trained.evaluator
zs = jax.jit(jax.vmap(ev.zero_shot, in_axes=(0, None, 0, None)))
keys = trained.eval_keys
g_star = float(trained.params.target_return[0])
params_with = lambda g: trained.params._replace(target_return=jnp.full(len(trained.seeds), g))
vel = np.asarray(split.tasks["velocity"])
print('(1) z probe')
E = 10
sub = {k: jnp.asarray(v[:, :E]) for k, v in ds.tasks_view(np.arange(50)).items()}
for s in range(2):
    p = jax.tree.map(lambda x: x[s], trained.params.world_model)
    z = np.asarray(encode_episodes(wm_model, p, cfg.world_model, sub["observations"], sub["actions"],
                                   sub["rewards"], sub["next_observations"]))   # [50, E, T, 16]
    X = z[:, :, 4:].reshape(50, -1, z.shape[-1]); y = np.repeat(vel[:, None], X.shape[1], 1)
    Xtr, ytr = X[train_ids].reshape(-1, X.shape[-1]), y[train_ids].ravel()
    A = np.c_[Xtr, np.ones(len(Xtr))]; w = np.linalg.lstsq(A, ytr, rcond=None)[0]
    pred = lambda Xs: np.c_[Xs, np.ones(len(Xs))] @ w
    r2 = lambda X_, y_: 1 - np.mean((pred(X_) - y_) ** 2) / np.var(y_)
    Xte, yte = X[test_ids].reshape(-1, X.shape[-1]), y[test_ids].ravel()
    print(f"seed {s}: linear probe R2 train {r2(Xtr, ytr):.3f} test {r2(Xte, yte):.3f}")
    per_task_pred = pred(X.reshape(-1, X.shape[-1])).reshape(50, -1).mean(1)
    print("  test v*", np.round(vel[test_ids], 2), "probe mean", np.round(per_task_pred[test_ids], 2))
    between = np.var(z[:, :, 4:].mean((1, 2)), 0).sum(); total = np.var(z[:, :, 4:].reshape(-1, z.shape[-1]), 0).sum()
    print(f"  between-task share of z variance {between / total:.3f}")
    # along time: probe error at t = 0..150
    for t in (0, 1, 2, 4, 8, 50, 150):
        e = np.abs(pred(z[test_ids, :, t].reshape(-1, z.shape[-1])) - np.repeat(vel[test_ids], E)).mean()
        print(f"  t={t}: |probe - v*| on test {e:.3f}")
rets = ds.episode_returns()
print('(2) targets')
print("G* (train_task_best_mean)", g_star)
variants = {"train_task_best_mean (ours)": [g_star] * 5,
            "test task's best medium return (original, leaks)": [float(rets[t].max()) for t in test_ids],
            "test task's expert-like return -60": [-60.0] * 5}
for name, gs in variants.items():
    t0 = time.time(); per_task = []
    for i, t in enumerate(test_ids):
        r = np.asarray(zs(params_with(gs[i]), trained.tasks([t]), keys, None))   # [S, 1, E]
        per_task.append(r.mean((1, 2)))
    per_task = np.array(per_task)   # [task, S]
    m = per_task.mean(0)
    print(f"{name}: mean {m.mean():.2f} ± {m.std(ddof=1)/np.sqrt(len(m)):.2f}; per task {np.round(per_task.mean(1),1)}; G* {np.round(gs,1)} ({time.time()-t0:.0f} s)", flush=True)
print('(3) episodes')
p0 = jax.tree.map(lambda x: x[0], trained.params)
for t in (48, 45, 49, 11, 0):
    task = jax.tree.map(lambda x: x[0], trained.tasks([t]))
    ep = jax.jit(ev.run_episode)(p0, task, jax.random.key(5), ev.empty_bank(1))
    obs = np.asarray(ep.observations); a = np.asarray(ep.actions)
    # obs: qpos[1:] (8) then qvel (9): rootx velocity = obs[:, 8]; root angle = obs[:, 1]
    data_obs = ds.observations[t, :20]
    print(f"task {t} v*={vel[t]:.2f} return {float(ep.rewards.sum()):.1f} | "
          f"eval vx mean(t>50) {obs[50:, 8].mean():.2f}, max|angle| {np.abs(obs[:, 1]).max():.2f}, |a| {np.abs(a).mean():.2f} | "
          f"data vx mean(t>50) {data_obs[:, 50:, 8].mean():.2f}, max|angle| {np.abs(data_obs[:, :, 1]).max():.2f}, |a| {np.abs(ds.actions[t, :20]).mean():.2f}, data return {rets[t].mean():.1f}")
print('(4) fit')
d0 = p0.transformer
data = jax.jit(lambda w, d: prepare_training_data(cfg.meta_dt, cfg.world_model, wm_model, w, d,
               Normalizer(p0.obs_mean, p0.obs_std), env.action_high, env.rtg_scale,
               p0.reward_edges))(p0.world_model, train)
_, prompt0 = dummy_inputs(cfg.meta_dt, env.obs_dim, env.act_dim, cfg.world_model.latent_dim)
rng = np.random.default_rng(0)
for task in (11, 0, 5):
    preds, targets = [], []
    for ep in range(8):
        for t in rng.integers(0, 200, 8):
            main = main_segment(data, task, ep, int(t), cfg.meta_dt.seq_len)
            out = dt_model.apply(d0, main, prompt0, 0.0)
            preds.append(np.asarray(out)[-1]); targets.append(np.asarray(main.actions)[-1])
    P_, T_ = np.array(preds), np.array(targets)
    r2 = 1 - ((P_ - T_) ** 2).mean(0) / T_.var(0)
    print(f"task {task}: |pred| {np.abs(P_).mean():.2f} |target| {np.abs(T_).mean():.2f} mse {((P_-T_)**2).mean():.3f} R2 per dim {np.round(r2,2)}")
