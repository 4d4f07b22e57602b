"""One run of an algorithm: the data stage (`collect.data_stage`), then the algorithm's family
(`algos.common.FAMILIES`: its models, trained or loaded from the cache, and its evaluation),
then results.json; and what the entry points set up before any of it (output folders, the
compiled-program cache, XLA's GPU schedule). Knows no algorithm's insides."""
from __future__ import annotations

import contextlib
import os
import platform
import re
import time
from typing import Dict, Sequence

import jax
import jax.numpy as jnp
import jaxlib
from jax.experimental.compilation_cache import compilation_cache
import numpy as np

import metadt_jax.algos  # noqa: F401  (the families register their algorithms on import)
from metadt_jax.algos.common import (FAMILIES, SCORES, Family, FamilyJob, ShownEpisode,
                                     run_seeds, shown_episode, task_data)
from metadt_jax.cache import dataset_path, model_dir
from metadt_jax.collect.build_datasets import sac_peak_bytes
from metadt_jax.collect.data_stage import ensure_datasets, sac_unlearned_tasks
from metadt_jax.configs import MODES, RunConfig, check_algo, make_env
from metadt_jax.core.errors import ConfigError, NonFiniteError
from metadt_jax.core.io import atomic_path, write_json
from metadt_jax.core.parallel import data_parallel, device_memory_bytes
from metadt_jax.core.resumable import LoopOptions
from metadt_jax.data.dataset import OfflineDataset, load_dataset
from metadt_jax.data.traces import per_task_record

# Beside results.json: the shown evaluation episode of every seed and test task
# (`ShownEpisode`'s arrays, [S, test task, ...]), what a rendering of them reads.
EPISODES_FILE = "episodes.npz"


def check_output_dir(path: str, flag: str = "--out") -> None:
    """Fails before any work if the folder `path` (given as `flag`) cannot hold outputs;
    creates nothing."""
    if os.path.exists(path) and not os.path.isdir(path):
        raise ConfigError(f"{flag} {path} is a file; expected a directory (new or existing)")
    ancestor = os.path.abspath(path)
    while not os.path.exists(ancestor):
        ancestor = os.path.dirname(ancestor)
    if not os.path.isdir(ancestor):
        raise ConfigError(f"{flag} {path} lies under the file {ancestor}; expected a directory")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise ConfigError(f"{flag} {path} is not writable ({ancestor} denies writing)")


def use_compilation_cache(cache: str) -> None:
    """Compiled XLA programs persist under CACHE/xla (JAX_COMPILATION_CACHE_DIR, when set,
    names another folder): a rerun of the same shapes (another seed, a killed run resumed, the
    next cell of a sweep on the same machine) loads them instead of compiling (README, "the
    cache"). For the entry points. The entries are keyed by the folder's absolute path as well
    (JAX makes its autotuning subfolder a compile option): a copied or moved folder misses."""
    if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        jax.config.update("jax_compilation_cache_dir", os.path.join(os.path.abspath(cache), "xla"))


@contextlib.contextmanager
def compilation_cache_of(cache: str):
    """`use_compilation_cache(cache)` inside the block, also where this process has compiled
    before (JAX opens its cache at a process's first compile, and would keep that one); the
    previous cache afterwards."""
    previous = jax.config.jax_compilation_cache_dir
    use_compilation_cache(cache)
    compilation_cache.reset_cache()
    try:
        yield
    finally:
        jax.config.update("jax_compilation_cache_dir", previous)
        compilation_cache.reset_cache()


# Independent kernels of one CUDA graph (a training step's weight and input gradients, say) run
# concurrently instead of in program order. The trainers' steps are hundreds of kernels of a
# few microseconds each, so this is their largest single gain (docs/performance.md).
CONCURRENT_GPU_SCHEDULE = "--xla_gpu_command_buffer_scheduling_mode=CONCURRENT"


def use_concurrent_gpu_schedule() -> None:
    """Adds CONCURRENT_GPU_SCHEDULE to XLA_FLAGS unless they already choose a scheduling mode
    (set --xla_gpu_command_buffer_scheduling_mode=LHS or SERIALIZE there to opt out). For the
    entry points, before the first computation; CPU ignores the flag. Older jaxlibs (before
    0.8), whose XLA aborts on a flag it does not know, are left alone."""
    release = tuple(int(p) for p in re.findall(r"\d+", jaxlib.__version__)[:2])
    flags = os.environ.get("XLA_FLAGS", "")
    if release >= (0, 8) and CONCURRENT_GPU_SCHEDULE.split("=")[0] not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {CONCURRENT_GPU_SCHEDULE}".strip()


def check_memory(cfg: RunConfig, env, cache: str, family: Family) -> None:
    """Raises ConfigError before any work if a stage of the run would hold more memory at once
    than the device has, by the rough upper estimates of SAC (unless its datasets are
    cached) and of the family's stages, naming the config values that set it."""
    needs = family.peak_bytes(cfg, env)
    if not os.path.exists(dataset_path(cache, cfg, cfg.dataset, env)):
        needs["SAC on every task"] = (sac_peak_bytes(env, cfg.sac),
                                      "sac.total_steps or sac.hidden")
    have, device = device_memory_bytes(), jax.devices()[0]
    for what, (need, set_by) in needs.items():
        if need > have:
            raise ConfigError(f"{what} would hold about {need / 2 ** 30:,.1f} GiB at once, and "
                              f"this {device.platform} device has {have / 2 ** 30:,.1f} GiB: "
                              f"lower {set_by}")


def run(cfg: RunConfig, out_dir: str, cache: str = "cache", progress: bool = True,
        checkpoint_every_s: float = 30.0, devices: int = 1,
        later_modes: Sequence[str] = ()) -> dict:
    """Runs every stage of `cfg` that has no saved output yet and writes out_dir/results.json.
    Long stages save their state every `checkpoint_every_s` seconds; rerunning after a kill
    continues from there. World-model and Meta-DT batches are split over `devices` devices
    (0 = all; data parallel, metadt_jax.core.parallel). `later_modes`: the modes this config runs
    in next (a sweep's following cells), whose evaluations the family may compile ahead."""
    check_output_dir(out_dir)
    check_output_dir(cache, "--cache")
    # A run that fails must not leave an earlier run's results under its name.
    for name in ("results.json", "config.json", EPISODES_FILE):
        if os.path.isfile(os.path.join(out_dir, name)):
            os.remove(os.path.join(out_dir, name))
    dp = data_parallel(devices, (("world_model.batch_size", cfg.world_model.batch_size),
                                 ("meta_dt.batch_size", cfg.meta_dt.batch_size)))
    env = make_env(cfg)
    family = FAMILIES.get(check_algo(cfg.algo).family)
    check_memory(cfg, env, cache, family)
    seeds = run_seeds(cfg)
    seconds: Dict[str, float] = {}

    t0 = time.perf_counter()
    log_dir = os.path.join(out_dir, "logs")   # CSV + TensorBoard, written while stages run
    dataset = ensure_datasets(cfg, env, cache, progress, checkpoint_every_s, log_dir)
    seconds["datasets"] = time.perf_counter() - t0
    data = task_data(cfg, dataset)
    data_hash = dataset.metadata["generator"]["hash"]
    # Evaluation (Alg. 4 / 5): test tasks and the evaluated training tasks in one batch.
    train_eval_ids = data.train_ids[:cfg.eval.train_tasks_evaluated]
    eval_ids = np.concatenate([data.test_ids, train_eval_ids])
    eval_tasks = jax.tree.map(jnp.asarray, env.task_split().select(eval_ids))
    job = FamilyJob(cfg, env, cache, dataset, data, data_hash, model_dir(cache, cfg, data_hash),
                    seeds, eval_ids, eval_tasks,
                    LoopOptions(None, "", checkpoint_every_s, progress, log_dir), seconds, dp,
                    later_modes)
    evaluation, losses, curve = family.train_and_evaluate(job)
    expert_path = dataset_path(cache, cfg, "expert", env)
    expert = (dataset if cfg.dataset == "expert" else
              load_dataset(expert_path, env=env, dataset_type="expert")
              if os.path.exists(expert_path) else None)
    shown = jax.tree.map(lambda x: np.asarray(x)[:, :job.n_test], evaluation.shown)
    record = per_task_record(env, shown.observations, shown.rewards,
                              shown_episode(cfg.mode, np.shape(evaluation.returns)[-1]),
                              env.task_split().select(data.test_ids), data.test_ids, dataset,
                              expert, shown.target_returns)
    return _write_results(cfg, out_dir, dataset, data.train_ids, data.test_ids, train_eval_ids,
                          np.asarray(evaluation.returns), losses, curve, seconds,
                          data.target_return, dp.n_devices, record, shown)


def _write_results(cfg: RunConfig, out_dir: str, dataset: OfflineDataset, train_ids, test_ids,
                   train_eval_ids, returns: np.ndarray, losses, curve, seconds: Dict[str, float],
                   g_star: float, n_devices: int, test_tasks: dict, shown: ShownEpisode) -> dict:
    """results.json (and config.json) of a run from its episode returns [S, task, episode]
    (test tasks first), training-loss curve [n_logs, S], test-return curve [n_evals, 2, S] and
    the test tasks' record (`data.traces.per_task_record`); and episodes.npz, every seed's
    shown test episodes (`ShownEpisode`, leaves [S, test task, ...]), for rendering."""
    seeds = run_seeds(cfg)
    n_seeds = len(seeds)
    if not np.isfinite(returns).all():
        seed_ids, task_ids, _ = np.nonzero(~np.isfinite(returns))
        raise NonFiniteError(f"{cfg.algo}'s evaluation returns became NaN or inf (seeds "
                             f"{sorted({seeds[i] for i in seed_ids})}, tasks "
                             f"{sorted({int(eval_task) for eval_task in task_ids})} of the "
                             f"evaluated list): a trained model's parameters are not finite")
    test_returns = returns[:, :len(test_ids)]                 # [S, task, episode]
    train_returns = returns[:, len(test_ids):]
    score = SCORES[cfg.mode]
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
        "sac_unlearned_task_ids": sac_unlearned_tasks(dataset),
        "test_tasks": test_tasks,
        "dataset_return_mean": {
            "train_tasks": float(dataset.episode_returns()[train_ids].mean()),
            "test_tasks": float(dataset.episode_returns()[test_ids].mean())},
        "meta_dt_loss_curve": losses,
        "test_return_curve": {
            "steps": [(i + 1) * cfg.eval.eval_every for i in range(len(curve))],
            "per_seed": [point[MODES.index(cfg.mode)] for point in curve]},
        "stage_seconds": seconds,
        "device": f"{jax.devices()[0].platform}:{jax.devices()[0].device_kind}",
        "devices": n_devices,
        "host": platform.node(),
    }
    # Outputs are written last and atomically: a failed run leaves no partial results.
    os.makedirs(out_dir, exist_ok=True)
    write_json(os.path.join(out_dir, "config.json"), cfg.to_dict())
    with atomic_path(os.path.join(out_dir, EPISODES_FILE)) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **{k: v for k, v in shown._asdict().items() if v is not None})
    write_json(os.path.join(out_dir, "results.json"), results)
    return results

