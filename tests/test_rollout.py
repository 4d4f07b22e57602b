"""Episode jobs (metadt_jax/collect/rollout.py): the same episodes as `rollout_episodes`, in
any grouping."""
import jax
import jax.numpy as jnp
import numpy as np

import envs
from metadt_jax.collect.rollout import (concat_jobs, episodes_of, make_job_runner, make_jobs,
                                        random_policy, rollout_episodes, run_jobs)
from metadt_jax.collect.sac import Actor, make_policy
from metadt_jax.configs import resolve


def test_jobs_give_each_request_its_rollout_episodes():
    """Three requests of 5 episodes (two actors, one uniform-random) as jobs of 2 episodes
    (the sixth episode of each request is padding) run 4 jobs a call (the third call padded):
    every request gets exactly the episodes `rollout_episodes` gives it from its key."""
    env = envs.make("point_robot")
    cfg = resolve("point_robot", "smoke").sac
    policy = make_policy(env, cfg)
    actors = jax.vmap(lambda k: Actor(cfg.hidden, 2).init(k, jnp.zeros(2)))(
        jax.random.split(jax.random.key(0), 3))
    tasks = jax.tree.map(lambda x: jnp.asarray(x[:3]), env.task_split().tasks)
    keys = jax.random.split(jax.random.key(1), 3)
    random = jnp.array([False, True, False])
    jobs = make_jobs(actors, tasks, keys, random, 5, 2)
    assert jobs.keys.shape[:2] == (9, 2) and jobs.random.tolist() == [0, 0, 0, 1, 1, 1, 0, 0, 0]
    # Split in two lists and joined again: concatenation keeps the jobs' order.
    first, rest = (jax.tree.map(lambda x: x[s], jobs) for s in (slice(0, 4), slice(4, None)))
    jobs = concat_jobs(first, rest)
    runner = make_job_runner(env, policy)
    traj = run_jobs(runner, jobs, 4)
    assert runner._cache_size() == 1 and traj.rewards.shape == (9, 2, env.episode_len)
    for a in range(3):
        pick = lambda x: jax.tree.map(lambda y: y[a], x)
        want = rollout_episodes(env, random_policy(env) if random[a] else policy, pick(actors),
                                pick(tasks), keys[a], 5)
        for got_field, want_field in zip(traj, want):
            np.testing.assert_allclose(episodes_of(got_field, 3, 5)[a], want_field, rtol=1e-6,
                                       atol=1e-7)
    # A reduction of every call: per-episode returns, [jobs, E].
    returns = run_jobs(runner, jobs, 4, lambda t: t.rewards.sum(-1))
    np.testing.assert_allclose(returns, traj.rewards.sum(-1), rtol=1e-6)
