"""Probes of the mode-action Cheetah-Vel Meta-DT run (README): python probe_returns.py CACHE

CACHE holds the run's world-model and transformer checkpoints and its medium dataset (the
sweep's --cache). Where it holds only the datasets' policies.npz, the run's command regenerates
them and reuses the models: python -m experiments.run --env cheetah_vel --preset paper
--num-seeds 5 --cache CACHE.

Prints: (1) the spread of the Medium episodes' returns within each task (how much behaviour
the return token could select between), (2) zero-shot test returns under several targets G*,
all from the training tasks' data or fixed numbers (no test-task data)."""
import sys, time

import jax, jax.numpy as jnp, numpy as np

from metadt_jax import load_trained, resolve
from metadt_jax.data.dataset import load_dataset
from metadt_jax.pipeline import dataset_path

cache = sys.argv[1]
# The run's config: --preset paper (mode-action data, generator hash 91dbc5eff834), 5 seeds.
cfg = resolve("cheetah_vel", "paper", algo="meta_dt", mode="zero_shot", num_seeds=5)
trained = load_trained(cfg, cache)
medium = load_dataset(dataset_path(cache, cfg, "medium", trained.env), env=trained.env, dataset_type="medium")
returns = medium.episode_returns()                  # [task, episode]
train_ids, test_ids = trained.train_ids, trained.test_ids

print("(1) Medium episode returns within a task")
spread = returns.std(1)
print(f"training tasks: within-task std median {np.median(spread[train_ids]):.2f}, max "
      f"{spread[train_ids].max():.2f}; max - min median "
      f"{np.median(np.ptp(returns[train_ids], 1)):.2f}")
for t in test_ids:
    r = returns[t]
    print(f"test task {t}: mean {r.mean():.1f} std {r.std():.2f} min {r.min():.1f} "
          f"max {r.max():.1f}")

print("(2) zero-shot test return by target G*")
zero_shot = jax.jit(jax.vmap(trained.evaluator.zero_shot, in_axes=(0, None, 0, None)))
g_star = float(trained.params.target_return[0])
train_best = returns[train_ids].max(1)              # each training task's best Medium episode
targets = {"ours: training tasks' best-episode mean": g_star,
           "best Medium episode over all training tasks": float(train_best.max()),
           "-100 (the paper's Meta-DT figure)": -100.0,
           "-40 (about the test tasks' experts)": -40.0}
for name, g in targets.items():
    t0 = time.time()
    params = trained.params._replace(target_return=jnp.full(len(trained.seeds), g))
    # [seed, task, episode]
    r = np.asarray(zero_shot(params, trained.tasks(test_ids), trained.eval_keys, None))
    per_seed = r.mean((1, 2))
    print(f"G* {g:8.2f} ({name}): {per_seed.mean():.2f} ± "
          f"{per_seed.std(ddof=1) / np.sqrt(len(per_seed)):.2f}; per task "
          f"{np.round(r.mean((0, 2)), 1)} ({time.time() - t0:.0f} s)", flush=True)
