"""The MJX envs as brax envs: one task of one of our envs behind `brax.envs.base.Env`, so that
brax's wrappers (`brax.envs.wrappers.training`: VmapWrapper, EpisodeWrapper, AutoResetWrapper,
DomainRandomizationVmapWrapper) and trainers (`brax.training.agents`) run on it. Our
`reset(key, task)` / `step(state, action)` stay the primary API; this is a view of them.

A task's physics is the adapter's `sys` (the task's mjx.Model, `task_model`), which is what
brax's domain-randomisation wrapper swaps: `task_randomization(env, tasks)` gives its
randomisation function for a batch of Hopper/Walker-Param tasks, one model per task, as MuJoCo
Playground's `randomize.py` does. The horizon is our env's (`done` marks it); wrap with
EpisodeWrapper for brax's truncation bookkeeping. brax's trainers run inside
`brax_trainer_compat()` (they call a JAX function that JAX 0.10 removed):

    with brax_trainer_compat():
        make_policy, params, metrics = ppo.train(TaskEnv(env, task), num_timesteps=...)
"""
from __future__ import annotations

import contextlib
from typing import Any, Callable, Tuple

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env as BraxEnv
from brax.envs.base import State as BraxState
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from mujoco import mjx

from envs.base import State
from envs.mjx_locomotion import MJXLocomotion


class TaskEnv(BraxEnv):
    """`env` with the fixed `task` (one task's pytree) as a brax env. Keys may be raw
    (jax.random.PRNGKey, as brax's trainers pass) or typed."""

    def __init__(self, env: MJXLocomotion, task: Any):
        if not isinstance(env, MJXLocomotion):
            raise ValueError(f"TaskEnv adapts the MJX envs; {env.name} is not one")
        env.check_task(task)
        self.env, self.task = env, jax.tree.map(jnp.asarray, task)
        self.sys: mjx.Model = env.task_model(self.task)

    def reset(self, rng: jax.Array) -> BraxState:
        ours = self.env.reset_in(self.sys, rng, self.task)
        return BraxState(pipeline_state=ours.physics, obs=ours.obs, reward=ours.reward,
                         done=ours.done.astype(jnp.float32), metrics={}, info={"t": ours.t})

    def step(self, state: BraxState, action: jax.Array) -> BraxState:
        ours = State(obs=state.obs, reward=state.reward, done=state.done > 0,
                     t=state.info["t"], physics=state.pipeline_state, task=self.task)
        nxt = self.env.step_in(self.sys, ours, action)
        return state.replace(pipeline_state=nxt.physics, obs=nxt.obs, reward=nxt.reward,
                             done=nxt.done.astype(jnp.float32), info={**state.info, "t": nxt.t})

    @property
    def observation_size(self) -> int:
        return self.env.obs_dim

    @property
    def action_size(self) -> int:
        return self.env.act_dim

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def dt(self) -> float:
        return self.env.dt


def task_randomization(env: MJXLocomotion,
                       tasks: Any) -> Callable[[mjx.Model], Tuple[mjx.Model, Any]]:
    """brax's `randomization_fn` for a batch of `env`'s dynamics tasks (a task pytree with
    leaves [n, ...] whose names are mjx.Model fields: Hopper/Walker-Param's body_mass,
    body_inertia, geom_friction, dof_damping, which `task_model` sets): sys -> (sys with those
    leaves batched, in_axes: 0 at them, None elsewhere). With
    DomainRandomizationVmapWrapper(TaskEnv(env, task_0), fn), env i steps task i's physics."""
    env.check_task(jax.tree.map(lambda x: x[0], tasks))
    not_physics = sorted(k for k in tasks if not hasattr(env.mjx_model, k))
    if not_physics:
        raise ValueError(f"{env.name}'s task fields {not_physics} are not model parameters: "
                         "brax's domain randomisation swaps physics only (use VmapWrapper over "
                         "one TaskEnv per task)")
    tasks = {k: jnp.asarray(v) for k, v in tasks.items()}

    def randomize(sys: mjx.Model):
        batched = sys.replace(**tasks)
        in_axes = jax.tree.map(lambda _: None, sys).replace(**{k: 0 for k in tasks})
        return batched, in_axes

    return randomize


def _device_put_replicated(x: Any, devices) -> Any:
    """JAX's drop-in for the removed jax.device_put_replicated: each leaf stacked once per
    device, [len(devices), ...], sharded one slice per device (what pmap takes)."""
    mesh = Mesh(np.asarray(devices), ("devices",))
    sharding = NamedSharding(mesh, PartitionSpec("devices"))
    return jax.tree.map(lambda leaf: jax.device_put(
        jnp.stack([jnp.asarray(leaf)] * len(devices)), sharding), x)


@contextlib.contextmanager
def brax_trainer_compat():
    """brax 0.12.4's trainers (`brax.training.agents.ppo`/`sac`) call
    jax.device_put_replicated, which JAX 0.10 removed (it raises AttributeError). Inside this
    block `jax.device_put_replicated` is JAX's documented drop-in; outside it, jax is as it
    was. A JAX that still has the function keeps its own."""
    if hasattr(jax, "device_put_replicated"):
        yield
        return
    jax.device_put_replicated = _device_put_replicated
    try:
        yield
    finally:
        del jax.device_put_replicated
