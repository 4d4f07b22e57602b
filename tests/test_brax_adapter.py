"""envs.brax_adapter: one task of an MJX env as a brax env. Under jax.jit and brax's vmapping
wrappers (VmapWrapper over reset keys for a fixed Cheetah-Vel task;
DomainRandomizationVmapWrapper, brax's VmapWrapper for per-task physics, over Hopper-Param's
tasks) its observations, rewards and done flags equal our env's for the same keys, tasks and
actions; brax's own PPO trains on it with finite losses. One compiled program per env: ours
and the adapter's rollouts side by side."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers.training import DomainRandomizationVmapWrapper, VmapWrapper
from brax.training.agents.ppo import train as ppo

import envs
from envs.brax_adapter import TaskEnv, brax_trainer_compat, task_randomization

N_KEYS, N_STEPS = 3, 6
DYNAMICS = ("hopper_param", "walker_param")


def _test_tasks(env, n):
    split = env.task_split()
    return jax.tree.map(np.asarray, split.select(split.test_ids[:n]))


def _side_by_side(env, tasks, keys, actions):
    """Records ([T + 1, key] obs, rewards, dones) of ours and of the adapter for `actions`
    [T, key, act], from one compiled program: (ours, the adapter's). On dynamics envs the
    adapter is DomainRandomizationVmapWrapper over the tasks (env i with key i and task i),
    on the others VmapWrapper(TaskEnv(env, task 0)) over the keys; ours is vmapped over the
    same (key, task) pairs."""
    task0 = jax.tree.map(lambda x: x[0], tasks)
    if env.name in DYNAMICS:
        ours_tasks = tasks
        brax_env = DomainRandomizationVmapWrapper(TaskEnv(env, task0),
                                                  task_randomization(env, tasks))
    else:
        ours_tasks = jax.tree.map(lambda x: jnp.repeat(x[None], keys.shape[0], 0), task0)
        brax_env = VmapWrapper(TaskEnv(env, task0))

    def records(*states):
        return tuple((s.obs, s.reward, s.done) for s in states)

    def program(keys, actions):
        starts = (jax.vmap(env.reset)(keys, ours_tasks), brax_env.reset(keys))

        def step(states, action):
            nxt = (jax.vmap(env.step)(states[0], action), brax_env.step(states[1], action))
            return nxt, records(*nxt)

        return records(*starts), jax.lax.scan(step, starts, actions)[1]

    first, rest = jax.tree.map(np.asarray, jax.jit(program)(keys, actions))
    return jax.tree.map(lambda f, r: np.concatenate([f[None], r]), first, rest)


@pytest.fixture(scope="module", params=["cheetah_vel", "hopper_param"])
def side_by_side(request):
    env = envs.make(request.param)
    tasks = _test_tasks(env, N_KEYS)
    if env.name in DYNAMICS:   # one reset key for all: the rows differ by their physics only
        keys = jnp.stack([jax.random.PRNGKey(0)] * N_KEYS)
    else:                      # raw keys, as brax passes them
        keys = jax.random.split(jax.random.PRNGKey(0), N_KEYS)
    actions = np.asarray(jax.random.uniform(jax.random.PRNGKey(1),
                                            (N_STEPS, N_KEYS, env.act_dim), minval=-1,
                                            maxval=1))
    return env, _side_by_side(env, tasks, keys, actions)


def test_same_observations_rewards_and_dones(side_by_side):
    env, ((obs, reward, done), (brax_obs, brax_reward, brax_done)) = side_by_side
    assert obs.shape == (N_STEPS + 1, N_KEYS, env.obs_dim)
    assert np.isfinite(obs).all() and np.isfinite(reward).all()
    np.testing.assert_array_equal(brax_obs, obs)
    np.testing.assert_array_equal(brax_reward, reward)
    np.testing.assert_array_equal(brax_done, done.astype(np.float32))
    assert not done.any()                                        # horizon 200 > N_STEPS
    if env.name in DYNAMICS:
        # Each env of the domain-randomisation wrapper runs its own task's physics: from one
        # start, under the same actions, tasks 1 and 2 end elsewhere than task 0.
        np.testing.assert_array_equal(obs[0, 1:], obs[0, :1].repeat(N_KEYS - 1, 0))
        assert not np.allclose(obs[-1, 1:], obs[-1, :1])


def test_brax_ppo_trains_on_one_cheetah_vel_task():
    env = envs.make("cheetah_vel")
    task = jax.tree.map(lambda x: x[0], _test_tasks(env, 1))
    # 300 env steps: 15 updates of 4 envs x 5 steps; episodes of 50 steps reset on their own
    # (AutoResetWrapper). Its metrics are the last update's losses (no evaluation rollouts:
    # another program to compile).
    with brax_trainer_compat():
        _, params, metrics = ppo.train(TaskEnv(env, task), num_timesteps=300,
                                       episode_length=50, num_envs=4, batch_size=4,
                                       num_minibatches=1, unroll_length=5,
                                       num_updates_per_batch=1, num_evals=1, run_evals=False,
                                       seed=0)
    losses = {k: float(v) for k, v in metrics.items() if k.endswith("_loss")}
    assert set(losses) == {"training/total_loss", "training/policy_loss", "training/v_loss",
                           "training/entropy_loss"}, metrics
    assert all(np.isfinite(v) for v in losses.values()) and losses["training/v_loss"] > 0
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(params))
    assert not hasattr(jax, "device_put_replicated")      # the shim is gone after the block


def test_adapter_properties_and_bad_input():
    env = envs.make("cheetah_vel")
    brax_env = TaskEnv(env, jax.tree.map(lambda x: x[0], _test_tasks(env, 1)))
    assert (brax_env.observation_size, brax_env.action_size) == (env.obs_dim, env.act_dim)
    assert brax_env.dt == env.dt and brax_env.backend == "mjx"
    with pytest.raises(ValueError, match="TaskEnv adapts the MJX envs; point_robot"):
        TaskEnv(envs.make("point_robot"), {"goal": np.zeros(2)})
    with pytest.raises(ValueError, match="are not model parameters"):
        task_randomization(env, _test_tasks(env, 2))
