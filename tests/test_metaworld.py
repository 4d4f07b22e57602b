"""Meta-World through the host callback: same trajectory as driving the env directly, under
jit and vmap; goal hidden; re-run steps idempotent; slots recycled; a dead worker reported."""
import os
import signal

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.metaworld_env import (PoolFull, WorkerDied, WorkerPool, episode_seed,
                                worker_failure)
from metadt_jax.core.errors import error_line
from envs.metaworld_worker import HORIZON, make_tasks

STEPS = 25


@pytest.fixture(scope="module")
def reach():
    return envs.make("reach", n_workers=2)


def _rollout(env, actions):
    def run(task, key):
        state = env.reset(key, task)

        def step(state, a):
            state = env.step(state, a)
            return state, (state.obs, state.reward)
        return jax.lax.scan(step, state, actions)[1]
    return run


def test_matches_direct_metaworld_under_jit_and_vmap(reach):
    tasks = jax.tree.map(jnp.asarray, reach.task_split().select([0, 17]))
    keys = jax.random.split(jax.random.key(0), (2, 2))
    actions = jax.random.uniform(jax.random.key(1), (STEPS, 4), minval=-1, maxval=1)
    run = _rollout(reach, actions)
    obs, rewards = jax.jit(jax.vmap(lambda t, ks: jax.vmap(lambda k: run(t, k))(ks)))(tasks, keys)
    assert obs.shape == (2, 2, STEPS, 39) and rewards.shape == (2, 2, STEPS)
    env_class, mw_tasks = make_tasks("reach-v3", 2024)
    for i, task_id in ((0, 0), (1, 17)):
        for j in range(2):
            direct = env_class()
            direct.set_task(mw_tasks[task_id])
            direct.reset(seed=int(episode_seed(keys[i, j])))
            for t, a in enumerate(np.asarray(actions)):
                o, r, *_ = direct.step(a.astype(np.float32))
                np.testing.assert_allclose(obs[i, j, t, :36], o[:36], atol=1e-6)
                assert rewards[i, j, t] == pytest.approx(r, abs=1e-5)
    # Unbatched, under jit only.
    single = jax.jit(run)(jax.tree.map(lambda x: x[0], tasks), keys[0, 0])
    np.testing.assert_allclose(single[0], obs[0, 0], atol=1e-6)


def test_goal_is_hidden_and_tasks_differ(reach):
    tasks = jax.tree.map(jnp.asarray, reach.task_split().select([0, 1, 15]))
    states = jax.jit(jax.vmap(reach.reset, in_axes=(None, 0)))(jax.random.key(2), tasks)
    assert float(jnp.abs(states.obs[:, 36:]).max()) == 0.0
    assert reach.obs_dim == 39 and reach.act_dim == 4 and reach.episode_len == 500
    split = reach.task_split()
    assert len(split.train_ids) == 15 and len(split.test_ids) == 5
    # Different tasks: different object positions after reset with the same key.
    assert float(jnp.abs(states.obs[0] - states.obs[1]).max()) > 1e-3


def test_rerun_step_is_idempotent_and_slots_are_recycled():
    pool = WorkerPool("reach-v3", 1)
    try:
        slots, _ = pool.reset(np.array([0]), np.array([5]))
        a = np.zeros((1, 4), np.float32)
        first = pool.step(slots, np.array([0]), a)
        again = pool.step(slots, np.array([0]), a)            # the compiler re-ran a step
        np.testing.assert_array_equal(first[0], again[0])
        second = pool.step(slots, np.array([1]), a)
        assert not np.array_equal(first[0], second[0])
        with pytest.raises(RuntimeError, match="a step was skipped"):
            pool.step(slots, np.array([5]), a)
        # A finished episode's simulator serves the next reset.
        for t in range(2, HORIZON):
            pool.step(slots, np.array([t]), a)
        new_slots, _ = pool.reset(np.array([1]), np.array([6]))
        assert new_slots.tolist() == slots.tolist() and pool.next_slot == 1
    finally:
        pool.close()


def test_dead_worker_is_a_clear_error_not_a_hang():
    pool = WorkerPool("reach-v3", 1)
    try:
        slots, _ = pool.reset(np.array([0]), np.array([1]))
        os.kill(pool.procs[0].pid, signal.SIGKILL)
        pool.procs[0].wait(timeout=10)
        with pytest.raises(WorkerDied, match="died with exit code -9"):
            pool.step(slots, np.array([0]), np.zeros((1, 4), np.float32))
    finally:
        pool.close()


@pytest.mark.parametrize("name", ["sweep", "door_lock"])
def test_other_benchmarks_step(name):
    env = envs.make(name, n_workers=1)
    task = jax.tree.map(lambda x: jnp.asarray(x[0]), env.task_split().tasks)
    obs, rewards = jax.jit(_rollout(env, jnp.zeros((3, 4))))(task, jax.random.key(0))
    assert obs.shape == (3, 39) and np.isfinite(np.asarray(rewards)).all()
    assert float(jnp.abs(obs[:, 36:]).max()) == 0.0


def test_abandoned_episodes_are_recycled_when_the_pool_is_full():
    pool = WorkerPool("reach-v3", 1, max_slots=2)
    try:
        first, _ = pool.reset(np.array([0, 1]), np.array([1, 2]))     # two unfinished episodes
        third, _ = pool.reset(np.array([2]), np.array([3]))
        assert third[0] == first[0] and pool.next_slot == 2            # the oldest is reused
        pool.step(third, np.array([0]), np.zeros((1, 4), np.float32))
    finally:
        pool.close()


def test_dead_worker_inside_jit_surfaces_as_one_line():
    """The CLI prints `worker_failure`'s line for a worker that died under a jitted step."""
    from envs import metaworld_env
    shared = metaworld_env._POOLS.pop("reach-v3", None)     # this test kills its own pool
    if shared is not None:
        shared.close()
    env = envs.make("reach", n_workers=1)
    try:
        state = jax.jit(env.reset)(jax.random.key(0), {"task_id": jnp.int32(0)})
        os.kill(env.pool.procs[0].pid, signal.SIGKILL)
        env.pool.procs[0].wait(timeout=10)
        with pytest.raises(Exception) as info:
            jax.block_until_ready(jax.jit(env.step)(state, jnp.zeros(4)))
        cause = worker_failure(info.value)
        assert cause.startswith("WorkerDied: Meta-World worker 0") and "exit code -9" in cause
        assert error_line(info.value) == cause      # what run and sweep print
    finally:
        metaworld_env._POOLS.pop("reach-v3").close()


def test_episodes_of_one_batch_never_share_a_simulator():
    """More episodes at once than simulators is an error (it once silently gave two episodes
    one simulator); equal (task, seed) pairs in one batch get their own; a re-run reset
    keeps its simulators."""
    pool = WorkerPool("reach-v3", 1, max_slots=3)
    try:
        with pytest.raises(PoolFull, match="4 episodes reset at once, more than the 3 "
                                           "simulators"):
            pool.reset(np.array([0, 1, 2, 3]), np.array([1, 2, 3, 4]))
        twins, obs = pool.reset(np.array([0, 0]), np.array([7, 7]))
        assert twins[0] != twins[1] and np.array_equal(obs[0], obs[1])
        rerun, _ = pool.reset(np.array([0, 0]), np.array([7, 7]))
        assert sorted(rerun.tolist()) == sorted(twins.tolist()) and pool.next_slot == 2
        actions = np.array([[1, 0, 0, 0], [-1, 0, 0, 0]], np.float32)
        stepped, _ = pool.step(twins, np.array([0, 0]), actions)
        assert not np.array_equal(stepped[0], stepped[1])
        # Pool full (3 simulators, none finished): a batch of two recycles the two oldest
        # abandoned episodes, each once; the same (task, seed) after stepping is a new episode.
        pool.reset(np.array([1]), np.array([8]))
        again, _ = pool.reset(np.array([0, 2]), np.array([7, 9]))
        assert len(set(again.tolist())) == 2 and set(again.tolist()) <= set(twins.tolist())
    finally:
        pool.close()


def test_too_many_episodes_inside_jit_surface_as_one_line():
    from envs import metaworld_env
    shared = metaworld_env._POOLS.pop("reach-v3", None)
    if shared is not None:
        shared.close()
    metaworld_env._POOLS["reach-v3"] = WorkerPool("reach-v3", 1, max_slots=2)
    env = envs.make("reach")
    try:
        with pytest.raises(Exception) as info:
            jax.block_until_ready(jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(
                jax.random.split(jax.random.key(0), 3), {"task_id": jnp.int32(0)}))
        assert error_line(info.value) == ("PoolFull: Meta-World: 3 episodes reset at once, "
                                          "more than the 2 simulators of the pool; run at "
                                          "most 2 episodes at once")
    finally:
        metaworld_env._POOLS.pop("reach-v3").close()
