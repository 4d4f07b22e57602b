"""Walker-Param's 50 tasks (the project's task split), uniform-random actions, 200-step
episodes on CPU: how many tasks have a non-finite episode, with the physics' matrix products
in float32 and with some of their inputs rounded to TF32 (10 mantissa bits, as Ampere and
later GPUs compute at JAX's default precision).

    python experiments/results/walker_param_tf32_nan/probe_tf32.py float32|tf32 [EPISODES]

The emulation wraps `jax._src.lax.lax.dot_general`; only the products that reach it under that
name are rounded, so it under-states TF32 (a GPU rounds every product). Run from the repo root.
"""
import sys

import jax
import jax.numpy as jnp
import numpy as np
from jax._src.lax import lax as lax_internal

ROUNDING, EPISODES = sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 10
exact_dot = lax_internal.dot_general


def to_tf32(x):
    """Round float32 to 10 mantissa bits (round half up on the dropped 13 bits)."""
    if x.dtype != jnp.float32:
        return x
    bits = jax.lax.bitcast_convert_type(x, jnp.uint32)
    bits = (bits + jnp.uint32(0x1000)) & jnp.uint32(0xFFFFE000)
    return jax.lax.bitcast_convert_type(bits, jnp.float32)


def tf32_dot(lhs, rhs, *args, **kwargs):
    return exact_dot(to_tf32(jnp.asarray(lhs)), to_tf32(jnp.asarray(rhs)), *args, **kwargs)


if ROUNDING == "tf32":
    lax_internal.dot_general = tf32_dot
    jax.lax.dot_general = tf32_dot

import envs  # noqa: E402  (after the patch, so the env's modules see it)
from metadt_jax.collect.rollout import random_policy, rollout_episode  # noqa: E402

env = envs.make("walker_param")
tasks = jax.tree.map(jnp.asarray, env.task_split().tasks)


def episode(key, task):
    """The data stage's uniform-random episode (its R_random): (return, all obs finite)."""
    traj = rollout_episode(env, random_policy(env), None, task, key)
    return traj.rewards.sum(), jnp.isfinite(traj.next_observations).all()


# At most 10 episodes per task in one call: one XLA:CPU program of thousands of MJX episodes
# stalled on this 2-core machine (metadt_jax/collect/build_datasets.py caps its calls too).
run = jax.jit(jax.vmap(jax.vmap(episode, in_axes=(0, None))))
keys = jax.random.split(jax.random.key(1), (50, EPISODES))
calls = [run(keys[:, i:i + 10], tasks) for i in range(0, EPISODES, 10)]
returns, finite = (np.concatenate([np.asarray(c[j]) for c in calls], 1) for j in (0, 1))
print(f"{ROUNDING}, {EPISODES} episodes per task: tasks with a non-finite episode "
      f"{np.where(~finite.all(1))[0].tolist()}, non-finite episodes {int((~finite).sum())} of "
      f"{finite.size}, mean return of the finite ones "
      f"{float(returns[finite].mean()):.1f}")
