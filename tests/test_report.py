"""experiments.report on a fixture of run outputs, and its bootstrap CI by hand."""
import json
import os

import numpy as np
import pytest

from experiments.report import (bootstrap_ci, bootstrap_indices, build_report, find_runs,
                               main, pool_seeds)


def test_bootstrap_ci_by_hand():
    samples = np.array([1.0, 2.0, 3.0, 10.0])
    indices = np.array([[0, 0, 0, 0],     # mean 1
                        [0, 1, 2, 3],     # 4
                        [3, 3, 3, 3],     # 10
                        [1, 2, 1, 2],     # 2.5
                        [0, 3, 0, 3]])    # 5.5
    low, high = bootstrap_ci(samples, indices, level=0.5)
    # Means sorted: 1, 2.5, 4, 5.5, 10; 25th / 75th percentiles by linear interpolation.
    assert low == pytest.approx(2.5) and high == pytest.approx(5.5)
    # Per time step over a [S, T] sample.
    curves = np.stack([samples, 2 * samples], 1)
    low2, high2 = bootstrap_ci(curves, indices, level=0.5)
    np.testing.assert_allclose(low2, [2.5, 5.0])
    np.testing.assert_allclose(high2, [5.5, 11.0])
    idx = bootstrap_indices(4, n_boot=3, seed=1)
    assert idx.shape == (3, 4) and idx.min() >= 0 and idx.max() < 4


def _write_run(root, env, dataset, algo, mode, per_seed, curve=None, study=None, config=None,
               folder=None, first_seed=0):
    parts = [root, env, dataset, algo, mode] + ([study] if study else []) + \
        ([folder] if folder else [])
    d = os.path.join(*parts)
    os.makedirs(d)
    per_seed = np.asarray(per_seed, float)
    result = {"env": env, "dataset": dataset, "algo": algo, "mode": mode,
              "seeds": list(range(first_seed, first_seed + len(per_seed))),
              "test_return_per_seed": per_seed.tolist(), "device": "cpu:cpu",
              "test_return_mean": per_seed.mean(),
              "test_return_se": per_seed.std(ddof=1) / np.sqrt(len(per_seed)),
              "test_return_curve": {"steps": [], "per_seed": []}}
    if config is not None:
        result["config"] = config
    if curve is not None:
        result["test_return_curve"] = {"steps": [100, 200, 300], "per_seed": curve}
    with open(os.path.join(d, "results.json"), "w") as f:
        json.dump(result, f)


def test_report_reproduces_the_table(tmp_path):
    root = str(tmp_path / "sweep")
    curve = [[-20.0, -21.0, -19.0], [-15.0, -14.0, -16.0], [-11.0, -10.0, -12.0]]
    _write_run(root, "point_robot", "medium", "meta_dt", "few_shot", [-9.0, -10.0, -11.0],
               curve=curve)
    _write_run(root, "point_robot", "medium", "dt", "few_shot", [-15.0, -17.0, -16.0],
               curve=curve)
    _write_run(root, "point_robot", "medium", "meta_dt", "zero_shot", [-10.0, -10.0, -10.0])
    _write_run(root, "point_robot", "medium", "meta_dt", "few_shot", [-11.0, -11.5, -12.0],
               study="context_horizon=6")
    text = build_report(root)
    assert "| env | meta_dt | dt |" in text
    # Ours: mean -10, se 1/sqrt(3) = 0.58; the paper: -10.18 ± 0.18 (few-shot) and the
    # ablation table's DT -17.04 ± 0.17.
    assert "| point_robot | -10.00 ± 0.58 (-10.18 ± 0.18) | -16.00 ± 0.58 (-17.04 ± 0.17) |" \
        in text
    assert "| point_robot | -10.00 ± 0.00 (-10.70 ± 0.30) |" in text
    assert "| 6 | -11.50 ± 0.29 | -11.08 ± 0.11 |" in text
    png = os.path.join(root, "curves", "point_robot-medium-few_shot.png")
    assert open(png, "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    assert open(os.path.join(root, "report.md")).read() == text


def test_runs_that_differ_in_config_get_a_row_each(tmp_path):
    """Runs of one env and algorithm are not folded into one cell: each is a row named by the
    fields where it differs from the most common values, or by its folder where none does."""
    root = str(tmp_path / "sweeps")
    base = {"env": "point_robot", "world_model": {"steps": 100, "lr": 0.001},
            "eval": {"target_return": "train_task_best_mean"}}
    longer = {**base, "world_model": {"steps": 500, "lr": 0.001}}
    both = {**longer, "eval": {"target_return": "nearest_train_task_best"}}
    for folder, config, per_seed in (("a", base, [-9.0, -11.0]), ("b", longer, [-8.0, -10.0]),
                                     ("c", both, [-7.0, -7.0]), ("d", base, [-12.0, -12.0])):
        _write_run(root, "point_robot", "medium", "meta_dt", "zero_shot", per_seed,
                   config=config, folder=folder)
    _write_run(root, "point_robot", "medium", "dt", "zero_shot", [-15.0, -15.0], config=base)
    text = build_report(root)
    rows = [line for line in text.splitlines() if line.startswith("| point_robot")]
    assert rows == [
        "| point_robot | – | -15.00 ± 0.00 (–) |",
        "| point_robot (eval.target_return=nearest_train_task_best, world_model.steps=500) | "
        "-7.00 ± 0.00 (-10.70 ± 0.30) | – |",
        "| point_robot (point_robot/medium/meta_dt/zero_shot/a) | -10.00 ± 1.00 (-10.70 ± 0.30) "
        "| – |",
        "| point_robot (point_robot/medium/meta_dt/zero_shot/d) | -12.00 ± 0.00 (-10.70 ± 0.30) "
        "| – |",
        "| point_robot (world_model.steps=500) | -9.00 ± 1.00 (-10.70 ± 0.30) | – |"]


def test_a_config_saved_before_a_hash_omitted_field_is_not_a_variant(tmp_path):
    """A run whose config lacks `sac.score_every` (saved before it existed; it ran at the
    default, 1) shares the row label of runs that hold score_every = 1; a run at another value
    gets its own."""
    root = str(tmp_path / "sweeps")
    older = {"sac": {"total_steps": 100}, "meta_dt": {"seq_len": 20}}
    newer = {"sac": {"total_steps": 100, "score_every": 1}, "meta_dt": {"seq_len": 20}}
    shorter = {"sac": {"total_steps": 100, "score_every": 1}, "meta_dt": {"seq_len": 8}}
    every5 = {"sac": {"total_steps": 100, "score_every": 5}, "meta_dt": {"seq_len": 20}}
    for folder, config in (("old", older), ("k8", shorter), ("new", newer), ("n5", every5)):
        _write_run(root, "point_robot", "medium", "meta_dt", "zero_shot", [-9.0, -11.0],
                   config=config, folder=folder)
    rows = [line.split(" |")[0] for line in build_report(root).splitlines()
            if line.startswith("| point_robot")]
    # "old" and "new" are alike, so each is named by its folder; nothing says score_every=-.
    assert rows == ["| point_robot (meta_dt.seq_len=8)",
                    "| point_robot (point_robot/medium/meta_dt/zero_shot/new)",
                    "| point_robot (point_robot/medium/meta_dt/zero_shot/old)",
                    "| point_robot (sac.score_every=5)"]


def test_runs_split_by_seeds_are_one_row_over_all_their_seeds(tmp_path):
    """Seeds 0-1 and 2-4 of one config (two sessions' runs) are one row: the mean and standard
    error (ddof 1) over the five seeds, the curves joined along the seed axis. A run at another
    config, and two runs sharing a seed, stay rows of their own."""
    root = str(tmp_path / "sweeps")
    config = {"seed": 0, "num_seeds": 2, "meta_dt": {"seq_len": 20}}
    curve2 = [[-20.0, -21.0], [-15.0, -14.0], [-11.0, -10.0]]                # [points, seeds]
    curve3 = [[-19.0, -22.0, -20.0], [-16.0, -15.0, -14.0], [-12.0, -10.0, -11.0]]
    _write_run(root, "point_robot", "medium", "meta_dt", "few_shot", [-9.0, -10.0],
               curve=curve2, config=config, folder="s01")
    _write_run(root, "point_robot", "medium", "meta_dt", "few_shot", [-11.0, -12.0, -8.0],
               curve=curve3, config=dict(config, seed=2, num_seeds=3), folder="s234",
               first_seed=2)
    _write_run(root, "point_robot", "medium", "meta_dt", "few_shot", [-30.0, -31.0],
               config=dict(config, meta_dt={"seq_len": 8}), folder="k8")
    _write_run(root, "point_robot", "medium", "dt", "few_shot", [-15.0, -16.0],
               config=config, folder="a")
    _write_run(root, "point_robot", "medium", "dt", "few_shot", [-17.0, -18.0],
               config=dict(config, seed=1), folder="b", first_seed=1)        # shares seed 1
    text = build_report(root)
    # Pooled: -10 ± sd(-9, -10, -11, -12, -8) / sqrt(5) = 1.58 / 2.24 = 0.71.
    rows = [line for line in text.splitlines() if line.startswith("| point_robot")]
    assert rows == [
        "| point_robot | -10.00 ± 0.71 (-10.18 ± 0.18) | -15.50 ± 0.50 (-17.04 ± 0.17) |",
        "| point_robot (meta_dt.seq_len=8) | -30.50 ± 0.50 (-10.18 ± 0.18) | – |",
        "| point_robot (seed=1) | – | -17.50 ± 0.50 (-17.04 ± 0.17) |"]
    assert "Seeds per run: 2, 5;" in text
    assert ("Pooled over runs that differ only in their seeds: point_robot meta_dt from "
            "point_robot/medium/meta_dt/few_shot/s01, point_robot/medium/meta_dt/few_shot/s234."
            ) in text
    pooled = [r for r in pool_seeds(find_runs(root)) if "_pooled_dirs" in r]
    assert len(pooled) == 1 and pooled[0]["seeds"] == [0, 1, 2, 3, 4]
    np.testing.assert_allclose(pooled[0]["test_return_curve"]["per_seed"],
                               np.concatenate([curve2, curve3], 1))
    assert os.path.exists(os.path.join(root, "curves", "point_robot-medium-few_shot.png"))
    # Curves of other steps are not joined, and the pooled run shows none rather than one
    # run's seeds.
    other = [dict(r, test_return_curve={"steps": [1, 2, 3], "per_seed": curve3})
             if r["seeds"] == [2, 3, 4] else r for r in find_runs(root)]
    pooled = [r for r in pool_seeds(other) if "_pooled_dirs" in r]
    assert pooled[0]["test_return_curve"] == {"steps": [], "per_seed": []}


def test_report_errors(tmp_path, capsys):
    assert main([str(tmp_path / "missing")]) == 2
    assert main([str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: no results.json under")
    # A results.json that is not a run's (not an object, or without its fields) is skipped.
    _write_run(str(tmp_path), "point_robot", "medium", "meta_dt", "few_shot", [-9.0, -11.0])
    for name, text in (("list", "[1, 2]"), ("partial", '{"env": "point_robot"}')):
        os.makedirs(tmp_path / name)
        (tmp_path / name / "results.json").write_text(text)
    assert main([str(tmp_path)]) == 0
    err = capsys.readouterr().err
    assert "[report] skipping %s: not a run's results (missing algo, dataset, env, mode, " \
        "seeds, test_return_mean, test_return_se)" % (tmp_path / "list" / "results.json") in err
    assert "partial/results.json: not a run's results (missing algo, dataset, mode," in err
    assert "| point_robot | -10.00 ± 1.00 (-10.18 ± 0.18) |" in open(tmp_path / "report.md").read()
    # A --paper file that is not the paper's tables: one error line, no report rewritten.
    os.remove(tmp_path / "report.md")
    for text, message in (("[]", "must be a JSON object of the paper's tables"),
                          ('{"few_shot_medium": [1]}', "non-objects at ['few_shot_medium']"),
                          ("{", "is not JSON (Expecting property name"),
                          (None, "cannot be read (No such file or directory)")):
        if text is not None:
            (tmp_path / "paper.json").write_text(text)
        paper = str(tmp_path / ("paper.json" if text is not None else "absent.json"))
        assert main([str(tmp_path), "--paper", paper]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"error: --paper {paper} ") and \
            message in err[0], err
    assert not os.path.exists(tmp_path / "report.md")
    # Tables left out of --paper show no figure.
    (tmp_path / "paper.json").write_text("{}")
    assert main([str(tmp_path), "--paper", str(tmp_path / "paper.json")]) == 0
    assert "| point_robot | -10.00 ± 1.00 (–) |" in capsys.readouterr().out


def test_paper_figures_of_mujoco_and_metaworld_tables():
    from experiments.report import PAPER_RESULTS, paper_figure
    with open(PAPER_RESULTS) as f:
        paper = json.load(f)
    assert paper_figure(paper, ("reach", "medium", "few_shot", "meta_dt")) == (2458.83, 162.1)
    assert paper_figure(paper, ("door_lock", "medium", "few_shot", "csro")) == (2216.67, 116.84)
    assert paper_figure(paper, ("reach", "medium", "zero_shot", "meta_dt")) is None
    # The OOD Ant-Dir split has its own table (paper App. G).
    assert paper_figure(paper, ("ant_dir_ood", "medium", "few_shot", "meta_dt")) == (412.67, 5.15)
    assert paper_figure(paper, ("ant_dir_ood", "medium", "zero_shot", "meta_dt")) is None
    mujoco = paper["few_shot_medium"]["cheetah_vel"]["meta_dt"]
    assert paper_figure(paper, ("cheetah_vel", "medium", "few_shot", "meta_dt")) == tuple(mujoco)
