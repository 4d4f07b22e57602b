"""The stages of a CORRO or CSRO run after the datasets: every seed at once (a leading vmap
axis), each stage cached under a hash of the configs it depends on and resumable from its
partial checkpoint, then the aligned zero- or few-shot evaluation. `metadt_jax.pipeline.run`
calls `train_and_evaluate` and writes the same results.json as for the DT family."""
from __future__ import annotations

import dataclasses
import os
import time
from typing import Callable, Dict, List, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs.registry import Registry
from metadt_jax.baselines import corro, csro
from metadt_jax.baselines.td_agent import TDPolicy, make_td_evaluator, transition_stats
from metadt_jax.checkpoint import has_checkpoint, load_tree, remove, save_tree
from metadt_jax.config import MODES, RunConfig, stage_hash
from metadt_jax.pipeline import _EVAL_KEY, SCORES, _check_finite, seed_keys
from metadt_jax.resumable import LoopOptions, run_resumable

# Seed streams of the baselines' stages (the DT family uses 1-3).
_MODEL_KEY, _ENCODER_KEY, _TD_KEY = 11, 12, 13


def _finite(stage: str, step: int, metrics: Dict[str, jax.Array]) -> Dict[str, float]:
    """Means over seeds for the progress line; a NaN or inf loss ends the run (NonFiniteError)."""
    values = {k: np.asarray(v) for k, v in metrics.items()}
    _check_finite(stage, step, np.concatenate([v.reshape(-1) for v in values.values()]))
    return {k: float(np.mean(v)) for k, v in values.items()}


def _cached_stage(name: str, directory: str, config_hash: str, total: int, chunk: int,
                  init_carry: Callable, advance: Callable, keep: Callable,
                  opts: LoopOptions, meta: Callable = lambda carry: {}):
    """A trained stage's kept tree (and its meta): loaded from `directory` when it holds one of
    this config, else trained (resumable from directory.partial) and saved there.
    init_carry() -> carry; advance(carry, done, n) -> (carry, metrics); keep(carry) -> tree."""
    if has_checkpoint(directory):
        target = jax.eval_shape(lambda: keep(init_carry()))
        return load_tree(directory, target, config_hash)
    carry = run_resumable(name, total, chunk, init_carry(), advance,
                          LoopOptions(directory + ".partial", config_hash, opts.checkpoint_every_s,
                                      opts.progress, opts.log_dir))
    tree, extra = keep(carry), meta(carry)
    save_tree(directory, tree, {"config_hash": config_hash, **extra})
    remove(directory + ".partial")
    return tree, {"config_hash": config_hash, **extra}


# Fields that only change the evaluation, not what a stage learns: kept out of stage hashes.
_EVAL_ONLY = ("exploration", "context_horizon")


def _training_fields(c, exclude=()) -> dict:
    return {k: v for k, v in dataclasses.asdict(c).items()
            if k not in _EVAL_ONLY and k not in exclude}


def _model_fields(c) -> dict:
    return {k: getattr(c, k) for k in ("model_latent", "model_hidden", "model_layers",
                                       "model_beta", "model_lr", "model_batch_size",
                                       "model_steps")}


class _StageInputs(NamedTuple):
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


class _PolicyStage(NamedTuple):
    """The last, policy-learning stage of a TD algorithm, ready for `_cached_stage`."""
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


def _corro_stages(inputs: _StageInputs) -> _PolicyStage:
    """CORRO: the optional CVAE negative model, the InfoNCE encoder (both trained or loaded
    here), then TD3+BC on [s, z] with the frozen encoder's z of every transition."""
    c, td_cfg = inputs.cfg.corro, inputs.cfg.td
    data, stats, seeds, opts = inputs.data, inputs.stats, inputs.seeds, inputs.opts
    model_dir, obs_dim, act_dim = inputs.model_dir, inputs.obs_dim, inputs.act_dim
    model_params, model_hash = None, None
    if c.negative_source == "model":
        t0 = time.perf_counter()
        model, m_init, m_run = corro.make_corro_model_train(c, obs_dim, act_dim)
        model_hash = stage_hash(inputs.base_hash, _model_fields(c))
        m_run = jax.jit(jax.vmap(m_run, in_axes=(0, None, None, None)), static_argnums=3)
        m_init = jax.jit(jax.vmap(m_init))

        def m_advance(state, done, n):
            state, metrics = m_run(state, data, stats, n)
            return state, _finite("corro_model", done + n, metrics)

        model_params, _ = _cached_stage(
            "corro_model", os.path.join(model_dir, f"corro_model-{model_hash}"), model_hash,
            c.model_steps, c.log_every, lambda: m_init(seed_keys(seeds, _MODEL_KEY)),
            m_advance, lambda s: s.params, opts, lambda s: {"seeds": seeds})
        inputs.seconds["corro_model"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    encoder, e_init, e_run = corro.make_corro_encoder_train(c, obs_dim, act_dim)
    enc_hash = stage_hash(inputs.base_hash, model_hash, _training_fields(c, _model_fields(c)))
    e_run = jax.jit(jax.vmap(e_run, in_axes=(0, None, None, 0 if model_params is not None
                                             else None, None)), static_argnums=4)
    e_init = jax.jit(jax.vmap(e_init))

    def e_advance(state, done, n):
        state, metrics = e_run(state, data, stats, model_params, n)
        return state, _finite("corro_encoder", done + n, metrics)

    enc_params, _ = _cached_stage(
        "corro_encoder", os.path.join(model_dir, f"corro_encoder-{enc_hash}"), enc_hash,
        c.steps, c.log_every, lambda: e_init(seed_keys(seeds, _ENCODER_KEY)), e_advance,
        lambda s: s.params, opts, lambda s: {"seeds": seeds})
    inputs.seconds["corro_encoder"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    encodings = jax.jit(jax.vmap(lambda p: corro.encode_dataset(encoder, p, data, stats)))(
        enc_params)
    agent, t_init, t_run = corro.make_corro_td_train(td_cfg, c, obs_dim, act_dim)
    td_hash = stage_hash(enc_hash, _training_fields(td_cfg), inputs.cfg.eval.eval_every, "corro")
    return _PolicyStage(
        "td_corro", os.path.join(model_dir, f"td_corro-{td_hash}"), td_hash, agent,
        corro.encode_fn(c), jax.jit(jax.vmap(t_init)),
        jax.jit(jax.vmap(t_run, in_axes=(0, None, None, 0, None)), static_argnums=4),
        lambda state: (encodings,), lambda state: TDPolicy(state.td.actor, enc_params, stats), t0)


def _csro_stages(inputs: _StageInputs) -> _PolicyStage:
    """CSRO: one stage that trains the encoder (CLUB and distance-metric losses) beside the
    actor-critic."""
    t0 = time.perf_counter()
    c, td_cfg, stats = inputs.cfg.csro, inputs.cfg.td, inputs.stats
    agent, t_init, t_run = csro.make_csro_train(td_cfg, c, inputs.obs_dim, inputs.act_dim)
    td_hash = stage_hash(inputs.base_hash, _training_fields(td_cfg), _training_fields(c),
                         inputs.cfg.eval.eval_every, "csro")
    return _PolicyStage(
        "csro", os.path.join(inputs.model_dir, f"csro-{td_hash}"), td_hash, agent,
        csro.encode_fn(c), jax.jit(jax.vmap(t_init)),
        jax.jit(jax.vmap(t_run, in_axes=(0, None, None, None)), static_argnums=3),
        lambda state: (), lambda state: TDPolicy(state.td.actor, state.encoder, stats), t0)


# TD algorithm -> the builder of its stages (its names are metadt_jax.baselines.config.TD_ALGOS).
TD_STAGES = Registry("TD algorithm")
TD_STAGES.register("corro", _corro_stages)
TD_STAGES.register("csro", _csro_stages)


def train_and_evaluate(cfg: RunConfig, env, train_data: Dict[str, jax.Array], eval_tasks,
                       n_test: int, seeds: List[int], model_dir: str, data_hash: str,
                       opts: LoopOptions, seconds: Dict[str, float]):
    """Trains (or loads) every stage of cfg.algo for all seeds and evaluates in cfg.mode.
    eval_tasks: the test tasks then the evaluated training tasks (n_test of them test).
    Returns (episode returns [S, task, episode], critic loss per log interval [n_logs, S],
    test returns along training [n_evals, 2, S]); fills `seconds` per stage."""
    td_cfg = cfg.td
    stats = transition_stats({k: np.asarray(v) for k, v in train_data.items()},
                             env.action_high)
    data = train_data
    n_seeds = len(seeds)
    every = cfg.eval.eval_every
    n_logs = td_cfg.steps // td_cfg.log_every
    n_evals = td_cfg.steps // every if every else 0
    eval_keys = seed_keys(seeds, _EVAL_KEY)      # the DT family's evaluation stream
    policy_axes = TDPolicy(0, 0, None)
    algo_cfg = getattr(cfg, cfg.algo)
    stage = TD_STAGES.get(cfg.algo)(_StageInputs(
        cfg, data, stats, seeds, stage_hash(data_hash, cfg.dataset, cfg.split, seeds), model_dir,
        opts, seconds, env.obs_dim, env.act_dim))

    ev = make_td_evaluator(env, cfg.eval, td_cfg, stage.agent.actor, stage.encode,
                           algo_cfg.exploration)
    run_eval = {m: jax.jit(jax.vmap(getattr(ev, m), in_axes=(policy_axes, None, 0)))
                for m in MODES}

    def advance(carry, done, n):
        """carry (state, losses [n_logs, S], test-return curve [n_evals, 2, S])."""
        state, losses, curve = carry
        state, metrics = stage.run(state, data, stats, *stage.extra_args(state), n)
        out = _finite(stage.name, done + n, metrics)
        losses = losses.at[done // td_cfg.log_every].set(metrics["critic_loss"])
        if n_evals and (done + n) % every == 0:
            test_return = evaluate_test(state)
            curve = curve.at[(done + n) // every - 1].set(test_return)
            out.update({f"test_{m}": float(np.mean(r)) for m, r in zip(MODES, test_return)})
        return (state, losses, curve), out

    def init_carry():
        return (stage.init(seed_keys(seeds, _TD_KEY)), jnp.full((n_logs, n_seeds), jnp.nan),
                jnp.full((n_evals, len(MODES), n_seeds), jnp.nan))

    def curves_meta(carry):
        return {"seeds": seeds, "loss_curve": np.asarray(carry[1]).tolist(),
                "test_return_curve": np.asarray(carry[2]).tolist()}

    test_tasks = jax.tree.map(lambda x: x[:n_test], eval_tasks)

    def evaluate_test(state) -> np.ndarray:
        """Mean test return per mode and seed [2, S] (the training curve's points)."""
        policy = stage.policy_of(state)
        return np.stack([np.asarray(SCORES[m](run_eval[m](policy, test_tasks, eval_keys)))
                         .mean(-1) for m in MODES])

    keep = lambda carry: stage.policy_of(carry[0])._replace(stats=None)
    policy, meta = _cached_stage(stage.name, stage.directory, stage.config_hash, td_cfg.steps,
                                 td_cfg.log_every, init_carry, advance, keep, opts, curves_meta)
    seconds[stage.name] = time.perf_counter() - stage.started

    t0 = time.perf_counter()
    policy = policy._replace(stats=stats)
    returns = np.asarray(run_eval[cfg.mode](policy, eval_tasks, eval_keys))
    seconds["evaluation"] = time.perf_counter() - t0
    return returns, meta["loss_curve"], meta["test_return_curve"]
