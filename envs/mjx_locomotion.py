"""Multi-task MuJoCo locomotion on MJX (paper App. B.1; formulas from the original code).

Reward-parameterised tasks (`cheetah_vel`, `cheetah_dir`, `ant_dir`) pass the task parameter
to the reward as data. Dynamics-parameterised tasks (`hopper_param`, `walker_param`) carry
their own body_mass, body_inertia, geom_friction and dof_damping; `step` swaps those leaves
into the shared `mjx.Model`, so under `vmap` one compiled program steps many physical systems
(a task pytree holds only these leaves, so vmapping over tasks batches them and shares the
rest of the model). MJX does not recompute derived quantities
(e.g. body_invweight0) from edited masses, and neither did the original (mujoco-py setters);
the CPU parity model `mj_model_for_task` is edited the same way.

Models: gymnasium's copies of the standard gym models (half_cheetah, ant, hopper, walker2d),
loaded as they are except hopper/walker's timestep, 0.004 as in the original's
rand_param_envs (gymnasium: 0.002), and, with the default physics="fast", capped solver
iterations and Euler instead of RK4 (`load_model`).
"""
from __future__ import annotations

import os
from typing import Dict

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs.base import TASK_SPLIT_SEED, Env, State, TaskSplit, check_task_count, on_cpu


def gym_model_path(name: str) -> str:
    import gymnasium
    return os.path.join(os.path.dirname(gymnasium.__file__), "envs", "mujoco", "assets", name)


# Solver settings of the "fast" physics (the default): at most 4 constraint-solver and 8
# line-search iterations (MuJoCo's defaults: 100 and 50) and the Euler integrator where the
# gym file asks for RK4 (ant, hopper, walker2d), as brax's MJX copies of these models do. On MJX
# a batched solver loop runs until the slowest env converges, and RK4 costs four dynamics
# evaluations per step; "exact" keeps the gym files' settings (README: deviations).
PHYSICS = ("fast", "exact")
FAST_SOLVER_ITERATIONS, FAST_LS_ITERATIONS = 4, 8

# The matmul precision the physics is traced under. MJX's dynamics are float32 matrix products
# (mass matrix, constraint Jacobians), which JAX's default precision runs in TF32 (10-bit
# mantissa) on Ampere and later GPUs. Under TF32 on an H200, Walker-Param (fast physics)
# diverged to NaN in the uniform-random episodes of 12 of its 50 tasks (100 episodes each) and
# in SAC's training on 23. On CPU, which computes in float32, random episodes stay finite;
# rounding the inputs of some of the products to TF32 there makes 3 tasks NaN. "highest"
# keeps the products in float32, as MuJoCo Playground advises for MJX on these GPUs. Only
# env.reset and env.step are scoped, so the networks' matmuls keep the backend's default;
# "default" gives the physics JAX's own choice too.
MATMUL_PRECISIONS = ("highest", "default")


def load_model(xml: str, timestep: float | None, physics: str) -> mujoco.MjModel:
    if physics not in PHYSICS:
        raise ValueError(f"physics must be one of {', '.join(PHYSICS)}; got {physics!r}")
    model = mujoco.MjModel.from_xml_path(gym_model_path(xml))
    if timestep is not None:
        model.opt.timestep = timestep
    if physics == "fast":
        model.opt.iterations = min(model.opt.iterations, FAST_SOLVER_ITERATIONS)
        model.opt.ls_iterations = min(model.opt.ls_iterations, FAST_LS_ITERATIONS)
        if model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4:
            model.opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
    return model


class MJXLocomotion(Env):
    """Shared machinery: model loading, reset noise, frame-skipped MJX stepping."""
    xml: str
    frame_skip: int
    timestep: float | None = None      # None: the model file's own
    uniform_qvel_noise: bool = False   # hopper/walker: qvel noise U(±scale); else scale·N(0, 1)
    reset_noise: float = 0.1
    action_high = 1.0
    simulator_choices = {"physics": PHYSICS, "matmul_precision": MATMUL_PRECISIONS}

    def __init__(self, physics: str = "fast", matmul_precision: str = "highest"):
        if matmul_precision not in MATMUL_PRECISIONS:
            raise ValueError(f"matmul_precision must be one of {', '.join(MATMUL_PRECISIONS)}; "
                             f"got {matmul_precision!r}")
        self.physics, self.matmul_precision = physics, matmul_precision
        model = load_model(self.xml, self.timestep, physics)
        self.mj_model = model
        self.mjx_model = mjx.put_model(model)
        self.dt = model.opt.timestep * self.frame_skip
        self.init_qpos = jnp.asarray(model.qpos0)
        self.init_qvel = jnp.zeros(model.nv)

    def simulator_settings(self) -> dict:
        return {"physics": self.physics, "matmul_precision": self.matmul_precision}

    # Per-task model leaves (none for reward-parameterised tasks).
    def task_model(self, task) -> mjx.Model:
        return self.mjx_model

    def reset(self, key, task):
        return self.reset_in(self.task_model(task), key, task)

    def step(self, state, action):
        return self.step_in(self.task_model(state.task), state, action)

    def reset_in(self, model: mjx.Model, key, task):
        """`reset` with the physics of `model`, an mjx.Model of this env's (`task_model`'s, or
        one with other parameters: brax's domain-randomisation wrapper swaps it)."""
        self.check_task(task)
        with jax.default_matmul_precision(self.matmul_precision):
            return self._reset(model, key, task)

    def step_in(self, model: mjx.Model, state, action):
        """`step` with the physics of `model` (see `reset_in`)."""
        self.check_action(action)
        with jax.default_matmul_precision(self.matmul_precision):
            return self._step(model, state, action)

    def _reset(self, model, key, task):
        k_pos, k_vel = jax.random.split(key)
        n = self.reset_noise
        qpos = self.init_qpos + jax.random.uniform(k_pos, self.init_qpos.shape, minval=-n,
                                                   maxval=n)
        if self.uniform_qvel_noise:
            qvel = self.init_qvel + jax.random.uniform(k_vel, self.init_qvel.shape, minval=-n,
                                                       maxval=n)
        else:
            qvel = self.init_qvel + n * jax.random.normal(k_vel, self.init_qvel.shape)
        data = mjx.forward(model, mjx.make_data(model).replace(qpos=qpos, qvel=qvel))
        return State(obs=self.observe(data), reward=jnp.zeros(()), done=jnp.array(False),
                     t=jnp.zeros((), jnp.int32), physics=data, task=task)

    def _step(self, model, state, action):
        action = jnp.clip(action, -self.action_high, self.action_high)
        before = state.physics
        data = jax.lax.fori_loop(0, self.frame_skip, lambda _, d: mjx.step(model, d),
                                 before.replace(ctrl=action))
        reward = self.reward(before, data, action, state.task)
        t = state.t + 1
        return State(obs=self.observe(data), reward=reward, done=t >= self.episode_len, t=t,
                     physics=data, task=state.task)

    def frame(self, state):
        return state.physics.qpos   # [nq]: what rendering a trajectory needs

    def x_velocity(self, before, after):
        return (after.qpos[0] - before.qpos[0]) / self.dt

    def observe(self, data) -> jax.Array:
        raise NotImplementedError

    def reward(self, before, after, action, task) -> jax.Array:
        raise NotImplementedError


class CheetahBase(MJXLocomotion):
    xml = "half_cheetah.xml"
    frame_skip = 5
    obs_dim, act_dim, episode_len = 20, 6, 200

    def __init__(self, physics: str = "fast", matmul_precision: str = "highest"):
        super().__init__(physics, matmul_precision)
        self.torso = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, "torso")

    def observe(self, data):
        # qpos[1:] (8), qvel (9), torso position (3: gym's get_body_com = data.xpos)
        return jnp.concatenate([data.qpos[1:], data.qvel, data.xpos[self.torso]])

    def trace(self, observations, task):
        # obs[8] = qvel[0], the root's forward velocity at the end of the step (the reward's
        # velocity is the step's mean, from the root's displacement).
        return {"forward velocity": np.asarray(observations)[:, 8]}


class CheetahVel(CheetahBase):
    name = "cheetah_vel"
    n_train_tasks, n_test_tasks = 45, 5

    def sample_tasks(self, key, n):
        return {"velocity": jax.random.uniform(key, (check_task_count(n),), minval=0.075,
                                               maxval=3.0)}

    def reward(self, before, after, action, task):
        return -jnp.abs(self.x_velocity(before, after) - task["velocity"]) - \
            0.05 * jnp.sum(jnp.square(action))

    def trace_targets(self, task):
        return {"forward velocity": np.asarray(task["velocity"])}


class CheetahDir(CheetahBase):
    name = "cheetah_dir"
    n_train_tasks, n_test_tasks = 2, 2

    def sample_tasks(self, key, n):
        del key  # the two directions, alternating: train (+1, -1), test (+1, -1)
        return {"direction": jnp.where(jnp.arange(check_task_count(n)) % 2 == 0, 1.0, -1.0)}

    def reward(self, before, after, action, task):
        return task["direction"] * self.x_velocity(before, after) - \
            0.05 * jnp.sum(jnp.square(action))


class AntDir(MJXLocomotion):
    name = "ant_dir"
    xml = "ant.xml"
    frame_skip = 5
    obs_dim, act_dim, episode_len = 27, 8, 200
    n_train_tasks, n_test_tasks = 45, 5

    def __init__(self, contact_cost_weight: float = 0.0, max_angle: float = 2 * np.pi,
                 physics: str = "fast", matmul_precision: str = "highest"):
        """contact_cost_weight: the gym term 5e-4·Σclip(cfrc_ext, -1, 1)² read zeros in the
        original, so its default is 0 here; > 0 computes it (mjx.rne_postconstraint).
        max_angle: directions U[0, max_angle) (the OOD split trains on [0, 1.5π])."""
        super().__init__(physics, matmul_precision)
        self.contact_cost_weight, self.max_angle = contact_cost_weight, max_angle

    def sample_tasks(self, key, n):
        return {"angle": jax.random.uniform(key, (check_task_count(n),), minval=0.0,
                                            maxval=self.max_angle)}

    def observe(self, data):
        return jnp.concatenate([data.qpos[2:], data.qvel])   # 13 + 14

    def trace(self, observations, task):
        # obs[13:15] = qvel[0:2], the torso's planar velocity, onto the task's direction.
        direction = np.stack([np.cos(task["angle"]), np.sin(task["angle"])])
        return {"heading velocity": np.asarray(observations)[:, 13:15] @ direction}

    def reward(self, before, after, action, task):
        velocity = (after.qpos[:2] - before.qpos[:2]) / self.dt
        direction = jnp.stack([jnp.cos(task["angle"]), jnp.sin(task["angle"])])
        reward = velocity @ direction - 0.5 * jnp.sum(jnp.square(action)) + 1.0
        if self.contact_cost_weight > 0:
            cfrc = mjx.rne_postconstraint(self.mjx_model, after).cfrc_ext
            reward -= self.contact_cost_weight * jnp.sum(jnp.square(jnp.clip(cfrc, -1, 1)))
        return reward


class AntDirOOD(AntDir):
    """The paper's out-of-distribution split (App. G): training directions U[0, 1.5π],
    test directions U[1.5π, 2π]."""
    name = "ant_dir_ood"
    train_max_angle = 1.5 * np.pi

    def task_split(self, seed: int = TASK_SPLIT_SEED) -> TaskSplit:
        def draw():
            k_train, k_test = jax.random.split(jax.random.key(seed))
            train = jax.random.uniform(k_train, (self.n_train_tasks,),
                                       maxval=self.train_max_angle)
            test = jax.random.uniform(k_test, (self.n_test_tasks,), minval=self.train_max_angle,
                                      maxval=2 * np.pi)
            return {"angle": jnp.concatenate([train, test])}
        n = self.n_train_tasks + self.n_test_tasks
        return TaskSplit(tasks=on_cpu(draw),
                         train_ids=np.arange(self.n_train_tasks),
                         test_ids=np.arange(self.n_train_tasks, n), seed=seed)


PARAM_FIELDS = {"body_mass": 1.5, "body_inertia": 1.5, "geom_friction": 1.5, "dof_damping": 1.3}


class ParamBase(MJXLocomotion):
    """Hopper/Walker with per-task physics: every element of body_mass, body_inertia and
    geom_friction times 1.5^u, of dof_damping times 1.3^u, u ~ U[-3, 3] per element."""
    frame_skip = 4
    timestep = 0.004
    uniform_qvel_noise = True
    reset_noise = 0.005
    episode_len = 200
    n_train_tasks, n_test_tasks = 45, 5

    def sample_tasks(self, key, n):
        n = check_task_count(n)
        keys = jax.random.split(key, len(PARAM_FIELDS))
        tasks = {}
        for k, (field, base) in zip(keys, PARAM_FIELDS.items()):
            value = jnp.asarray(getattr(self.mj_model, field))
            u = jax.random.uniform(k, (n,) + value.shape, minval=-3.0, maxval=3.0)
            tasks[field] = value * base ** u
        return tasks

    def task_model(self, task):
        return self.mjx_model.replace(**task)

    def mj_model_for_task(self, task: Dict[str, np.ndarray]) -> mujoco.MjModel:
        """A CPU MjModel with this task's parameters, edited as the MJX model is."""
        model = load_model(self.xml, self.timestep, self.physics)
        for field, value in task.items():
            getattr(model, field)[:] = np.asarray(value)
        return model

    def observe(self, data):
        return jnp.concatenate([data.qpos[1:], jnp.clip(data.qvel, -10.0, 10.0)])

    def trace(self, observations, task):
        # obs = qpos[1:] (rootz first), then qvel clipped to ±10 (qvel[0]: forward velocity).
        observations = np.asarray(observations)
        return {"height": observations[:, 0],
                "forward velocity": observations[:, self.mj_model.nq - 1]}

    def reward(self, before, after, action, task):
        return self.x_velocity(before, after) + 1.0 - 1e-3 * jnp.sum(jnp.square(action))


class HopperParam(ParamBase):
    name = "hopper_param"
    xml = "hopper.xml"
    obs_dim, act_dim = 11, 3


class WalkerParam(ParamBase):
    name = "walker_param"
    xml = "walker2d.xml"
    obs_dim, act_dim = 17, 6
