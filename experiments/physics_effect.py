"""The effect of the fast MJX solver settings on returns: the same episodes (same tasks, reset
keys and action sequences) under physics="fast" and physics="exact".

    python -m experiments.physics_effect [--envs cheetah_vel,...] [--episodes 8]
                                         [--policy random|sine]

`random`: uniform actions; `sine`: a fixed open-loop gait a_j(t) = sin(2π t / 20 + j), which
moves the bodies far more than noise does. Prints, per env, the mean episode return under each
physics, their difference, and the largest gap in the first qpos entry along the episodes.
"""
from __future__ import annotations

import argparse
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from experiments.cli_types import PAPER_MJX_ENVS, mjx_env_list, positive_int


def episode_returns(name: str, physics: str, n: int, policy: str):
    import envs
    env = envs.make(name, physics=physics)
    split = env.task_split()
    tasks = jax.tree.map(lambda x: jnp.asarray(x)[:n], split.tasks)
    T = env.episode_len
    if policy == "random":
        actions = jax.random.uniform(jax.random.key(1), (n, T, env.act_dim), minval=-1, maxval=1)
    else:
        t = jnp.arange(T)[:, None]
        gait = jnp.sin(2 * jnp.pi * t / 20 + jnp.arange(env.act_dim)[None])
        actions = jnp.broadcast_to(gait, (n, T, env.act_dim))

    def run(task, key, acts):
        state = env.reset(key, task)

        def step(state, a):
            state = env.step(state, a)
            return state, (state.reward, state.physics.qpos[0])
        return jax.lax.scan(step, state, acts)[1]

    rewards, x = jax.jit(jax.vmap(run))(tasks, jax.random.split(jax.random.key(0), n), actions)
    return np.asarray(rewards).sum(-1), np.asarray(x)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.physics_effect", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", default=PAPER_MJX_ENVS, type=mjx_env_list)
    p.add_argument("--episodes", type=positive_int, default=8)
    p.add_argument("--policy", default="sine", choices=("random", "sine"))
    args = p.parse_args(argv)
    rows = []
    for name in args.envs:
        fast, x_fast = episode_returns(name, "fast", args.episodes, args.policy)
        exact, x_exact = episode_returns(name, "exact", args.episodes, args.policy)
        row = {"env": name, "policy": args.policy, "episodes": args.episodes,
               "return_fast": float(fast.mean()), "return_exact": float(exact.mean()),
               "mean_abs_return_gap": float(np.abs(fast - exact).mean()),
               "max_qpos0_gap": float(np.abs(x_fast - x_exact).max()),
               "device": jax.devices()[0].device_kind}
        print(json.dumps(row), flush=True)
        rows.append(row)
    print("\n| env | policy | return, fast | return, exact | mean |gap| per episode | "
          "max qpos[0] gap |\n|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['env']} | {r['policy']} | {r['return_fast']:.2f} | {r['return_exact']:.2f} "
              f"| {r['mean_abs_return_gap']:.2f} | {r['max_qpos0_gap']:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
