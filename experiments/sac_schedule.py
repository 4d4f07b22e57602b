"""Expert quality of the dataset SAC against its update schedule: SAC with the env's paper
preset on chosen training tasks, once per value of `--updates` (gradient updates after each
lock-step iteration of `sac.envs_per_task` envs; = envs_per_task is one update per env step,
the paper's schedule).

    python -m experiments.sac_schedule [--env cheetah_vel] [--updates 25,50]
                                       [--total-steps 500000] [--task-ids ID,...]

Default task: the training task with the largest first task parameter (Cheetah-Vel: the
fastest target velocity, the hardest task for SAC). Prints one JSON line per schedule with the
return of 10 checkpoints along training (stochastic policy, `sac.score_episodes` episodes),
then one per policy of the final checkpoint over 10 episodes: the stochastic policy, which
writes the datasets, and the deterministic tanh(mean) action, with the mean per-episode sum
of squared actions. On a 2-core CPU one Cheetah-Vel task at 500k steps takes 20-30 minutes.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments.cli_types import mjx_env, positive_int, positive_int_list


def default_task_ids(split) -> tuple:
    """The training task with the largest first task parameter."""
    first = np.asarray(jax.tree.leaves(split.tasks)[0])
    train = np.asarray(split.train_ids)
    return (int(train[np.argmax(first[train].reshape(len(train), -1)[:, 0])]),)


def task_id_list(text: str) -> tuple:
    """'3,17' -> (3, 17): task ids >= 0 (checked against the env's task count in main)."""
    try:
        ids = tuple(int(part) for part in text.split(","))
    except ValueError:
        ids = (-1,)
    if min(ids) < 0:
        raise argparse.ArgumentTypeError(f"must be comma-separated task ids >= 0; got {text!r}")
    return ids


def schedule_run(env, tasks, sac_cfg, updates: int) -> list:
    from metadt_jax.collect.build_datasets import score_checkpoints, train_sac
    from metadt_jax.collect.rollout import rollout_episodes
    from metadt_jax.collect.sac import make_policy
    from metadt_jax.configs import ROLLOUT_ACTIONS
    cfg = dataclasses.replace(sac_cfg, updates_per_iteration=updates)
    t0 = time.perf_counter()
    checkpoints, _ = train_sac(env, tasks, cfg, jax.random.key(0))
    sac_s = time.perf_counter() - t0
    scores = score_checkpoints(env, tasks, checkpoints, cfg, jax.random.key(1))
    rows = [{"updates_per_iteration": updates, "envs_per_task": cfg.envs_per_task,
             "total_steps": cfg.total_steps, "sac_s": round(sac_s, 1),
             "scores_by_checkpoint": np.round(scores, 1).tolist()}]
    final = jax.tree.map(lambda x: x[:, -1], checkpoints)
    for name in ROLLOUT_ACTIONS:
        policy = make_policy(env, cfg, name)
        # Every task's 10 episodes in one program, from the same reset keys.
        episodes = jax.jit(jax.vmap(lambda p, t: rollout_episodes(
            env, policy, p, t, jax.random.key(2), 10)))(final, tasks)
        returns = np.asarray(episodes.rewards).sum(-1).mean(-1)                  # [task]
        sum_sq = np.asarray(jnp.square(episodes.actions).sum((-1, -2))).mean(-1)  # [task]
        rows += [{"updates_per_iteration": updates, "task": i, "policy": name,
                  "return": round(float(returns[i]), 2),
                  "sum_sq_action": round(float(sum_sq[i]), 2)} for i in range(len(returns))]
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.sac_schedule", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="cheetah_vel", type=mjx_env)
    p.add_argument("--updates", default=(25, 50), type=positive_int_list)
    p.add_argument("--total-steps", type=positive_int, default=None)
    p.add_argument("--task-ids", type=task_id_list, default=None)
    args = p.parse_args(argv)
    import envs
    from experiments.run import UsageError, error_exit
    from metadt_jax.configs import resolve
    env = envs.make(args.env)
    split = env.task_split()
    n_tasks = len(split.train_ids) + len(split.test_ids)
    task_ids = args.task_ids or default_task_ids(split)
    sac_cfg = resolve(args.env, "paper").sac
    total = args.total_steps or sac_cfg.total_steps
    # Ten checkpoints, each at the end of a whole round of envs_per_task episodes.
    unit = 10 * sac_cfg.envs_per_task * env.episode_len
    if max(task_ids) >= n_tasks:
        return error_exit(UsageError(
            f"--task-ids must be below {n_tasks} (the {args.env} task count); "
            f"got {','.join(map(str, task_ids))}"))
    if total % unit:
        return error_exit(UsageError(
            f"--total-steps must be a multiple of {unit} (10 checkpoints x "
            f"{sac_cfg.envs_per_task} envs x {env.episode_len} steps); got {total}"))
    sac_cfg = dataclasses.replace(sac_cfg, total_steps=total, save_every=total // 10)
    tasks = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)[list(task_ids)]), split.tasks)
    print(json.dumps({"env": args.env, "task_ids": list(task_ids),
                      "tasks": jax.tree.map(lambda x: np.asarray(x).round(4).tolist(), tasks),
                      "device": jax.devices()[0].device_kind}), flush=True)
    for updates in args.updates:
        for row in schedule_run(env, tasks, sac_cfg, updates):
            print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
