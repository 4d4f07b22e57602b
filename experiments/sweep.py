"""python -m experiments.sweep: many runs of the pipeline as one resumable job.

    python -m experiments.sweep --out sweeps/point_robot --envs point_robot \\
        --algos meta_dt,dt,wo_context,wo_com,wo_prompt --modes zero_shot,few_shot \\
        --datasets medium --num-seeds 5 --preset paper [--study context_horizon] [--set ...]

Cells are env x dataset x algo x mode (x the values of --study); each is one
`experiments.run` with its own directory OUT/<env>/<dataset>/<algo>/<mode>[/<field>=<value>]
and a shared --cache, so datasets and world models are trained once for all cells that share
them. Every cell is validated before any runs. A cell whose results.json holds the same config
is finished and is not rerun: a killed sweep restarted with the same command continues, and
the cell that was running resumes from its stage checkpoints. OUT/sweep.json lists the cells
and their state. Bad input ends in one `error: ...` line and exit code 2.

Studies (paper Sec. 5.4 and App. G): context_horizon (h = 4, 6, 8), prompt_len (k = 3, 5, 7),
train_tasks (15, 30, 45 training tasks); the OOD Ant-Dir split is the env `ant_dir_ood`.
"""
from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import os
import sys
import time
from typing import Dict, List, NamedTuple, Optional, Tuple

from envs.registry import Registry
from experiments.cli_types import non_negative_seconds

STUDIES = Registry("study")
STUDIES.register("context_horizon", ("world_model", "context_horizon", (4, 6, 8)))
STUDIES.register("prompt_len", ("meta_dt", "prompt_len", (3, 5, 7)))
STUDIES.register("train_tasks", ("split", "train_tasks", (15, 30, 45)))


class Cell(NamedTuple):
    env: str
    dataset: str
    algo: str
    mode: str
    study: Optional[Tuple[str, str, object]]   # (stage, field, value) or None

    def path(self, root: str) -> str:
        parts = [root, self.env, self.dataset, self.algo, self.mode]
        if self.study is not None:
            parts.append(f"{self.study[1]}={self.study[2]}")
        return os.path.join(*parts)

    def name(self) -> str:
        extra = f" {self.study[1]}={self.study[2]}" if self.study else ""
        return f"{self.env} {self.dataset} {self.algo} {self.mode}{extra}"


def _list(text: str) -> List[str]:
    return [x for x in text.split(",") if x]


def plan(args, overrides: Dict[str, Dict]) -> List[Tuple[Cell, object]]:
    """Every cell with its resolved config; raises on the first bad name or value."""
    from metadt_jax.configs import resolve
    study_values = [None]
    if args.study:
        stage, field, values = STUDIES.get(args.study)
        study_values = [(stage, field, v) for v in values]
    cells = []
    for env, dataset, algo, mode, study in itertools.product(
            _list(args.envs), _list(args.datasets), _list(args.algos), _list(args.modes),
            study_values):
        cell_overrides = {k: dict(v) for k, v in overrides.items()}
        if study is not None:
            cell_overrides.setdefault(study[0], {})[study[1]] = study[2]
        cfg = resolve(env, args.preset, algo=algo, mode=mode, dataset=dataset, seed=args.seed,
                      num_seeds=args.num_seeds, overrides=cell_overrides)
        cells.append((Cell(env, dataset, algo, mode, study), cfg))
    return cells


def is_finished(path: str, cfg) -> bool:
    """results.json exists, parses, and was produced by this very config."""
    try:
        with open(os.path.join(path, "results.json")) as f:
            saved = json.load(f).get("config")
    except (OSError, ValueError, AttributeError):
        return False
    return isinstance(saved, dict) and cfg.made(saved)


def later_modes(later_cells: List[Tuple[Cell, object]], cfg, root: str) -> List[str]:
    """Modes of the unfinished later cells that run `cfg` in another mode (they load its
    models and only evaluate, so their evaluations can compile while this cell trains)."""
    return [cell.mode for cell, other in later_cells
            if dataclasses.replace(other, mode=cfg.mode) == cfg
            and not is_finished(cell.path(root), other)]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.sweep", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="sweep directory")
    p.add_argument("--envs", required=True, help="comma-separated env names")
    p.add_argument("--algos", default="meta_dt", help="comma-separated algorithms")
    p.add_argument("--modes", default="zero_shot,few_shot")
    p.add_argument("--datasets", default="medium")
    p.add_argument("--preset", default="default")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--num-seeds", type=int, default=1)
    p.add_argument("--study", default=None, help=f"one of: {', '.join(STUDIES.names())}")
    p.add_argument("--set", action="append", default=[], metavar="STAGE.FIELD=VALUE")
    p.add_argument("--cache", default="cache")
    p.add_argument("--checkpoint-every", type=non_negative_seconds, default=30.0,
                   metavar="SECONDS", help="seconds between partial checkpoints of a stage "
                   "(0: after every chunk)")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    from experiments.run import stop_on_sigterm
    with stop_on_sigterm():
        return _run_sweep(args, argv)


def _run_sweep(args, argv) -> int:
    from experiments.cli_types import jax_platform_error
    from experiments.run import UsageError, error_exit, parse_overrides
    from metadt_jax.core.io import write_json
    try:
        platform_error = jax_platform_error()
        if platform_error:
            raise UsageError(platform_error)
        if args.study:
            STUDIES.check(args.study)
        cells = plan(args, parse_overrides(args.set))
        from metadt_jax.pipeline import (check_output_dir, run, use_compilation_cache,
                                         use_concurrent_gpu_schedule)
        check_output_dir(args.out)
        check_output_dir(args.cache, "--cache")
        use_compilation_cache(args.cache)
        use_concurrent_gpu_schedule()
        states = {}
        for i, (cell, cfg) in enumerate(cells):
            path = cell.path(args.out)
            if is_finished(path, cfg):
                states[cell.name()] = "finished earlier"
                print(f"[sweep] {cell.name()}: finished earlier, not rerun", flush=True)
                continue
            t0 = time.perf_counter()
            results = run(cfg, path, cache=args.cache, progress=not args.quiet,
                          checkpoint_every_s=args.checkpoint_every,
                          later_modes=later_modes(cells[i + 1:], cfg, args.out))
            states[cell.name()] = "ran"
            print(f"[sweep] {cell.name()}: test return {results['test_return_mean']:.2f} ± "
                  f"{results['test_return_se']:.2f} ({time.perf_counter() - t0:.0f} s)",
                  flush=True)
        write_json(os.path.join(args.out, "sweep.json"), {
            "argv": sys.argv[1:] if argv is None else list(argv),
            "cells": [{"name": c.name(), "path": os.path.relpath(c.path(args.out), args.out),
                       "state": states[c.name()]} for c, _ in cells]})
    except (Exception, KeyboardInterrupt) as err:
        return error_exit(err, "interrupted (rerun the same command to continue)")
    print(f"[sweep] {len(cells)} cells done; report: python -m experiments.report {args.out}")
    return 0


if __name__ == "__main__":
    from experiments.run import exit_quietly
    sys.exit(exit_quietly(main()))
