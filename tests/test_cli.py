"""The CLI end to end on the smoke preset, stage reuse, and one clear error line for bad input."""
import glob
import json
import os
import shutil
import subprocess
import sys

import jax
import numpy as np
import pytest

import envs
from experiments.run import main
from metadt_jax.configs import MEASURED_MEDIUM_RULE, ORIGINAL_MEDIUM_STEPS, resolve
from metadt_jax.data.dataset import load_dataset
from metadt_jax.cache import dataset_path, sac_record_path
from metadt_jax.pipeline import (CONCURRENT_GPU_SCHEDULE, use_compilation_cache,
                                 use_concurrent_gpu_schedule)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# The env of the smoke runs here; its simulator settings are part of the data hash.
POINT_ROBOT = envs.make("point_robot")


def _cli(*args, cwd=None):
    """experiments.run in a new process. It inherits JAX_COMPILATION_CACHE_DIR, the test
    session's one folder of compiled programs (tests/conftest.py), instead of CACHE/xla: JAX
    keys an entry by the folder's absolute path too, so the runs of every test file share
    programs by naming one folder."""
    return subprocess.run([sys.executable, "-m", "experiments.run", *args], cwd=cwd or ROOT,
                          capture_output=True, text=True, timeout=900)


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("smoke")
    cache, out = str(root / "cache"), str(root / "out")
    proc = _cli("--env", "point_robot", "--preset", "smoke", "--out", out, "--cache", cache,
                "--num-seeds", "2")
    assert proc.returncode == 0, proc.stderr[-3000:]
    return root, cache, out, proc


def test_smoke_pipeline_writes_results(smoke_run):
    _, _, out, proc = smoke_run
    results = json.load(open(os.path.join(out, "results.json")))
    for key in ("env", "mode", "dataset", "seed", "config", "test_return_mean",
                "test_return_per_task", "train_return_mean", "stage_seconds"):
        assert key in results
    assert results["env"] == "point_robot" and results["mode"] == "zero_shot"
    assert len(results["test_return_per_task"]) == 5 and results["seeds"] == [0, 1]
    assert results["test_task_ids"] == [45, 46, 47, 48, 49]
    assert set(results["stage_seconds"]) == {"datasets", "world_model", "meta_dt", "evaluation"}
    assert -20 * 3 < results["test_return_mean"] < 0
    assert json.load(open(os.path.join(out, "config.json")))["preset"] == "smoke"
    # Its compiled programs persisted where JAX_COMPILATION_CACHE_DIR says (else CACHE/xla:
    # test_compiled_programs_persist_under_the_cache_unless_a_folder_is_named).
    assert os.listdir(os.environ["JAX_COMPILATION_CACHE_DIR"])
    assert "[sac]" in proc.stderr and "[meta_dt]" in proc.stderr   # progress lines
    # CSV and TensorBoard logs of every long stage.
    for stage in ("sac", "world_model", "meta_dt"):
        rows = open(os.path.join(out, "logs", f"{stage}.csv")).read().splitlines()
        assert len(rows) >= 2 and "seconds" in rows[0]
    assert "loss" in open(os.path.join(out, "logs", "meta_dt.csv")).readline()
    assert any(f.startswith("events.out.tfevents")
               for f in os.listdir(os.path.join(out, "logs", "tensorboard")))


def test_a_loaded_run_gives_its_results_again(tmp_path, smoke_run):
    """load_trained: the run's own agent, whose evaluation on the run's task list with its
    keys gives the returns of its results.json; a cache without the models says so."""
    from metadt_jax import load_trained
    from metadt_jax.core.errors import ConfigError
    _, cache, out, _ = smoke_run
    cfg = resolve("point_robot", "smoke", num_seeds=2)
    trained = load_trained(cfg, cache)
    assert trained.seeds == [0, 1] and trained.test_ids.tolist() == [45, 46, 47, 48, 49]
    ids = np.concatenate([trained.test_ids, trained.train_ids[:cfg.eval.train_tasks_evaluated]])
    returns = jax.jit(jax.vmap(trained.evaluator.zero_shot, in_axes=(0, None, 0, None)))(
        trained.params, trained.tasks(ids), trained.eval_keys, None).returns  # [S, task, ep]
    results = json.load(open(os.path.join(out, "results.json")))
    np.testing.assert_allclose(np.asarray(returns)[:, :5], results["test_episode_returns"],
                               rtol=1e-5)
    with pytest.raises(ConfigError, match="holds no finished model: .*seeds \\[0, 1, 2\\]"):
        load_trained(resolve("point_robot", "smoke", num_seeds=3), cache)
    with pytest.raises(ConfigError, match="holds no medium dataset"):
        load_trained(cfg, str(tmp_path / "empty"))


def test_nearest_task_target_return_evaluates_the_trained_models_again(tmp_path, smoke_run):
    """eval.target_return=nearest_train_task_best: the same models (evaluation settings are
    not in their hash), each seed's training-task latents (mean z of each training task's
    steps t >= 1 under that seed's world model) and best returns, and a run that only
    evaluates."""
    from metadt_jax import load_trained
    from metadt_jax.algos.meta_dt.train_transformer import encode_episodes
    from metadt_jax.algos.meta_dt.train_world_model import make_world_model
    _, cache, _, _ = smoke_run
    rule = ["--set", "eval.target_return=nearest_train_task_best"]
    cfg = resolve("point_robot", "smoke", num_seeds=2,
                  overrides={"eval": {"target_return": "nearest_train_task_best"}})
    trained = load_trained(cfg, cache)
    data = load_dataset(dataset_path(cache, cfg, "medium", POINT_ROBOT), env=POINT_ROBOT,
                        dataset_type="medium")
    view = data.tasks_view(trained.train_ids)
    assert trained.params.task_latents.shape == (2, 45, cfg.world_model.latent_dim)
    model = make_world_model(cfg.world_model, POINT_ROBOT.obs_dim)
    seed1 = jax.tree.map(lambda x: x[1], trained.params.world_model)
    z = np.asarray(encode_episodes(model, seed1, cfg.world_model, view["observations"],
                                   view["actions"], view["rewards"],
                                   view["next_observations"]))          # [45, ep, T, latent]
    by_hand = np.stack([z[i, :, 1:].reshape(-1, z.shape[-1]).mean(0) for i in range(45)])
    np.testing.assert_allclose(trained.params.task_latents[1], by_hand, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(trained.params.task_best_returns[0],
                               np.asarray(view["rewards"]).sum(-1).max(1), rtol=1e-6)
    models = sorted(glob.glob(os.path.join(cache, "models", "*", "*")))
    out = tmp_path / "nearest"
    assert main(["--env", "point_robot", "--preset", "smoke", "--num-seeds", "2", "--quiet",
                 "--out", str(out), "--cache", cache, *rule]) == 0
    assert sorted(glob.glob(os.path.join(cache, "models", "*", "*"))) == models
    results = json.load(open(out / "results.json"))
    assert results["config"]["eval"]["target_return"] == "nearest_train_task_best"
    assert np.isfinite(results["test_episode_returns"]).all()
    for reads_z in ("nearest_train_task_best", "max_mean_nearest_train_task_best"):
        assert main(["--env", "point_robot", "--preset", "smoke", "--algo", "dt", "--quiet",
                     "--out", str(tmp_path / "dt"), "--cache", cache,
                     "--set", f"eval.target_return={reads_z}"]) == 2


def test_same_seed_and_config_give_bit_identical_numbers(tmp_path, smoke_run):
    """Everything regenerated from scratch (SAC data, world model, transformer, evaluation)
    in a fresh cache: the same numbers to the bit on CPU. Only the compiled programs are the
    first run's, loaded from the session's folder of them (they are code, not results)."""
    _, cache, out, _ = smoke_run
    proc = _cli("--env", "point_robot", "--preset", "smoke", "--num-seeds", "2", "--quiet",
                "--out", str(tmp_path / "again"), "--cache", str(tmp_path / "cache"))
    assert proc.returncode == 0, proc.stderr[-2000:]
    a = json.load(open(os.path.join(out, "results.json")))
    b = json.load(open(tmp_path / "again" / "results.json"))
    for key in ("test_return_per_seed", "train_return_per_seed", "test_episode_returns",
                "meta_dt_loss_curve", "target_return", "dataset_return_mean"):
        assert a[key] == b[key], key


def test_vmapped_seeds_equal_seeds_run_one_by_one(tmp_path, smoke_run):
    """Seed 1 of the two-seed program equals seed 1 trained and evaluated alone."""
    _, cache, out, _ = smoke_run
    alone = tmp_path / "seed1"
    assert main(["--env", "point_robot", "--preset", "smoke", "--quiet", "--seed", "1",
                 "--out", str(alone), "--cache", str(_copy_datasets(cache, tmp_path))]) == 0
    both = json.load(open(os.path.join(out, "results.json")))
    one = json.load(open(alone / "results.json"))
    assert one["seeds"] == [1]
    np.testing.assert_allclose(one["test_return_per_seed"], both["test_return_per_seed"][1:],
                               rtol=1e-5)
    np.testing.assert_allclose(np.asarray(one["test_episode_returns"][0]),
                               np.asarray(both["test_episode_returns"][1]), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(one["meta_dt_loss_curve"])[:, 0],
                               np.asarray(both["meta_dt_loss_curve"])[:, 1], rtol=1e-5)


def test_eval_curve_along_training(tmp_path, smoke_run):
    _, cache, _, _ = smoke_run
    out = tmp_path / "curve"
    assert main(["--env", "point_robot", "--preset", "smoke", "--quiet", "--out", str(out),
                 "--cache", cache, "--set", "eval.eval_every=50"]) == 0
    curve = json.load(open(out / "results.json"))["test_return_curve"]
    assert curve["steps"] == [50, 100] and len(curve["per_seed"]) == 2
    assert "test_zero_shot" in open(out / "logs" / "meta_dt.csv").readline()


def test_second_mode_reuses_every_trained_stage(smoke_run, capsys):
    root, cache, _, _ = smoke_run
    out = str(root / "few")
    assert main(["--env", "point_robot", "--preset", "smoke", "--mode", "few_shot", "--out", out,
                 "--cache", cache, "--num-seeds", "2"]) == 0
    err = capsys.readouterr().err
    assert "[sac]" not in err and "[world_model]" not in err and "[meta_dt]" not in err
    results = json.load(open(os.path.join(out, "results.json")))
    assert results["mode"] == "few_shot" and len(results["test_episode_returns"][0][0]) == 2


def test_context_probe_of_a_trained_run(smoke_run, capsys):
    """experiments.context_probe reads the smoke run's world models: a line per seed, its
    shares and errors in range."""
    from experiments import context_probe
    _, cache, _, _ = smoke_run
    assert context_probe.main(["--env", "point_robot", "--preset", "smoke", "--num-seeds", "2",
                               "--cache", cache]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["seed"] for r in rows] == [0, 1] and all(r["decoders"] == "both" for r in rows)
    assert all(0 <= r["z_task_accuracy"] <= 1 and r["reward_rms"] > 0 and
               0 <= r["reward_rmse_own_z"] and 0 <= r["reward_rmse_swapped_z"] for r in rows)


def test_prompt_windows_of_a_trained_run(smoke_run, capsys):
    """experiments.prompt_windows reads the smoke run's datasets and world models: a line per
    seed, every demo trajectory of every training task counted (5 each)."""
    from experiments import prompt_windows
    _, cache, _, _ = smoke_run
    argv = ["--env", "point_robot", "--preset", "smoke", "--num-seeds", "2", "--cache", cache]
    assert prompt_windows.main(argv + ["--early", "10"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    n_train = envs.make("point_robot").n_train_tasks
    assert [r["seed"] for r in rows] == [0, 1]
    assert all(r["demos"] == 5 * n_train and r["h"] == 4 and
               4 <= r["argmax_from_h_quartiles"][0] and 0 <= r["mass_before_h_median"] <= 1
               for r in rows)
    assert prompt_windows.main(argv + ["--early", "4"]) == 2
    assert capsys.readouterr().err.strip() == (
        "error: --early must be in (4, 19] (above the context horizon h, at most the number "
        "of prompt windows); got 4")


def test_unlearned_tasks_are_named_under_quiet_and_in_results(tmp_path, smoke_run, capsys):
    """Smoke SAC leaves some tasks no better than random: a run on the cached data says so in
    one warning line even with --quiet, and results.json lists the same ids as the data
    stage's record."""
    _, cache, _, _ = smoke_run
    out = tmp_path / "quiet"
    assert main(["--env", "point_robot", "--preset", "smoke", "--quiet", "--out", str(out),
                 "--cache", cache, "--num-seeds", "2"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    summary = load_dataset(dataset_path(cache, resolve("point_robot", "smoke"), "medium",
                                        POINT_ROBOT)).metadata["sac"]
    ids = [i for i, (e, r) in enumerate(zip(summary["expert_return"], summary["random_return"]))
           if e <= r]
    assert ids and err == [f"[datasets] warning: SAC's last checkpoint scored no better than "
                           f"the random policy on {len(ids)} of 50 tasks (ids {ids}): their "
                           "Medium and Expert data are not those of a learned policy; train "
                           "SAC longer (sac.total_steps)"]
    assert json.load(open(out / "results.json"))["sac_unlearned_task_ids"] == ids


def test_datasets_only_reports_the_cached_data_and_stops(tmp_path, smoke_run, capsys):
    """--datasets-only writes datasets.json (mean episode return per type and task, split into
    training and test tasks, and SAC's record) from the cached data and trains nothing."""
    _, cache, _, _ = smoke_run
    out = tmp_path / "data_only"
    assert main(["--env", "point_robot", "--preset", "smoke", "--quiet", "--datasets-only",
                 "--out", str(out), "--cache", cache]) == 0
    printed = capsys.readouterr().out
    report = json.load(open(out / "datasets.json"))
    assert sorted(os.listdir(out)) == ["datasets.json"]            # no model, no results.json
    cfg = resolve("point_robot", "smoke")
    for kind in ("medium", "expert", "mixed"):
        data = load_dataset(dataset_path(cache, cfg, kind, POINT_ROBOT))
        per_task = data.rewards.sum(-1).mean(1)
        got = report["datasets"][kind]
        np.testing.assert_allclose(got["return_per_task"], per_task, rtol=1e-6)
        np.testing.assert_allclose(got["return_test_tasks"], per_task[45:].mean(), rtol=1e-6)
        np.testing.assert_allclose(got["return_train_tasks"], per_task[:45].mean(), rtol=1e-6)
        spread = data.rewards.sum(-1).std(1)
        np.testing.assert_allclose(got["return_sd_per_task"], spread, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(got["return_sd_within_task_mean"], spread.mean(), rtol=1e-5)
        assert f"{kind} {got['return_mean']:.2f}" in printed
        # The normalised score per task, (R - R_random) / (R_expert - R_random), with no
        # scale (None) where SAC did not learn the task; the means over the learned ones.
        sac = data.metadata["sac"]
        r_random, r_expert = np.array(sac["random_return"]), np.array(sac["expert_return"])
        learned = r_expert > r_random
        want = (per_task - r_random) / np.where(learned, r_expert - r_random, 1)
        got_per_task = got["normalised_per_task"]
        assert [v is None for v in got_per_task] == (~learned).tolist()
        np.testing.assert_allclose([v for v in got_per_task if v is not None], want[learned],
                                   rtol=1e-5)
        np.testing.assert_allclose(got["normalised_test_tasks"],
                                   want[45:][learned[45:]].mean(), rtol=1e-5)
        assert f"{kind} {got['return_mean']:.2f} ({got['normalised_mean']:.2f} normalised)" \
            in printed
    assert report["expert_score_per_task"] == sac["expert_return"]
    assert report["random_return_per_task"] == sac["random_return"]
    assert report["sac_seconds"] == data.metadata["generator"]["sac_seconds"]
    assert report["sac_unlearned_task_ids"] == [
        i for i, (e, r) in enumerate(zip(sac["expert_return"], sac["random_return"])) if e <= r]
    assert report["medium_rule"] == sac["medium_rule"] in printed
    assert report["sac_checkpoints"]["bytes"] == os.path.getsize(report["sac_checkpoints"]["path"])
    # Every episode of each part, all finite (each part stops the stage at a NaN): SAC's
    # training episodes, every checkpoint's scoring episodes, R_random's, Medium's and Expert's.
    n_tasks, n_episodes = data.rewards.shape[:2]
    assert report["finite_episodes"] == {
        "sac_training": n_tasks * (cfg.sac.total_steps // POINT_ROBOT.episode_len),
        "checkpoint_scoring": n_tasks * (cfg.sac.total_steps // cfg.sac.save_every)
        * cfg.sac.score_episodes,
        "random_policy": n_tasks * cfg.sac.random_episodes, "datasets": 2 * n_tasks * n_episodes}


def _one_error_line(capsys, argv, match):
    code = None
    try:
        code = main(argv)
    except SystemExit as exit_:
        code = exit_.code
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) >= 1 and "Traceback" not in "\n".join(err)
    assert match in err[-1], err


@pytest.mark.parametrize("argv,match", [
    (["--env", "point_robo"],
     "unknown env 'point_robo'; valid envs: ant_dir, ant_dir_ood, cheetah_dir, cheetah_vel, "
     "door_lock, hopper_param, point_robot, reach, sweep, walker_param"),
    (["--env", "point_robot", "--mode", "one_shot"], "mode must be one of zero_shot, few_shot"),
    (["--env", "point_robot", "--dataset", "random"], "dataset must be one of medium, expert"),
    (["--env", "point_robot", "--algo", "bc"], "unknown algo 'bc'"),
    (["--env", "point_robot", "--preset", "fast"], "unknown preset 'fast'"),
    (["--env", "point_robot", "--seed", "x"], "--seed must be an integer"),
    (["--env", "point_robot", "--set", "meta_dt.steps=-5"], "meta_dt.steps must be"),
    (["--env", "point_robot", "--set", "meta_dt.prompt_len=9"], "meta_dt.prompt_len (k)"),
    (["--env", "point_robot", "--set", "world_model.context_horizon=0"], "context_horizon"),
    (["--env", "point_robot", "--set", "meta_dt.seq_len=0"], "meta_dt.seq_len (K)"),
    (["--env", "point_robot", "--set", "eval.prompt_draw=once"],
     "eval.prompt_draw must be one of per_step, per_episode"),
    (["--env", "point_robot", "--set", "eval.prompt_error_span=suffix"],
     "eval.prompt_error_span must be one of window, to_episode_end"),
])
def test_bad_input_one_clear_line(capsys, tmp_path, argv, match):
    out = tmp_path / "out"
    _one_error_line(capsys, argv + ["--out", str(out), "--cache", str(tmp_path / "c")], match)
    assert not out.exists()


def test_out_that_is_a_file(capsys, tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    _one_error_line(capsys, ["--env", "point_robot", "--preset", "smoke", "--out", str(f),
                             "--cache", str(tmp_path / "c")], "is a file")


def test_out_that_is_not_writable(capsys, tmp_path, monkeypatch):
    """A read-only parent directory (simulated: the tests may run as root, who may write
    anywhere, so os.access answers as it would for a normal user)."""
    locked = tmp_path / "locked"
    locked.mkdir()
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda path, mode: False if os.path.abspath(path) ==
                        str(locked) else real_access(path, mode))
    out = locked / "run"
    _one_error_line(capsys, ["--env", "point_robot", "--preset", "smoke", "--out", str(out),
                             "--cache", str(tmp_path / "c")], "is not writable")
    assert not out.exists() and not (tmp_path / "c").exists()


@pytest.mark.parametrize("extra", [[], ["--datasets-only"]])
def test_cache_that_is_a_file(capsys, tmp_path, extra):
    f = tmp_path / "file"
    f.write_text("x")
    out = tmp_path / "out"
    _one_error_line(capsys, ["--env", "point_robot", "--preset", "smoke", "--out", str(out),
                             "--cache", str(f), *extra], f"--cache {f} is a file")
    assert not out.exists() and f.read_text() == "x"


def test_out_under_a_file(capsys, tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    _one_error_line(capsys, ["--env", "point_robot", "--preset", "smoke", "--out",
                             str(f / "run"), "--cache", str(tmp_path / "c")], "lies under the file")


def _seed_cache_with(tmp_path, smoke_run, content_fn, files=("medium.npz", "expert.npz",
                                                         "mixed.npz")):
    """A fresh cache holding `files` of the smoke run's dataset folder, the first one passed
    through content_fn; returns its path."""
    _, cache, _, _ = smoke_run
    cfg = resolve("point_robot", "smoke")
    src_dir = os.path.dirname(dataset_path(cache, cfg, "medium", POINT_ROBOT))
    new_cache = str(tmp_path / "cache")
    dst_dir = os.path.dirname(dataset_path(new_cache, cfg, "medium", POINT_ROBOT))
    os.makedirs(dst_dir)
    for i, name in enumerate(files):
        data = open(os.path.join(src_dir, name), "rb").read()
        open(os.path.join(dst_dir, name), "wb").write(content_fn(data) if i == 0 else data)
    return new_cache


def test_corrupt_dataset_file(capsys, tmp_path, smoke_run):
    cache = _seed_cache_with(tmp_path, smoke_run, lambda b: b[: len(b) // 2])
    out = tmp_path / "out"
    _one_error_line(capsys, ["--env", "point_robot", "--preset", "smoke", "--out", str(out),
                             "--cache", cache], "corrupt or truncated")
    assert not out.exists()


def test_datasets_regenerate_from_the_policies_file_alone(tmp_path, smoke_run, monkeypatch):
    """The policies file (each task's Medium and Expert actor) is all a cache needs: the three
    datasets come back bit-identical, metadata included, without SAC."""
    from metadt_jax.collect import data_stage
    from metadt_jax.data.dataset import load_dataset

    _, cache, _, _ = smoke_run
    cfg = resolve("point_robot", "smoke")
    new_cache = _seed_cache_with(tmp_path, smoke_run, lambda b: b, files=("policies.npz",))

    def no_sac(*args, **kwargs):
        raise AssertionError("SAC ran although the policies file was there")

    monkeypatch.setattr(data_stage, "train_sac_record", no_sac)
    data_stage.ensure_datasets(cfg, envs.make("point_robot"), new_cache, progress=False)
    for t in ("medium", "expert", "mixed"):
        old = load_dataset(dataset_path(cache, cfg, t, POINT_ROBOT))
        new = load_dataset(dataset_path(new_cache, cfg, t, POINT_ROBOT))
        assert new.metadata == old.metadata
        for name in ("observations", "actions", "rewards", "next_observations", "terminals"):
            np.testing.assert_array_equal(getattr(new, name), getattr(old, name))


def test_another_medium_rule_trains_no_sac_and_makes_a_fresh_runs_datasets(tmp_path, smoke_run,
                                                                          monkeypatch):
    """The data stage keeps every scored checkpoint of its SAC run: a run with another Medium
    rule on that cache picks from them without SAC, and its datasets are those a fresh run
    with that rule makes (bit for bit on CPU; SAC's seconds differ)."""
    from metadt_jax.collect import data_stage

    _, cache, _, _ = smoke_run
    default = resolve("point_robot", "smoke")
    cfg = resolve("point_robot", "smoke", overrides={"data": {"medium_checkpoint_steps": [80]}})
    assert sac_record_path(cache, cfg, POINT_ROBOT) == \
        sac_record_path(cache, default, POINT_ROBOT)
    reused = str(tmp_path / "reused")
    shutil.copytree(os.path.join(cache, "sac"), os.path.join(reused, "sac"))

    def no_sac(*args, **kwargs):
        raise AssertionError("SAC ran although its checkpoints were in the cache")

    with monkeypatch.context() as m:
        m.setattr(data_stage, "train_sac_record", no_sac)
        data_stage.ensure_datasets(cfg, POINT_ROBOT, reused, progress=False)
    fresh = str(tmp_path / "fresh")
    data_stage.ensure_datasets(cfg, POINT_ROBOT, fresh, progress=False)
    timing = lambda meta: {**meta, "generator": {**meta["generator"], "sac_seconds": 0},
                           "sac": {**meta["sac"], "after_sac_seconds": 0}}
    for t in ("medium", "expert", "mixed"):
        got = load_dataset(dataset_path(reused, cfg, t, POINT_ROBOT))
        want = load_dataset(dataset_path(fresh, cfg, t, POINT_ROBOT))
        assert timing(got.metadata) == timing(want.metadata)
        for name in ("observations", "actions", "rewards", "next_observations", "terminals"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name))
    assert got.metadata["sac"]["medium_checkpoint_step"] == [80] * 50
    other = load_dataset(dataset_path(cache, default, "medium", POINT_ROBOT))
    assert other.metadata["sac"]["medium_checkpoint_step"] != [80] * 50


def test_corrupt_policies_file(capsys, tmp_path, smoke_run):
    new_cache = _seed_cache_with(tmp_path, smoke_run, lambda b: b[: len(b) // 2],
                                 files=("policies.npz",))
    out = tmp_path / "out"
    _one_error_line(capsys, ["--env", "point_robot", "--preset", "smoke", "--out", str(out),
                             "--cache", new_cache], "dataset policies")
    assert not out.exists()


def test_dataset_of_another_env(capsys, tmp_path, smoke_run):
    import zipfile
    import io

    def other_env(blob):
        src = zipfile.ZipFile(io.BytesIO(blob))
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as dst:
            for name in src.namelist():
                data = src.read(name)
                if name == "metadata.json":
                    meta = json.loads(data)
                    meta["env"] = "cheetah_vel"
                    data = json.dumps(meta).encode()
                dst.writestr(name, data)
        return buf.getvalue()

    cache = _seed_cache_with(tmp_path, smoke_run, other_env)
    out = tmp_path / "out"
    _one_error_line(capsys, ["--env", "point_robot", "--preset", "smoke", "--out", str(out),
                             "--cache", cache], "is for env 'cheetah_vel'")
    assert not out.exists()


def test_compiled_programs_persist_under_the_cache_unless_a_folder_is_named(tmp_path,
                                                                          monkeypatch):
    """The entry points' persistent XLA cache: CACHE/xla (absolute), unless
    JAX_COMPILATION_CACHE_DIR names another folder, which is then kept."""
    previous = jax.config.jax_compilation_cache_dir
    try:
        monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR")
        monkeypatch.chdir(tmp_path)
        use_compilation_cache("cache")
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "cache" / "xla")
        monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "named"))
        jax.config.update("jax_compilation_cache_dir", str(tmp_path / "named"))
        use_compilation_cache("cache")
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "named")
    finally:
        jax.config.update("jax_compilation_cache_dir", previous)


def test_concurrent_gpu_schedule_keeps_the_users_xla_flags(monkeypatch):
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    use_concurrent_gpu_schedule()
    assert os.environ["XLA_FLAGS"] == CONCURRENT_GPU_SCHEDULE
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=8")
    use_concurrent_gpu_schedule()
    assert os.environ["XLA_FLAGS"] == ("--xla_force_host_platform_device_count=8 "
                                       "--xla_gpu_command_buffer_scheduling_mode=CONCURRENT")
    use_concurrent_gpu_schedule()   # idempotent
    assert os.environ["XLA_FLAGS"].count("scheduling_mode") == 1
    # A scheduling mode the user chose wins.
    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_command_buffer_scheduling_mode=LHS")
    use_concurrent_gpu_schedule()
    assert os.environ["XLA_FLAGS"] == "--xla_gpu_command_buffer_scheduling_mode=LHS"


def test_help_and_dry_run(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    for flag in ("--env", "--mode", "--dataset", "--seed", "--preset", "--out", "--algo"):
        assert flag in text
    assert main(["--env", "point_robot", "--preset", "paper", "--dry-run"]) == 0
    cfg = json.loads(capsys.readouterr().out)
    assert cfg["meta_dt"]["steps"] == 100000 and cfg["meta_dt"]["seq_len"] == 8
    # Every MuJoCo env's Medium rule: the original's checkpoint steps, or Cheetah-Vel's
    # measured normalised score (metadt_jax.configs).
    for env in envs.MJX_ENVS:
        assert main(["--env", env, "--preset", "paper", "--dry-run"]) == 0
        data = json.loads(capsys.readouterr().out)["data"]
        rule = ({**MEASURED_MEDIUM_RULE, "medium_checkpoint_steps": []} if env == "cheetah_vel"
                else dict(medium_checkpoint_steps=list(ORIGINAL_MEDIUM_STEPS[env]),
                          medium_low=1 / 3, medium_high=1 / 2))
        assert {k: data[k] for k in rule} == rule, env


def test_test_task_data_never_reaches_training(tmp_path, smoke_run):
    """Poison every test-task array of the dataset: world model, transformer, target return,
    normalisation and hence every reported number stay bit-identical (fresh cache, retrained)."""
    import numpy as np
    from metadt_jax.data.dataset import ARRAY_NAMES, load_dataset, make_dataset, save_dataset
    from metadt_jax.pipeline import run
    _, cache, out, _ = smoke_run
    cfg = resolve("point_robot", "smoke", num_seeds=2)
    env = envs.make("point_robot")
    fresh = str(tmp_path / "cache")
    for t in ("medium", "expert", "mixed"):
        ds = load_dataset(dataset_path(cache, cfg, t, POINT_ROBOT))
        arrays = {n: np.array(getattr(ds, n)) for n in ARRAY_NAMES}
        for n in ("observations", "actions", "rewards", "next_observations"):
            arrays[n][ds.test_ids] = 123.0
        meta = ds.metadata
        poisoned = make_dataset(arrays, env=env, dataset_type=t, split_json=meta["split"],
                                generator=meta["generator"], extra={"sac": meta["sac"]})
        save_dataset(dataset_path(fresh, cfg, t, POINT_ROBOT), poisoned)
    results = run(cfg, str(tmp_path / "out"), cache=fresh, progress=False)
    reference = json.load(open(os.path.join(out, "results.json")))
    assert results["test_return_per_seed"] == reference["test_return_per_seed"]
    assert results["target_return"] == reference["target_return"]
    assert results["train_return_per_seed"] == reference["train_return_per_seed"]


def test_killed_run_resumes_to_the_same_result(tmp_path, smoke_run):
    """SIGKILL a run in the middle of transformer training, rerun the same command and SIGTERM
    that one too, rerun it again: each rerun resumes from the last saved state, and the run
    ends with the same numbers as an uninterrupted one."""
    import signal
    import time
    _, cache, _, _ = smoke_run
    steps = 600   # 24 saved chunks of 25: the kill and SIGTERM below land inside training
    args = ["--env", "point_robot", "--preset", "smoke", "--quiet", "--checkpoint-every", "0",
            "--set", f"meta_dt.steps={steps}"]
    # SIGTERM (preemption, `timeout`) with no periodic saves: the stage saves once more after
    # the chunk in flight. Progress lines on (no --quiet) tell when training is under way.
    no_saves = [x if x != "0" else "100000" for x in args]
    no_saves.remove("--quiet")

    cache1 = str(_copy_cache(cache, tmp_path / "c1", "datasets"))
    reference = _cli(*args, "--out", str(tmp_path / "ref"), "--cache", cache1)
    assert reference.returncode == 0, reference.stderr[-2000:]
    world_models = glob.glob(os.path.join(cache1, "models", "*", "world_model-*"))
    assert world_models
    # Datasets and the finished world model (the stage before the one interrupted here)
    # reused, so that only the reference run trains one; transformers trained anew.
    cache2 = _copy_cache(cache, tmp_path / "c2", "datasets")
    for src in world_models:
        if os.path.isdir(src):   # not the entry's lock file beside it
            shutil.copytree(src, cache2 / os.path.relpath(src, cache1))
    out = str(tmp_path / "resumed")
    proc = subprocess.Popen([sys.executable, "-m", "experiments.run", *args, "--out", out,
                             "--cache", str(cache2)], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    deadline = time.time() + 600
    done_at_kill = None
    while time.time() < deadline and done_at_kill is None:
        for root, dirs, files in os.walk(cache2):
            if root.endswith(".partial") and "transformer" in root and "meta.json" in files:
                try:   # the saver may be replacing this very checkpoint
                    done_at_kill = json.load(open(os.path.join(root, "meta.json")))["done"]
                except (OSError, ValueError):
                    pass
        time.sleep(0.2)
    assert done_at_kill is not None, "no partial checkpoint appeared"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (tmp_path / "resumed" / "results.json").exists()
    assert 0 < done_at_kill < steps

    proc = subprocess.Popen([sys.executable, "-m", "experiments.run", *no_saves, "--out", out,
                             "--cache", str(cache2)], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    seen = []
    for line in proc.stderr:                     # progress lines of the stages
        seen.append(line)
        if line.startswith("[meta_dt] ") and "resuming" not in line:   # training under way
            proc.send_signal(signal.SIGTERM)
            break
    err = "".join(seen) + proc.stderr.read()
    assert proc.wait(timeout=300) == 130
    assert f"resuming at {done_at_kill}/{steps}" in err, err[-2000:]
    last = err.strip().splitlines()[-1]
    assert "Traceback" not in err
    assert "stopped by SIGTERM at" in last and "state saved to" in last, last
    done_at_term = int(last.split("stopped by SIGTERM at ")[1].split("/")[0])
    assert done_at_kill < done_at_term < steps
    assert not (tmp_path / "resumed" / "results.json").exists()

    resumed = _cli(*no_saves, "--out", out, "--cache", str(cache2))
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert f"resuming at {done_at_term}/{steps}" in resumed.stderr
    a = json.load(open(tmp_path / "ref" / "results.json"))
    b = json.load(open(tmp_path / "resumed" / "results.json"))
    for key in ("test_return_per_seed", "train_return_per_seed", "meta_dt_loss_curve",
                "test_episode_returns"):
        assert a[key] == b[key], key


def test_nan_loss_stops_with_stage_and_step(capsys, tmp_path, smoke_run):
    _, cache, _, _ = smoke_run
    out = tmp_path / "out"
    _one_error_line(capsys, ["--env", "point_robot", "--preset", "smoke", "--quiet", "--out",
                             str(out), "--cache", str(_copy_datasets(cache, tmp_path)),
                             "--set", "world_model.lr=1e30"],
                    "world_model loss became nan at step 100")
    assert not (out / "results.json").exists()


def _copy_cache(cache, dst, part):
    """CACHE/part copied to dst/part (datasets: the data reused)."""
    shutil.copytree(os.path.join(cache, part), dst / part)
    return dst


def _copy_datasets(cache, tmp_path):
    return _copy_cache(cache, tmp_path / "cache", "datasets")
