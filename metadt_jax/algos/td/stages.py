"""The stages of a CORRO or CSRO run after the datasets: every seed at once (a leading vmap
axis), each stage cached under a hash of the configs it depends on and resumable from its
partial checkpoint, then the aligned zero- or few-shot evaluation. `metadt_jax.pipeline.run`
calls `train_and_evaluate` and writes the same results.json as for the DT family."""
from __future__ import annotations

import dataclasses
import time
from typing import Callable, Dict, List, NamedTuple, Optional, Tuple

import jax
import numpy as np

from envs.registry import Registry
from metadt_jax.algos.common import (EVAL_STREAM, FAMILIES, FLOAT_BYTES, Family, FamilyJob,
                                     cached_stage, check_finite, mean_test_returns, seed_keys,
                                     train_with_curves)
from metadt_jax.algos.td import corro, csro
from metadt_jax.algos.td.config import TDConfig, td_presets, validate_td
from metadt_jax.algos.td.td_agent import TDPolicy, make_td_evaluator, transition_stats
from metadt_jax.cache import baseline_hash, model_stage_dir
from metadt_jax.configs import ALGORITHMS, MODES, Algorithm, RunConfig, stage_hash
from metadt_jax.configs.algorithms import Presets
from metadt_jax.core.errors import ConfigError
from metadt_jax.core.resumable import LoopOptions, run_resumable

# Seed streams of the baselines' stages (the Meta-DT family uses 1-3).
MODEL_STREAM, ENCODER_STREAM, TD_STREAM = 11, 12, 13
# This family's name in `algos.common.FAMILIES`, which its algorithms name.
FAMILY = "td"


def _finite(stage: str, step: int, metrics: Dict[str, jax.Array]) -> Dict[str, float]:
    """Means over seeds for the progress line; a NaN or inf loss ends the run (NonFiniteError)."""
    values = {k: np.asarray(v) for k, v in metrics.items()}
    check_finite(stage, step, np.concatenate([v.reshape(-1) for v in values.values()]))
    return {k: float(np.mean(v)) for k, v in values.items()}


def _trained_stage(name: str, directory: str, config_hash: str, total: int, chunk: int,
                   init_carry: Callable, advance: Callable, keep: Callable,
                   opts: LoopOptions, meta: Callable = lambda carry: {}):
    """A stage's kept tree and meta (`cached_stage`), trained by `advance` over `total` steps
    in chunks. init_carry() -> carry; advance(carry, done, n) -> (carry, metrics);
    keep(carry) -> tree."""
    def train(loop_opts):
        carry = run_resumable(name, total, chunk, init_carry(), advance, loop_opts)
        return keep(carry), meta(carry)
    return cached_stage(directory, config_hash, jax.eval_shape(lambda: keep(init_carry())),
                        train, opts)


# Fields that only change the evaluation, not what a stage learns: kept out of stage hashes.
_EVAL_ONLY = ("exploration", "context_horizon")


def _training_fields(c, exclude=()) -> dict:
    return {k: v for k, v in dataclasses.asdict(c).items()
            if k not in _EVAL_ONLY and k not in exclude}


def _model_fields(c) -> dict:
    return {k: getattr(c, k) for k in ("model_latent", "model_hidden", "model_layers",
                                       "model_beta", "model_lr", "model_batch_size",
                                       "model_steps")}


class StageInputs(NamedTuple):
    """What every TD algorithm's stages are built from (all seeds at once)."""
    cfg: RunConfig
    data: Dict[str, jax.Array]      # the training tasks' transitions
    stats: object                   # transition_stats of the training data
    seeds: List[int]
    base_hash: str                  # the data, dataset type, split and seeds
    model_dir: str
    opts: LoopOptions
    seconds: Dict[str, float]       # filled per stage trained before the policy stage
    obs_dim: int
    act_dim: int


class PolicyStage(NamedTuple):
    """The last, policy-learning stage of a TD algorithm, which `train_and_evaluate` trains
    (or loads) and evaluates."""
    name: str
    directory: str
    config_hash: str
    agent: object                   # .actor is the evaluated network
    encode: Callable                # (encoder params, features) -> z, for the evaluator
    init: Callable                  # (keys [S]) -> state, vmapped over seeds
    run: Callable                   # (state, data, stats, *extra, n) -> (state, metrics)
    extra_args: Callable            # state -> the run's arguments after stats
    policy_of: Callable             # state -> TDPolicy
    started: float                  # perf_counter at the stage's start (its seconds)


def corro_stage_hashes(cfg: RunConfig, base_hash: str) -> tuple:
    """CORRO's stages' hashes: (negative model or None, encoder, TD3+BC), each from the one
    before it and the fields that change what it learns."""
    c = cfg.corro
    model_hash = stage_hash(base_hash, _model_fields(c)) if c.negative_source == "model" else None
    enc_hash = stage_hash(base_hash, model_hash, _training_fields(c, _model_fields(c)))
    return model_hash, enc_hash, stage_hash(enc_hash, _training_fields(cfg.td),
                                            cfg.eval.eval_every, "corro")


def csro_stage_hash(cfg: RunConfig, base_hash: str) -> str:
    """CSRO's one stage's hash."""
    return stage_hash(base_hash, _training_fields(cfg.td), _training_fields(cfg.csro),
                      cfg.eval.eval_every, "csro")


def corro_stages(inputs: StageInputs) -> PolicyStage:
    """CORRO: the optional CVAE negative model, the InfoNCE encoder (both trained or loaded
    here), then TD3+BC on [s, z] with the frozen encoder's z of every transition."""
    c, td_cfg = inputs.cfg.corro, inputs.cfg.td
    data, stats, seeds, opts = inputs.data, inputs.stats, inputs.seeds, inputs.opts
    model_dir, obs_dim, act_dim = inputs.model_dir, inputs.obs_dim, inputs.act_dim
    model_hash, enc_hash, td_hash = corro_stage_hashes(inputs.cfg, inputs.base_hash)
    model_params = None
    if c.negative_source == "model":
        t0 = time.perf_counter()
        model, m_init, m_run = corro.make_corro_model_train(c, obs_dim, act_dim)
        m_run = jax.jit(jax.vmap(m_run, in_axes=(0, None, None, None)), static_argnums=3)
        m_init = jax.jit(jax.vmap(m_init))

        def m_advance(state, done, n):
            state, metrics = m_run(state, data, stats, n)
            return state, _finite("corro_model", done + n, metrics)

        model_params, _ = _trained_stage(
            "corro_model", model_stage_dir(model_dir, "corro_model", model_hash), model_hash,
            c.model_steps, c.log_every, lambda: m_init(seed_keys(seeds, MODEL_STREAM)),
            m_advance, lambda s: s.params, opts, lambda s: {"seeds": seeds})
        inputs.seconds["corro_model"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    encoder, e_init, e_run = corro.make_corro_encoder_train(c, obs_dim, act_dim)
    e_run = jax.jit(jax.vmap(e_run, in_axes=(0, None, None, 0 if model_params is not None
                                             else None, None)), static_argnums=4)
    e_init = jax.jit(jax.vmap(e_init))

    def e_advance(state, done, n):
        state, metrics = e_run(state, data, stats, model_params, n)
        return state, _finite("corro_encoder", done + n, metrics)

    enc_params, _ = _trained_stage(
        "corro_encoder", model_stage_dir(model_dir, "corro_encoder", enc_hash), enc_hash,
        c.steps, c.log_every, lambda: e_init(seed_keys(seeds, ENCODER_STREAM)), e_advance,
        lambda s: s.params, opts, lambda s: {"seeds": seeds})
    inputs.seconds["corro_encoder"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    encodings = jax.jit(jax.vmap(lambda p: corro.encode_dataset(encoder, p, data, stats)))(
        enc_params)
    agent, t_init, t_run = corro.make_corro_td_train(td_cfg, c, obs_dim, act_dim)
    return PolicyStage(
        "td_corro", model_stage_dir(model_dir, "td_corro", td_hash), td_hash, agent,
        corro.encode_fn(c), jax.jit(jax.vmap(t_init)),
        jax.jit(jax.vmap(t_run, in_axes=(0, None, None, 0, None)), static_argnums=4),
        lambda state: (encodings,), lambda state: TDPolicy(state.td.actor, enc_params, stats), t0)


def csro_stages(inputs: StageInputs) -> PolicyStage:
    """CSRO: one stage that trains the encoder (CLUB and distance-metric losses) beside the
    actor-critic."""
    t0 = time.perf_counter()
    c, td_cfg, stats = inputs.cfg.csro, inputs.cfg.td, inputs.stats
    agent, t_init, t_run = csro.make_csro_train(td_cfg, c, inputs.obs_dim, inputs.act_dim)
    td_hash = csro_stage_hash(inputs.cfg, inputs.base_hash)
    return PolicyStage(
        "csro", model_stage_dir(inputs.model_dir, "csro", td_hash), td_hash, agent,
        csro.encode_fn(c), jax.jit(jax.vmap(t_init)),
        jax.jit(jax.vmap(t_run, in_axes=(0, None, None, None)), static_argnums=3),
        lambda state: (), lambda state: TDPolicy(state.td.actor, state.encoder, stats), t0)


# TD algorithm -> the builder of its stages: (StageInputs) -> PolicyStage.
TD_STAGES = Registry("TD algorithm")


def register_td_baseline(name: str, config_cls: type, build_stages: Callable,
                         presets: Optional[Presets] = None,
                         validate: Callable = lambda cfg: None) -> None:
    """A TD baseline of this family: its encoder stage's config class (the stage is named
    `name`: `--set NAME.field=...`), the builder of its stages after the data (`build_stages`,
    as `corro_stages`), its stage's presets (env -> preset -> stage -> fields; the family's
    `td` presets apply too) and its stage's value checks. One call adds it to `--algo`."""
    def all_presets(env: str):
        own = presets(env) if presets else {}
        return {p: {**fields, **own.get(p, {})} for p, fields in td_presets(env).items()}

    def check(cfg) -> None:
        validate_td(cfg)
        validate(cfg)

    ALGORITHMS.register(name, Algorithm(FAMILY, stages=(("td", TDConfig), (name, config_cls)),
                                        presets=all_presets, validate=check))
    TD_STAGES.register(name, build_stages)


def train_and_evaluate(job: FamilyJob):
    """Trains (or loads) every stage of job.cfg.algo for all seeds and evaluates in cfg.mode
    on the job's tasks (the test tasks then the evaluated training tasks). Returns (every
    seed's Evaluation [S, task, ...], critic loss per log interval [n_logs, S], test returns along
    training [n_evals, 2, S]); fills job.seconds per stage."""
    cfg, env, seeds = job.cfg, job.env, job.seeds
    if job.dp.n_devices > 1:
        raise ConfigError(f"--devices splits Meta-DT-family batches; {cfg.algo} trains on one "
                          "device (use --devices 1)")
    td_cfg = cfg.td
    data = job.data.train_data
    stats = transition_stats({k: np.asarray(v) for k, v in data.items()}, env.action_high)
    eval_keys = seed_keys(seeds, EVAL_STREAM)
    policy_axes = TDPolicy(0, 0, None)
    stage = TD_STAGES.get(cfg.algo)(StageInputs(
        cfg, data, stats, seeds, baseline_hash(job.data_hash, cfg, seeds), job.model_dir,
        job.opts, job.seconds, env.obs_dim, env.act_dim))

    ev = make_td_evaluator(env, cfg.eval, td_cfg, stage.agent.actor, stage.encode,
                           getattr(cfg, cfg.algo).exploration)
    run_eval = {m: jax.jit(jax.vmap(getattr(ev, m), in_axes=(policy_axes, None, 0)))
                for m in MODES}
    test_tasks = jax.tree.map(lambda x: x[:job.n_test], job.eval_tasks)

    def run_chunk(state, done, n):
        state, metrics = stage.run(state, data, stats, *stage.extra_args(state), n)
        return state, metrics["critic_loss"], _finite(stage.name, done + n, metrics)

    def train(opts):
        state, losses, curve = train_with_curves(
            stage.name, td_cfg.steps, td_cfg.log_every, cfg.eval.eval_every,
            stage.init(seed_keys(seeds, TD_STREAM)), run_chunk,
            lambda state: mean_test_returns(run_eval, stage.policy_of(state), test_tasks,
                                            eval_keys), len(seeds), opts)
        return stage.policy_of(state)._replace(stats=None), {
            "seeds": seeds, "loss_curve": losses.tolist(), "test_return_curve": curve.tolist()}

    target = jax.eval_shape(lambda: stage.policy_of(
        stage.init(seed_keys(seeds, TD_STREAM)))._replace(stats=None))
    policy, meta = cached_stage(stage.directory, stage.config_hash, target, train, job.opts)
    job.seconds[stage.name] = time.perf_counter() - stage.started

    t0 = time.perf_counter()
    policy = policy._replace(stats=stats)
    evaluation = jax.tree.map(np.asarray, run_eval[cfg.mode](policy, job.eval_tasks, eval_keys))
    job.seconds["evaluation"] = time.perf_counter() - t0
    return evaluation, meta["loss_curve"], meta["test_return_curve"]


def peak_bytes(cfg: RunConfig, env) -> Dict[str, Tuple[float, str]]:
    """A rough upper estimate (`algos.common.Family.peak_bytes`) of the actor-critic's
    training step for every seed: its networks with gradients and Adam moments, a batch's
    activations and the training transitions."""
    t, S = cfg.td, cfg.num_seeds
    width = env.obs_dim + env.act_dim + 64          # s, a and a generous z
    networks = 3 * (t.layers * t.hidden * t.hidden + width * t.hidden)   # actor, 2 critics
    n_train = cfg.split.train_tasks or env.n_train_tasks
    data = n_train * cfg.data.episodes_per_task * env.episode_len * (2 * env.obs_dim +
                                                                     env.act_dim + 1)
    step = FLOAT_BYTES * (S * (4 * networks + 2 * t.batch_size * t.layers * t.hidden * 6) +
                          data)
    return {"the actor-critic's training step": (step, f"td.batch_size ({t.batch_size}), "
                                                 f"td.hidden or --num-seeds ({S})")}


FAMILIES.register(FAMILY, Family(train_and_evaluate, peak_bytes))
