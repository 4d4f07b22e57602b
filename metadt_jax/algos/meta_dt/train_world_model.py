"""Algorithm 1: pretraining the context-aware world model on training tasks.

`make_world_model_train(cfg, obs_dim)` returns pure functions of one seed (vmap them over
seeds): `init(key, data) -> state`, `run(state, data, n) -> (state, mean loss)` (n steps in a
`lax.scan`, batches sampled inside jit) and `valid_loss(params, data, indices)`. Model
selection keeps the parameters with the lowest loss on held-out EPISODES OF TRAINING TASKS:
test tasks are never looked at.
"""
from __future__ import annotations

from typing import Callable, Dict, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from metadt_jax.configs import WorldModelConfig
from metadt_jax.data.sampling import context_window
from metadt_jax.models.world_model import WorldModel, prediction_error, with_statistics
from metadt_jax.core.flat import FlatTrainState

VALID_SAMPLES = 8192


def make_world_model(cfg: WorldModelConfig, obs_dim: int) -> WorldModel:
    return WorldModel(cfg, obs_dim)


def _transition_batch(data: Dict[str, jax.Array], task, episode, t, h: int):
    """Context mu_t and the transition at t of (task, episode): Alg. 1 lines 3-6."""
    obs, act, rew, nxt = (data[k][task, episode] for k in
                          ("observations", "actions", "rewards", "next_observations"))
    ctx = context_window(obs, act, rew, nxt, t, h)
    return ctx, obs[t], act[t], rew[t], nxt[t]


def make_world_model_train(cfg: WorldModelConfig, obs_dim: int,
                           split_batch: Callable = lambda batch: batch):
    """Pure functions of one seed over training-task data (a dict of observations, actions,
    rewards, next_observations arrays [task, episode, time, ...], passed as an argument so it
    is never baked into the compiled program). The last valid_fraction of each task's episodes
    is held out for model selection. `split_batch` places the sampled batch across devices
    (metadt_jax.core.parallel)."""
    model = make_world_model(cfg, obs_dim)
    tx = optax.chain(optax.clip_by_global_norm(cfg.grad_clip), optax.adam(cfg.lr))

    def split_sizes(data):
        n_episodes = data["rewards"].shape[1]
        n_valid = max(1, int(round(cfg.valid_fraction * n_episodes)))
        if n_episodes - n_valid < 1:
            raise ValueError("the world model needs at least 2 episodes per task")
        return n_episodes - n_valid, n_valid

    def sample_transitions(data, tasks, episodes, steps):
        return jax.vmap(lambda i, e, t: _transition_batch(data, i, e, t, cfg.context_horizon))(
            tasks, episodes, steps)

    def loss_fn(params, batch):
        ctx, obs, act, rew, nxt = batch
        pred = model.apply(params, ctx, obs, act, nxt)
        return jnp.mean(prediction_error(cfg, pred, rew, nxt))

    def init(key, data) -> FlatTrainState:
        k_init, k_run = jax.random.split(key)
        ctx, obs, act, rew, nxt = _transition_batch(data, 0, 0, 0, cfg.context_horizon)
        params = with_statistics(cfg, model.init(k_init, ctx, obs, act, nxt),
                                 data["observations"], data["rewards"])
        # The normaliser's statistics ride along in the vector: they reach the loss through
        # stop_gradient, so their gradient and Adam update are exactly zero.
        return FlatTrainState.create(params, tx, k_run)

    def run(state: FlatTrainState, data, n_steps: int):
        """n_steps of Alg. 1 in one lax.scan; returns (state, mean loss)."""
        n_tasks, _, horizon = data["rewards"].shape
        n_fit, _ = split_sizes(data)

        def train_step(state: FlatTrainState, _):
            key, k_task, k_ep, k_t = jax.random.split(state.key, 4)
            b = cfg.batch_size
            ids = (jax.random.randint(k_task, (b,), 0, n_tasks),
                   jax.random.randint(k_ep, (b,), 0, n_fit),
                   jax.random.randint(k_t, (b,), 0, horizon))
            batch = split_batch(sample_transitions(data, *ids))
            loss, grads = jax.value_and_grad(
                lambda flat: loss_fn(state.layout.unravel(flat), batch))(state.flat_params)
            return state.apply_gradients(tx, grads, key), loss

        state, losses = jax.lax.scan(train_step, state, None, n_steps)
        return state, losses.mean()

    def valid_indices(data):
        """Fixed validation transitions (task, episode, t) from the held-out episodes."""
        n_tasks, _, horizon = data["rewards"].shape
        n_fit, n_valid = split_sizes(data)
        rng = np.random.default_rng(0)
        n_val = min(VALID_SAMPLES, n_tasks * n_valid * horizon)
        flat = rng.choice(n_tasks * n_valid * horizon, n_val, replace=False)
        v_task, rest = np.divmod(flat, n_valid * horizon)
        v_ep, v_t = np.divmod(rest, horizon)
        return jnp.asarray(v_task), jnp.asarray(v_ep + n_fit), jnp.asarray(v_t)

    def valid_loss(params, data, indices):
        return loss_fn(params, sample_transitions(data, *indices))

    return WMTrainer(model, init, run, valid_indices, valid_loss)


class WMTrainer(NamedTuple):
    model: WorldModel
    init: Callable        # (key, data) -> FlatTrainState
    run: Callable         # (state, data, n_steps) -> (state, mean loss)
    valid_indices: Callable  # (data) -> fixed held-out (task, episode, t) indices
    valid_loss: Callable  # (params, data, indices) -> loss
