"""python -m experiments.report DIR: tables and curves from every finished run under DIR.

Finds each results.json below DIR (a sweep or any tree of runs) and writes DIR/report.md:
per (dataset, mode) a table in the paper's layout, envs as rows and algorithms as columns,
mean ± standard error over seeds with the paper's figure beside ours (runs of one env and
algorithm that differ in their config, e.g. sweeps with `--set`, each get a row named by the
fields where they differ from the others' most common values; runs of one experiment split
by seeds, whose configs differ only in `seed` and `num_seeds` and which share no seed, are one
row over all their seeds, named under the table)
(experiments/paper_results.json, copied from the paper's tables), and a table per
hyperparameter study. Runs trained with eval.eval_every > 0 also get return curves,
DIR/curves/<env>-<dataset>-<mode>.png: the mean over seeds with a 95% bootstrap confidence
interval (seeds resampled with replacement) against training steps. Runs whose results.json
holds the test-task record get per-task pictures, DIR/tasks/<run>-returns.png and
-traces.png, each with the data it draws as JSON beside it (experiments.task_pictures), and
runs on the MJX envs a page per test task playing its shown episode in brax's viewer,
DIR/pages/<run>-task<id>.html (experiments.episode_pages).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from collections import defaultdict
from typing import Dict, List, Optional, Tuple

import numpy as np

from experiments.episode_pages import write_pages
from experiments.task_pictures import draw_task_pictures, save_png
from metadt_jax.configs import omitted_defaults

PAPER_RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "paper_results.json")
ALGO_ORDER = ("meta_dt", "prompt_dt", "generalized_dt", "corro", "csro", "dt", "wo_context",
              "wo_com", "wo_prompt")
STUDY_FIELDS = {"context_horizon": ("world_model", "context_horizon_h"),
                "prompt_len": ("meta_dt", "prompt_length_k"),
                "train_tasks": ("split", "num_train_tasks")}
# What a results.json must hold to be tabulated (experiments.run writes these and more).
RUN_FIELDS = {"env", "dataset", "mode", "algo", "seeds", "test_return_mean", "test_return_se"}


def bootstrap_indices(n_samples: int, n_boot: int = 2000, seed: int = 0) -> np.ndarray:
    """[n_boot, n_samples] indices drawn with replacement."""
    return np.random.default_rng(seed).integers(0, n_samples, size=(n_boot, n_samples))


def bootstrap_ci(samples: np.ndarray, indices: np.ndarray, level: float = 0.95
                 ) -> Tuple[np.ndarray, np.ndarray]:
    """Percentile bootstrap CI of the mean over axis 0: samples [S, ...], indices
    [B, S] -> (low, high), each [...]."""
    means = samples[indices].mean(1)                               # [B, ...]
    tail = (1 - level) / 2 * 100
    return np.percentile(means, tail, axis=0), np.percentile(means, 100 - tail, axis=0)


def find_runs(root: str) -> List[dict]:
    runs = []
    for directory, _, files in os.walk(root):
        if "results.json" in files:
            path = os.path.join(directory, "results.json")
            try:
                with open(path) as f:
                    result = json.load(f)
            except (OSError, ValueError):
                print(f"[report] skipping unreadable {path}", file=sys.stderr)
                continue
            missing = (RUN_FIELDS - set(result)) if isinstance(result, dict) else RUN_FIELDS
            if missing:
                print(f"[report] skipping {path}: not a run's results (missing "
                      f"{', '.join(sorted(missing))})", file=sys.stderr)
                continue
            result["_dir"] = directory
            runs.append(result)
    return runs


def load_paper(path: str) -> dict:
    """The paper's tables: a JSON object of table name -> object (a table left out has no
    figures to show)."""
    from metadt_jax.core.errors import ConfigError
    try:
        with open(path) as f:
            paper = json.load(f)
    except OSError as err:
        raise ConfigError(f"--paper {path} cannot be read ({err.strerror}); give the paper's "
                          "tables as JSON (experiments/paper_results.json)") from None
    except ValueError as err:
        raise ConfigError(f"--paper {path} is not JSON ({err})") from None
    expected = (f"--paper {path} must be a JSON object of the paper's tables, each an object "
                "(as experiments/paper_results.json); got ")
    if not isinstance(paper, dict):
        raise ConfigError(expected + type(paper).__name__)
    # Tables are objects; notes such as "_about" and "compute" are strings.
    bad = [k for k, v in paper.items() if not isinstance(v, (dict, str))]
    if bad:
        raise ConfigError(expected + f"non-objects at {bad}")
    return paper


def study_of(run: dict) -> Optional[Tuple[str, int]]:
    """(study name, value) when the run's directory names one (sweep --study), else None."""
    leaf = os.path.basename(run["_dir"])
    field, sep, value = leaf.partition("=")
    if sep and field in STUDY_FIELDS:
        return field, int(value)
    return None


def paper_figure(paper: dict, run_key: Tuple[str, str, str, str]) -> Optional[Tuple[float, float]]:
    env, dataset, mode, algo = run_key
    # Meta-World figures sit in their own table (paper App. F).
    table = (paper.get(f"{mode}_{dataset}", {}).get(env)
             or paper.get(f"{mode}_{dataset}_metaworld", {}).get(env, {}))
    if (env, dataset, mode) == ("ant_dir_ood", "medium", "few_shot"):
        table = paper.get("ood_ant_dir_medium_few_shot", {})    # paper App. G, its OOD table
    if algo in table:
        return tuple(table[algo])
    if mode == "few_shot" and dataset == "medium":
        return tuple(paper.get("ablation_medium", {}).get(env, {}).get(algo, ())) or None
    return None


def _cell(mean: float, se: float, paper: Optional[Tuple[float, float]]) -> str:
    ours = f"{mean:.2f} ± {se:.2f}"
    return f"{ours} ({paper[0]:.2f} ± {paper[1]:.2f})" if paper else f"{ours} (–)"


def _flat_config(run: dict) -> Dict[str, str]:
    """The run's config.json (its results' "config") as "stage.field" -> value (JSON). A
    hash-omitted field the config lacks (saved before the field existed) takes its default,
    which is what the run ran at."""
    flat = {field: json.dumps(default, sort_keys=True)
            for field, default in omitted_defaults().items()
            if field.partition(".")[0] in (run.get("config") or {})}
    for key, value in (run.get("config") or {}).items():
        for field, x in (value.items() if isinstance(value, dict) else [(None, value)]):
            flat[key if field is None else f"{key}.{field}"] = json.dumps(x, sort_keys=True)
    return flat


# Config fields that say which seeds a run trained, not what it trained.
SEED_FIELDS = ("seed", "num_seeds")


def pool_seeds(runs: List[dict]) -> List[dict]:
    """Runs of one env, dataset, algo and mode whose configs differ only in their seeds (one
    experiment split over several runs: sessions, machines, processes) as one run of all their
    seeds, in seed order: the test return's mean and standard error over seeds (as a run
    computes them, ddof 1), its per-seed and per-task returns and its return curve (where every
    run has the same curve steps) over the union. Runs that share a seed, or lack the per-seed
    returns or the config, stay as they are. A pooled run's `_pooled_dirs` lists its runs."""
    groups: Dict[tuple, List[dict]] = defaultdict(list)
    alone = []
    for r in runs:
        if "test_return_per_seed" not in r or not r.get("config"):
            alone.append(r)
            continue
        config = {f: v for f, v in _flat_config(r).items() if f not in SEED_FIELDS}
        groups[(r["dataset"], r["mode"], r["env"], r["algo"],
                json.dumps(config, sort_keys=True))].append(r)
    pooled = []
    for members in groups.values():
        seeds = [s for r in members for s in r["seeds"]]
        if len(members) == 1 or len(set(seeds)) < len(seeds):
            pooled += members
            continue
        pooled.append(_pooled_run(sorted(members, key=lambda r: min(r["seeds"]))))
    return alone + pooled


def _pooled_run(members: List[dict]) -> dict:
    per_seed = np.concatenate([np.asarray(r["test_return_per_seed"], float) for r in members])
    n = len(per_seed)
    counts = np.array([len(r["seeds"]) for r in members], float)
    run = dict(members[0], seeds=[s for r in members for s in r["seeds"]],
               test_return_per_seed=per_seed.tolist(), test_return_mean=float(per_seed.mean()),
               test_return_se=float(per_seed.std(ddof=1) / np.sqrt(n)),
               _pooled_dirs=[r["_dir"] for r in members])
    # What not every run holds is left out, rather than shown for the first run's seeds alone.
    for field in ("test_return_per_task", "train_return_per_seed", "train_return_mean"):
        run.pop(field, None)
    if all("test_return_per_task" in r for r in members):
        per_task = np.array([r["test_return_per_task"] for r in members], float)
        run["test_return_per_task"] = (counts @ per_task / counts.sum()).tolist()
    if all("train_return_per_seed" in r for r in members):
        train = np.concatenate([np.asarray(r["train_return_per_seed"], float) for r in members])
        run.update(train_return_per_seed=train.tolist(), train_return_mean=float(train.mean()))
    curves = [r.get("test_return_curve", {}) for r in members]
    run["test_return_curve"] = {"steps": [], "per_seed": []}
    if curves[0].get("steps") and all(c.get("steps") == curves[0]["steps"] for c in curves):
        run["test_return_curve"] = {"steps": curves[0]["steps"], "per_seed": np.concatenate(
            [np.asarray(c["per_seed"], float) for c in curves], 1).tolist()}   # [points, S]
    return run


def variant_labels(runs: List[dict], root: str) -> List[str]:
    """One label per run: "" for a run alone in its (dataset, mode, env, algo); otherwise the
    config fields ("stage.field=value, ...") where it differs from the most common value of
    the runs beside it (the first in sorted order on a tie), or, where that leaves two runs
    alike, its folder under root."""
    groups: Dict[Tuple[str, str, str, str], List[int]] = defaultdict(list)
    for i, r in enumerate(runs):
        groups[(r["dataset"], r["mode"], r["env"], r["algo"])].append(i)
    labels = [""] * len(runs)
    for members in groups.values():
        if len(members) < 2:
            continue
        configs = [_flat_config(runs[i]) for i in members]
        fields = sorted({f for c in configs for f in c})
        common = {}
        for f in fields:
            values = sorted(c.get(f, "") for c in configs)
            common[f] = max(values, key=values.count)
        for i, c in zip(members, configs):
            labels[i] = ", ".join(f"{f}={json.loads(c[f]) if c.get(f) else '-'}"
                                  for f in fields if c.get(f, "") != common[f])
        names = [labels[i] for i in members]
        for i in members:
            if names.count(labels[i]) > 1:
                labels[i] = os.path.relpath(runs[i]["_dir"], root)
    return labels


def main_tables(runs: List[dict], paper: dict, root: str = "") -> List[str]:
    groups: Dict[Tuple[str, str], Dict[str, Dict[str, dict]]] = defaultdict(lambda: defaultdict(dict))
    tabled = [r for r in runs if study_of(r) is None]
    for r, label in zip(tabled, variant_labels(tabled, root)):
        groups[(r["dataset"], r["mode"])][f"{r['env']} ({label})" if label else r["env"]][
            r["algo"]] = r
    lines = []
    for (dataset, mode), by_env in sorted(groups.items()):
        algos = [a for a in ALGO_ORDER if any(a in row for row in by_env.values())]
        lines += [f"### {dataset}, {mode.replace('_', '-')}: test return, ours (paper)", "",
                  "| env | " + " | ".join(algos) + " |", "|---" * (len(algos) + 1) + "|"]
        for env, row in sorted(by_env.items()):
            cells = []
            for algo in algos:
                r = row.get(algo)
                cells.append(_cell(r["test_return_mean"], r["test_return_se"],
                                   paper_figure(paper, (r["env"], dataset, mode, algo)))
                             if r else "–")
            lines.append(f"| {env} | " + " | ".join(cells) + " |")
        seeds = sorted({len(r["seeds"]) for row in by_env.values() for r in row.values()})
        lines += ["", f"Seeds per run: {', '.join(map(str, seeds))}; ± is the standard error "
                      "over seeds of the mean test-task return.", ""]
        pooled = [(env, r) for env, row in sorted(by_env.items()) for r in row.values()
                  if "_pooled_dirs" in r]
        if pooled:
            lines += ["Pooled over runs that differ only in their seeds: " + "; ".join(
                f"{env} {r['algo']} from " + ", ".join(
                    os.path.relpath(d, root) if root else d for d in r["_pooled_dirs"])
                for env, r in pooled) + ".", ""]
    return lines


def study_tables(runs: List[dict], paper: dict) -> List[str]:
    groups: Dict[Tuple[str, str, str, str, str], Dict[int, dict]] = defaultdict(dict)
    for r in runs:
        study = study_of(r)
        if study is not None:
            groups[(study[0], r["env"], r["dataset"], r["mode"], r["algo"])][study[1]] = r
    lines = []
    for (field, env, dataset, mode, algo), by_value in sorted(groups.items()):
        paper_study = paper.get("hyperparameters_meta_dt_few_shot_medium", {}).get(
            STUDY_FIELDS[field][1], {})
        values = paper_study.get("values", [])
        figures = paper_study.get(env, []) if (algo, dataset, mode) == (
            "meta_dt", "medium", "few_shot") else []
        lines += [f"### {field} study: {env} {dataset} {algo} {mode.replace('_', '-')}", "",
                  f"| {field} | ours | paper |", "|---|---|---|"]
        for value, r in sorted(by_value.items()):
            fig = figures[values.index(value)] if value in values and figures else None
            lines.append(f"| {value} | {r['test_return_mean']:.2f} ± {r['test_return_se']:.2f} | "
                         + (f"{fig[0]:.2f} ± {fig[1]:.2f}" if fig else "–") + " |")
        lines.append("")
    return lines


def plot_curves(runs: List[dict], out_dir: str) -> List[str]:
    """One PNG per (env, dataset, mode) with a curve per algorithm; returns the file names."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    groups: Dict[Tuple[str, str, str], List[dict]] = defaultdict(list)
    for r in runs:
        curve = r.get("test_return_curve", {})
        if study_of(r) is None and curve.get("steps"):
            groups[(r["env"], r["dataset"], r["mode"])].append(r)
    written = []
    for (env, dataset, mode), group in sorted(groups.items()):
        fig, ax = plt.subplots(figsize=(5, 3.5))
        for r in sorted(group, key=lambda r: ALGO_ORDER.index(r["algo"])
                        if r["algo"] in ALGO_ORDER else 99):
            steps = np.asarray(r["test_return_curve"]["steps"])
            per_seed = np.asarray(r["test_return_curve"]["per_seed"]).T     # [S, n_points]
            low, high = bootstrap_ci(per_seed, bootstrap_indices(per_seed.shape[0]))
            ax.plot(steps, per_seed.mean(0), label=r["algo"])
            ax.fill_between(steps, low, high, alpha=0.2)
        ax.set_xlabel("training steps")
        ax.set_ylabel("test return")
        ax.set_title(f"{env} {dataset} {mode.replace('_', '-')}")
        ax.legend(fontsize=7)
        name = f"{env}-{dataset}-{mode}.png"
        save_png(fig, os.path.join(out_dir, "curves", name), dpi=120)
        written.append(name)
    return written


def build_report(root: str, paper_path: str = PAPER_RESULTS, video: bool = False) -> str:
    """Writes root/report.md (and root/curves/*.png, root/tasks/*, root/pages/*.html; with
    `video`, the test episodes' GIFs under root/videos where MuJoCo can render); returns the
    markdown."""
    from metadt_jax.core.errors import ConfigError
    from metadt_jax.core.io import write_text
    if not os.path.isdir(root):
        raise ConfigError(f"{root} is not a directory of runs")
    paper = load_paper(paper_path)
    runs = find_runs(root)
    if not runs:
        raise ConfigError(f"no results.json under {root}: nothing to report")
    # Tables and curves pool the runs of one experiment split by seeds; the per-task pictures
    # and pages draw each run.
    tabled = pool_seeds(runs)
    curves = plot_curves(tabled, root)
    pictures = draw_task_pictures(runs, root, ALGO_ORDER)
    pages, no_pages = write_pages(runs, root)
    for line in no_pages:
        print(f"[report] {line}", file=sys.stderr)
    lines = [f"# Results under {os.path.basename(os.path.abspath(root))}", "",
             f"{len(runs)} runs. Devices: "
             f"{', '.join(sorted({r.get('device', '?') for r in runs}))}.", ""]
    lines += main_tables(tabled, paper, root) + study_tables(tabled, paper)
    if curves:
        lines += ["## Curves (mean over seeds, 95% bootstrap CI)", ""]
        lines += [f"![{c}](curves/{c})" for c in curves] + [""]
    if pictures:
        lines += ["## Per test task (returns; the shown evaluation episode traced)", ""]
        lines += [f"![{os.path.basename(p)}]({p})" for p in pictures] + [""]
    if pages:
        lines += ["## Episode pages (seed 0's shown episode in brax's viewer; open in a browser "
                  "online: it loads three.js from a CDN)", ""]
        lines += [f"- [{os.path.basename(p)}]({p})" for p in pages] + [""]
    if video:
        from experiments.videos import write_videos
        videos, skipped = write_videos(runs, root)
        for line in skipped:
            print(f"[report] {line}", file=sys.stderr)
        if videos:
            lines += ["## Videos (seed 0's shown episode)", ""]
            lines += [f"- [{os.path.basename(v)}]({v})" for v in videos] + [""]
    text = "\n".join(lines)
    write_text(os.path.join(root, "report.md"), text)
    return text


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.report", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dir", help="a sweep directory or any directory holding runs")
    p.add_argument("--paper", default=PAPER_RESULTS, help="the paper's tables (JSON)")
    p.add_argument("--video", action="store_true",
                   help="also a GIF of each MuJoCo run's test episodes (needs an OpenGL backend "
                        "for MuJoCo, e.g. MUJOCO_GL=egl; without one a line says it is skipped)")
    args = p.parse_args(argv)
    from metadt_jax.core.errors import USER_ERRORS
    try:
        print(build_report(args.dir, args.paper, args.video))
    except (OSError, ValueError, *USER_ERRORS) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
