import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import TASK_SPLIT_SEED, UnknownNameError


@pytest.fixture(scope="module")
def env():
    return envs.make("point_robot")


def test_make_unknown_name_lists_registered():
    with pytest.raises(UnknownNameError, match="point_robot"):
        envs.make("pointrobot")


def test_dims(env):
    assert (env.obs_dim, env.act_dim, env.episode_len) == (2, 2, 20)
    assert (env.n_train_tasks, env.n_test_tasks) == (45, 5)


def test_dynamics_and_reward_by_hand(env):
    task = {"goal": jnp.array([0.5, -0.2])}
    s = env.reset(jax.random.key(0), task)
    np.testing.assert_allclose(s.obs, [0.0, 0.0])
    s = env.step(s, jnp.array([0.05, 0.3]))            # second component clipped to 0.1
    np.testing.assert_allclose(s.obs, [0.05, 0.1], atol=1e-7)
    np.testing.assert_allclose(s.reward, -np.hypot(0.05 - 0.5, 0.1 + 0.2), rtol=1e-6)
    s = env.step(s, jnp.array([-1.0, -0.02]))
    np.testing.assert_allclose(s.obs, [-0.05, 0.08], atol=1e-7)
    np.testing.assert_allclose(s.reward, -np.hypot(-0.05 - 0.5, 0.08 + 0.2), rtol=1e-6)
    assert int(s.t) == 2 and not bool(s.done)


def test_done_at_horizon(env):
    task = {"goal": jnp.zeros(2)}
    s = env.reset(jax.random.key(0), task)
    for _ in range(20):
        assert not bool(s.done)
        s = env.step(s, jnp.zeros(2))
    assert bool(s.done)


def test_jit_vmap_over_tasks(env):
    tasks = env.sample_tasks(jax.random.key(1), 8)
    assert tasks["goal"].shape == (8, 2)
    assert float(jnp.abs(tasks["goal"]).max()) <= 1.0
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), 8), tasks)
    actions = jnp.tile(jnp.array([0.1, 0.1]), (8, 1))
    nxt = jax.jit(jax.vmap(env.step))(states, actions)
    np.testing.assert_allclose(nxt.reward, -jnp.linalg.norm(0.1 - tasks["goal"], axis=-1),
                               rtol=1e-6)


def test_task_split_fixed_and_disjoint(env):
    a, b = env.task_split(), env.task_split()
    assert a.seed == TASK_SPLIT_SEED
    np.testing.assert_array_equal(a.tasks["goal"], b.tasks["goal"])
    assert set(a.train_ids) & set(a.test_ids) == set()
    assert len(a.train_ids) == 45 and len(a.test_ids) == 5
    assert a.to_json()["test_ids"] == [45, 46, 47, 48, 49]
