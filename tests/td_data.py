"""Tiny training-task arrays [task, episode, T, dim] for the TD-baseline tests."""
import jax.numpy as jnp
import numpy as np


def tiny_td_data(n_tasks: int, n_episodes: int = 2, T: int = 5) -> dict:
    r = np.random.default_rng(0)
    return {"observations": jnp.asarray(r.normal(size=(n_tasks, n_episodes, T, 2)), jnp.float32),
            "actions": jnp.asarray(r.uniform(-0.1, 0.1, (n_tasks, n_episodes, T, 2)),
                                   jnp.float32),
            "rewards": jnp.asarray(-r.uniform(size=(n_tasks, n_episodes, T)), jnp.float32),
            "next_observations": jnp.asarray(r.normal(size=(n_tasks, n_episodes, T, 2)),
                                             jnp.float32),
            "terminals": jnp.zeros((n_tasks, n_episodes, T), bool)}
