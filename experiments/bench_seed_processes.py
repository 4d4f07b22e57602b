"""python -m experiments.bench_seed_processes: several seeds' Meta-DT training as one program or
as one process per seed, on one device.

    python -m experiments.bench_seed_processes [--seeds 5] [--steps 2000] [--dtype bfloat16]
                                               [--preset paper] [--out FILE.jsonl]

The model is the train bench's (`experiments.bench --what train`: Cheetah-Vel's `--preset`
Meta-DT on synthetic data of its shapes). First `--seeds` seeds in one program, the pipeline's
(vmapped on an accelerator, side by side on CPU); then `--seeds` processes of one seed each at
once. On an NVIDIA GPU start the MPS daemon first (`nvidia-cuda-mps-control -d`), so that the
processes share the GPU's SMs instead of taking turns. Every process compiles its step (one
untimed call of `--steps` steps), waits until all have, then times `--steps` steps. A row's
`seed_steps_per_s` is every seed's timed steps over the span from the first start to the last
end, so processes that do not overlap count against themselves. JSON lines, then a table.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

from experiments.bench import print_row
from experiments.cli_types import appendable_file, positive_int

POLL_S = 0.02
# A child that has not compiled by then has hung (a paper-shape compile takes about 30 s on
# the 2-core CPU).
READY_TIMEOUT_S = 600.0
DTYPES = ("float32", "bfloat16")
PRESETS = ("paper", "smoke")


def _child(folder: str, index: int, n_seeds: int, steps: int, dtype: str, preset: str) -> int:
    """One process: compile, say ready, wait for go, time `steps` steps, write the result."""
    import jax
    from experiments.bench import (meta_dt_bench_model, seed_train_program, timed,
                                   train_bench_inputs)
    from metadt_jax.core.seeds import seed_program_name
    cfg, data = train_bench_inputs(preset)
    init, run, _ = meta_dt_bench_model(cfg, dtype)
    step, state = seed_train_program(init, run, data, n_seeds, seed_program_name())
    (state, _), first_s = timed(step, state, data, steps)
    open(os.path.join(folder, f"ready-{index}"), "w").close()
    while not os.path.exists(os.path.join(folder, "go")):
        time.sleep(POLL_S)
    start = time.time()
    (state, _), seconds = timed(step, state, data, steps)
    result = {"start": start, "end": time.time(), "seconds": seconds, "first_call_s": first_s,
              "device": f"{jax.devices()[0].platform}:{jax.devices()[0].device_kind}"}
    path = os.path.join(folder, f"result-{index}.json")
    with open(path + ".tmp", "w") as f:
        json.dump(result, f)
    os.replace(path + ".tmp", path)
    return 0


def run_processes(n_processes: int, seeds_each: int, steps: int, dtype: str,
                  preset: str) -> dict:
    """`n_processes` child processes of `seeds_each` seeds each, timed together: one row."""
    with tempfile.TemporaryDirectory(prefix="seed-processes-") as folder:
        procs = [subprocess.Popen(
            [sys.executable, "-m", "experiments.bench_seed_processes", "--child", folder,
             "--index", str(i), "--seeds", str(seeds_each), "--steps", str(steps),
             "--dtype", dtype, "--preset", preset]) for i in range(n_processes)]
        try:
            deadline = time.time() + READY_TIMEOUT_S
            ready = lambda: all(os.path.exists(os.path.join(folder, f"ready-{i}"))
                                for i in range(n_processes))
            while not ready():
                failed = [i for i, p in enumerate(procs) if p.poll() not in (None, 0)]
                if failed or time.time() > deadline:
                    raise RuntimeError(f"bench process(es) {failed or 'all'} "
                                       f"{'failed' if failed else 'did not compile in time'}")
                time.sleep(POLL_S)
            open(os.path.join(folder, "go"), "w").close()
            codes = [p.wait() for p in procs]
            if any(codes):
                raise RuntimeError(f"bench processes exited with codes {codes}")
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
        results = []
        for i in range(n_processes):
            with open(os.path.join(folder, f"result-{i}.json")) as f:
                results.append(json.load(f))
    span = max(r["end"] for r in results) - min(r["start"] for r in results)
    return {"bench": "seed_processes", "processes": n_processes, "seeds_per_process": seeds_each,
            "seeds": n_processes * seeds_each, "dtype": dtype, "preset": preset, "steps": steps,
            "seed_steps_per_s": n_processes * seeds_each * steps / span, "span_s": span,
            "steps_per_s_each": [steps / r["seconds"] for r in results],
            "first_call_s_each": [r["first_call_s"] for r in results],
            "device": results[0]["device"]}


def summary_line(r: dict) -> str:
    each = ", ".join(f"{x:,.0f}" for x in r["steps_per_s_each"])
    return (f"| {r['processes']} x {r['seeds_per_process']} | {r['seed_steps_per_s']:,.0f} | "
            f"{each} | {r['device']} |")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.bench_seed_processes",
                                description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=positive_int, default=5)
    p.add_argument("--steps", type=positive_int, default=2000)
    p.add_argument("--dtype", default="bfloat16", choices=DTYPES)
    p.add_argument("--preset", default="paper", choices=PRESETS,
                   help="Cheetah-Vel's Meta-DT config the model takes (smoke: a tiny one)")
    p.add_argument("--out", default=None, type=appendable_file,
                   help="also append the JSON lines to this file")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    p.add_argument("--index", type=int, default=0, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        return _child(args.child, args.index, args.seeds, args.steps, args.dtype, args.preset)
    rows = []
    for n_processes, seeds_each in ((1, args.seeds), (args.seeds, 1)):
        try:
            row = run_processes(n_processes, seeds_each, args.steps, args.dtype, args.preset)
        except RuntimeError as err:
            print(f"error: {err}", file=sys.stderr)
            return 1
        print_row(row, args.out)
        rows.append(row)
    print("\n| processes x seeds | seed-steps/s together | steps/s of each | device |")
    print("|---|---|---|---|")
    for r in rows:
        print(summary_line(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
