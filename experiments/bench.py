"""python -m experiments.bench: speed and memory figures, as JSON lines and a summary table.

    python -m experiments.bench [--what envs,data,train,eval] [--envs cheetah_vel,...]
                                [--batches 1024,8192] [--seeds 5] [--steps 500]
                                [--pipeline ENV] [--profile DIR] [--out FILE.jsonl]

- envs: env steps/s of the project's vmapped rollout beside raw `mjx.step` at the same batch
  (experiments.bench_envs).
- data: where each env's data stage (`--preset paper`) spends its time: SAC's milliseconds per
  gradient update of all tasks' agents after its compile, and the SAC stage projected from it,
  with the share of SAC's time that its env steps alone take (`sac_env_steps`); then the
  scoring of its checkpoints and of the random policy (one job list; its compile is that of
  the rollout program, which the dataset rollouts reuse), the dataset rollouts and the three
  writes, each timed once, as the stage runs them.
- train: world-model and Meta-DT training steps/s at the paper's Cheetah-Vel shapes (batch
  128, K = 20, k = 5, state 20, action 6), all seeds in one program as the pipeline builds it
  on this backend (`metadt_jax.core.seeds.seed_program`: side by side on CPU, vmapped
  elsewhere) and, with several seeds, the other program too, beside a PyTorch eager model of
  the same shapes timed in the same process (skipped, with a note, without torch).
- eval: seconds for 5 test tasks x 5 episodes x `--seeds` seeds after compile, and the
  compile time, for zero-shot and few-shot.
- --pipeline ENV: the whole pipeline with --preset paper and `--seeds` seeds, both modes as a
  sweep runs them (each run's wall-clock and stage seconds from its results.json, and the
  total).
--profile DIR: the train programs and one SAC call also run under jax.profiler (traces under
DIR), and their rows carry the device kernels per step (experiments.kernel_profile).
Every row carries the device and, on accelerators, the peak device memory so far.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from experiments.cli_types import (PAPER_MJX_ENVS, appendable_file, choice_list, env_name,
                                   mjx_env_list, positive_int, positive_int_list)
from experiments.kernel_profile import summary_lines, trace_kernels
from metadt_jax.pipeline import use_concurrent_gpu_schedule
from metadt_jax.core.seeds import SEED_PROGRAMS, seed_program_name

OBS, ACT, LATENT, T = 20, 6, 16, 200     # Cheetah-Vel


def _device() -> str:
    d = jax.devices()[0]
    return f"{d.platform}:{d.device_kind}"


def _peak_memory_mb():
    stats = jax.devices()[0].memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    return None if peak is None else peak / 2 ** 20


def timed(fn, *args):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t0


def _paper_dt_config(preset: str = "paper"):
    from metadt_jax.configs import resolve
    return resolve("cheetah_vel", preset)


def _synthetic_dt_data(cfg, n_tasks=45, n_episodes=20):
    from metadt_jax.algos.meta_dt.train_transformer import DTData
    r = np.random.default_rng(0)
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    return DTData(f32(r.normal(size=(n_tasks, n_episodes, T, OBS))),
                  f32(r.uniform(-1, 1, (n_tasks, n_episodes, T, ACT))),
                  f32(r.normal(size=(n_tasks, n_episodes, T))),
                  f32(r.normal(size=(n_tasks, n_episodes, T, LATENT))),
                  jnp.tile(jnp.arange(5), (n_tasks, 1)),
                  f32(r.uniform(size=(n_tasks, 5, T - cfg.meta_dt.prompt_len + 1))))


def print_row(row: dict, out: Optional[str] = None) -> None:
    """One bench row as a JSON line on stdout and, with `out`, appended to that file."""
    line = json.dumps(row)
    print(line, flush=True)
    if out:
        with open(out, "a") as f:
            f.write(line + "\n")


def seed_train_program(init, run, data, n_seeds: int, program: str):
    """(step, state): `n_seeds` seeds' training states from `init(key, data)` and their jitted
    step `step(state, data, steps) -> (state, metrics)`, the seeds run as
    SEED_PROGRAMS[program] (the state is donated)."""
    keys = jax.random.split(jax.random.key(0), n_seeds)
    state = jax.jit(jax.vmap(init, in_axes=(0, None)))(keys, data)
    step = jax.jit(SEED_PROGRAMS[program](run, data_per_seed=False), static_argnums=2,
                   donate_argnums=0)
    return step, state


def train_bench_inputs(preset: str = "paper"):
    """(cfg, data) of the train bench: Cheetah-Vel's `preset` config (paper: batch 128, K = 20,
    k = 5, d = 128, 3 layers) and synthetic data of Cheetah-Vel's shapes (state 20, action 6,
    45 tasks x 20 episodes of 200 steps)."""
    cfg = _paper_dt_config(preset)
    return cfg, _synthetic_dt_data(cfg)


def meta_dt_bench_model(cfg, dtype: str):
    """(init, run, batch) of the train bench's Meta-DT: `cfg`'s in compute dtype `dtype`."""
    import dataclasses
    from metadt_jax.algos.meta_dt.train_transformer import make_meta_dt_train
    m = dataclasses.replace(cfg.meta_dt, compute_dtype=dtype)
    _, init, run = make_meta_dt_train(m, OBS, ACT, LATENT, T)
    return (lambda key, _: init(key)), run, m.batch_size


def bench_train(n_seeds: int, steps: int, dtypes=("float32",), profile_dir=None) -> list:
    """Rows of steps/s; with `profile_dir`, each program also runs `steps` steps more under the
    profiler and its row gets the kernel summary (`profile`)."""
    from metadt_jax.algos.meta_dt.train_world_model import make_world_model_train
    cfg, data = train_bench_inputs()
    rows = []
    # The pipeline's seed program on this backend, and with several seeds the other one.
    pipeline_program = seed_program_name()
    programs = [pipeline_program] + ([p for p in SEED_PROGRAMS if p != pipeline_program]
                                     if n_seeds > 1 else [])

    def timed_rows(model, impl, batch, init, run, data):
        for program in programs:
            step, state = seed_train_program(init, run, data, n_seeds, program)
            (state, _), compile_s = timed(step, state, data, steps)
            (state, _), seconds = timed(step, state, data, steps)
            row = {"bench": "train", "model": model, "impl": impl,
                   "seed_program": program, "pipeline": program == pipeline_program,
                   "seeds": n_seeds, "batch": batch, "steps_per_s": steps / seconds,
                   "seed_steps_per_s": n_seeds * steps / seconds, "first_call_s": compile_s}
            if profile_dir:
                _, row["profile"] = trace_kernels(step, (state, data, steps), steps, os.path.join(
                    profile_dir, f"{model}-{impl.replace(' ', '-')}-{program}-{n_seeds}"))
            rows.append(row)

    for dtype in dtypes:
        init, run, batch = meta_dt_bench_model(cfg, dtype)
        timed_rows("meta_dt", f"jax {dtype}", batch, init, run, data)
    wm = make_world_model_train(cfg.world_model, OBS)
    wm_data = {"observations": data.obs, "actions": data.actions, "rewards": data.rtg,
               "next_observations": data.obs}
    timed_rows("world_model", "jax", cfg.world_model.batch_size, wm.init, wm.run, wm_data)
    rows.append(bench_torch_reference(cfg.meta_dt, steps))
    return rows


def bench_torch_reference(m, steps: int) -> dict:
    """A PyTorch eager Meta-DT of the same shapes (prompt (3k) + (z, R, s, a) x K tokens,
    pre-LN blocks, AdamW, clipping), batches sampled on the device: one seed."""
    try:
        import torch
        import torch.nn as tnn
    except ImportError:
        return {"bench": "train", "model": "meta_dt", "impl": "torch_eager",
                "skipped": "torch is not installed"}
    dev = "cuda" if torch.cuda.is_available() else "cpu"
    d, K, k, B = m.d_model, m.seq_len, m.prompt_len, m.batch_size

    class Block(tnn.Module):
        def __init__(self):
            super().__init__()
            self.ln1, self.ln2 = tnn.LayerNorm(d), tnn.LayerNorm(d)
            self.attn = tnn.MultiheadAttention(d, m.n_heads, dropout=m.dropout, batch_first=True)
            self.mlp = tnn.Sequential(tnn.Linear(d, m.mlp_dim), tnn.ReLU(),
                                      tnn.Linear(m.mlp_dim, d), tnn.Dropout(m.dropout))

        def forward(self, x, mask):
            h = self.ln1(x)
            x = x + self.attn(h, h, h, attn_mask=mask, need_weights=False)[0]
            return x + self.mlp(self.ln2(x))

    class Model(tnn.Module):
        def __init__(self):
            super().__init__()
            self.time, self.ptime = tnn.Embedding(T, d), tnn.Embedding(T, d)
            self.emb = tnn.ModuleList([tnn.Linear(n, d) for n in (LATENT, 1, OBS, ACT)])
            self.pemb = tnn.ModuleList([tnn.Linear(n, d) for n in (1, OBS, ACT)])
            self.ln, self.lnf = tnn.LayerNorm(d), tnn.LayerNorm(d)
            self.blocks = tnn.ModuleList([Block() for _ in range(m.n_layers)])
            self.head = tnn.Linear(d, ACT)
            self.drop = tnn.Dropout(m.dropout)

        def forward(self, z, r, s, a, ts, pr, ps, pa, pts):
            t = self.time(ts)
            main = torch.stack([e(x) + t for e, x in zip(self.emb, (z, r, s, a))], 2)
            pt = self.ptime(pts)
            prompt = torch.stack([e(x) + pt for e, x in zip(self.pemb, (pr, ps, pa))], 2)
            x = torch.cat([prompt.reshape(B, 3 * k, d), main.reshape(B, 4 * K, d)], 1)
            n = x.shape[1]
            mask = torch.triu(torch.ones(n, n, dtype=torch.bool, device=x.device), 1)
            x = self.drop(self.ln(x))
            for block in self.blocks:
                x = block(x, mask)
            x = self.lnf(x)[:, 3 * k:].reshape(B, K, 4, d)[:, :, 2]
            return torch.tanh(self.head(x))

    model = Model().to(dev)
    opt = torch.optim.AdamW(model.parameters(), lr=m.lr, weight_decay=m.weight_decay)
    g = torch.Generator(device=dev).manual_seed(0)
    data = {n: torch.randn((45 * 20, T, dim), device=dev, generator=g)
            for n, dim in (("z", LATENT), ("r", 1), ("s", OBS), ("a", ACT))}

    def step():
        ep = torch.randint(0, 45 * 20, (B,), device=dev)
        t0 = torch.randint(0, T - K, (B,), device=dev)
        idx = t0[:, None] + torch.arange(K, device=dev)
        pidx = torch.randint(0, T - k, (B,), device=dev)[:, None] + torch.arange(k, device=dev)
        take = lambda x, i: x[ep[:, None], i]
        pred = model(take(data["z"], idx), take(data["r"], idx), take(data["s"], idx),
                     take(data["a"], idx), idx, take(data["r"], pidx), take(data["s"], pidx),
                     take(data["a"], pidx), pidx)
        loss = torch.mean((pred - take(data["a"], idx)) ** 2)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), m.grad_clip)
        opt.step()
        return loss

    sync = torch.cuda.synchronize if dev == "cuda" else (lambda: None)
    for _ in range(20):
        step()
    sync()
    n = max(50, steps // 2)
    t0 = time.perf_counter()
    for _ in range(n):
        step()
    sync()
    seconds = time.perf_counter() - t0
    return {"bench": "train", "model": "meta_dt", "impl": "torch_eager", "seeds": 1,
            "batch": B, "steps_per_s": n / seconds, "seed_steps_per_s": n / seconds,
            "torch": torch.__version__}


def bench_eval(n_seeds: int) -> list:
    import envs
    from metadt_jax.algos.meta_dt.evaluate import PolicyParams, make_evaluator
    from metadt_jax.algos.meta_dt.inputs import dummy_inputs
    from metadt_jax.algos.meta_dt.train_transformer import make_transformer
    from metadt_jax.algos.meta_dt.train_world_model import make_world_model_train
    cfg = _paper_dt_config()
    env = envs.make("cheetah_vel")
    dt = make_transformer(cfg.meta_dt, ACT, T)
    wm = make_world_model_train(cfg.world_model, OBS)
    data = _synthetic_dt_data(cfg, 2, 2)
    wm_data = {"observations": data.obs, "actions": data.actions, "rewards": data.rtg,
               "next_observations": data.obs}
    keys = jax.random.split(jax.random.key(0), n_seeds)
    main, prompt = dummy_inputs(cfg.meta_dt, OBS, ACT, LATENT)
    params = PolicyParams(jax.vmap(lambda kk: dt.init(kk, main, prompt))(keys),
                          jax.vmap(lambda kk: wm.init(kk, wm_data).params)(keys),
                          jnp.zeros((n_seeds, OBS)), jnp.ones((n_seeds, OBS)),
                          jnp.full(n_seeds, -50.0), jnp.zeros((n_seeds, 31)))
    evaluator = make_evaluator(env, cfg.world_model, cfg.meta_dt, cfg.eval, dt, wm.model)
    tasks = jax.tree.map(jnp.asarray, env.task_split().select(env.task_split().test_ids))
    rows = []
    for mode in ("zero_shot", "few_shot"):
        fn = jax.jit(jax.vmap(getattr(evaluator, mode), in_axes=(0, None, 0, None)))
        _, first = timed(fn, params, tasks, keys, None)
        returns, seconds = timed(fn, params, tasks, keys, None)
        rows.append({"bench": "eval", "mode": mode, "seeds": n_seeds,
                     "episodes": int(np.prod(returns.shape)), "seconds": seconds,
                     "compile_and_first_s": first})
    return rows


def bench_data(name: str, preset: str = "paper", profile_dir=None, overrides=None) -> list:
    """The data stage of env `name` in parts (module docstring). Scoring rolls out the actors
    of one SAC round in place of all of SAC's checkpoints: a rollout's time does not depend on
    the weights, so the parts cost what they cost after the full SAC without training it.
    With `profile_dir`, one more SAC call runs under the profiler (the SAC row's `profile`,
    per gradient update). `overrides` (stage -> fields, as --set gives them) change the
    preset's config."""
    from metadt_jax.collect import build_datasets as data_stage
    from metadt_jax.collect.sac import make_sac
    from metadt_jax.configs import make_env, resolve
    from metadt_jax.configs.stages import checkpoint_layout
    from metadt_jax.data.dataset import save_dataset
    cfg = resolve(name, preset, overrides=overrides)
    env = make_env(cfg)
    split = env.task_split()
    tasks = jax.tree.map(jnp.asarray, split.tasks)
    n_tasks = jax.tree.leaves(tasks)[0].shape[0]
    init, run_segments = make_sac(env, cfg.sac)
    sac = jax.jit(jax.vmap(init))(jax.random.split(jax.random.key(0), n_tasks), tasks)
    run = jax.jit(jax.vmap(run_segments, in_axes=(0, None)), static_argnums=1,
                  donate_argnums=0)
    per_call = checkpoint_layout(cfg.sac, env.episode_len).per_round   # checkpoints per call
    env_steps = per_call * cfg.sac.save_every                           # per task and call
    updates = env_steps // cfg.sac.envs_per_task * cfg.sac.updates_per_iteration
    # Calls until SAC's warm-up (no updates) is over, the first one with the compile.
    t0, done = time.perf_counter(), 0
    while done <= cfg.sac.warmup_steps:
        (sac, actors, _), done = jax.block_until_ready(run(sac, per_call)), done + env_steps
    warm_s = time.perf_counter() - t0
    (sac, actors, _), seconds = timed(run, sac, per_call)
    rows = [{"bench": "data", "env": name, "part": "sac", "ms_per_update": 1e3 * seconds / updates,
             "tasks": n_tasks, "updates_per_call": updates, "compile_and_warmup_s": warm_s,
             "projected_s": warm_s + seconds * (cfg.sac.total_steps - done) / env_steps}]
    if profile_dir:
        (sac, actors, _), rows[0]["profile"] = trace_kernels(
            run, (sac, per_call), updates, os.path.join(profile_dir, f"sac-{name}"))
    del sac   # the replay buffers
    env_s = timed(*_sac_env_steps(env, tasks, cfg.sac.envs_per_task,
                                   env_steps // cfg.sac.envs_per_task))[1]
    rows.append({"bench": "data", "env": name, "part": "sac_env_steps",
                 "ms_per_iteration": 1e3 * env_s / (env_steps // cfg.sac.envs_per_task),
                 "envs": n_tasks * cfg.sac.envs_per_task, "share_of_sac": env_s / seconds})
    n_ckpt = cfg.sac.total_steps // cfg.sac.save_every
    checkpoints = jax.tree.map(   # [task, n_ckpt, ...]: one round's actors, tiled
        lambda x: jnp.tile(x, (1, -(-n_ckpt // per_call)) + (1,) * (x.ndim - 2))[:, :n_ckpt],
        actors)
    actor = jax.tree.map(lambda x: np.asarray(x[:, -1]), actors)
    policies = data_stage.DatasetPolicies(actor, actor, {"sac_seconds": 0.0})
    # As the stage runs them: the checkpoints and the random policy as one job list, whose
    # call compiles the rollout program that the dataset rollouts then reuse.
    scoring = lambda: data_stage.checkpoint_and_random_returns(
        env, tasks, checkpoints, cfg.sac, jax.random.key(1), jax.random.key(2),
        cfg.data.rollout_actions, data_stage.stage_batch(env, cfg.sac, cfg.data, n_tasks))
    rows.append({"bench": "data", "env": name, "part": "scoring",
                 "seconds": timed(scoring)[1]})
    datasets, seconds = timed(data_stage.rollout_datasets, env, split, cfg.sac, cfg.data,
                               policies)
    rows.append({"bench": "data", "env": name, "part": "rollouts", "seconds": seconds})
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        for kind, dataset in datasets.items():
            save_dataset(os.path.join(tmp, f"{kind}.npz"), dataset)
        rows.append({"bench": "data", "env": name, "part": "writes",
                     "seconds": time.perf_counter() - t0,
                     "mb": sum(os.path.getsize(os.path.join(tmp, f)) for f in os.listdir(tmp))
                     / 2 ** 20})
    return rows


def _sac_env_steps(env, tasks, n_envs: int, n_iterations: int):
    """(program, keys, tasks), compiled by a first call: the env steps of one SAC call alone,
    as `rollout_episodes` of the uniform-random policy (every task's n_envs envs in lock step
    for n_iterations steps, a multiple of the episode length), so the SAC row's time splits
    into stepping and updates."""
    from metadt_jax.collect.rollout import random_policy, rollout_episodes
    uniform = random_policy(env)

    def one_task(key, task):
        def episode_round(key, _):
            key, k_round = jax.random.split(key)
            return key, rollout_episodes(env, uniform, None, task, k_round, n_envs).rewards.sum()
        return jax.lax.scan(episode_round, key, None, n_iterations // env.episode_len)[1].sum()

    n_tasks = jax.tree.leaves(tasks)[0].shape[0]
    program = jax.jit(jax.vmap(one_task))
    keys = jax.random.split(jax.random.key(3), n_tasks)
    jax.block_until_ready(program(keys, tasks))
    return program, keys, tasks


def bench_pipeline(env: str, n_seeds: int, overrides=None) -> list:
    """Meta-DT's whole pipeline on `env` (--preset paper) as a sweep of both modes runs it: on
    a fresh cache (datasets, models, persistent XLA programs), the first mode's run trains
    every stage and compiles the second's evaluation ahead; the second loads the models and
    evaluates. A row per mode (wall-clock, stage seconds, test return) and one with the total;
    `overrides` as in `bench_data`."""
    from metadt_jax.configs import MODES, resolve
    from metadt_jax.pipeline import compilation_cache_of, run
    rows = []
    with tempfile.TemporaryDirectory() as tmp, compilation_cache_of(f"{tmp}/cache"):
        start = time.perf_counter()
        for i, mode in enumerate(MODES):
            cfg = resolve(env, "paper", algo="meta_dt", mode=mode, num_seeds=n_seeds,
                          overrides=overrides)
            t0 = time.perf_counter()
            results = run(cfg, f"{tmp}/{mode}", cache=f"{tmp}/cache", progress=False,
                          later_modes=MODES[i + 1:])
            rows.append({"bench": "pipeline", "env": env, "mode": mode, "seeds": n_seeds,
                         "wall_s": time.perf_counter() - t0,
                         "stage_seconds": results["stage_seconds"],
                         "test_return": results["test_return_mean"],
                         "test_return_se": results["test_return_se"]})
        rows.append({"bench": "pipeline", "env": env, "mode": "total", "seeds": n_seeds,
                     "wall_s": time.perf_counter() - start})
    return rows


def bench_list(text: str) -> tuple:
    return choice_list(text, ("envs", "data", "train", "eval"), "bench")


def dtype_list(text: str) -> tuple:
    from metadt_jax.configs import CHOICES
    return choice_list(text, CHOICES["compute_dtype"], "dtype")


def summary_line(r: dict) -> str:
    """One row of the summary table."""
    if r["bench"] == "train":
        figure = r.get("skipped") or f"{r['steps_per_s']:,.0f} steps/s ({r['seeds']} seeds)"
        program = f" {r['seed_program']}" if "seed_program" in r else ""
        return f"| train | {r['model']} {r['impl']}{program} | {figure} | {r['device']} |"
    if r["bench"] == "eval":
        return (f"| eval | {r['mode']} {r['episodes']} episodes | {r['seconds']:.2f} s after "
                f"compile ({r['compile_and_first_s']:.1f} s first call) | {r['device']} |")
    if r["bench"] == "data":
        if r["part"] == "sac":
            figure = f"{r['ms_per_update']:.3f} ms per update, {r['projected_s']:.0f} s projected"
        elif r["part"] == "sac_env_steps":
            figure = (f"{r['ms_per_iteration']:.2f} ms per step of {r['envs']} envs, "
                      f"{r['share_of_sac']:.0%} of SAC")
        else:
            figure = f"{r['seconds']:.1f} s"
        return f"| data | {r['env']} {r['part'].replace('_', ' ')} | {figure} | {r['device']} |"
    if r["bench"] == "pipeline":
        stages = ", ".join(f"{k} {v:.0f} s" for k, v in r.get("stage_seconds", {}).items())
        return (f"| pipeline | {r['env']} {r['mode']} ({r['seeds']} seeds) | {r['wall_s']:.0f} s"
                f"{f' ({stages})' if stages else ''} | {r['device']} |")
    return (f"| envs | {r['env']} batch {r['batch']} | {r['project_steps_per_s']:,.0f} vs "
            f"raw {r['raw_mjx_steps_per_s']:,.0f} steps/s | {r['device']} |")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--what", default=("train", "eval"), type=bench_list,
                   help="any of envs, data, train, eval, comma-separated")
    p.add_argument("--envs", default=PAPER_MJX_ENVS, type=mjx_env_list)
    p.add_argument("--batches", default=(1024, 8192), type=positive_int_list)
    p.add_argument("--seeds", type=positive_int, default=5)
    p.add_argument("--steps", type=positive_int, default=500)
    p.add_argument("--dtypes", default=("float32", "bfloat16"), type=dtype_list,
                   help="Meta-DT compute dtypes to time (train)")
    p.add_argument("--pipeline", default=None, metavar="ENV", type=env_name)
    p.add_argument("--profile", default=None, metavar="DIR",
                   help="also trace each train program and SAC's update with jax.profiler "
                        "into DIR and report their device kernels per step (use a few "
                        "--steps: each traced step is kept)")
    p.add_argument("--set", action="append", default=[], metavar="STAGE.FIELD=VALUE",
                   help="override one config value of the data and pipeline benches, e.g. "
                        "--set sac.update_unroll=5 (repeatable); each row records them")
    p.add_argument("--out", default=None, type=appendable_file,
                   help="also append the JSON lines to this file")
    args = p.parse_args(argv)
    what = set(args.what)
    rows = []
    from experiments.run import UsageError, error_exit, parse_overrides
    from metadt_jax.configs import resolve
    from metadt_jax.core.errors import MetaDTError
    try:   # a bad --set is one error line before any bench runs
        overrides = parse_overrides(args.set)
        if overrides and "data" not in what and not args.pipeline:
            raise UsageError("--set applies to the data and pipeline benches (--what data, "
                             f"--pipeline ENV); got --what {','.join(args.what)}")
        set_envs = (list(args.envs) if "data" in what else []) + (
            [args.pipeline] if args.pipeline else [])
        for name in set_envs:
            resolve(name, "paper", overrides=overrides)
    except (UsageError, ValueError, MetaDTError) as err:
        return error_exit(err)
    # Timed as the entry points run (XLA_FLAGS choosing a scheduling mode override it).
    use_concurrent_gpu_schedule()

    def emit(new_rows):
        for row in new_rows:
            row.update(device=_device(), peak_memory_mb=_peak_memory_mb(),
                       xla_flags=os.environ.get("XLA_FLAGS", ""), overrides=args.set)
            print_row(row, args.out)
            rows.append(row)

    if "envs" in what:
        from experiments.bench_envs import bench_env
        for name in args.envs:
            for batch in args.batches:
                emit([bench_env(name, batch, 50, 3)])
    if "data" in what:
        for name in args.envs:
            emit(bench_data(name, profile_dir=args.profile, overrides=overrides))
    if "train" in what:
        emit(bench_train(args.seeds, args.steps, args.dtypes, args.profile))
    if "eval" in what:
        emit(bench_eval(args.seeds))
    if args.pipeline:
        emit(bench_pipeline(args.pipeline, args.seeds, overrides))
    print("\n| bench | what | figure | device |\n|---|---|---|---|")
    for r in rows:
        print(summary_line(r))
    for r in rows:
        if "profile" in r:
            label = r.get("part") or f"{r['model']} {r['impl']} {r['seed_program']}"
            print("\n".join(summary_lines(f"{label} ({r['device']})", r["profile"])))
    return 0


if __name__ == "__main__":
    sys.exit(main())
