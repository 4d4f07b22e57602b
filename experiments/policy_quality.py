"""How good the dataset policies are, beside the trajectories they wrote: each task's Medium
and Expert SAC actor of a `policies.npz` (the file beside a cache's datasets) rolled out on its
own task with sampled actions, as the dataset rollouts act by default, and with the mode
action action_high * tanh(mean).

    python -m experiments.policy_quality --env cheetah_vel --policies CACHE/datasets/.../policies.npz
                                         [--preset paper] [--episodes 5] [--bar=-60]
                                         [--physics fast|exact]

Prints one JSON line per (policy, actions): the mean return over all tasks, the median, worst
and best task, and with --bar the number of tasks whose mean return is above it. --preset
names the preset the file was made with (its SAC and data config must match the file's).
--physics rolls the actors out under another MJX physics than the one they were trained and
their data rolled out under (the preset's): what the benchmark's dynamics do to the same
policies.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from experiments.cli_types import env_name, positive_int

KINDS = ("expert", "medium")
ACTIONS = ("stochastic", "deterministic")


def policy_returns(env, sac_cfg, policies, tasks, actions: str, kind: str, n_episodes: int,
                   key) -> np.ndarray:
    """Mean episode return of every task's `kind` actor on its own task: [task]. Scored as the
    data stage scores its checkpoints (each actor as a task's only checkpoint)."""
    from metadt_jax.collect.build_datasets import score_checkpoints
    actors = jax.tree.map(lambda x: x[:, None], getattr(policies, kind))   # [task, 1, ...]
    cfg = dataclasses.replace(sac_cfg, score_episodes=n_episodes)
    return score_checkpoints(env, tasks, actors, cfg, key, actions)[:, 0]


def summary_row(kind: str, actions: str, returns: np.ndarray, bar) -> dict:
    row = {"policy": kind, "actions": actions, "mean": round(float(returns.mean()), 2),
           "median_task": round(float(np.median(returns)), 2),
           "worst_task": round(float(returns.min()), 2),
           "best_task": round(float(returns.max()), 2), "tasks": int(returns.size)}
    if bar is not None:
        row["tasks_above_bar"] = int((returns > bar).sum())
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.policy_quality", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", required=True, type=env_name)
    p.add_argument("--policies", required=True, help="a policies.npz written by a run")
    p.add_argument("--preset", default="paper")
    p.add_argument("--episodes", type=positive_int, default=5)
    p.add_argument("--bar", type=float, default=None)
    p.add_argument("--physics", default=None,
                   help="fast|exact: the MJX physics of the rollouts (default: the preset's)")
    args = p.parse_args(argv)
    from experiments.run import error_exit
    try:
        from metadt_jax.cache import data_stage_hash
        from metadt_jax.collect.build_datasets import load_dataset_policies
        from metadt_jax.configs import make_env, resolve
        cfg = resolve(args.env, args.preset)
        env = make_env(cfg)   # the physics the policies were made under, in their file's hash
        rollout_env = env if args.physics is None else make_env(
            resolve(args.env, args.preset, overrides={"sim": {"physics": args.physics}}))
        split = env.task_split()
        policies = load_dataset_policies(args.policies, data_stage_hash(env, cfg.sac, cfg.data),
                                         split)
        tasks = jax.tree.map(jnp.asarray, split.tasks)
        print(json.dumps({"env": args.env, "policies": args.policies,
                          "episodes_per_task": args.episodes,
                          "simulator": rollout_env.simulator_settings(),
                          "device": jax.devices()[0].device_kind}), flush=True)
        for kind in KINDS:
            for actions in ACTIONS:
                returns = policy_returns(rollout_env, cfg.sac, policies, tasks, actions, kind,
                                         args.episodes, jax.random.key(1))
                print(json.dumps(summary_row(kind, actions, returns, args.bar)), flush=True)
    except (Exception, KeyboardInterrupt) as err:
        return error_exit(err)
    return 0


if __name__ == "__main__":
    sys.exit(main())
