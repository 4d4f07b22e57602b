"""Device-kernel profile of one compiled program, for `python -m experiments.bench --profile DIR`.

`trace_kernels` runs a program under `jax.profiler.trace` (a Perfetto JSON trace beside the
XPlane one, under DIR) and `kernel_summary` reads the device's kernel events out of it: the
span and the busy time of the device per step, kernels per step, and the time per step by
kernel category (the kernel's name without its trailing instance number, digits as '#', so
`loop_add_fusion_49` and `loop_add_fusion_2` are one category) and by kernel. On CPU the
trace has no device process, and the summary says so (`kernels_per_step` 0).
"""
from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import re

import jax

TOP = 15   # categories and kernels listed


def kernel_category(name: str) -> str:
    return re.sub(r"\d+", "#", re.sub(r"_\d+$", "", name))


def _union_length(intervals) -> float:
    """Total length covered by [start, end) intervals (kernels of several streams overlap)."""
    covered, end = 0.0, float("-inf")
    for s, e in sorted(intervals):
        if e > end:
            covered += e - max(s, end)
            end = e
    return covered


def kernel_summary(events: list, steps: int) -> dict:
    """Perfetto trace events (a list of dicts) of `steps` steps -> per-step figures of the
    complete ("X") events of the device processes (named /device:*), on their "Stream" lines
    where there are any; times in microseconds."""
    meta = lambda what: {(e["pid"], e.get("tid")): str(e["args"].get("name", ""))
                         for e in events if e.get("ph") == "M" and e.get("name") == what}
    devices = {pid for (pid, _), name in meta("process_name").items() if "/device:" in name}
    # A GPU's kernels are on its "Stream #N" lines; lines derived from them (XLA Modules, XLA
    # Ops, Steps) cover the same time and are left out.
    streams = {key for key, name in meta("thread_name").items()
               if key[0] in devices and name.startswith("Stream")}
    kernels = [e for e in events if e.get("ph") == "X" and e.get("pid") in devices
               and (not streams or (e["pid"], e.get("tid")) in streams)]
    if not kernels:
        return {"kernels_per_step": 0, "note": "no device kernels in the trace (CPU backend)"}
    starts = [float(e["ts"]) for e in kernels]
    durations = [float(e.get("dur", 0)) for e in kernels]
    ends = [s + d for s, d in zip(starts, durations)]
    by_category, by_kernel = collections.defaultdict(lambda: [0.0, 0]), \
        collections.defaultdict(lambda: [0.0, 0])
    for e, duration in zip(kernels, durations):
        for table, key in ((by_category, kernel_category(e["name"])), (by_kernel, e["name"])):
            table[key][0] += duration
            table[key][1] += 1

    def ranked(table):
        rows = sorted(table.items(), key=lambda kv: (-kv[1][0], kv[0]))[:TOP]   # ties by name
        return [{"name": k, "us_per_step": t / steps, "per_step": n / steps}
                for k, (t, n) in rows]
    return {"steps": steps, "span_us_per_step": (max(ends) - min(starts)) / steps,
            "busy_us_per_step": _union_length(zip(starts, ends)) / steps,
            "kernels_per_step": len(kernels) / steps,
            "mean_kernel_us": sum(durations) / len(kernels),
            "by_category": ranked(by_category), "top_kernels": ranked(by_kernel)}


def trace_kernels(fn, args: tuple, steps: int, out_dir: str):
    """Run fn(*args) once under the profiler (compile it before: the trace should hold the
    run alone) -> (its output, kernel_summary of the trace as covering `steps` steps)."""
    os.makedirs(out_dir, exist_ok=True)
    before = set(glob.glob(os.path.join(out_dir, "**", "*.trace.json.gz"), recursive=True))
    with jax.profiler.trace(out_dir, create_perfetto_trace=True):
        out = jax.block_until_ready(fn(*args))
    new = set(glob.glob(os.path.join(out_dir, "**", "*.trace.json.gz"), recursive=True)) - before
    with gzip.open(max(new, key=os.path.getmtime)) as f:
        trace = json.load(f)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    return out, kernel_summary(events, steps)


def summary_lines(label: str, summary: dict) -> list:
    """The summary as text lines (the bench prints them under its table)."""
    if not summary["kernels_per_step"]:
        return [f"{label}: {summary['note']}"]
    lines = [f"{label}: span {summary['span_us_per_step']:.1f} us/step, busy "
             f"{summary['busy_us_per_step']:.1f} us/step, {summary['kernels_per_step']:.1f} "
             f"kernels/step, mean {summary['mean_kernel_us']:.2f} us"]
    lines += [f"  {r['us_per_step']:9.1f} us {r['per_step']:7.1f}x  {r['name']}"
              for r in summary["by_category"]]
    return lines
