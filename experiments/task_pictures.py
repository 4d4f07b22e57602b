"""Per-test-task pictures of a finished run, drawn from its results.json alone (the record
`metadt_jax.data.traces.per_task_record` wrote; no model runs): the returns of each test
task beside its data's, its Expert's and the uniform-random policy's, and each task's shown
evaluation episode traced over time (`Env.trace`) against the task's target and beside one
data and one Expert episode. Each PNG has the data it draws beside it as JSON."""
from __future__ import annotations

import io
import os
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

# Pixels per inch of every picture; the sizes below are in inches.
DPI = 100
RETURNS_SIZE = (6.4, 3.6)
TRACE_PANEL = (3.2, 2.2)      # one task x one series
MAX_TRACE_ROWS = 10           # test tasks drawn (Meta-World: 5; more are left out)


def run_name(run: dict, root: str) -> str:
    """A file-name stem for a run: its folder under the report's root, '/' as '-', or
    env-dataset-algo-mode when the root is the run's own folder."""
    rel = os.path.relpath(run["_dir"], root)
    return (f"{run['env']}-{run['dataset']}-{run['algo']}-{run['mode']}" if rel == "."
            else rel.replace(os.sep, "-"))


def shown_mujoco_frames(runs: List[dict], root: str,
                        what: str) -> Tuple[List[tuple], List[str]]:
    """For each run on a MuJoCo-rendered env: (run, env, file-name stem, seed 0's shown test
    episodes' qpos [test task, T + 1, nq] from the run's episodes.npz); and one line per run
    with no episodes.npz, saying it gets no `what`. Runs on other envs are left out."""
    import envs
    from metadt_jax.pipeline import EPISODES_FILE
    found, skipped = [], []
    for run in runs:
        env = envs.make(run["env"])
        if not hasattr(env, "mj_model"):
            continue   # Point-Robot and Meta-World: their traces are the pictures
        path = os.path.join(run["_dir"], EPISODES_FILE)
        if not os.path.exists(path):
            skipped.append(f"{run_name(run, root)}: no {EPISODES_FILE}, no {what}")
            continue
        with np.load(path) as f:
            found.append((run, env, run_name(run, root), f["frames"][0]))
    return found, skipped


def per_seed_task_scores(run: dict) -> Optional[List[List[float]]]:
    """The per-seed score of each test task [S][task] as results.json's per-task means
    average them (episodes scored as the mode scores them)."""
    from metadt_jax.algos.common import SCORES
    episodes = run.get("test_episode_returns")
    if episodes is None:
        return None
    return np.asarray(SCORES[run["mode"]](np.asarray(episodes, float))).tolist()


def _task_label(record: dict, i: int, task_id: int) -> str:
    """'task 45: velocity 1.23' for scalar task parameters; the id alone otherwise."""
    scalars = [f"{name} {np.asarray(v[i]).item():.3g}" for name, v in record["tasks"].items()
               if np.ndim(v[i]) == 0]
    return f"task {task_id}" + (f": {', '.join(scalars)}" if scalars else "")


def returns_picture(run: dict, path: str) -> dict:
    """Writes the per-test-task returns PNG at `path` and returns what it drew (also written
    beside it as JSON by `draw_task_pictures`)."""
    import matplotlib.pyplot as plt
    record, task_ids = run["test_tasks"], run["test_task_ids"]
    drawn = {"kind": "returns", "env": run["env"], "algo": run["algo"], "mode": run["mode"],
             "dataset": run["dataset"], "task_ids": task_ids,
             "width": round(RETURNS_SIZE[0] * DPI), "height": round(RETURNS_SIZE[1] * DPI),
             "per_task": run["test_return_per_task"], "per_seed": per_seed_task_scores(run),
             "data_return": record["data_return"], "expert_return": record["expert_return"],
             "random_return": record["random_return"]}
    fig, ax = plt.subplots(figsize=RETURNS_SIZE, dpi=DPI)
    x = np.arange(len(task_ids))
    if drawn["per_seed"] is not None:
        per_seed = np.asarray(drawn["per_seed"])                      # [S, task]
        for s in range(per_seed.shape[0]):
            ax.scatter(x - 0.2, per_seed[s], s=10, color="tab:blue", alpha=0.5,
                       label="seeds" if s == 0 else None)
    ax.scatter(x - 0.2, drawn["per_task"], marker="_", s=500, linewidths=2.5, color="tab:blue",
               label=f"{run['algo']} (mean over seeds)")
    for key, style, label in (("data_return", dict(color="tab:orange", marker="s"),
                               f"{run['dataset']} data"),
                              ("expert_return", dict(color="tab:green", marker="^"), "Expert data"),
                              ("random_return", dict(color="tab:gray", marker="v"),
                               "uniform random")):
        if drawn[key] is not None:
            ax.scatter(x + 0.2, drawn[key], s=36, label=label, **style)
    ax.set_xticks(x, [str(i) for i in task_ids])
    ax.set_xlabel("test task")
    ax.set_ylabel("return")
    ax.set_title(f"{run['env']} {run['dataset']} {run['algo']} {run['mode'].replace('_', '-')}",
                 fontsize=9)
    ax.legend(fontsize=7, loc="best")
    save_png(fig, path)
    return drawn


def traces_picture(run: dict, path: str) -> dict:
    """Writes the traces PNG at `path` (rows: test tasks; columns: the env's trace series and
    the per-step reward) and returns what it drew."""
    import matplotlib.pyplot as plt
    record, task_ids = run["test_tasks"], run["test_task_ids"]
    traces = record["traces"]
    series = list(traces["agent"]) + ["reward"]
    rows = min(len(task_ids), MAX_TRACE_ROWS)
    size = (TRACE_PANEL[0] * len(series), TRACE_PANEL[1] * rows)
    drawn = {"kind": "traces", "env": run["env"], "algo": run["algo"], "mode": run["mode"],
             "task_ids": task_ids[:rows], "episode": traces["episode"],
             "width": round(size[0] * DPI), "height": round(size[1] * DPI),
             "agent": {n: [seed[:rows] for seed in v] for n, v in traces["agent"].items()},
             "agent_reward": [seed[:rows] for seed in traces["agent_reward"]],
             "targets": {n: v[:rows] for n, v in traces["targets"].items()},
             "data": {n: v[:rows] for n, v in traces["data"].items()},
             "expert": ({n: v[:rows] for n, v in traces["expert"].items()}
                        if traces["expert"] is not None else None)}
    fig, axes = plt.subplots(rows, len(series), figsize=size, dpi=DPI, squeeze=False)
    for i in range(rows):
        for j, name in enumerate(series):
            ax = axes[i, j]
            agent = (np.asarray(drawn["agent_reward"])[:, i] if name == "reward" else
                     np.asarray(drawn["agent"][name])[:, i])             # [S, T(+1)(, 2)]
            others = {} if name == "reward" else {
                "data": drawn["data"].get(name), "expert": (drawn["expert"] or {}).get(name)}
            target = None if name == "reward" else drawn["targets"].get(name)
            _panel(ax, name, agent, {k: None if v is None else np.asarray(v[i])
                                     for k, v in others.items()},
                   None if target is None else np.asarray(target[i]), run["dataset"])
            if i == 0:
                ax.set_title(name, fontsize=9)
            if j == 0:
                ax.set_ylabel(_task_label(record, i, task_ids[i]), fontsize=7)
    axes[0, 0].legend(fontsize=6, loc="best")
    fig.suptitle(f"{run['env']} {run['algo']} {run['mode'].replace('_', '-')}: evaluation "
                 f"episode {traces['episode']} of each test task", fontsize=9)
    save_png(fig, path)
    return drawn


def _panel(ax, name: str, agent: np.ndarray, others: Dict[str, Optional[np.ndarray]],
           target: Optional[np.ndarray], dataset: str) -> None:
    """One task's series: every seed's agent episode, the data's and the Expert's median
    episodes, the target; a [.., 2] series is drawn as a planar path."""
    colours = {"data": "tab:orange", "expert": "tab:green"}
    labels = {"data": f"{dataset} data", "expert": "Expert data"}
    path = agent.ndim == 3
    for s, episode in enumerate(agent):
        xy = (episode[:, 0], episode[:, 1]) if path else (np.arange(len(episode)), episode)
        ax.plot(*xy, color="tab:blue", lw=1.2 if s == 0 else 0.6, alpha=1.0 if s == 0 else 0.5,
                label="agent (seeds)" if s == 0 else None)
    for kind, episode in others.items():
        if episode is not None:
            xy = (episode[:, 0], episode[:, 1]) if path else (np.arange(len(episode)), episode)
            ax.plot(*xy, color=colours[kind], lw=1.0, ls="--", label=labels[kind])
    if target is not None:
        if path:
            ax.plot(target[0], target[1], marker="*", ms=10, color="tab:red", ls="",
                    label="goal")
        else:
            ax.axhline(float(target), color="tab:red", ls=":", lw=1.0, label="target")
    ax.tick_params(labelsize=6)
    if not path:
        ax.set_xlabel("step", fontsize=7)


def save_png(fig, path: str, dpi: int = DPI) -> None:
    """Lays out, writes (atomically) and closes a matplotlib figure as a 256-colour palette
    PNG: line plots on white lose nothing visible, and the file is ~40% of matplotlib's RGBA
    one (the results folders are committed)."""
    import matplotlib.pyplot as plt
    from PIL import Image

    from metadt_jax.core.io import atomic_path
    fig.tight_layout()
    rendered = io.BytesIO()
    fig.savefig(rendered, format="png", dpi=dpi)
    plt.close(fig)
    rendered.seek(0)
    palette = Image.open(rendered).convert("RGB").quantize(colors=256)
    with atomic_path(path) as tmp:
        palette.save(tmp, format="PNG", optimize=True)


def draw_task_pictures(runs: List[dict], root: str, algo_order: Sequence[str] = ()) -> List[str]:
    """For every run whose results.json holds the test-task record: ROOT/tasks/<run>-returns
    and -traces, each a PNG with its JSON, runs in `algo_order` (others after). Returns the
    PNGs' paths relative to `root`."""
    import matplotlib
    matplotlib.use("Agg")
    from metadt_jax.core.io import write_json
    order = list(algo_order)
    rank = lambda r: (r["env"], r["dataset"], order.index(r["algo"]) if r["algo"] in order
                      else len(order), r["algo"], r["mode"] != "zero_shot", r["_dir"])
    written = []
    folder = os.path.join(root, "tasks")
    for run in sorted(runs, key=rank):
        if "test_tasks" not in run:
            continue
        os.makedirs(folder, exist_ok=True)
        stem = os.path.join(folder, run_name(run, root))
        for kind, draw in (("returns", returns_picture), ("traces", traces_picture)):
            drawn = draw(run, f"{stem}-{kind}.png")
            write_json(f"{stem}-{kind}.json", drawn)
            written.append(os.path.relpath(f"{stem}-{kind}.png", root))
    return written
