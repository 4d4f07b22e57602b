"""The report's per-task record (`metadt_jax.data.traces`) and the envs' trace functions, by
hand: which observation entries each env's series read (checked against MuJoCo's own state on
CPU), the median data episode, and the record's reference returns."""
import jax
import mujoco
import numpy as np
import pytest

import envs
from metadt_jax.data.dataset import make_dataset
from metadt_jax.data.traces import (dataset_traces, episode_traces, median_episode, rounded,
                                    per_task_record)


def _mujoco_observation(env, rng):
    """(observation, qpos, qvel) of a random state of env's model, computed by MuJoCo on CPU
    (env.observe reads numpy MjData fields as it reads MJX's)."""
    data = mujoco.MjData(env.mj_model)
    data.qpos[:] = env.mj_model.qpos0 + rng.uniform(-0.3, 0.3, env.mj_model.nq)
    data.qvel[:] = rng.uniform(-3.0, 3.0, env.mj_model.nv)
    mujoco.mj_forward(env.mj_model, data)
    return np.asarray(env.observe(data)), data.qpos.copy(), data.qvel.copy()


@pytest.mark.parametrize("name", ["cheetah_vel", "cheetah_dir", "ant_dir", "hopper_param",
                                  "walker_param"])
def test_mjx_traces_read_the_state_they_name(name):
    env, rng = envs.make(name), np.random.default_rng(0)
    obs, qpos, qvel = zip(*[_mujoco_observation(env, rng) for _ in range(3)])
    obs, qpos, qvel = np.stack(obs), np.stack(qpos), np.stack(qvel)          # [3, ...]
    task = {k: np.asarray(v)[0] for k, v in env.sample_tasks(jax.random.key(1), 1).items()}
    trace = env.trace(obs, task)
    if name == "ant_dir":
        heading = qvel[:, :2] @ np.array([np.cos(task["angle"]), np.sin(task["angle"])])
        np.testing.assert_allclose(trace["heading velocity"], heading, rtol=1e-6)
    else:
        np.testing.assert_allclose(trace["forward velocity"], qvel[:, 0], rtol=1e-6)
    if name in ("hopper_param", "walker_param"):
        np.testing.assert_allclose(trace["height"], qpos[:, 1], rtol=1e-6)
    targets = env.trace_targets(task)
    assert targets == ({"forward velocity": task["velocity"]} if name == "cheetah_vel" else {})


def test_point_robot_trace_is_the_path_to_the_goal():
    env = envs.make("point_robot")
    obs = np.array([[0.0, 0.0], [0.1, -0.05], [0.2, 0.0]])
    task = {"goal": np.array([0.5, 0.4])}
    np.testing.assert_array_equal(env.trace(obs, task)["position"], obs)
    np.testing.assert_array_equal(env.trace_targets(task)["position"], [0.5, 0.4])


def _dataset(env, rewards):
    """A dataset of point_robot with given rewards [task, episode, T] and observations that
    name their (task, episode, t): obs[..., 0] = 100 task + 10 episode + t."""
    n_tasks, n_episodes, T = rewards.shape
    i, e, t = np.meshgrid(np.arange(n_tasks), np.arange(n_episodes), np.arange(T + 1),
                          indexing="ij")
    states = np.stack([100 * i + 10 * e + t, np.zeros_like(t)], -1).astype(np.float32)
    arrays = {"observations": states[:, :, :-1], "next_observations": states[:, :, 1:],
              "actions": np.zeros((n_tasks, n_episodes, T, 2)), "rewards": rewards,
              "terminals": np.zeros(rewards.shape, bool)}
    split = {"seed": 0, "train_ids": [0], "test_ids": [1, 2], "tasks": {}}
    return make_dataset(arrays, env=env, dataset_type="medium", split_json=split,
                        generator={"hash": "x"},
                        extra={"sac": {"random_return": [-9.0, -8.0, -7.0],
                                       "expert_return": [-1.0, -2.0, -3.0]}})


def test_median_episode_and_its_trace_by_hand():
    env = envs.make("point_robot")
    # Returns per (task, episode): task 1 -> [3, 1, 2, 5] (median, lower middle: 2 at episode
    # 2), task 2 -> [4, 4, 0, 9] (sorted 0, 4, 4, 9 -> the first 4, episode 0).
    rewards = np.zeros((3, 4, 3), np.float32)
    rewards[1, :, 0] = [3, 1, 2, 5]
    rewards[2, :, 0] = [4, 4, 0, 9]
    data = _dataset(env, rewards)
    np.testing.assert_array_equal(median_episode(data, np.array([1, 2])), [2, 0])
    tasks = {"goal": np.zeros((2, 2))}
    path = dataset_traces(env, data, np.array([1, 2]), tasks)["position"]   # [task, T + 1, 2]
    np.testing.assert_array_equal(path[0, :, 0], [120, 121, 122, 123])
    np.testing.assert_array_equal(path[1, :, 0], [200, 201, 202, 203])


def test_episode_traces_keep_leading_axes():
    env = envs.make("point_robot")
    obs = np.arange(2 * 3 * 5 * 2, dtype=float).reshape(2, 3, 5, 2)        # [S, task, T+1, 2]
    traces = episode_traces(env, obs, {"goal": np.zeros((3, 2))})
    np.testing.assert_array_equal(traces["position"], obs)


def test_test_task_record_by_hand():
    env = envs.make("point_robot")
    rewards = np.zeros((3, 2, 3), np.float32)
    rewards[1] = [[-1, -1, -1], [-2, -2, -2]]       # returns -3, -6: mean -4.5
    rewards[2] = [[-0.5, 0, 0], [0, 0, -1.5]]       # -0.5, -1.5: mean -1.0
    data = _dataset(env, rewards)
    tasks = {"goal": np.array([[0.5, 0.5], [-0.25, 1.0]])}
    shown_obs = np.zeros((2, 2, 4, 2)) + np.arange(4)[:, None] * 0.123456789   # [S, task, T+1]
    shown_rewards = -np.ones((2, 2, 3)) / 3
    record = per_task_record(env, shown_obs, shown_rewards, 1, tasks, np.array([1, 2]), data,
                              None)
    assert record["data_return"] == [-4.5, -1.0]
    assert record["expert_return"] is None
    assert record["expert_score"] == [-2.0, -3.0] and record["random_return"] == [-8.0, -7.0]
    assert record["tasks"] == {"goal": [[0.5, 0.5], [-0.25, 1.0]]}
    traces = record["traces"]
    assert traces["episode"] == 1 and traces["expert"] is None
    assert traces["targets"] == {"position": [[0.5, 0.5], [-0.25, 1.0]]}
    # Five significant digits: 3 x 0.123456789 = 0.370370367 -> 0.37037.
    assert traces["agent"]["position"][1][0][3] == [0.37037, 0.37037]
    assert traces["agent_reward"][0][0] == [-0.33333] * 3
    assert traces["agent_target_return"] is None        # a family without a return token
    g_star = np.full((2, 2, 3), -4.123456)
    assert per_task_record(env, shown_obs, shown_rewards, 1, tasks, np.array([1, 2]), data,
                           None, g_star)["traces"]["agent_target_return"][1][0] == [-4.1235] * 3
    assert rounded(np.array([123456.7, -0.000123456])) == [123460.0, -0.00012346]
