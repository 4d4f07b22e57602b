"""Meta-World env steps/s through the host callback (a jitted, vmapped rollout) against a
plain Python loop over the same number of envs in this process.

    python -m experiments.bench_metaworld [--env reach] [--batches 20,100] [--steps 100]
                                          [--workers N]

The batch is tasks x episodes (the 20 tasks, repeated); workers default to the CPU count.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments.cli_types import positive_int, positive_int_list


def bench(name: str, batch: int, steps: int, workers: int) -> dict:
    import envs
    from envs.metaworld_env import episode_seed
    from envs.metaworld_worker import make_tasks
    env = envs.make(name, n_workers=workers)
    n_tasks = env.n_train_tasks + env.n_test_tasks
    task_ids = np.arange(batch) % n_tasks
    tasks = {"task_id": jnp.asarray(task_ids, jnp.int32)}
    actions = jax.random.uniform(jax.random.key(1), (steps, batch, env.act_dim), minval=-1,
                                 maxval=1)

    def steps_from(states, actions):
        def step(states, a):
            states = jax.vmap(env.step)(states, a)
            return states, states.reward
        return jax.lax.scan(step, states, actions)[1]

    # Resets (simulator construction included) are outside the timed part, as in the loop.
    reset = jax.jit(jax.vmap(env.reset))
    run = jax.jit(steps_from)
    keys = lambda i: jax.random.split(jax.random.key(i), batch)
    jax.block_until_ready(run(reset(keys(0), tasks), actions))   # compile, start workers
    states = jax.block_until_ready(reset(keys(1), tasks))
    t0 = time.perf_counter()
    jax.block_until_ready(run(states, actions))
    callback_s = time.perf_counter() - t0

    env_class, mw_tasks = make_tasks(env.benchmark, 2024)
    sims = []
    for i, task_id in enumerate(task_ids):
        sim = env_class()
        sim.set_task(mw_tasks[task_id])
        sim.reset(seed=int(episode_seed(keys(1)[i])))
        sims.append(sim)
    acts = np.asarray(actions, np.float32)
    t0 = time.perf_counter()
    for t in range(steps):
        for i, sim in enumerate(sims):
            sim.step(acts[t, i])
    loop_s = time.perf_counter() - t0
    n = batch * steps
    return {"env": name, "batch": batch, "steps": steps, "workers": workers,
            "callback_steps_per_s": n / callback_s, "python_loop_steps_per_s": n / loop_s,
            "speedup": loop_s / callback_s, "cpus": os.cpu_count()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.bench_metaworld", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="reach", choices=("reach", "sweep", "door_lock"))
    p.add_argument("--batches", default=(20, 100), type=positive_int_list)
    p.add_argument("--steps", type=positive_int, default=100)
    p.add_argument("--workers", type=positive_int, default=os.cpu_count() or 1)
    args = p.parse_args(argv)
    rows = []
    for batch in args.batches:
        row = bench(args.env, batch, args.steps, args.workers)
        print(json.dumps(row), flush=True)
        rows.append(row)
    print("\n| env | batch | workers | callback steps/s | Python loop steps/s | speedup |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['env']} | {r['batch']} | {r['workers']} | {r['callback_steps_per_s']:,.0f} "
              f"| {r['python_loop_steps_per_s']:,.0f} | {r['speedup']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
