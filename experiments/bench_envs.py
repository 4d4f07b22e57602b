"""Env-stepping throughput: the project's vmapped env rollout against raw `mjx.step` at the
same batch, as JSON lines and a summary table.

    python -m experiments.bench_envs [--envs cheetah_vel,ant_dir,...] [--batches 1024,8192]
                                     [--steps 50] [--repeats 3] [--physics fast|exact]
                                     [--matmul-precision highest|default]

An env step is `frame_skip` physics steps. Raw MJX steps one shared model with random controls;
the project's rollout steps `env.step` with per-task parameters (and per-task physics for
hopper/walker) and computes observations and rewards. Both run their matrix products at the
env's physics precision (`--matmul-precision`; "default" is TF32 on Ampere and later GPUs).
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import jax

from envs.mjx_locomotion import MATMUL_PRECISIONS, PHYSICS
from experiments.cli_types import PAPER_MJX_ENVS, mjx_env_list, positive_int, positive_int_list


def _time(fn, *args, repeats: int) -> float:
    jax.block_until_ready(fn(*args))           # compile and warm up
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def bench_env(name: str, batch: int, steps: int, repeats: int, physics: str = "fast",
              matmul_precision: str = "highest") -> dict:
    import envs
    from mujoco import mjx
    env = envs.make(name, physics=physics, matmul_precision=matmul_precision)
    keys = jax.random.split(jax.random.key(0), batch)
    tasks = env.sample_tasks(jax.random.key(1), batch)
    states = jax.jit(jax.vmap(env.reset))(keys, tasks)

    def project(states, key):
        def step(states, k):
            actions = jax.random.uniform(k, (batch, env.act_dim), minval=-1.0, maxval=1.0)
            nxt = jax.vmap(env.step)(states, actions)
            return nxt, nxt.reward.sum()
        return jax.lax.scan(step, states, jax.random.split(key, steps))[1]

    def raw(data, key):
        def step(data, k):
            ctrl = jax.random.uniform(k, (batch, env.act_dim), minval=-1.0, maxval=1.0)
            data = data.replace(ctrl=ctrl)
            with jax.default_matmul_precision(env.matmul_precision):   # as env.step
                for _ in range(env.frame_skip):
                    data = jax.vmap(mjx.step, in_axes=(None, 0))(env.mjx_model, data)
            return data, data.qpos[:, 0].sum()
        return jax.lax.scan(step, data, jax.random.split(key, steps))[1]

    t_project = _time(jax.jit(project), states, jax.random.key(2), repeats=repeats)
    t_raw = _time(jax.jit(raw), states.physics, jax.random.key(2), repeats=repeats)
    n = batch * steps
    return {"env": name, "batch": batch, "steps": steps, "project_steps_per_s": n / t_project,
            "raw_mjx_steps_per_s": n / t_raw, "ratio": t_raw / t_project, "physics": physics,
            "matmul_precision": matmul_precision,
            "device": jax.devices()[0].device_kind}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.bench_envs", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", default=PAPER_MJX_ENVS, type=mjx_env_list)
    p.add_argument("--batches", default=(1024, 8192), type=positive_int_list)
    p.add_argument("--steps", type=positive_int, default=50)
    p.add_argument("--repeats", type=positive_int, default=3)
    p.add_argument("--physics", default="fast", choices=PHYSICS,
                   help="fast (default) or exact (README)")
    p.add_argument("--matmul-precision", default="highest", choices=MATMUL_PRECISIONS,
                   help="the physics' matrix products: highest (float32, the envs' default) or "
                        "default (JAX's: TF32 on Ampere and later GPUs)")
    args = p.parse_args(argv)
    rows = []
    for name in args.envs:
        for batch in args.batches:
            row = bench_env(name, batch, args.steps, args.repeats, args.physics,
                            args.matmul_precision)
            print(json.dumps(row), flush=True)
            rows.append(row)
    print("\n| env | batch | project env steps/s | raw mjx env steps/s | ratio | device |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['env']} | {r['batch']} | {r['project_steps_per_s']:,.0f} | "
              f"{r['raw_mjx_steps_per_s']:,.0f} | {r['ratio']:.2f} | {r['device']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
