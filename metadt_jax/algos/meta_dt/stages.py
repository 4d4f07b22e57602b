"""The Meta-DT family's stages after the datasets, every seed at once: the world model (Alg. 1),
the transformer (Alg. 2, 3) and the zero- or few-shot evaluation (Alg. 5 / 4), each model
cached under a hash of what it depends on (`metadt_jax.cache`) and resumable; and the trained
agent again from the cache (`load_trained`)."""
from __future__ import annotations

import os
import time
from typing import Any, Callable, Dict, List, NamedTuple, Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from metadt_jax.algos.common import (EVAL_STREAM, FLOAT_BYTES, TRANSFORMER_STREAM,
                                     WORLD_MODEL_STREAM, FamilyJob, TaskData, cached_stage,
                                     check_finite, mean_test_returns, run_seeds, seed_keys,
                                     task_data, train_with_curves)
from metadt_jax.algos.meta_dt.evaluate import (Evaluator, PolicyParams, make_evaluator,
                                               needs_expert_demos)
from metadt_jax.algos.meta_dt.train_transformer import (make_meta_dt_train, prepare_training_data,
                                                       training_task_latents)
from metadt_jax.algos.meta_dt.train_world_model import make_world_model_train
from metadt_jax.cache import (dataset_path, model_dir, model_stage_dir, transformer_hash,
                              world_model_hash)
from metadt_jax.configs import LATENT_TARGET_RETURNS, MODES, RunConfig, check_algo, make_env
from metadt_jax.core.checkpoint import has_checkpoint, load_tree
from metadt_jax.core.compile_ahead import compile_ahead
from metadt_jax.core.errors import ConfigError
from metadt_jax.core.parallel import SINGLE_DEVICE, DataParallel
from metadt_jax.core.resumable import LoopOptions, run_resumable
from metadt_jax.core.seeds import seed_program
from metadt_jax.data.dataset import load_dataset


# This family's name in `algos.common.FAMILIES`, which its algorithms name.
FAMILY = "meta_dt"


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
        seed_keys(seeds, WORLD_MODEL_STREAM), train_data))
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
        check_finite("world_model", done + n, np.concatenate([np.asarray(loss), np.asarray(v)]))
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
    mcfg = cfg.meta_dt
    program = program or transformer_program(cfg, env, data_per_seed, dp)
    dt_data = dp.replicate(dt_data)
    state = dp.replicate(program.init(seed_keys(seeds, TRANSFORMER_STREAM)))

    def run_chunk(state, done, n):
        state, loss = program.run(state, dt_data, n)
        check_finite(cfg.algo, done + n, loss)
        return state, loss, {"loss": float(np.mean(loss))}

    state, losses, curve = train_with_curves(
        cfg.algo, mcfg.steps, mcfg.log_every, cfg.eval.eval_every, state, run_chunk,
        None if evaluate_test is None else (lambda state: evaluate_test(state.params)),
        len(seeds), opts)
    return state.params, losses, curve


def needs_world_model(cfg: RunConfig) -> bool:
    m = cfg.meta_dt
    return m.use_context or (m.use_prompt and m.prompt_selection != "random")


class DTModels(NamedTuple):
    """A Meta-DT-family config's two models: where they are saved (`cache.model_stage_dir`),
    their parameters' shapes for every seed, and the programs that use them."""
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
    wm_hash = world_model_hash(data_hash, cfg, seeds)
    dt_hash = transformer_hash(wm_hash, cfg)
    wm_trainer = make_world_model_train(cfg.world_model, env.obs_dim)
    wm_target = (jax.eval_shape(jax.vmap(lambda k: wm_trainer.init(k, data.train_data).params),
                                seed_keys(seeds, WORLD_MODEL_STREAM))
                 if needs_world_model(cfg) else None)
    dt_program = transformer_program(cfg, env, wm_target is not None, dp)
    dt_target = jax.eval_shape(lambda k: dt_program.init(k).params,
                               seed_keys(seeds, TRANSFORMER_STREAM))
    evaluator = make_evaluator(env, cfg.world_model, cfg.meta_dt, cfg.eval, dt_program.model,
                               wm_trainer.model)
    return DTModels(wm_hash, model_stage_dir(folder, "world_model", wm_hash), dt_hash,
                    model_stage_dir(folder, f"transformer-{cfg.algo}", dt_hash), wm_trainer,
                    wm_target, dt_program, dt_target, evaluator)


def policy_params(dt_params, wm_params, data: TaskData, n_seeds: int,
                  task_latents=None) -> PolicyParams:
    """Every seed's PolicyParams (leading axis S), the statistics shared by all seeds;
    `task_latents` [S, n_train, latent] (`task_latents_program`) for the per-step G* of
    eval.target_return in LATENT_TARGET_RETURNS, else None."""
    every_seed = lambda x: jnp.broadcast_to(x, (n_seeds,) + jnp.shape(x))
    best = None if task_latents is None else every_seed(jnp.asarray(data.task_best_returns))
    return PolicyParams(dt_params, wm_params, every_seed(data.normalizer.mean),
                        every_seed(data.normalizer.std),
                        jnp.full(n_seeds, data.target_return), every_seed(data.reward_edges),
                        task_latents, best)


def task_latents_program(cfg: RunConfig, wm_model) -> Callable:
    """(world-model params [S, ...], training data) -> each seed's training-task latents
    [S, n_train, latent] when eval.target_return reads them, else None."""
    if cfg.eval.target_return not in LATENT_TARGET_RETURNS:
        return lambda wm_params, train_data: None
    return jax.jit(jax.vmap(lambda p, d: training_task_latents(wm_model, p, cfg.world_model, d),
                            in_axes=(0, None)))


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


def peak_bytes(cfg: RunConfig, env) -> Dict[str, Tuple[float, str]]:
    """Rough upper estimates (`algos.common.Family.peak_bytes`) of the world model's and the
    transformer's training steps for every seed: parameters with their gradient and Adam
    moments, the batch's activations kept for the backward pass, and the training data."""
    S, m, w = cfg.num_seeds, cfg.meta_dt, cfg.world_model
    n_train = cfg.split.train_tasks or env.n_train_tasks
    steps = n_train * cfg.data.episodes_per_task * env.episode_len
    returns = m.histogram_bins if m.return_token == "histogram" else 1
    tokens = (4 if m.use_context and m.z_layout == "token" else 3) * m.seq_len + \
        (3 * m.prompt_len if m.use_prompt else 0)
    d = m.d_model
    params = m.n_layers * (4 * d * d + 2 * d * m.mlp_dim + 9 * d) + d * (
        env.obs_dim + env.act_dim + returns + w.latent_dim + env.episode_len + 4)
    activations = m.batch_size * tokens * m.n_layers * (12 * d + 2 * m.mlp_dim +
                                                       4 * m.n_heads * tokens)
    data = steps * (env.obs_dim + env.act_dim + returns + w.latent_dim) * (
        S if m.use_context else 1)
    transformer = FLOAT_BYTES * (S * (4 * params + 2 * activations) + data)
    wm_width = w.context_horizon * (3 * w.input_embed_dim + 4 * w.gru_hidden) + \
        2 * max(w.decoder_layers, 1) * w.decoder_hidden + env.obs_dim
    wm_params = 3 * w.gru_hidden * (3 * w.input_embed_dim + w.gru_hidden) + \
        2 * w.decoder_hidden * (w.decoder_hidden * w.decoder_layers + 2 * env.obs_dim)
    world_model = FLOAT_BYTES * (S * (4 * wm_params + 2 * w.batch_size * wm_width) +
                                 steps * (2 * env.obs_dim + env.act_dim + 1))
    seeds = f"--num-seeds ({S})"
    return {"the transformer's training step": (transformer, f"meta_dt.batch_size "
                                                f"({m.batch_size}), meta_dt.seq_len, "
                                                f"meta_dt.d_model or {seeds}"),
            "the world model's training step": (world_model, f"world_model.batch_size "
                                                f"({w.batch_size}) or {seeds}")}


def train_and_evaluate(job: FamilyJob):
    """Trains (or loads) the world model and the transformer of job.cfg for every seed and
    evaluates them in cfg.mode on the job's tasks. The transformer's programs (unless it is on
    disk) and the evaluation compile on a background thread while the world model trains; a
    sweep's later modes (`job.later_modes`) compile too, so that the runs that only evaluate
    these models find them in the persistent XLA cache."""
    cfg, env, data, seeds, dp = job.cfg, job.env, job.data, job.seeds, job.dp
    train_data, n_seeds, eval_tasks = data.train_data, len(seeds), job.eval_tasks
    models = dt_models(cfg, env, data, job.model_dir, job.data_hash, seeds, dp)
    wm_model, wm_target = models.wm_trainer.model, models.wm_target
    dt_program = models.dt_program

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
    eval_keys = seed_keys(seeds, EVAL_STREAM)
    demos = expert_demos(cfg, env, job.cache, job.eval_ids)
    latents_of = task_latents_program(cfg, wm_model)
    policy_of = lambda dt_params, wm_params, latents: policy_params(dt_params, wm_params, data,
                                                                    n_seeds, latents)

    # Compiled ahead on one device only: across several, the inputs' shardings would have to
    # match too.
    ahead = {}
    if dp.n_devices == 1:
        if not has_checkpoint(models.dt_dir):
            dt_data_shapes = jax.eval_shape(prepare_all, wm_target, train_data)
            keys = seed_keys(seeds, TRANSFORMER_STREAM)
            ahead["prepare"] = compile_ahead(prepare_all, wm_target, train_data)
            ahead["init"] = compile_ahead(dt_program.init, keys)
            ahead["run"] = compile_ahead(dt_program.run, jax.eval_shape(dt_program.init, keys),
                                         dt_data_shapes, min(cfg.meta_dt.log_every,
                                                             cfg.meta_dt.steps))
        policy_shapes = jax.eval_shape(policy_of, models.dt_target, wm_target,
                                       jax.eval_shape(latents_of, wm_target, train_data))
        for mode in [cfg.mode] + [m for m in job.later_modes if m != cfg.mode]:
            ahead[f"evaluation {mode}"] = compile_ahead(run_eval[mode], policy_shapes,
                                                        eval_tasks, eval_keys, demos)
    wait_for = lambda *names: [ahead[n].result() for n in names if n in ahead]

    def world_models(opts):
        params, best = train_world_models(cfg, env, train_data, seeds, opts, dp)
        return params, {"valid_loss": best.tolist(), "seeds": seeds}

    t0 = time.perf_counter()
    wm_params = None if wm_target is None else cached_stage(
        models.wm_dir, models.wm_hash, wm_target, world_models, job.opts)[0]
    latents = latents_of(wm_params, train_data)
    job.seconds["world_model"] = time.perf_counter() - t0

    test_only = lambda tree: jax.tree.map(lambda x: x[:job.n_test], tree)
    evaluate_test = lambda dt_params: mean_test_returns(
        run_eval, policy_of(dt_params, wm_params, latents), test_only(eval_tasks), eval_keys,
        None if demos is None else test_only(demos))

    def transformers(opts):
        wait_for("prepare", "init", "run")
        params, losses, curve = train_transformers(
            cfg, env, prepare_all(wm_params, train_data), seeds, opts,
            data_per_seed=wm_params is not None, evaluate_test=evaluate_test, dp=dp,
            program=dt_program)
        return params, {"seeds": seeds, "loss_curve": losses.tolist(),
                        "test_return_curve": curve.tolist()}

    t0 = time.perf_counter()
    dt_params, dt_meta = cached_stage(models.dt_dir, models.dt_hash, models.dt_target,
                                      transformers, job.opts)
    job.seconds["meta_dt"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    wait_for(f"evaluation {cfg.mode}")
    evaluation = jax.tree.map(np.asarray, run_eval[cfg.mode](
        policy_of(dt_params, wm_params, latents), eval_tasks, eval_keys, demos))
    job.seconds["evaluation"] = time.perf_counter() - t0
    wait_for(*[f"evaluation {m}" for m in job.later_modes])   # in the XLA cache on return
    return evaluation, dt_meta["loss_curve"], dt_meta["test_return_curve"]


class TrainedPolicy(NamedTuple):
    """A finished Meta-DT-family run's agent (`load_trained`): every seed's parameters stacked
    on axis 0, for `evaluator`'s pure functions. For instance, zero-shot on the test tasks:

        trained = load_trained(resolve("point_robot", "paper", num_seeds=5), cache="cache")
        tasks = trained.tasks(trained.test_ids)
        returns = jax.jit(jax.vmap(trained.evaluator.zero_shot, in_axes=(0, None, 0, None)))(
            trained.params, tasks, trained.eval_keys, None).returns  # [S, task, episode]

    `demos` is that last argument (None but for Prompt-DT's and Generalized DT's few-shot,
    which read the evaluated tasks' expert trajectories): `expert_demos(cfg, env, cache, ids)`.
    """
    env: Any
    evaluator: Evaluator
    params: PolicyParams        # [S, ...]
    seeds: List[int]
    train_ids: np.ndarray
    test_ids: np.ndarray
    # The training tasks' data the run trained on ({observations, actions, rewards,
    # next_observations}: [task, episode, T, ...]), for probes of its models.
    train_data: Dict[str, jax.Array]

    def tasks(self, ids):
        """The task parameters of task ids `ids` ([n] arrays), as the evaluator takes them.
        Raises ValueError unless every id is one of the env's tasks."""
        ids, n = np.asarray(ids), self.env.n_train_tasks + self.env.n_test_tasks
        if ids.ndim != 1 or not np.issubdtype(ids.dtype, np.integer) or \
                not ((0 <= ids) & (ids < n)).all():
            raise ValueError(f"ids must be a list of task ids in [0, {n}) of {self.env.name}; "
                             f"got {ids.tolist()}")
        return jax.tree.map(jnp.asarray, self.env.task_split().select(ids))

    @property
    def eval_keys(self) -> jax.Array:
        """The run's own evaluation keys [S]: with its task list (the test tasks, then the
        first eval.train_tasks_evaluated training tasks) they give its results.json returns."""
        return seed_keys(self.seeds, EVAL_STREAM)


def load_trained(cfg: RunConfig, cache: str = "cache") -> TrainedPolicy:
    """The world models and transformers that `run(cfg, ..., cache)` trained, with the
    statistics it took from the training tasks' data: the agent it evaluated, to evaluate or
    probe further. Raises ConfigError if `cache` lacks the run's dataset or models, or if
    cfg.algo is not of this family."""
    if check_algo(cfg.algo).family != FAMILY:
        raise ConfigError(f"load_trained loads the Meta-DT family's models; {cfg.algo} is of "
                          f"the {check_algo(cfg.algo).family!r} family")
    env = make_env(cfg)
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
    latents = task_latents_program(cfg, models.wm_trainer.model)(wm_params, data.train_data)
    return TrainedPolicy(env, models.evaluator,
                         policy_params(dt_params, wm_params, data, len(seeds), latents), seeds,
                         data.train_ids, data.test_ids, data.train_data)
