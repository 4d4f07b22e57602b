"""The whole Meta-DT pipeline for one run: datasets -> world model (Alg. 1) -> Meta-DT (Alg. 2)
-> few- or zero-shot evaluation (Alg. 4 / 5). Every stage output is cached under a content
hash of the configs it depends on, so it is reused when present and matching, and recomputed
otherwise. Seeds are a leading axis: `num_seeds` seeds train and evaluate in one compiled
program. Only this module knows every stage."""
from __future__ import annotations

import os
import platform
import time
from typing import Dict, List

import jax
import jax.numpy as jnp
import numpy as np

import envs
from metadt_jax.checkpoint import has_checkpoint, load_tree, remove, save_tree
from metadt_jax.collect.build_datasets import collect_datasets
from metadt_jax.config import RunConfig, stage_hash
from metadt_jax.data.dataset import OfflineDataset, load_dataset, save_dataset
from metadt_jax.data.sampling import state_normalizer, target_return
from metadt_jax.errors import ConfigError, NonFiniteError
from metadt_jax.evaluate import PolicyParams, few_shot_score, make_evaluator
from metadt_jax.io import write_json
from metadt_jax.resumable import LoopOptions, run_resumable
from metadt_jax.train.meta_dt import make_meta_dt_train, prepare_training_data
from metadt_jax.train.world_model import make_world_model_train

_WM_KEY, _DT_KEY, _EVAL_KEY = 1, 2, 3


def seed_keys(seeds: List[int], stream: int) -> jax.Array:
    return jnp.stack([jax.random.fold_in(jax.random.key(s), stream) for s in seeds])


def check_output_dir(path: str) -> None:
    """Fails before any work if `path` cannot hold the run's outputs; creates nothing."""
    if os.path.exists(path) and not os.path.isdir(path):
        raise ConfigError(f"--out {path} is a file; expected a directory (new or existing)")
    ancestor = os.path.abspath(path)
    while not os.path.exists(ancestor):
        ancestor = os.path.dirname(ancestor)
    if not os.path.isdir(ancestor):
        raise ConfigError(f"--out {path} lies under the file {ancestor}; expected a directory")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise ConfigError(f"--out {path} is not writable ({ancestor} denies writing)")


def dataset_path(cache: str, cfg: RunConfig, dataset_type: str) -> str:
    return os.path.join(cache, "datasets", f"{cfg.env}-{stage_hash(cfg.sac, cfg.data)}",
                        f"{dataset_type}.npz")


def ensure_datasets(cfg: RunConfig, env, cache: str, progress: bool,
                    checkpoint_every_s: float = 30.0, log_dir: str | None = None
                    ) -> OfflineDataset:
    """Stage 1: SAC + rollouts for medium, expert and mixed, unless already on disk."""
    paths = {t: dataset_path(cache, cfg, t) for t in ("medium", "expert", "mixed")}
    if not all(os.path.exists(p) for p in paths.values()):
        actors = os.path.join(os.path.dirname(paths["medium"]), "sac_actor_checkpoints")
        datasets = collect_datasets(env, env.task_split(), cfg.sac, cfg.data, progress, actors,
                                    checkpoint_every_s, log_dir)
        for name, path in paths.items():
            save_dataset(path, datasets[name])
    return load_dataset(paths[cfg.dataset], env=env, dataset_type=cfg.dataset)


def _check_finite(stage: str, step: int, losses) -> None:
    losses = np.asarray(losses)
    if not np.all(np.isfinite(losses)):
        raise NonFiniteError(f"{stage} loss became {losses[~np.isfinite(losses)][0]} at step "
                             f"{step}; lower the learning rate or check the dataset")


def _select(better, new, old):
    """Per-seed choice between two stacked pytrees: better [S] bool."""
    return jax.tree.map(lambda n, o: jnp.where(better.reshape((-1,) + (1,) * (n.ndim - 1)), n, o),
                        new, old)


def train_world_models(cfg: RunConfig, env, train_data: Dict[str, jax.Array],
                       seeds: List[int], opts: LoopOptions = LoopOptions()):
    """Alg. 1 for every seed at once; keeps each seed's best validation parameters.
    Returns (best params [S, ...], best validation loss [S])."""
    wcfg = cfg.world_model
    trainer = make_world_model_train(wcfg, env.obs_dim)
    state = jax.jit(jax.vmap(trainer.init, in_axes=(0, None)))(seed_keys(seeds, _WM_KEY),
                                                               train_data)
    run = jax.jit(jax.vmap(trainer.run, in_axes=(0, None, None)), static_argnums=2,
                  donate_argnums=0)
    valid = jax.jit(jax.vmap(trainer.valid_loss, in_axes=(0, None, None)))
    indices = trainer.valid_indices(train_data)
    best_params = jax.tree.map(jnp.copy, state.params)   # `run` donates state.params
    best_loss = jnp.full(len(seeds), jnp.inf)

    def advance(carry, done, n):
        state, best_params, best_loss = carry
        state, loss = run(state, train_data, n)
        v = valid(state.params, train_data, indices)
        _check_finite("world_model", done + n, np.concatenate([np.asarray(loss), np.asarray(v)]))
        better = v < best_loss
        carry = (state, _select(better, state.params, best_params), jnp.where(better, v, best_loss))
        return carry, {"train_loss": float(np.mean(loss)), "valid_loss": float(np.mean(v))}

    _, best_params, best_loss = run_resumable(
        "world_model", wcfg.steps, wcfg.valid_every, (state, best_params, best_loss), advance,
        opts)
    return best_params, np.asarray(best_loss)


def train_transformers(cfg: RunConfig, env, dt_data, seeds: List[int],
                       opts: LoopOptions = LoopOptions(), data_per_seed: bool = True):
    """Alg. 2 for every seed at once. dt_data has a leading seed axis if `data_per_seed`
    (z from each seed's world model), else one copy serves every seed. Returns (params
    [S, ...], mean loss of every log interval [n_logs, S])."""
    mcfg = cfg.meta_dt
    _, init, run = make_meta_dt_train(mcfg, env.obs_dim, env.act_dim,
                                      cfg.world_model.latent_dim, env.episode_len)
    state = jax.jit(jax.vmap(init))(seed_keys(seeds, _DT_KEY))
    run = jax.jit(jax.vmap(run, in_axes=(0, 0 if data_per_seed else None, None)),
                  static_argnums=2, donate_argnums=0)
    losses = jnp.full((mcfg.steps // mcfg.log_every, len(seeds)), jnp.nan)

    def advance(carry, done, n):
        state, losses = carry
        state, loss = run(state, dt_data, n)
        _check_finite(cfg.algo, done + n, loss)
        return (state, losses.at[done // mcfg.log_every].set(loss)), \
            {"loss": float(np.mean(loss))}

    state, losses = run_resumable(
        cfg.algo, mcfg.steps, mcfg.log_every, (state, losses), advance, opts)
    return state.params, np.asarray(losses)


def needs_world_model(cfg: RunConfig) -> bool:
    m = cfg.meta_dt
    return m.use_context or (m.use_prompt and m.prompt_selection != "random")


def run(cfg: RunConfig, out_dir: str, cache: str = "cache", progress: bool = True,
        checkpoint_every_s: float = 30.0) -> dict:
    """Runs every stage of `cfg` that has no saved output yet and writes out_dir/results.json.
    Long stages save their state every `checkpoint_every_s` seconds; rerunning after a kill
    continues from there."""
    check_output_dir(out_dir)
    env = envs.make(cfg.env)
    seeds = [cfg.seed + i for i in range(cfg.num_seeds)]
    seconds: Dict[str, float] = {}

    t0 = time.perf_counter()
    log_dir = os.path.join(out_dir, "logs")   # CSV + TensorBoard, written while stages run
    dataset = ensure_datasets(cfg, env, cache, progress, checkpoint_every_s, log_dir)
    seconds["datasets"] = time.perf_counter() - t0
    train_ids, test_ids = dataset.train_ids, dataset.test_ids
    train_data = {k: jnp.asarray(v) for k, v in dataset.tasks_view(train_ids).items()}
    # Statistics for the policy come from training tasks only.
    normalizer = state_normalizer(train_data["observations"])
    g_star = target_return(train_data["rewards"], cfg.eval.target_return)

    data_hash = dataset.metadata["generator"]["hash"]
    model_dir = os.path.join(cache, "models", f"{cfg.env}-{cfg.dataset}-{data_hash}")
    wm_hash = stage_hash(data_hash, cfg.dataset, cfg.world_model, seeds)
    wm_dir = os.path.join(model_dir, f"world_model-{wm_hash}")
    t0 = time.perf_counter()
    wm_trainer = make_world_model_train(cfg.world_model, env.obs_dim)
    wm_model = wm_trainer.model
    if needs_world_model(cfg):
        wm_target = jax.eval_shape(jax.vmap(lambda k: wm_trainer.init(k, train_data).params),
                                   seed_keys(seeds, _WM_KEY))
        if has_checkpoint(wm_dir):
            wm_params, _ = load_tree(wm_dir, wm_target, wm_hash)
        else:
            wm_params, best = train_world_models(cfg, env, train_data, seeds, LoopOptions(
                wm_dir + ".partial", wm_hash, checkpoint_every_s, progress, log_dir))
            save_tree(wm_dir, wm_params, {"config_hash": wm_hash, "valid_loss": best.tolist(),
                                          "seeds": seeds})
            remove(wm_dir + ".partial")
    else:
        wm_params = None
    seconds["world_model"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    dt_hash = stage_hash(wm_hash, cfg.meta_dt, cfg.algo)
    dt_dir = os.path.join(model_dir, f"transformer-{cfg.algo}-{dt_hash}")
    prepare = lambda p, data: prepare_training_data(cfg.meta_dt, cfg.world_model, wm_model, p,
                                                    data, normalizer, env.action_high,
                                                    env.rtg_scale)
    dt_model, dt_init, _ = make_meta_dt_train(cfg.meta_dt, env.obs_dim, env.act_dim,
                                              cfg.world_model.latent_dim, env.episode_len)
    dt_target = jax.eval_shape(jax.vmap(lambda k: dt_init(k).params), seed_keys(seeds, _DT_KEY))
    if has_checkpoint(dt_dir):
        dt_params, dt_meta = load_tree(dt_dir, dt_target, dt_hash)
        losses = dt_meta["loss_curve"]
    else:
        if wm_params is None:   # no world model: one copy of the data serves every seed
            dt_data = jax.jit(lambda d: prepare(None, d))(train_data)
        else:
            dt_data = jax.jit(jax.vmap(prepare, in_axes=(0, None)))(wm_params, train_data)
        dt_params, losses = train_transformers(cfg, env, dt_data, seeds, LoopOptions(
            dt_dir + ".partial", dt_hash, checkpoint_every_s, progress, log_dir),
            data_per_seed=wm_params is not None)
        losses = losses.tolist()
        save_tree(dt_dir, dt_params, {"config_hash": dt_hash, "seeds": seeds,
                                      "loss_curve": losses})
        remove(dt_dir + ".partial")
    seconds["meta_dt"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    evaluator = make_evaluator(env, cfg.world_model, cfg.meta_dt, cfg.eval, dt_model, wm_model)
    evaluate = evaluator.zero_shot if cfg.mode == "zero_shot" else evaluator.few_shot
    n_seeds = len(seeds)
    policy = PolicyParams(dt_params, wm_params, jnp.broadcast_to(normalizer.mean, (n_seeds,) +
                                                                 normalizer.mean.shape),
                          jnp.broadcast_to(normalizer.std, (n_seeds,) + normalizer.std.shape),
                          jnp.full(n_seeds, g_star))
    split = env.task_split()
    train_eval_ids = train_ids[:cfg.eval.train_tasks_evaluated]
    # Test tasks and the evaluated training tasks in one batch: one compiled program.
    eval_tasks = jax.tree.map(jnp.asarray, split.select(np.concatenate([test_ids,
                                                                          train_eval_ids])))
    run_eval = jax.jit(jax.vmap(evaluate, in_axes=(0, None, 0)))
    returns = np.asarray(run_eval(policy, eval_tasks, seed_keys(seeds, _EVAL_KEY)))
    test_returns = returns[:, :len(test_ids)]                 # [S, task, episode]
    train_returns = returns[:, len(test_ids):]
    seconds["evaluation"] = time.perf_counter() - t0

    score = (lambda r: few_shot_score(r)) if cfg.mode == "few_shot" else (lambda r: r.mean(-1))
    test_per_seed_task = np.asarray(score(test_returns))                  # [S, task]
    test_per_seed = test_per_seed_task.mean(1)
    train_per_seed = np.asarray(score(train_returns)).mean(1)
    se = float(test_per_seed.std(ddof=1) / np.sqrt(n_seeds)) if n_seeds > 1 else 0.0
    results = {
        "env": cfg.env, "mode": cfg.mode, "dataset": cfg.dataset, "algo": cfg.algo,
        "preset": cfg.preset, "seed": cfg.seed, "seeds": seeds, "config": cfg.to_dict(),
        "test_return_mean": float(test_per_seed.mean()), "test_return_se": se,
        "test_return_per_seed": test_per_seed.tolist(),
        "test_return_per_task": test_per_seed_task.mean(0).tolist(),
        "test_episode_returns": test_returns.tolist(),
        "train_return_mean": float(train_per_seed.mean()),
        "train_return_per_seed": train_per_seed.tolist(),
        "test_task_ids": [int(i) for i in test_ids],
        "train_task_ids_evaluated": [int(i) for i in train_eval_ids],
        "target_return": g_star,
        "dataset_return_mean": {
            "train_tasks": float(dataset.episode_returns()[train_ids].mean()),
            "test_tasks": float(dataset.episode_returns()[test_ids].mean())},
        "meta_dt_loss_curve": losses,
        "stage_seconds": seconds,
        "device": f"{jax.devices()[0].platform}:{jax.devices()[0].device_kind}",
        "host": platform.node(),
    }
    # Outputs are written last and atomically: a failed run leaves no partial results.
    os.makedirs(out_dir, exist_ok=True)
    write_json(os.path.join(out_dir, "config.json"), cfg.to_dict())
    write_json(os.path.join(out_dir, "results.json"), results)
    return results
