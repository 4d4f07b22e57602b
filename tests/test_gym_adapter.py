import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from envs.gym_adapter import GymnasiumEnv


@pytest.mark.parametrize("name", ["point_robot", "cheetah_vel"])
def test_passes_gymnasium_env_checker(name):
    env = GymnasiumEnv(name)
    check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert obs.shape == (env.jax_env.obs_dim,) and obs.dtype == np.float32
    steps, truncated = 0, False
    while not truncated and steps < 5:
        obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        steps += 1
        assert not terminated and np.isfinite(reward)


def test_point_robot_episode_is_the_jax_env():
    env = GymnasiumEnv("point_robot", task={"goal": np.array([0.5, 0.0], np.float32)})
    obs, _ = env.reset(seed=0)
    np.testing.assert_allclose(obs, [0.0, 0.0])
    total, truncated, n = 0.0, False, 0
    while not truncated:
        obs, reward, _, truncated, _ = env.step(np.array([0.1, 0.0], np.float32))
        total += reward
        n += 1
    assert n == 20
    # x moves 0.1 per step until 0.5, then overshoots: r_t = -|0.1 t - 0.5|.
    np.testing.assert_allclose(total, -sum(abs(0.1 * t - 0.5) for t in range(1, 21)), rtol=1e-5)
