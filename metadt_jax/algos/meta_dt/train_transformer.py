"""Algorithm 2: training the Meta-DT causal transformer with complementary prompts.

`prepare_training_data` turns the training-task dataset and a frozen world model into on-device
arrays (normalised states, scaled actions and returns-to-go, z of every step, the top-return
demo set of each task and the world-model window errors of its trajectories).
`make_meta_dt_train(cfg, ...)` returns `(model, init, run)`: the transformer and pure
functions of one seed (vmap them over seeds), `init(key) -> state` and
`run(state, data, n_steps) -> (state, mean loss)`, batches sampled inside jit.
"""
from __future__ import annotations

from typing import Callable, Dict, NamedTuple

import jax
import jax.numpy as jnp
import optax

from metadt_jax.configs import MetaDTConfig, WorldModelConfig
from metadt_jax.algos.meta_dt.inputs import dummy_inputs, prompt_segment, step_window
from metadt_jax.data.sampling import (Normalizer, all_contexts, future_reward_histograms,
                                      return_to_go, top_return_episodes)
from metadt_jax.models.transformer import MetaDecisionTransformer, Segment
from metadt_jax.algos.meta_dt.prompt import prompt_window_sums, select_prompt_start
from metadt_jax.core.flat import FlatTrainState, flat_layout


class DTData(NamedTuple):
    obs: jax.Array          # [task, episode, T, obs_dim] normalised
    actions: jax.Array      # [task, episode, T, act_dim] in [-1, 1]
    rtg: jax.Array          # [task, episode, T] return-to-go / rtg_scale, or with
                            # return_token="histogram" [task, episode, T, bins]
    z: jax.Array            # [task, episode, T, latent] (zeros without context)
    demo_ids: jax.Array     # [task, n_demo] top-return episodes (D_demo, Alg. 2 line 1-2)
    demo_sums: jax.Array    # [task, n_demo, T - k + 1] world-model error of each prompt window


def encode_episodes(wm, wm_params, wm_cfg: WorldModelConfig, obs, actions, rewards, next_obs):
    """z_t = E_psi(mu_t) of every step: arrays [..., T, dim] -> [..., T, latent]."""
    def one(o, a, r, n):
        ctx = all_contexts(o, a, r, n, wm_cfg.context_horizon)
        return wm.apply(wm_params, ctx, method=wm.encode)
    lead = rewards.shape[:-1]   # leading axes before time
    flat = [x.reshape((-1,) + x.shape[len(lead):]) for x in (obs, actions, rewards, next_obs)]
    z = jax.lax.map(lambda args: one(*args), tuple(flat), batch_size=256)
    return z.reshape(obs.shape[:-1] + (z.shape[-1],))


def training_task_latents(wm, wm_params, wm_cfg: WorldModelConfig, data: Dict[str, jax.Array]):
    """Each training task's mean z over its data's steps t >= 1 (z_0 reads an all-zero
    context, the same in every task): arrays [task, episode, T, ...] -> [task, latent]."""
    z = encode_episodes(wm, wm_params, wm_cfg, data["observations"], data["actions"],
                        data["rewards"], data["next_observations"])
    return z[:, :, 1:].mean((1, 2))


def demo_trajectory_ids(cfg: MetaDTConfig, rewards: jax.Array) -> jax.Array:
    """D_demo (Alg. 2 lines 1-2): rewards [task, episode, T] -> the ids of each task's
    `demo_trajectories` highest-return episodes [task, n_demo] (all of them, if fewer)."""
    return top_return_episodes(rewards, min(cfg.demo_trajectories, rewards.shape[1]))


def demo_window_sums(wm, wm_params, wm_cfg: WorldModelConfig, cfg: MetaDTConfig, demo_ids,
                     obs, actions, rewards, next_obs) -> jax.Array:
    """The world-model error of every prompt window of each demo trajectory (Eq. 4):
    arrays [task, episode, T, ...], demo_ids [task, n_demo] -> [task, n_demo, T - k + 1]."""
    take = lambda x: jax.vmap(lambda xi, ids: xi[ids])(x, demo_ids)  # [task, n_demo, ...]
    return jax.vmap(jax.vmap(lambda o, a, r, n: prompt_window_sums(
        wm, wm_params, wm_cfg, cfg, o, a, r, n)))(
        take(obs), take(actions), take(rewards), take(next_obs))


def prepare_training_data(cfg: MetaDTConfig, wm_cfg: WorldModelConfig, wm, wm_params,
                          data: Dict[str, jax.Array], normalizer: Normalizer,
                          action_high: float, rtg_scale: float,
                          reward_edges: jax.Array) -> DTData:
    """data: training-task arrays [task, episode, T, ...] (pass them as jit arguments, not
    closure constants). One seed's world model. reward_edges [bins + 1]: the histogram bins
    (used with return_token="histogram")."""
    obs = jnp.asarray(data["observations"])
    act = jnp.asarray(data["actions"])
    rew = jnp.asarray(data["rewards"])
    nxt = jnp.asarray(data["next_observations"])
    horizon = rew.shape[-1]
    if cfg.use_context:
        z = encode_episodes(wm, wm_params, wm_cfg, obs, act, rew, nxt)
    else:
        z = jnp.zeros(rew.shape + (wm_cfg.latent_dim,))
    demo_ids = demo_trajectory_ids(cfg, rew)
    if cfg.use_prompt and cfg.prompt_selection != "random":
        sums = demo_window_sums(wm, wm_params, wm_cfg, cfg, demo_ids, obs, act, rew, nxt)
    else:
        sums = jnp.zeros(demo_ids.shape + (horizon - cfg.prompt_len + 1,))
    returns = future_reward_histograms(rew, reward_edges) if cfg.return_token == "histogram" \
        else return_to_go(rew) / rtg_scale
    return DTData(normalizer(obs), act / action_high, returns, z, demo_ids, sums)


def main_segment(data: DTData, task, episode, t, K: int) -> Segment:
    """The K-step window ending at t of (task, episode); its `actions` are also the targets."""
    return step_window(data.rtg[task, episode], data.obs[task, episode],
                       data.actions[task, episode], t, K, data.z[task, episode])


def masked_action_mse(pred, target, mask):
    """Mean squared error over real (unpadded) steps: pred/target [B, K, act], mask [B, K]."""
    err = jnp.sum(jnp.square(pred - target), -1) * mask
    return jnp.sum(err) / (jnp.maximum(jnp.sum(mask), 1.0) * pred.shape[-1])


def make_transformer(cfg: MetaDTConfig, act_dim: int, max_timestep: int):
    return MetaDecisionTransformer(cfg, act_dim, max_timestep)


def make_optimizer(cfg: MetaDTConfig):
    # Linear warm-up then constant (DT's LambdaLR(min((step + 1) / warmup, 1))).
    schedule = lambda step: cfg.lr * jnp.minimum((step + 1) / max(cfg.warmup_steps, 1), 1.0)
    return optax.chain(optax.clip_by_global_norm(cfg.grad_clip),
                       optax.adamw(schedule, weight_decay=cfg.weight_decay))


def make_meta_dt_train(cfg: MetaDTConfig, obs_dim: int, act_dim: int, latent_dim: int,
                       horizon: int, split_batch: Callable = lambda batch: batch):
    """`split_batch` places the sampled batch (leading axis) across devices
    (metadt_jax.core.parallel); the default keeps it where it is."""
    model = make_transformer(cfg, act_dim, horizon)
    tx = make_optimizer(cfg)
    K, k = cfg.seq_len, cfg.prompt_len
    main0, prompt0 = dummy_inputs(cfg, obs_dim, act_dim, latent_dim)
    init_params = lambda key: model.init(key, main0, prompt0 if cfg.use_prompt else None)
    layout = flat_layout(jax.eval_shape(init_params, jax.random.key(0)))

    def sample_one(data: DTData, key, use_prompt_now):
        k_task, k_ep, k_t, k_demo, k_start, k_drop = jax.random.split(key, 6)
        n_tasks, n_episodes, T = data.rtg.shape[:3]
        task = jax.random.randint(k_task, (), 0, n_tasks)
        episode = jax.random.randint(k_ep, (), 0, n_episodes)
        t = jax.random.randint(k_t, (), 0, T)
        main = main_segment(data, task, episode, t, K)
        # Alg. 3: a trajectory of D_demo, then its window by the configured selection rule.
        d = jax.random.randint(k_demo, (), 0, data.demo_ids.shape[1])
        start = select_prompt_start(data.demo_sums[task, d], k_start, cfg.prompt_selection,
                                    cfg.prompt_min_start)
        ep = data.demo_ids[task, d]
        prompt = prompt_segment(data.rtg[task, ep], data.obs[task, ep], data.actions[task, ep],
                                start, k)
        prompt_on = (jax.random.uniform(k_drop) >= cfg.prompt_dropout) & use_prompt_now
        return main, prompt, prompt_on.astype(jnp.float32)

    def loss_fn(flat_params, data: DTData, key, step):
        params = layout.unravel(flat_params)
        k_batch, k_dropout = jax.random.split(key)
        use_prompt_now = step >= cfg.no_prompt_steps
        main, prompt, prompt_on = split_batch(jax.vmap(
            lambda kk: sample_one(data, kk, use_prompt_now))(
            jax.random.split(k_batch, cfg.batch_size)))
        apply = lambda m, p, on, kd: model.apply(params, m, p if cfg.use_prompt else None, on,
                                                 deterministic=False, rngs={"dropout": kd})
        pred = jax.vmap(apply)(main, prompt, prompt_on,
                               split_batch(jax.random.split(k_dropout, cfg.batch_size)))
        return masked_action_mse(pred, main.actions, main.mask)

    def init(key) -> FlatTrainState:
        k_init, k_run = jax.random.split(key)
        return FlatTrainState.create(init_params(k_init), tx, k_run)

    def run(state: FlatTrainState, data: DTData, n_steps: int):
        def train_step(state, _):
            key, k_loss = jax.random.split(state.key)
            loss, grads = jax.value_and_grad(loss_fn)(state.flat_params, data, k_loss,
                                                      state.step)
            return state.apply_gradients(tx, grads, key), loss

        state, losses = jax.lax.scan(train_step, state, None, n_steps)
        return state, losses.mean()

    return model, init, run
