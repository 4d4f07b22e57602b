"""The two Medium rules on this run's SAC checkpoints (README): python medium_rules.py CACHE

Reads the checkpoint scores the data stage recorded in the datasets' policies.npz (every
task's 250 checkpoints, 2k env steps apart, scored by their mode over 10 episodes) and prints,
for the test tasks and for all tasks, the Medium return under the paper's rule (the chosen
checkpoint, normalised return nearest 5/12 in [1/3, 1/2]) and under the original code's
(`data.medium_checkpoint_step=60000`: the 60k-step checkpoint of every task)."""
import os
import sys

import numpy as np

import envs
from metadt_jax import resolve
from metadt_jax.collect.build_datasets import (data_stage_hash, load_dataset_policies,
                                               select_medium)
from metadt_jax.pipeline import dataset_path, policies_file

cfg = resolve("cheetah_vel", "paper", num_seeds=5)   # the run's data: hash 91dbc5eff834
env = envs.make("cheetah_vel")
split = env.task_split()
summary = load_dataset_policies(policies_file(os.path.dirname(dataset_path(sys.argv[1], cfg,
                                                                         "medium", env))),
                                data_stage_hash(env, cfg.sac, cfg.data), split).summary
scores, r_random = np.array(summary["checkpoint_scores"]), np.array(summary["random_return"])
test = np.asarray(split.test_ids)
original_ids, normalised = select_medium(scores, r_random, cfg.data.medium_low,
                                         cfg.data.medium_high, 60000 // cfg.sac.save_every - 1)
rules = {"paper (normalised return in [1/3, 1/2])": np.array(summary["medium_checkpoint"]),
         "original (the 60k-step checkpoint)": original_ids}
rows = np.arange(len(scores))
for name, ids in rules.items():
    r, n = scores[rows, ids], normalised[rows, ids]
    print(f"{name}: test tasks {np.round(r[test], 1)} mean {r[test].mean():.1f}; all tasks mean "
          f"{r.mean():.1f}; normalised mean {n.mean():.2f} (test {np.round(n[test], 2)})")
print(f"expert (last checkpoint): test mean {scores[test, -1].mean():.1f}; random policy: test "
      f"mean {r_random[test].mean():.1f}")
