"""The Meta-DT run of this folder, loaded again with `metadt_jax.load_trained` and evaluated
zero-shot on its own task list and keys: python reload_check.py CACHE (the run's --cache:
its datasets, regenerated from policies.npz, and its model checkpoints)."""
import json, os, sys, time
import jax, numpy as np
from metadt_jax import load_trained, resolve

# The run's config: --preset paper, 5 seeds, on the sampled-action data it was made with.
cfg = resolve("cheetah_vel", "paper", algo="meta_dt", mode="zero_shot", num_seeds=5,
              overrides={"data": {"rollout_actions": "stochastic"}})
trained = load_trained(cfg, sys.argv[1])
print("seeds", trained.seeds, "G*", float(trained.params.target_return[0]))
ids = np.concatenate([trained.test_ids, trained.train_ids[:cfg.eval.train_tasks_evaluated]])
zero_shot = jax.jit(jax.vmap(trained.evaluator.zero_shot, in_axes=(0, None, 0, None)))
t0 = time.time()
returns = np.asarray(zero_shot(trained.params, trained.tasks(ids), trained.eval_keys, None))
per_seed = returns[:, :len(trained.test_ids)].mean((1, 2))
print(f"reloaded, {jax.devices()[0].device_kind}: zero-shot test return {per_seed.mean():.2f} "
      f"+- {per_seed.std(ddof=1) / np.sqrt(len(per_seed)):.2f}, per task "
      f"{', '.join(f'{x:.1f}' for x in returns[:, :5].mean((0, 2)))} ({time.time() - t0:.0f} s)")
run = json.load(open(os.path.join(os.path.dirname(os.path.abspath(__file__)),
                                  "meta_dt-zero_shot.json")))
print(f"results.json, {run['device']}: {run['test_return_mean']:.2f} +- "
      f"{run['test_return_se']:.2f}, per task "
      f"{', '.join(f'{x:.1f}' for x in run['test_return_per_task'])}")
