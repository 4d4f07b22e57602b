"""Probes of the Cheetah-Vel Meta-DT run (README): python probe_policy.py CACHE

CACHE holds the run's medium dataset and its world-model and transformer checkpoints (the
sweep's --cache). Prints: (1) a linear probe of the target velocity from z, (2) zero-shot test
returns under three targets G*, (3) the agent's forward velocity and action size in one
zero-shot episode per task beside the data's, (4) how well the transformer fits the data's
actions on training windows."""
import glob, json, sys, time, numpy as np, jax, jax.numpy as jnp
import envs
from metadt_jax.config import resolve
from metadt_jax import pipeline as P
from metadt_jax.data.dataset import load_dataset
from metadt_jax.data.sampling import reward_bin_edges, state_normalizer, target_return
from metadt_jax.checkpoint import load_tree
from metadt_jax.train.world_model import make_world_model_train
from metadt_jax.evaluate import make_evaluator, PolicyParams
from metadt_jax.parallel import SINGLE_DEVICE
C = sys.argv[1]   # a --cache holding the run's datasets and models
cfg = resolve("cheetah_vel", "paper", algo="meta_dt", mode="zero_shot", num_seeds=5)
env = envs.make("cheetah_vel"); split = env.task_split()
ds = load_dataset(P.dataset_path(C, cfg, "medium"), env=env, dataset_type="medium")
train_ids, test_ids = np.arange(45), np.arange(45, 50)
train = {k: jnp.asarray(v) for k, v in ds.tasks_view(train_ids).items()}
normalizer = state_normalizer(train["observations"])
g_star = target_return(train["rewards"], cfg.eval.target_return)
edges = reward_bin_edges(train["rewards"], cfg.meta_dt.histogram_bins)
seeds = list(range(5))
wt = make_world_model_train(cfg.world_model, env.obs_dim)
wm_target = jax.eval_shape(jax.vmap(lambda k: wt.init(k, train).params), P.seed_keys(seeds, P._WM_KEY))
load = lambda pat, tgt: load_tree(glob.glob(f"{C}/models/*/{pat}")[0], tgt,
                                  json.load(open(glob.glob(f"{C}/models/*/{pat}")[0] + "/meta.json"))["config_hash"])[0]
wm_params = load("world_model-*", wm_target)
prog = P.transformer_program(cfg, env, True, SINGLE_DEVICE)
dt_target = jax.eval_shape(lambda k: prog.init(k).params, P.seed_keys(seeds, P._DT_KEY))
dt_params = load("transformer-meta_dt-*", dt_target)
ev = make_evaluator(env, cfg.world_model, cfg.meta_dt, cfg.eval, prog.model, wt.model)
zs = jax.jit(jax.vmap(ev.zero_shot, in_axes=(0, None, 0, None)))
keys = P.seed_keys(seeds, P._EVAL_KEY)
S = len(seeds)
def params_with(g):
    return PolicyParams(dt_params, wm_params, jnp.broadcast_to(normalizer.mean, (S,) + normalizer.mean.shape),
                        jnp.broadcast_to(normalizer.std, (S,) + normalizer.std.shape), jnp.full(S, g),
                        jnp.broadcast_to(edges, (S,) + edges.shape))
from metadt_jax.train.meta_dt import encode_episodes
vel = np.asarray(split.tasks["velocity"])
print('(1) z probe')
E = 10
sub = {k: jnp.asarray(v[:, :E]) for k, v in ds.tasks_view(np.arange(50)).items()}
for s in range(2):
    p = jax.tree.map(lambda x: x[s], wm_params)
    z = np.asarray(encode_episodes(wt.model, p, cfg.world_model, sub["observations"], sub["actions"],
                                   sub["rewards"], sub["next_observations"]))   # [50, E, T, 16]
    X = z[:, :, 4:].reshape(50, -1, z.shape[-1]); y = np.repeat(vel[:, None], X.shape[1], 1)
    Xtr, ytr = X[:45].reshape(-1, X.shape[-1]), y[:45].ravel()
    A = np.c_[Xtr, np.ones(len(Xtr))]; w = np.linalg.lstsq(A, ytr, rcond=None)[0]
    pred = lambda Xs: np.c_[Xs, np.ones(len(Xs))] @ w
    r2 = lambda X_, y_: 1 - np.mean((pred(X_) - y_) ** 2) / np.var(y_)
    Xte, yte = X[45:].reshape(-1, X.shape[-1]), y[45:].ravel()
    print(f"seed {s}: linear probe R2 train {r2(Xtr, ytr):.3f} test {r2(Xte, yte):.3f}")
    per_task_pred = pred(X.reshape(-1, X.shape[-1])).reshape(50, -1).mean(1)
    print("  test v*", np.round(vel[45:], 2), "probe mean", np.round(per_task_pred[45:], 2))
    between = np.var(z[:, :, 4:].mean((1, 2)), 0).sum(); total = np.var(z[:, :, 4:].reshape(-1, z.shape[-1]), 0).sum()
    print(f"  between-task share of z variance {between / total:.3f}")
    # along time: probe error at t = 0..10
    for t in (0, 1, 2, 4, 8, 50, 150):
        e = np.abs(pred(z[45:, :, t].reshape(-1, z.shape[-1])) - np.repeat(vel[45:], E)).mean()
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
        task = jax.tree.map(lambda x: jnp.asarray(x)[t:t + 1], split.tasks)
        r = np.asarray(zs(params_with(gs[i]), task, keys, None))   # [S, 1, E]
        per_task.append(r.mean((1, 2)))
    per_task = np.array(per_task)   # [task, S]
    m = per_task.mean(0)
    print(f"{name}: mean {m.mean():.2f} ± {m.std(ddof=1)/np.sqrt(S):.2f}; per task {np.round(per_task.mean(1),1)}; G* {np.round(gs,1)} ({time.time()-t0:.0f} s)", flush=True)
print('(3) episodes')
p0 = jax.tree.map(lambda x: x[0], params_with(g_star))
for t in (48, 45, 49, 11, 0):
    task = jax.tree.map(lambda x: jnp.asarray(x)[t], split.tasks)
    ep = jax.jit(ev.run_episode)(p0, task, jax.random.key(5), ev.empty_bank(1))
    obs = np.asarray(ep.observations); a = np.asarray(ep.actions)
    # obs: qpos[1:] (8) then qvel (9): rootx velocity = obs[:, 8]; root angle = obs[:, 1]
    data_obs = ds.observations[t, :20]
    print(f"task {t} v*={float(np.asarray(split.tasks['velocity'])[t]):.2f} return {float(ep.rewards.sum()):.1f} | "
          f"eval vx mean(t>50) {obs[50:, 8].mean():.2f}, max|angle| {np.abs(obs[:, 1]).max():.2f}, |a| {np.abs(a).mean():.2f} | "
          f"data vx mean(t>50) {data_obs[:, 50:, 8].mean():.2f}, max|angle| {np.abs(data_obs[:, :, 1]).max():.2f}, |a| {np.abs(ds.actions[t, :20]).mean():.2f}, data return {ds.episode_returns()[t].mean():.1f}")
print('(4) fit')
from metadt_jax.train.meta_dt import prepare_training_data, main_segment, dummy_inputs
w0 = jax.tree.map(lambda x: x[0], wm_params); d0 = jax.tree.map(lambda x: x[0], dt_params)
data = jax.jit(lambda w, d: prepare_training_data(cfg.meta_dt, cfg.world_model, wt.model, w, d, normalizer,
               env.action_high, env.rtg_scale, edges))(w0, train)
_, prompt0 = dummy_inputs(cfg.meta_dt, env.obs_dim, env.act_dim, cfg.world_model.latent_dim)
rng = np.random.default_rng(0)
for task in (11, 0, 5):
    preds, targets = [], []
    for ep in range(8):
        for t in rng.integers(0, 200, 8):
            main = main_segment(data, task, ep, int(t), cfg.meta_dt.seq_len)
            out = prog.model.apply(d0, main, prompt0, 0.0)
            preds.append(np.asarray(out)[-1]); targets.append(np.asarray(main.actions)[-1])
    P_, T_ = np.array(preds), np.array(targets)
    r2 = 1 - ((P_ - T_) ** 2).mean(0) / T_.var(0)
    print(f"task {task}: |pred| {np.abs(P_).mean():.2f} |target| {np.abs(T_).mean():.2f} mse {((P_-T_)**2).mean():.3f} R2 per dim {np.round(r2,2)}")
