"""The whole Meta-DT pipeline for one run: datasets -> world model (Alg. 1) -> Meta-DT (Alg. 2)
-> few- or zero-shot evaluation (Alg. 4 / 5). Every stage output is cached under a content
hash of the configs it depends on, so it is reused when present and matching, and recomputed
otherwise. Seeds are a leading axis: `num_seeds` seeds train and evaluate in one compiled
program. Only this module knows every stage."""
from __future__ import annotations

import contextlib
import os
import platform
import re
import sys
import time
from typing import Any, Callable, Dict, List, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import jaxlib
from jax.experimental.compilation_cache import compilation_cache
import numpy as np

import envs
from metadt_jax.checkpoint import has_checkpoint, load_tree, remove, save_tree
from metadt_jax.collect.build_datasets import (data_stage_hash, load_dataset_policies,
                                               load_sac_record,
                                               rollout_datasets, sac_stage_hash,
                                               save_dataset_policies, save_sac_record,
                                               select_dataset_policies,
                                               tasks_expert_not_above_random, train_sac_record)
from metadt_jax.compile_ahead import compile_ahead
from metadt_jax.config import MODES, RunConfig, stage_hash
from metadt_jax.data.dataset import OfflineDataset, load_dataset, save_dataset
from metadt_jax.data.sampling import reward_bin_edges, state_normalizer, target_return
from metadt_jax.errors import ConfigError, NonFiniteError
from metadt_jax.evaluate import (Evaluator, PolicyParams, few_shot_score, make_evaluator,
                                 needs_expert_demos)
from metadt_jax.io import write_json
from metadt_jax.parallel import SINGLE_DEVICE, DataParallel, data_parallel
from metadt_jax.resumable import LoopOptions, run_resumable
from metadt_jax.seeds import seed_program
from metadt_jax.train.meta_dt import make_meta_dt_train, prepare_training_data
from metadt_jax.train.world_model import make_world_model_train

_WM_KEY, _DT_KEY, _EVAL_KEY = 1, 2, 3
# A run's score per (seed, task) from its episode returns [..., episode]: zero-shot averages
# independent episodes; few-shot scores its sequential episodes (`few_shot_score`).
SCORES = {"zero_shot": lambda r: r.mean(-1), "few_shot": few_shot_score}


def run_seeds(cfg: RunConfig) -> List[int]:
    """The seeds a run trains and evaluates side by side: cfg.seed, cfg.seed + 1, ..."""
    return [cfg.seed + i for i in range(cfg.num_seeds)]


def seed_keys(seeds: List[int], stream: int) -> jax.Array:
    return jnp.stack([jax.random.fold_in(jax.random.key(s), stream) for s in seeds])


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
    next cell of a sweep on the same machine) loads them instead of compiling. For the entry
    points; on a 2-core CPU the Point-Robot smoke run with a new seed (datasets cached) takes
    22.0 s without the programs and 10.7 s with them, and one MJX step alone compiles for
    26-68 s there. The entries are keyed by the folder's absolute path as well (JAX makes its
    autotuning subfolder a compile option): a copied or moved folder misses."""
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
# few microseconds each, so this is their largest single gain: Meta-DT at the paper's
# Cheetah-Vel shapes, one seed, 917 -> 1,067 steps/s, five seeds 298.5 -> 325.5 (one H200,
# same code, same losses up to float error; experiments/results/bench_h100/README.md).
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


def dataset_path(cache: str, cfg: RunConfig, dataset_type: str, env) -> str:
    """env: `envs.make(cfg.env)`, whose simulator settings are part of the data's hash."""
    folder = f"{cfg.env}-{data_stage_hash(env, cfg.sac, cfg.data)}"
    return os.path.join(cache, "datasets", folder, f"{dataset_type}.npz")


def sac_record_path(cache: str, cfg: RunConfig, env) -> str:
    """Where the SAC run behind `cfg`'s datasets is kept (every checkpoint's actor and the
    scores, `save_sac_record`): by the SAC stage's hash, which the Medium rule and the
    datasets' sizes are not part of, so that datasets of another rule reuse it."""
    folder = f"{cfg.env}-{sac_stage_hash(env, cfg.sac, cfg.data)}"
    return os.path.join(cache, "sac", folder, "checkpoints.npz")


def ensure_sac_record(cfg: RunConfig, env, cache: str, progress: bool,
                      checkpoint_every_s: float = 30.0, log_dir: str | None = None
                      ) -> tuple:
    """SAC and its checkpoint scores, unless kept in the cache: (SACRecord, trained now).
    SAC's state is saved beside the record while it trains (an interrupted run resumes) and
    removed once the record is written."""
    path = sac_record_path(cache, cfg, env)
    sac_hash, split = sac_stage_hash(env, cfg.sac, cfg.data), env.task_split()
    if os.path.exists(path):
        return load_sac_record(path, sac_hash, split), False
    partial = os.path.join(os.path.dirname(path), "sac.partial")
    record = train_sac_record(env, split, cfg.sac, cfg.data, progress, partial,
                              checkpoint_every_s, log_dir)
    save_sac_record(path, record, sac_hash, split)
    remove(partial)
    return record, True


def ensure_datasets(cfg: RunConfig, env, cache: str, progress: bool,
                    checkpoint_every_s: float = 30.0, log_dir: str | None = None
                    ) -> OfflineDataset:
    """Stage 1: the medium, expert and mixed datasets, unless already on disk. They are rolled
    out of the dataset policies (`policies.npz` beside them: each task's Medium and Expert SAC
    actor), so a cache that holds the few-MB policies file alone regenerates the datasets in
    seconds. Without it the Medium rule picks them from the SAC run's checkpoints
    (`ensure_sac_record`), which SAC trains only when the cache does not hold them: datasets
    of another Medium rule cost no SAC."""
    paths = {t: dataset_path(cache, cfg, t, env) for t in ("medium", "expert", "mixed")}
    if not all(os.path.exists(p) for p in paths.values()):
        policies_path = policies_file(os.path.dirname(paths["medium"]))
        data_hash = data_stage_hash(env, cfg.sac, cfg.data)
        split = env.task_split()
        if os.path.exists(policies_path):
            policies = load_dataset_policies(policies_path, data_hash, split)
            source = f"policies from {policies_path}"
        else:
            record, trained = ensure_sac_record(cfg, env, cache, progress, checkpoint_every_s,
                                                log_dir)
            policies = select_dataset_policies(record, cfg.sac, cfg.data)
            save_dataset_policies(policies_path, policies, data_hash, split)
            source = (_sac_parts(record.summary) if trained else
                      f"SAC checkpoints from {sac_record_path(cache, cfg, env)} (no SAC)")
        t0 = time.perf_counter()
        datasets = rollout_datasets(env, split, cfg.sac, cfg.data, policies)
        t_rollouts, t0 = time.perf_counter() - t0, time.perf_counter()
        for name, path in paths.items():
            save_dataset(path, datasets[name])
        if progress:
            print(f"[datasets] {source}, rollouts {t_rollouts:.1f} s, writes "
                  f"{time.perf_counter() - t0:.1f} s; Medium: "
                  f"{policies.summary.get('medium_rule', 'as recorded')}", file=sys.stderr,
                  flush=True)
    dataset = load_dataset(paths[cfg.dataset], env=env, dataset_type=cfg.dataset)
    unlearned = sac_unlearned_tasks(dataset)
    if unlearned:
        # A warning about the data themselves, so also under --quiet and for cached datasets.
        print(f"[datasets] warning: SAC's last checkpoint scored no better than the random "
              f"policy on {len(unlearned)} of {len(dataset.rewards)} tasks (ids {unlearned}): "
              "their Medium and Expert data are not those of a learned policy; train SAC "
              "longer (sac.total_steps)", file=sys.stderr, flush=True)
    return dataset


def sac_unlearned_tasks(dataset: OfflineDataset) -> List[int]:
    """Task ids whose SAC Expert scored no better than the random policy, from the data
    stage's record in the dataset's metadata (none for data made elsewhere, which lack it)."""
    summary = dataset.metadata.get("sac")
    return tasks_expert_not_above_random(summary) if summary else []


def dataset_report(cfg: RunConfig, env, cache: str, progress: bool,
                   checkpoint_every_s: float = 30.0, log_dir: str | None = None) -> dict:
    """The data stage on its own (`experiments.run --datasets-only`): makes the medium, expert
    and mixed datasets unless cached (`ensure_datasets`) and returns what they hold: the mean
    episode return of each type per task and over the training and test tasks, beside the
    data stage's record of R_random, the Expert's score and the Medium pick per task."""
    t0 = time.perf_counter()
    loaded = {cfg.dataset: ensure_datasets(cfg, env, cache, progress, checkpoint_every_s, log_dir)}
    seconds = time.perf_counter() - t0
    sac = loaded[cfg.dataset].metadata.get("sac", {})
    per_type = {}
    for kind in ("medium", "expert", "mixed"):
        path = dataset_path(cache, cfg, kind, env)
        dataset = loaded.get(kind) or load_dataset(path, env=env, dataset_type=kind)
        per_task = dataset.episode_returns().mean(1)                  # [task]
        per_type[kind] = {"return_mean": float(per_task.mean()),
                          "return_train_tasks": float(per_task[dataset.train_ids].mean()),
                          "return_test_tasks": float(per_task[dataset.test_ids].mean()),
                          "return_per_task": per_task.tolist(), "path": path}
        if sac:
            per_type[kind].update(_normalised_returns(per_task, sac, dataset))
    record = sac_record_path(cache, cfg, env)
    return {"env": cfg.env, "preset": cfg.preset,
            "data_hash": data_stage_hash(env, cfg.sac, cfg.data),
            "sac_hash": sac_stage_hash(env, cfg.sac, cfg.data),
            "medium_rule": sac.get("medium_rule"),
            "sac_checkpoints": ({"path": record, "bytes": os.path.getsize(record)}
                                if os.path.exists(record) else None),
            "datasets": per_type, "seconds": seconds,
            # The time of the SAC run that made these data (kept by a reused cache); `seconds`
            # is this call's, the whole stage when nothing was cached.
            "sac_seconds": dataset.metadata["generator"].get("sac_seconds"),
            "after_sac_seconds": sac.get("after_sac_seconds"),
            "random_return_per_task": sac.get("random_return"),
            "expert_score_per_task": sac.get("expert_return"),
            "medium_checkpoint_step": sac.get("medium_checkpoint_step"),
            "medium_normalised_return": sac.get("medium_normalised_return"),
            "sac_unlearned_task_ids": sac_unlearned_tasks(dataset),
            "device": f"{jax.devices()[0].platform}:{jax.devices()[0].device_kind}"}


def _normalised_returns(per_task: np.ndarray, sac: dict, dataset: OfflineDataset) -> dict:
    """A dataset's mean return per task [task] on the data stage's own scale, (R - R_random) /
    (R_expert - R_random) with that task's R_random and Expert score (SAC's last checkpoint),
    and its means over all, the training and the test tasks. Tasks SAC did not learn have no
    such scale: None per task, and left out of the means (None if none is left)."""
    r_random, r_expert = np.asarray(sac["random_return"]), np.asarray(sac["expert_return"])
    learned = r_expert > r_random
    normalised = (per_task - r_random) / np.where(learned, r_expert - r_random, 1.0)
    mean = lambda ids: (float(normalised[ids][learned[ids]].mean())
                        if learned[ids].any() else None)
    everything = np.arange(len(per_task))
    return {"normalised_mean": mean(everything),
            "normalised_train_tasks": mean(dataset.train_ids),
            "normalised_test_tasks": mean(dataset.test_ids),
            "normalised_per_task": [float(v) if ok else None
                                    for v, ok in zip(normalised, learned)]}


def _sac_parts(summary: dict) -> str:
    """SAC's part of the data stage's time (train_sac_record's record)."""
    return ", ".join([f"SAC {summary['sac_seconds']:.1f} s"] +
                     [f"{k.replace('_', ' ')} {v:.1f} s"
                      for k, v in summary["after_sac_seconds"].items()])


def policies_file(dataset_folder: str) -> str:
    return os.path.join(dataset_folder, "policies.npz")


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
                       seeds: List[int], opts: LoopOptions = LoopOptions(),
                       dp: DataParallel = SINGLE_DEVICE):
    """Alg. 1 for every seed at once (each batch split over `dp`'s devices); keeps each
    seed's best validation parameters. Returns (best params [S, ...], best validation loss
    [S])."""
    wcfg = cfg.world_model
    trainer = make_world_model_train(wcfg, env.obs_dim, dp.constrain)
    train_data = dp.replicate(train_data)
    state = dp.replicate(jax.jit(jax.vmap(trainer.init, in_axes=(0, None)))(
        seed_keys(seeds, _WM_KEY), train_data))
    run = jax.jit(seed_program(trainer.run, data_per_seed=False), static_argnums=2,
                  donate_argnums=0)
    valid = jax.jit(jax.vmap(trainer.valid_loss, in_axes=(0, None, None)))
    indices = trainer.valid_indices(train_data)
    best_params = state.params   # new arrays unravelled from the flat vector `run` donates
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


class TransformerProgram(NamedTuple):
    """Alg. 2's compiled programs for every seed at once, and the transformer they train."""
    model: Any
    init: Callable   # keys [S] -> training state [S, ...]
    run: Callable    # (state [S, ...] (donated), data, n steps (static)) -> (state, loss [S])


def transformer_program(cfg: RunConfig, env, data_per_seed: bool = True,
                        dp: DataParallel = SINGLE_DEVICE) -> TransformerProgram:
    """`train_transformers`' programs; data has a leading seed axis if `data_per_seed`."""
    model, init, run = make_meta_dt_train(cfg.meta_dt, env.obs_dim, env.act_dim,
                                          cfg.world_model.latent_dim, env.episode_len,
                                          dp.constrain)

    def init_transformers(keys):
        return jax.vmap(init)(keys)

    every_seed = seed_program(run, data_per_seed)

    def train_transformers_steps(state, data, n: int):
        return every_seed(state, data, n)

    return TransformerProgram(model, jax.jit(init_transformers),
                              jax.jit(train_transformers_steps, static_argnums=2,
                                      donate_argnums=0))


def train_transformers(cfg: RunConfig, env, dt_data, seeds: List[int],
                       opts: LoopOptions = LoopOptions(), data_per_seed: bool = True,
                       evaluate_test: Optional[Callable] = None,
                       dp: DataParallel = SINGLE_DEVICE,
                       program: Optional[TransformerProgram] = None):
    """Alg. 2 for every seed at once. dt_data has a leading seed axis if `data_per_seed`
    (z from each seed's world model), else one copy serves every seed. With `evaluate_test`
    (params [S, ...] -> zero- and few-shot test returns [2, S]) and eval.eval_every > 0, both
    are also measured every eval_every steps (the paper's curves). Returns (params [S, ...],
    mean loss of every log interval [n_logs, S], test returns along training
    [n_evals, 2, S]). Each batch is split over `dp`'s devices. `program`: this config's
    `transformer_program`, when already built (and compiled ahead)."""
    mcfg, every = cfg.meta_dt, cfg.eval.eval_every
    program = program or transformer_program(cfg, env, data_per_seed, dp)
    dt_data = dp.replicate(dt_data)
    state = dp.replicate(program.init(seed_keys(seeds, _DT_KEY)))
    run = program.run
    losses = jnp.full((mcfg.steps // mcfg.log_every, len(seeds)), jnp.nan)
    n_evals = mcfg.steps // every if (every and evaluate_test is not None) else 0
    curve = jnp.full((n_evals, len(MODES), len(seeds)), jnp.nan)

    def advance(carry, done, n):
        state, losses, curve = carry
        state, loss = run(state, dt_data, n)
        _check_finite(cfg.algo, done + n, loss)
        metrics = {"loss": float(np.mean(loss))}
        if n_evals and (done + n) % every == 0:
            test_return = evaluate_test(state.params)
            curve = curve.at[(done + n) // every - 1].set(test_return)
            metrics.update({f"test_{m}": float(np.mean(r)) for m, r in zip(MODES, test_return)})
        return (state, losses.at[done // mcfg.log_every].set(loss), curve), metrics

    state, losses, curve = run_resumable(
        cfg.algo, mcfg.steps, mcfg.log_every, (state, losses, curve), advance, opts)
    return state.params, np.asarray(losses), np.asarray(curve)


def needs_world_model(cfg: RunConfig) -> bool:
    m = cfg.meta_dt
    return m.use_context or (m.use_prompt and m.prompt_selection != "random")


class TaskData(NamedTuple):
    """A run's view of its dataset: the task split and the statistics the policy takes from
    training tasks only."""
    train_ids: np.ndarray
    test_ids: np.ndarray
    train_data: Dict[str, jax.Array]   # the training tasks' episodes, [task, episode, T, ...]
    normalizer: Any                    # state normalizer (mean, std [obs_dim])
    target_return: float               # G*
    reward_edges: jax.Array            # [bins + 1]


def task_data(cfg: RunConfig, dataset: OfflineDataset) -> TaskData:
    train_ids, test_ids = dataset.train_ids, dataset.test_ids
    if cfg.split.train_tasks:
        train_ids = train_ids[:cfg.split.train_tasks]
    train_data = {k: jnp.asarray(v) for k, v in dataset.tasks_view(train_ids).items()}
    return TaskData(train_ids, test_ids, train_data, state_normalizer(train_data["observations"]),
                    target_return(train_data["rewards"], cfg.eval.target_return),
                    reward_bin_edges(train_data["rewards"], cfg.meta_dt.histogram_bins))


def model_dir(cache: str, cfg: RunConfig, data_hash: str) -> str:
    """Where a config's models of the dataset with generator hash `data_hash` are saved."""
    return os.path.join(cache, "models", f"{cfg.env}-{cfg.dataset}-{data_hash}")


class DTModels(NamedTuple):
    """A DT-family config's two models: where they are saved (hash-named folders of
    `model_dir`), their parameters' shapes for every seed, and the programs that use them."""
    wm_hash: str
    wm_dir: str
    dt_hash: str
    dt_dir: str
    wm_trainer: Any                 # make_world_model_train's (model, init, ...)
    wm_target: Any                  # world-model parameters [S, ...] as shapes; None if unused
    dt_program: TransformerProgram
    dt_target: Any                  # transformer parameters [S, ...] as shapes
    evaluator: Evaluator


def dt_models(cfg: RunConfig, env, data: TaskData, folder: str, data_hash: str,
              seeds: List[int], dp: DataParallel = SINGLE_DEVICE) -> DTModels:
    wm_hash = stage_hash(data_hash, cfg.dataset, cfg.world_model, cfg.split, seeds)
    dt_hash = stage_hash(wm_hash, cfg.meta_dt, cfg.algo, cfg.eval.eval_every)
    wm_trainer = make_world_model_train(cfg.world_model, env.obs_dim)
    wm_target = (jax.eval_shape(jax.vmap(lambda k: wm_trainer.init(k, data.train_data).params),
                                seed_keys(seeds, _WM_KEY)) if needs_world_model(cfg) else None)
    dt_program = transformer_program(cfg, env, wm_target is not None, dp)
    dt_target = jax.eval_shape(lambda k: dt_program.init(k).params, seed_keys(seeds, _DT_KEY))
    evaluator = make_evaluator(env, cfg.world_model, cfg.meta_dt, cfg.eval, dt_program.model,
                               wm_trainer.model)
    return DTModels(wm_hash, os.path.join(folder, f"world_model-{wm_hash}"), dt_hash,
                    os.path.join(folder, f"transformer-{cfg.algo}-{dt_hash}"), wm_trainer,
                    wm_target, dt_program, dt_target, evaluator)


def policy_params(dt_params, wm_params, data: TaskData, n_seeds: int) -> PolicyParams:
    """Every seed's PolicyParams (leading axis S), the statistics shared by all seeds."""
    every_seed = lambda x: jnp.broadcast_to(x, (n_seeds,) + jnp.shape(x))
    return PolicyParams(dt_params, wm_params, every_seed(data.normalizer.mean),
                        every_seed(data.normalizer.std),
                        jnp.full(n_seeds, data.target_return), every_seed(data.reward_edges))


def expert_demos(cfg: RunConfig, env, cache: str, task_ids: np.ndarray):
    """Prompt-DT / Generalized DT few-shot: the tasks' top expert trajectories (their
    protocol; no other algorithm reads test-task data), (observations, actions, rewards)
    [task, N, T, ...]; None for the other algorithms."""
    if not needs_expert_demos(cfg.meta_dt):
        return None
    expert = load_dataset(dataset_path(cache, cfg, "expert", env), env=env, dataset_type="expert")
    top = np.argsort(-expert.episode_returns()[task_ids], 1)[:, :cfg.meta_dt.demo_trajectories]
    return tuple(jnp.asarray(getattr(expert, name)[task_ids[:, None], top])
                 for name in ("observations", "actions", "rewards"))


def run(cfg: RunConfig, out_dir: str, cache: str = "cache", progress: bool = True,
        checkpoint_every_s: float = 30.0, devices: int = 1,
        later_modes: Sequence[str] = ()) -> dict:
    """Runs every stage of `cfg` that has no saved output yet and writes out_dir/results.json.
    Long stages save their state every `checkpoint_every_s` seconds; rerunning after a kill
    continues from there. World-model and Meta-DT batches are split over `devices` devices
    (0 = all; data parallel, metadt_jax.parallel). `later_modes`: the modes this config runs
    in next (a sweep's following cells); the DT family's evaluations in those modes compile in
    the background too, so that with the persistent XLA cache (`use_compilation_cache`) those
    runs, which load the trained models and only evaluate, find them compiled."""
    check_output_dir(out_dir)
    check_output_dir(cache, "--cache")
    dp = data_parallel(devices, (("world_model.batch_size", cfg.world_model.batch_size),
                                 ("meta_dt.batch_size", cfg.meta_dt.batch_size)))
    env = envs.make(cfg.env)
    seeds = run_seeds(cfg)
    seconds: Dict[str, float] = {}

    t0 = time.perf_counter()
    log_dir = os.path.join(out_dir, "logs")   # CSV + TensorBoard, written while stages run
    dataset = ensure_datasets(cfg, env, cache, progress, checkpoint_every_s, log_dir)
    seconds["datasets"] = time.perf_counter() - t0
    data = task_data(cfg, dataset)
    train_ids, test_ids, train_data = data.train_ids, data.test_ids, data.train_data
    data_hash = dataset.metadata["generator"]["hash"]
    folder = model_dir(cache, cfg, data_hash)
    # Evaluation (Alg. 4 / 5): test tasks and the evaluated training tasks in one batch, one
    # compiled program per mode.
    n_seeds = len(seeds)
    split = env.task_split()
    train_eval_ids = train_ids[:cfg.eval.train_tasks_evaluated]
    eval_ids = np.concatenate([test_ids, train_eval_ids])
    eval_tasks = jax.tree.map(jnp.asarray, split.select(eval_ids))
    eval_keys = seed_keys(seeds, _EVAL_KEY)
    report = lambda returns, losses, curve: _write_results(
        cfg, out_dir, dataset, train_ids, test_ids, train_eval_ids, returns, losses, curve,
        seconds, data.target_return, dp.n_devices)
    if cfg.td is not None:   # CORRO / CSRO: their own stages (metadt_jax/baselines)
        if dp.n_devices > 1:
            raise ConfigError(f"--devices splits DT-family batches; {cfg.algo} trains on one "
                              "device (use --devices 1)")
        from metadt_jax.baselines.pipeline import train_and_evaluate
        return report(*train_and_evaluate(
            cfg, env, train_data, eval_tasks, len(test_ids), seeds, folder, data_hash,
            LoopOptions(None, "", checkpoint_every_s, progress, log_dir), seconds))
    models = dt_models(cfg, env, data, folder, data_hash, seeds, dp)
    wm_hash, wm_dir, dt_hash, dt_dir = models.wm_hash, models.wm_dir, models.dt_hash, models.dt_dir
    wm_model, wm_target = models.wm_trainer.model, models.wm_target
    dt_program, dt_target = models.dt_program, models.dt_target

    @jax.jit
    def prepare_all(wm_params, episodes):
        """The transformer's training data of every seed (z from each seed's world model) or,
        without a world model, one copy that serves every seed."""
        prepare = lambda p: prepare_training_data(cfg.meta_dt, cfg.world_model, wm_model, p,
                                                  episodes, data.normalizer, env.action_high,
                                                  env.rtg_scale, data.reward_edges)
        return prepare(None) if wm_params is None else jax.vmap(prepare)(wm_params)

    run_eval = {m: jax.jit(jax.vmap(getattr(models.evaluator, m), in_axes=(0, None, 0, None)))
                for m in MODES}
    demos = expert_demos(cfg, env, cache, eval_ids)
    policy_of = lambda dt_params, wm_params: policy_params(dt_params, wm_params, data, n_seeds)

    # The transformer's programs (unless it is on disk) and the evaluation compile on a
    # background thread while the world model trains; their inputs' shapes are known now.
    # On one device only: across several, the inputs' shardings would have to match too.
    ahead = {}
    if dp.n_devices == 1:
        if not has_checkpoint(dt_dir):
            dt_data_shapes = jax.eval_shape(prepare_all, wm_target, train_data)
            keys = seed_keys(seeds, _DT_KEY)
            ahead["prepare"] = compile_ahead(prepare_all, wm_target, train_data)
            ahead["init"] = compile_ahead(dt_program.init, keys)
            ahead["run"] = compile_ahead(dt_program.run, jax.eval_shape(dt_program.init, keys),
                                         dt_data_shapes, min(cfg.meta_dt.log_every,
                                                             cfg.meta_dt.steps))
        policy_shapes = jax.eval_shape(policy_of, dt_target, wm_target)
        for mode in [cfg.mode] + [m for m in later_modes if m != cfg.mode]:
            ahead[f"evaluation {mode}"] = compile_ahead(run_eval[mode], policy_shapes,
                                                        eval_tasks, eval_keys, demos)
    wait_for = lambda *names: [ahead[n].result() for n in names if n in ahead]

    t0 = time.perf_counter()
    if wm_target is not None:
        if has_checkpoint(wm_dir):
            wm_params, _ = load_tree(wm_dir, wm_target, wm_hash)
        else:
            wm_params, best = train_world_models(cfg, env, train_data, seeds, LoopOptions(
                wm_dir + ".partial", wm_hash, checkpoint_every_s, progress, log_dir), dp)
            save_tree(wm_dir, wm_params, {"config_hash": wm_hash, "valid_loss": best.tolist(),
                                          "seeds": seeds})
            remove(wm_dir + ".partial")
    else:
        wm_params = None
    seconds["world_model"] = time.perf_counter() - t0

    def evaluate_test(dt_params) -> np.ndarray:
        """Mean test return per mode and seed [2, S] (the training curve's points)."""
        test_only = lambda tree: jax.tree.map(lambda x: x[:len(test_ids)], tree)
        return np.stack([np.asarray(SCORES[m](run_eval[m](
            policy_of(dt_params, wm_params), test_only(eval_tasks), eval_keys,
            None if demos is None else test_only(demos)))).mean(-1) for m in MODES])

    t0 = time.perf_counter()
    if has_checkpoint(dt_dir):
        dt_params, dt_meta = load_tree(dt_dir, dt_target, dt_hash)
        losses, curve = dt_meta["loss_curve"], dt_meta["test_return_curve"]
    else:
        wait_for("prepare", "init", "run")
        dt_params, losses, curve = train_transformers(
            cfg, env, prepare_all(wm_params, train_data), seeds,
            LoopOptions(dt_dir + ".partial", dt_hash, checkpoint_every_s, progress, log_dir),
            data_per_seed=wm_params is not None, evaluate_test=evaluate_test, dp=dp,
            program=dt_program)
        losses, curve = losses.tolist(), curve.tolist()
        save_tree(dt_dir, dt_params, {"config_hash": dt_hash, "seeds": seeds,
                                      "loss_curve": losses, "test_return_curve": curve})
        remove(dt_dir + ".partial")
    seconds["meta_dt"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    wait_for(f"evaluation {cfg.mode}")
    returns = np.asarray(run_eval[cfg.mode](policy_of(dt_params, wm_params), eval_tasks,
                                            eval_keys, demos))
    seconds["evaluation"] = time.perf_counter() - t0
    wait_for(*[f"evaluation {m}" for m in later_modes])   # in the XLA cache before we return
    return report(returns, losses, curve)


class TrainedPolicy(NamedTuple):
    """A finished DT-family run's agent (`load_trained`): every seed's parameters stacked on
    axis 0, for `evaluator`'s pure functions. For instance, zero-shot on the test tasks:

        trained = load_trained(resolve("point_robot", "paper", num_seeds=5), cache="cache")
        tasks = trained.tasks(trained.test_ids)
        returns = jax.jit(jax.vmap(trained.evaluator.zero_shot, in_axes=(0, None, 0, None)))(
            trained.params, tasks, trained.eval_keys, None)  # [S, task, episode]

    `demos` is that last argument (None but for Prompt-DT's and Generalized DT's few-shot,
    which read the evaluated tasks' expert trajectories): `expert_demos(cfg, env, cache, ids)`.
    """
    env: Any
    evaluator: Evaluator
    params: PolicyParams        # [S, ...]
    seeds: List[int]
    train_ids: np.ndarray
    test_ids: np.ndarray

    def tasks(self, ids):
        """The task parameters of task ids `ids` ([n] arrays), as the evaluator takes them."""
        return jax.tree.map(jnp.asarray, self.env.task_split().select(np.asarray(ids)))

    @property
    def eval_keys(self) -> jax.Array:
        """The run's own evaluation keys [S]: with its task list (the test tasks, then the
        first eval.train_tasks_evaluated training tasks) they give its results.json returns."""
        return seed_keys(self.seeds, _EVAL_KEY)


def load_trained(cfg: RunConfig, cache: str = "cache") -> TrainedPolicy:
    """The world models and transformers that `run(cfg, ..., cache)` trained, with the
    statistics it took from the training tasks' data: the agent it evaluated, to evaluate or
    probe further (experiments/results/cheetah_vel_medium_paper/reload_check.py). Raises
    ConfigError if `cache` lacks the run's dataset or models."""
    if cfg.td is not None:
        raise ConfigError(f"load_trained loads the DT family's models; {cfg.algo} is a TD "
                          "baseline (metadt_jax.baselines)")
    env = envs.make(cfg.env)
    path = dataset_path(cache, cfg, cfg.dataset, env)
    if not os.path.exists(path):
        raise ConfigError(f"{path} does not exist: this cache holds no {cfg.dataset} dataset "
                          f"of this config (make it with experiments.run and --cache {cache})")
    dataset = load_dataset(path, env=env, dataset_type=cfg.dataset)
    data = task_data(cfg, dataset)
    seeds = run_seeds(cfg)
    data_hash = dataset.metadata["generator"]["hash"]
    models = dt_models(cfg, env, data, model_dir(cache, cfg, data_hash), data_hash, seeds)
    for folder in [models.dt_dir] + ([models.wm_dir] if models.wm_target is not None else []):
        if not has_checkpoint(folder):
            raise ConfigError(f"{folder} holds no finished model: this cache has not trained "
                              f"{cfg.algo} with this config and seeds {seeds} (train it with "
                              f"experiments.run and --cache {cache})")
    wm_params = (None if models.wm_target is None else
                 load_tree(models.wm_dir, models.wm_target, models.wm_hash)[0])
    dt_params = load_tree(models.dt_dir, models.dt_target, models.dt_hash)[0]
    return TrainedPolicy(env, models.evaluator,
                         policy_params(dt_params, wm_params, data, len(seeds)), seeds,
                         data.train_ids, data.test_ids)


def _write_results(cfg: RunConfig, out_dir: str, dataset: OfflineDataset, train_ids, test_ids,
                   train_eval_ids, returns: np.ndarray, losses, curve, seconds: Dict[str, float],
                   g_star: float, n_devices: int) -> dict:
    """results.json (and config.json) of a run from its episode returns [S, task, episode]
    (test tasks first), training-loss curve [n_logs, S] and test-return curve [n_evals, 2, S]."""
    seeds = run_seeds(cfg)
    n_seeds = len(seeds)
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
    write_json(os.path.join(out_dir, "results.json"), results)
    return results
