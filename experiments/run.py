"""python -m experiments.run: the whole Meta-DT pipeline for one env, dataset and mode.

Only this entry point parses flags. Bad input ends in one `error: ...` line and exit code 2.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import sys


def build_parser() -> argparse.ArgumentParser:
    from envs import registered_names
    from metadt_jax.configs import DATASETS, MODES, PRESETS, algo_names
    p = argparse.ArgumentParser(
        prog="python -m experiments.run",
        description="Generate the offline datasets (per-task SAC), pretrain the context-aware "
                    "world model (Alg. 1), train Meta-DT (Alg. 2, 3) and evaluate it on the "
                    "held-out tasks (Alg. 4 few-shot or Alg. 5 zero-shot). Stages whose output "
                    "is already in --cache for the same config are reused.")
    p.add_argument("--env", default=None,
                   help=f"benchmark (required but with --list-config): "
                        f"{', '.join(registered_names())}")
    p.add_argument("--mode", default="zero_shot",
                   help=f"evaluation: {' or '.join(MODES)} (default zero_shot)")
    p.add_argument("--dataset", default="medium",
                   help=f"offline data type: {', '.join(DATASETS)} (default medium)")
    p.add_argument("--algo", default="meta_dt",
                   help=f"algorithm or ablation: {', '.join(algo_names())} (default meta_dt; "
                        "corro and csro are the TD-based baselines)")
    p.add_argument("--preset", default="default",
                   help=f"hyperparameters: {', '.join(PRESETS.names())}; paper = the paper's "
                        "tables (GPU), default = minutes on a 2-core CPU, smoke = seconds")
    p.add_argument("--seed", default="0", help="first seed, an integer >= 0 (default 0)")
    p.add_argument("--num-seeds", default="1",
                   help="seeds seed .. seed+N-1, trained and evaluated together (default 1)")
    p.add_argument("--out", default=None,
                   help="run directory for config.json and results.json "
                        "(default runs/<env>-<dataset>-<algo>-<mode>-seed<seed>)")
    p.add_argument("--cache", default="cache",
                   help="where datasets and model checkpoints are kept and reused "
                        "(default ./cache)")
    p.add_argument("--set", action="append", default=[], metavar="STAGE.FIELD=VALUE",
                   help="override one config value, e.g. --set meta_dt.steps=2000 (repeatable; "
                        "stages: sac, data, world_model, meta_dt, eval, split; td, corro, csro "
                        "for the TD baselines)")
    p.add_argument("--checkpoint-every", default="30", metavar="SECONDS",
                   help="save the state of long stages this often (and never sooner than 9x "
                        "the last save's duration), so a killed run resumes when restarted "
                        "with the same command (default 30)")
    p.add_argument("--devices", default="1",
                   help="split world-model and Meta-DT batches over this many devices "
                        "(data parallel; 0 = all; default 1)")
    p.add_argument("--datasets-only", action="store_true",
                   help="make (or reuse) the medium, expert and mixed datasets, write their "
                        "mean returns per type and task and SAC's record to OUT/datasets.json, "
                        "and stop before the world model")
    p.add_argument("--dry-run", action="store_true", help="print the resolved config and exit")
    p.add_argument("--list-config", action="store_true",
                   help="list every --set field (stage.field, type, default, its value in "
                        "--preset of --env when --env is given, meaning) and exit")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    return p


class UsageError(Exception):
    pass


class Terminated(KeyboardInterrupt):
    """SIGTERM outside a training loop (`stop_on_sigterm`)."""


@contextlib.contextmanager
def stop_on_sigterm():
    """Inside the block, SIGTERM (a scheduler's preemption, `timeout`) anywhere in a run ends
    it as Ctrl-C does: one `error: interrupted` line and exit code 130 (`error_exit`). Long
    stages install their own handler while they train, to stop after the chunk in flight with
    one more save. The previous handler comes back after."""
    def terminate(signum, frame):
        raise Terminated("stopped by SIGTERM")
    previous = signal.signal(signal.SIGTERM, terminate)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def exit_quietly(code: int) -> int:
    """An entry point's exit code; after a failure (its one `error:` line printed) stderr goes
    to /dev/null, so that what the interpreter's shutdown prints (orbax's asyncio loops
    closed mid-restore, say) never follows the error line."""
    if code:
        sys.stderr.flush()
        os.dup2(os.open(os.devnull, os.O_WRONLY), 2)
    return code


def error_exit(err: BaseException, interrupted: str = "interrupted") -> int:
    """A CLI failure as one `error:` line on stderr and its exit code (130 for Ctrl-C or
    SIGTERM, else 2); a bug (an error with no user-facing line) is re-raised with its
    traceback."""
    from metadt_jax.core.errors import error_line
    if isinstance(err, KeyboardInterrupt):
        # A stage stopped by SIGTERM says where it stopped and where its state is.
        line, code = (f"{interrupted}: {err}" if str(err) else interrupted), 130
    else:
        line, code = (str(err) if isinstance(err, UsageError) else error_line(err)), 2
    if line is None:
        raise err
    print(f"error: {line}", file=sys.stderr)
    return code


def _int(name: str, text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise UsageError(f"--{name} must be an integer; got {text!r}") from None


def parse_overrides(items) -> dict:
    overrides: dict = {}
    for item in items:
        key, sep, raw = item.partition("=")
        stage, dot, field = key.partition(".")
        if not sep or not dot or not field:
            raise UsageError(f"--set takes STAGE.FIELD=VALUE; got {item!r}")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        overrides.setdefault(stage, {})[field] = value
    return overrides


def main(argv=None) -> int:
    parser = build_parser()
    # argparse's own usage errors already print one line and exit 2.
    args = parser.parse_args(argv)
    if args.env is None and not args.list_config:
        parser.error("the following arguments are required: --env")
    with stop_on_sigterm():
        return _run_command(args)


def _run_command(args) -> int:
    from experiments.cli_types import jax_platform_error
    from metadt_jax.configs import resolve
    try:
        if args.list_config:
            return _list_config(args)
        platform_error = jax_platform_error()
        if platform_error:
            raise UsageError(platform_error)
        seed, num_seeds = _int("seed", args.seed), _int("num-seeds", args.num_seeds)
        devices = _int("devices", args.devices)
        try:
            checkpoint_every = float(args.checkpoint_every)
        except ValueError:
            raise UsageError(f"--checkpoint-every must be a number of seconds; got "
                             f"{args.checkpoint_every!r}") from None
        if not checkpoint_every >= 0:
            raise UsageError(f"--checkpoint-every must be >= 0 seconds; got {checkpoint_every}")
        cfg = resolve(args.env, args.preset, algo=args.algo, mode=args.mode,
                      dataset=args.dataset, seed=seed, num_seeds=num_seeds,
                      overrides=parse_overrides(args.set))
        if args.dry_run:
            print(json.dumps(cfg.to_dict(), indent=2))
            return 0
        out = args.out or os.path.join("runs", f"{cfg.env}-datasets" if args.datasets_only else
                                       f"{cfg.env}-{cfg.dataset}-{cfg.algo}-{cfg.mode}-seed"
                                       f"{cfg.seed}")
        from metadt_jax.pipeline import (check_output_dir, run, use_compilation_cache,
                                         use_concurrent_gpu_schedule)
        check_output_dir(args.cache, "--cache")
        use_compilation_cache(args.cache)
        use_concurrent_gpu_schedule()
        if args.datasets_only:
            return _datasets_only(cfg, out, args.cache, not args.quiet, checkpoint_every)
        results = run(cfg, out, cache=args.cache, progress=not args.quiet,
                      checkpoint_every_s=checkpoint_every, devices=devices)
    except (Exception, KeyboardInterrupt) as err:
        return error_exit(err)
    se = f" ± {results['test_return_se']:.2f}" if len(results["seeds"]) > 1 else ""
    print(f"{cfg.env} {cfg.dataset} {cfg.algo} {cfg.mode}: test return "
          f"{results['test_return_mean']:.2f}{se} (train tasks {results['train_return_mean']:.2f})"
          f"; results in {os.path.join(out, 'results.json')}")
    print("stage seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in
                                        results["stage_seconds"].items()))
    return 0


def _list_config(args) -> int:
    """--list-config: one line per field, columns aligned."""
    import metadt_jax  # noqa: F401  (registers the algorithms and their stages)
    from metadt_jax.configs.describe import config_fields
    rows = config_fields(args.env, args.preset, args.algo, args.dataset)

    def show(value) -> str:
        """JSON; a long list (per-task checkpoint steps) as its first items and its length."""
        text = json.dumps(value)
        if isinstance(value, (list, tuple)) and len(text) > 32:
            text = f"[{', '.join(json.dumps(v) for v in value[:3])}, ... ({len(value)} values)]"
        return text
    table = [("field", "type", "default") + ((f"{args.env} {args.preset}",) if args.env else ())
             + ("meaning",)]
    for r in rows:
        table.append((f"{r.stage}.{r.name}", r.type, show(r.default)) +
                     ((show(r.value),) if args.env else ()) + (r.meaning,))
    widths = [max(len(row[i]) for row in table) for i in range(len(table[0]) - 1)]
    try:
        for row in table:
            print("  ".join(c.ljust(w) for c, w in zip(row, widths)) + "  " + row[-1])
        sys.stdout.flush()
    except BrokenPipeError:   # `| head`: the reader has all it wanted
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 0


def _datasets_only(cfg, out: str, cache: str, progress: bool, checkpoint_every: float) -> int:
    from metadt_jax.configs import make_env
    from metadt_jax.core.io import write_json
    from metadt_jax.collect.data_stage import dataset_report
    from metadt_jax.pipeline import check_output_dir
    check_output_dir(out)
    report = dataset_report(cfg, make_env(cfg), cache, progress, checkpoint_every,
                            os.path.join(out, "logs"))
    write_json(os.path.join(out, "datasets.json"), report)
    means = ", ".join(f"{kind} {d['return_mean']:.2f}" + (
        f" ({d['normalised_mean']:.2f} normalised)" if d.get("normalised_mean") is not None
        else "") for kind, d in report["datasets"].items())
    print(f"{cfg.env} datasets ({report['seconds']:.1f} s): mean episode return {means}; "
          f"Medium: {report['medium_rule']}; "
          f"SAC did not learn {len(report['sac_unlearned_task_ids'])} of "
          f"{len(report['datasets']['medium']['return_per_task'])} tasks; "
          f"report in {os.path.join(out, 'datasets.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(exit_quietly(main()))
