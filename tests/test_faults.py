"""Faults a realistic user meets: damaged files, runs started together on one cache, full
disks, SIGTERM at any point, noise after an error line, values only a later stage would have
refused, a failed run's output folder, and bad arguments to the functional API."""
import builtins
import glob
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp
import pytest

import envs
import metadt_jax
from experiments.run import main
from metadt_jax.algos import common
from metadt_jax.algos.meta_dt import stages as meta_dt_stages
from metadt_jax.collect import build_datasets, data_stage
from metadt_jax.configs import resolve

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SMOKE = ["--env", "point_robot", "--preset", "smoke", "--quiet"]


def _command(*args):
    return [sys.executable, "-m", "experiments.run", *args]


def _cli(*args, **env):
    return subprocess.run(_command(*args), cwd=ROOT, capture_output=True, text=True,
                          timeout=900, env={**os.environ, **env})


def _strict_json(path):
    """results.json read by a parser that refuses NaN and Infinity tokens."""
    def refuse(token):
        raise ValueError(f"non-JSON token {token}")
    with open(path) as f:
        return json.load(f, parse_constant=refuse)


def _clean_tail(stderr: str, starts: str) -> None:
    """The error line is stderr's last line, and nothing a traceback or the interpreter's
    shutdown prints comes with it."""
    lines = stderr.strip().splitlines()
    assert lines and lines[-1].startswith(starts), lines[-5:]
    for noise in ("Traceback", "Exception ignored", "Event loop is closed"):
        assert noise not in stderr, stderr[-3000:]


def _side_by_side(runs) -> None:
    """experiments.run processes started together, one per argv; each must exit 0."""
    procs = [subprocess.Popen(_command(*argv), cwd=ROOT, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for argv in runs]
    for proc in procs:
        _, err = proc.communicate(timeout=900)
        assert proc.returncode == 0, err[-3000:]


@pytest.fixture(scope="module")
def alone(tmp_path_factory):
    """The smoke run alone on a new cache of its own: what every faulted run below must end
    with."""
    root = tmp_path_factory.mktemp("alone")
    _side_by_side([[*SMOKE, "--seed", "0", "--out", str(root / "out0"),
                    "--cache", str(root / "cache0")]])
    return root, {0: _strict_json(root / "out0" / "results.json")}


def _same_run(got: dict, want: dict) -> None:
    for key in ("test_episode_returns", "meta_dt_loss_curve", "target_return"):
        assert got[key] == want[key], key


def _flip_byte(path: str) -> None:
    blob = bytearray(open(path, "rb").read())
    blob[len(blob) // 2] ^= 0x10
    open(path, "wb").write(bytes(blob))


@pytest.mark.parametrize("stage", ["world_model", "transformer"])
def test_a_damaged_model_checkpoint_is_trained_again_to_the_same_result(stage, tmp_path, alone,
                                                                          capsys):
    root, results = alone
    cache = tmp_path / "cache"
    shutil.copytree(root / "cache0", cache)
    files = [f for f in glob.glob(f"{cache}/models/*/{stage}*/tree/**/*", recursive=True)
             if os.path.isfile(f)]
    _flip_byte(max(files, key=os.path.getsize))
    out = tmp_path / "out"
    assert main([*SMOKE, "--out", str(out), "--cache", str(cache)]) == 0
    err = capsys.readouterr().err
    assert "is damaged" in err and "training it again" in err
    _same_run(_strict_json(out / "results.json"), results[0])


def test_a_damaged_dataset_is_refused_with_one_line(tmp_path, alone, capsys):
    root, _ = alone
    cache = tmp_path / "cache"
    shutil.copytree(root / "cache0" / "datasets", cache / "datasets")
    _flip_byte(glob.glob(f"{cache}/datasets/*/medium.npz")[0])
    assert main([*SMOKE, "--out", str(tmp_path / "out"), "--cache", str(cache)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: dataset") and "Traceback" not in "\n".join(err)
    assert not (tmp_path / "out" / "results.json").exists()


def test_runs_started_together_on_one_cache_share_it(tmp_path, alone):
    """Two runs of one config at once on one new cache: one makes each stage while the
    other waits for it, and both end as the run alone."""
    _, results = alone
    runs = [("same", 0, 0), ("same", 1, 0)]
    _side_by_side([[*SMOKE, "--seed", str(seed), "--cache", str(tmp_path / cache),
                    "--out", str(tmp_path / f"{cache}-{i}")] for cache, i, seed in runs])
    for cache, i, seed in runs:
        _same_run(_strict_json(tmp_path / f"{cache}-{i}" / "results.json"), results[seed])


def _refuse_writes_under(root: str, monkeypatch) -> None:
    """A full disk under `root`: files opened there for writing, temporary files made there,
    renames into it and orbax saves there all fail with ENOSPC."""
    full = OSError(28, "No space left on device")
    under = lambda path: os.path.abspath(os.fspath(path)).startswith(root)
    real_open, real_mkstemp, real_replace = builtins.open, tempfile.mkstemp, os.replace
    real_save = ocp.StandardCheckpointer.save

    def open_(file, mode="r", *args, **kwargs):
        if isinstance(file, (str, os.PathLike)) and set(mode) & set("wax") and under(file):
            raise full
        return real_open(file, mode, *args, **kwargs)

    def mkstemp(*args, dir=None, **kwargs):
        if dir is not None and under(dir):
            raise full
        return real_mkstemp(*args, dir=dir, **kwargs)

    def replace(src, dst, *args, **kwargs):
        if under(dst):
            raise full
        return real_replace(src, dst, *args, **kwargs)

    def save(self, directory, *args, **kwargs):
        if under(directory):
            raise ValueError("RESOURCE_EXHAUSTED: No space left on device")
        return real_save(self, directory, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", open_)
    monkeypatch.setattr(tempfile, "mkstemp", mkstemp)
    monkeypatch.setattr(os, "replace", replace)
    monkeypatch.setattr(ocp.StandardCheckpointer, "save", save)


@pytest.mark.parametrize("full", ["cache", "out"])
def test_a_full_disk_ends_in_one_line_and_a_rerun_with_space_works(full, tmp_path, alone,
                                                                   capsys, monkeypatch):
    _, results = alone
    paths = {"cache": tmp_path / "cache", "out": tmp_path / "out"}
    argv = [*SMOKE, "--out", str(paths["out"]), "--cache", str(paths["cache"])]
    with monkeypatch.context() as m:
        _refuse_writes_under(str(paths[full]), m)
        assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith(f"error: cannot write {paths[full]}") and \
        err[-1].endswith("No space left on device"), err[-1]
    assert "Traceback" not in "\n".join(err)
    left = [f for f in glob.glob(f"{tmp_path}/**/*", recursive=True) if ".tmp" in f]
    assert not left, left
    assert main(argv) == 0
    _same_run(_strict_json(paths["out"] / "results.json"), results[0])


def _sigterm_before(real):
    """`real` that receives SIGTERM as it starts (the handler runs at its first bytecode)."""
    def wrapped(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)
        return real(*args, **kwargs)
    return wrapped


def _interrupted(capsys, argv) -> None:
    assert main(argv) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == "error: interrupted: stopped by SIGTERM", err[-3:]
    assert "Traceback" not in "\n".join(err)


def test_sigterm_while_scoring_keeps_sac(tmp_path, alone, capsys, monkeypatch):
    """SAC's checkpoints are written before they are scored: a run stopped while scoring (the
    smoke SAC ends before its first partial save) trains no SAC again."""
    _, results = alone
    argv = [*SMOKE, "--out", str(tmp_path / "out"), "--cache", str(tmp_path / "cache")]
    with monkeypatch.context() as m:
        m.setattr(build_datasets, "checkpoint_and_random_returns",
                  _sigterm_before(build_datasets.checkpoint_and_random_returns))
        _interrupted(capsys, argv)

    def no_sac(*args, **kwargs):
        raise AssertionError("SAC ran again")
    monkeypatch.setattr(data_stage, "train_sac_record", no_sac)
    assert main(argv) == 0
    _same_run(_strict_json(tmp_path / "out" / "results.json"), results[0])


@pytest.mark.parametrize("where", ["loading", "evaluation"])
def test_sigterm_while_loading_or_evaluating(where, tmp_path, alone, capsys, monkeypatch):
    root, results = alone
    cache = tmp_path / "cache"
    shutil.copytree(root / "cache0", cache)
    argv = [*SMOKE, "--out", str(tmp_path / "out"), "--cache", str(cache)]
    module, name = ((common, "load_tree") if where == "loading" else
                    (meta_dt_stages, "policy_params"))
    with monkeypatch.context() as m:
        m.setattr(module, name, _sigterm_before(getattr(module, name)))
        _interrupted(capsys, argv)
    assert not (tmp_path / "out" / "results.json").exists()
    assert main(argv) == 0
    _same_run(_strict_json(tmp_path / "out" / "results.json"), results[0])


def test_a_real_sigterm_and_a_late_error_print_one_clean_line(tmp_path, alone):
    """In a process of its own: SIGTERM mid-SAC ends in exit 130 and one line; a NaN loss after
    orbax has saved a checkpoint ends in one line; neither is followed by any noise."""
    proc = subprocess.Popen(_command("--env", "point_robot", "--preset", "smoke", "--out",
                                     str(tmp_path / "out"), "--cache", str(tmp_path / "cache")),
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen = ""
    while "[sac]" not in seen:
        line = proc.stderr.readline()
        assert line, "the run ended before SAC started"
        seen += line
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130
    _clean_tail(seen + err, "error: interrupted")
    root, _ = alone
    late = _cli(*SMOKE, "--out", str(tmp_path / "nan"), "--cache", str(root / "cache0"),
                "--set", "meta_dt.lr=1e30")
    assert late.returncode == 2
    _clean_tail(late.stderr, "error: ")


@pytest.mark.parametrize("argv,match", [
    (["--seed", "99999999999999999999"], "error: seed must be an integer in [0, 2147483647]"),
    (["--set", "meta_dt.batch_size=100000000"], "error: the transformer's training step would "
                                                "hold about"),
    (["--num-seeds", "100000"], "--num-seeds (100000)"),
])
def test_values_a_stage_would_fail_on_are_refused_before_any_work(argv, match, tmp_path,
                                                                  capsys):
    out, cache = tmp_path / "out", tmp_path / "cache"
    started = time.perf_counter()
    assert main(["--env", "point_robot", *argv, "--out", str(out), "--cache", str(cache)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and match in err[0], err
    assert not out.exists() and not cache.exists() and time.perf_counter() - started < 30


@pytest.mark.parametrize("platform", ["cuda", "tpu"])
def test_a_platform_this_machine_lacks_is_refused_in_one_line(platform, tmp_path):
    """(The test machines have neither; JAX itself fails with a bare AssertionError.)"""
    proc = _cli(*SMOKE, "--out", str(tmp_path / "out"), JAX_PLATFORMS=platform)
    assert proc.returncode == 2
    _clean_tail(proc.stderr, f"error: JAX_PLATFORMS='{platform}': JAX cannot start its "
                             "backend here")
    assert len(proc.stderr.strip().splitlines()) == 1 and not (tmp_path / "out").exists()


def test_outputs_are_strict_json(tmp_path):
    """A NaN never reaches a JSON file as a non-JSON token (the results' returns are checked
    before: NonFiniteError)."""
    from metadt_jax.core.io import write_json
    with pytest.raises(ValueError, match="Out of range float values are not JSON compliant"):
        write_json(str(tmp_path / "x.json"), {"return": float("nan")})
    assert not os.listdir(tmp_path)


def test_a_failed_run_leaves_no_results_in_its_out(tmp_path, alone, capsys):
    """Neither its own nor an earlier run's (the folder held a finished run's results)."""
    root, _ = alone
    out = tmp_path / "out"
    shutil.copytree(root / "out0", out)
    assert main([*SMOKE, "--out", str(out), "--cache", str(root / "cache0"), "--set",
                 "world_model.lr=1e30"]) == 2
    assert "loss became nan" in capsys.readouterr().err
    assert not (out / "results.json").exists() and not (out / "config.json").exists()


def test_bad_api_arguments_raise_value_errors_naming_them(alone):
    env = envs.make("point_robot")
    key = jax.random.key(0)
    cases = [
        (lambda: metadt_jax.window_error_sums(jnp.zeros(8), -1),
         r"k \(the prompt length\) must be"),
        (lambda: metadt_jax.window_error_sums(jnp.zeros(8), 9), r"k .* in \[1, 8\]"),
        (lambda: metadt_jax.select_complementary_prompt(jnp.zeros(0)), "window_sums"),
        (lambda: env.reset(key, {"foo": jnp.zeros(2)}), "task must be one point_robot task"),
        (lambda: env.reset(key, {"goal": jnp.zeros(3)}), r"shaped \{'goal': \(2,\)\}"),
        (lambda: env.sample_tasks(key, -1), "n .* must be an integer >= 0; got -1"),
        (lambda: env.step(env.reset(key, {"goal": jnp.zeros(2)}), jnp.zeros(5)),
         r"action must have shape \(2,\)"),
    ]
    root, _ = alone
    trained = metadt_jax.load_trained(resolve("point_robot", "smoke"),
                                      cache=str(root / "cache0"))
    cases.append((lambda: trained.tasks([-1]), r"ids must be .* in \[0, 50\)"))
    cases.append((lambda: trained.tasks([50]), r"got \[50\]"))
    for call, match in cases:
        with pytest.raises(ValueError, match=match):
            call()


def test_non_finite_returns_end_in_one_line_not_in_results(tmp_path, alone, capsys,
                                                          monkeypatch):
    """A model whose parameters are not finite (here made NaN on purpose) gives NaN returns:
    one NonFiniteError line and no results.json, never a `NaN` token in one."""
    root, _ = alone
    cache = tmp_path / "cache"
    shutil.copytree(root / "cache0", cache)
    real = meta_dt_stages.policy_params
    monkeypatch.setattr(meta_dt_stages, "policy_params", lambda dt, wm, data, n, *latents:
                        real(jax.tree.map(lambda x: x * jnp.nan, dt), wm, data, n, *latents))
    out = tmp_path / "out"
    assert main([*SMOKE, "--out", str(out), "--cache", str(cache)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "evaluation returns became NaN or inf" in err[-1]
    assert not (out / "results.json").exists()
