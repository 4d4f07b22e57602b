"""MJX locomotion envs: one compiled, vmapped 200-step rollout per env (module-scoped; Cheetah-Dir
reads Cheetah-Vel's physics with its own rewards), and every check reads from it: dims,
NaN-free episodes, reward formulas by hand, physics parity with CPU MuJoCo, and per-task
dynamics for hopper/walker."""
from typing import NamedTuple

import jax
import mujoco
import numpy as np
import pytest

import envs

DIMS = {"cheetah_vel": (20, 6), "cheetah_dir": (20, 6), "ant_dir": (27, 8),
        "hopper_param": (11, 3), "walker_param": (17, 6)}
N_TASKS = 8
# Parity: MJX (float32) vs CPU mj_step (float64) after one env step (frame_skip substeps);
# measured here: 1.5e-7 to 6.5e-7 in qpos.
PARITY_ATOL = 1e-5


def _rollout(env, tasks, actions, key):
    """Every task from the same reset key, with the same actions: [task, T, ...] records."""
    def one(task):
        state = env.reset(key, task)

        def step(state, action):
            nxt = env.step(state, action)
            rec = dict(obs=state.obs, reward=nxt.reward, done=nxt.done,
                       qpos=state.physics.qpos, qvel=state.physics.qvel,
                       next_qpos=nxt.physics.qpos, next_qvel=nxt.physics.qvel)
            return nxt, rec

        return jax.lax.scan(step, state, actions)[1]

    return jax.jit(jax.vmap(one))(tasks)


class _Physics(NamedTuple):
    qpos: jax.Array   # what the reward functions read of a physics state


def _shared_physics_records(env, tasks, actions, rec):
    """Cheetah-Dir's records from Cheetah-Vel's rollout: one model, observation and step
    (CheetahBase), so only the rewards differ, and those come from Cheetah-Dir's own reward
    function applied to every step's states. One MJX compile fewer than a rollout of its own."""
    reward = jax.vmap(jax.vmap(env.reward, in_axes=(0, 0, 0, None)), in_axes=(0, 0, None, 0))
    rewards = reward(_Physics(rec["qpos"]), _Physics(rec["next_qpos"]), actions, tasks)
    return dict(rec, reward=np.asarray(rewards))


@pytest.fixture(scope="module")
def cheetah_vel_records():
    return _records(envs.make("cheetah_vel"))


def _records(env):
    tasks = env.sample_tasks(jax.random.key(0), N_TASKS)
    actions = jax.random.uniform(jax.random.key(1), (env.episode_len, env.act_dim),
                                 minval=-1.0, maxval=1.0)
    rec = jax.tree.map(np.asarray, _rollout(env, tasks, actions, jax.random.key(2)))
    return env, jax.tree.map(np.asarray, tasks), np.asarray(actions), rec


@pytest.fixture(scope="module", params=sorted(DIMS))
def rollout(request):
    if request.param == "cheetah_dir":
        env = envs.make("cheetah_dir")
        vel_env, _, actions, rec = request.getfixturevalue("cheetah_vel_records")
        # What the sharing rests on: the same model file, frame skip, reset, step and
        # observation code; only the reward is Cheetah-Dir's own.
        assert (env.xml, env.frame_skip) == (vel_env.xml, vel_env.frame_skip)
        for method in ("reset", "step", "observe"):
            assert getattr(type(env), method) is getattr(type(vel_env), method), method
        tasks = jax.tree.map(np.asarray, env.sample_tasks(jax.random.key(0), N_TASKS))
        return env, tasks, actions, _shared_physics_records(env, tasks, actions, rec)
    if request.param == "cheetah_vel":
        return request.getfixturevalue("cheetah_vel_records")
    return _records(envs.make(request.param))


def test_dims_and_no_nan(rollout):
    env, _, _, rec = rollout
    assert (env.obs_dim, env.act_dim) == DIMS[env.name]
    assert env.episode_len == 200
    assert rec["obs"].shape == (N_TASKS, 200, env.obs_dim)
    for name, value in rec.items():
        assert np.isfinite(value).all(), name
    assert rec["done"][:, -1].all() and not rec["done"][:, :-1].any()


def _hand_reward(env, tasks, actions, rec):
    dx = (rec["next_qpos"][..., 0] - rec["qpos"][..., 0]) / env.dt
    ctrl = np.sum(np.square(actions), -1)[None]
    if env.name == "cheetah_vel":
        return -np.abs(dx - tasks["velocity"][:, None]) - 0.05 * ctrl
    if env.name == "cheetah_dir":
        return tasks["direction"][:, None] * dx - 0.05 * ctrl
    if env.name == "ant_dir":
        dxy = (rec["next_qpos"][..., :2] - rec["qpos"][..., :2]) / env.dt
        angle = tasks["angle"][:, None]
        return dxy[..., 0] * np.cos(angle) + dxy[..., 1] * np.sin(angle) - 0.5 * ctrl + 1.0
    return dx + 1.0 - 1e-3 * ctrl


def test_reward_formula_by_hand(rollout):
    env, tasks, actions, rec = rollout
    np.testing.assert_allclose(rec["reward"], _hand_reward(env, tasks, actions, rec),
                               rtol=1e-4, atol=1e-4)


def test_observation_layout(rollout):
    env, _, _, rec = rollout
    obs, qpos, qvel = rec["obs"], rec["qpos"], rec["qvel"]
    if env.name.startswith("cheetah"):
        np.testing.assert_allclose(obs[..., :8], qpos[..., 1:], atol=1e-6)
        np.testing.assert_allclose(obs[..., 8:17], qvel, atol=1e-6)
    elif env.name == "ant_dir":
        np.testing.assert_allclose(obs, np.concatenate([qpos[..., 2:], qvel], -1), atol=1e-6)
    else:
        np.testing.assert_allclose(obs, np.concatenate([qpos[..., 1:], np.clip(qvel, -10, 10)],
                                                       -1), atol=1e-6)


def test_physics_parity_with_cpu_mujoco(rollout):
    env, tasks, actions, rec = rollout
    task0 = jax.tree.map(lambda x: x[0], tasks)
    model = env.mj_model_for_task(task0) if hasattr(env, "mj_model_for_task") else env.mj_model
    data = mujoco.MjData(model)
    worst = 0.0
    for t in (0, 1, 50, 120):
        data.qpos[:], data.qvel[:] = rec["qpos"][0, t], rec["qvel"][0, t]
        data.ctrl[:] = np.clip(actions[t], -1, 1)
        for _ in range(env.frame_skip):
            mujoco.mj_step(model, data)
        worst = max(worst, float(np.abs(data.qpos - rec["next_qpos"][0, t]).max()))
    print(f"{env.name} parity worst |dqpos| {worst:.2e}")
    assert worst < PARITY_ATOL, worst


def test_tasks_differ_as_they_should(rollout):
    env, _, _, rec = rollout
    spread = np.abs(rec["next_qpos"] - rec["next_qpos"][:1]).max()
    if env.name in ("hopper_param", "walker_param"):
        # Same state, same actions, different physics: different trajectories.
        assert spread > 1e-2
        first_step = np.abs(rec["next_qpos"][:, 0] - rec["next_qpos"][:1, 0]).max()
        assert first_step > 1e-6
    else:
        # Reward-parameterised: identical physics, different rewards.
        assert spread < 1e-5
        assert np.abs(rec["reward"] - rec["reward"][:1]).max() > 1e-3


def test_ant_dir_ood_split():
    """Paper App. G: train directions in [0, 1.5π], test directions in [1.5π, 2π)."""
    split = envs.make("ant_dir_ood").task_split()
    angles = np.asarray(split.tasks["angle"])
    assert angles[split.train_ids].max() <= 1.5 * np.pi
    assert angles[split.test_ids].min() >= 1.5 * np.pi and angles[split.test_ids].max() < 2 * np.pi
    assert len(split.train_ids) == 45 and len(split.test_ids) == 5


@pytest.mark.parametrize("precision, expected", [("highest", "HIGHEST"), ("default", "DEFAULT")])
def test_physics_is_traced_at_its_matmul_precision(precision, expected):
    """Every matrix product of reset and step carries the env's precision ("highest" by
    default: TF32 made Walker-Param diverge on GPU), whatever the caller's default is."""
    env = envs.make("walker_param", matmul_precision=precision)
    task = jax.tree.map(lambda x: x[0], env.sample_tasks(jax.random.key(0), 1))
    state = jax.eval_shape(env.reset, jax.random.key(1), task)     # traced, not run
    for jaxpr in (jax.make_jaxpr(env.reset)(jax.random.key(1), task),
                  jax.make_jaxpr(env.step)(state, np.zeros(env.act_dim, np.float32))):
        dots = [e for e in _equations(jaxpr.jaxpr) if e.primitive.name == "dot_general"]
        assert dots
        for eqn in dots:
            assert {p.name for p in eqn.params["precision"]} == {expected}


def _equations(jaxpr):
    """Every equation of a jaxpr, those of its sub-jaxprs (loops, conds) included."""
    for eqn in jaxpr.eqns:
        yield eqn
        for value in eqn.params.values():
            for sub in value if isinstance(value, (tuple, list)) else (value,):
                if hasattr(sub, "jaxpr"):
                    yield from _equations(getattr(sub.jaxpr, "jaxpr", sub.jaxpr))
                elif hasattr(sub, "eqns"):
                    yield from _equations(sub)


def test_matmul_precision_is_checked():
    with pytest.raises(ValueError, match="matmul_precision must be one of highest, default"):
        envs.make("hopper_param", matmul_precision="tf32")
