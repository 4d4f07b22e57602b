"""experiments.sweep: cells run once, a rerun skips finished cells, bad input fails first."""
import argparse
import contextlib
import json
import logging
import os

import jax

from experiments.sweep import is_finished, later_modes, main, plan
from metadt_jax.pipeline import compilation_cache_of

# One training (dt), evaluated in both modes: the second cell loads the first's models.
ARGS = ["--envs", "point_robot", "--algos", "dt", "--modes", "zero_shot,few_shot",
        "--preset", "smoke", "--quiet"]


@contextlib.contextmanager
def persistent_cache_log(cache: str):
    """The persistent XLA cache's hit and miss lines (JAX logs them at DEBUG), with the sweep's
    cache open (`compilation_cache_of`: JAX opened one long ago in a test session) and every
    program cached (the smoke programs may compile in under the 1 s threshold)."""
    messages = []
    handler = logging.Handler(logging.DEBUG)
    handler.emit = lambda record: messages.append(record.getMessage())
    logger = logging.getLogger("jax._src.compiler")
    level, min_compile_s = logger.level, jax.config.jax_persistent_cache_min_compile_time_secs
    logger.addHandler(handler)
    logger.setLevel(logging.DEBUG)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    try:
        with compilation_cache_of(cache):
            yield messages
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", min_compile_s)


def test_sweep_runs_cells_and_resumes(tmp_path, capsys):
    out, cache = str(tmp_path / "sweep"), str(tmp_path / "cache")
    argv = ARGS + ["--out", out, "--cache", cache]
    with persistent_cache_log(cache) as messages:   # the sweeps below use this --cache
        assert main(argv) == 0
        # The few-shot cell only evaluates the zero-shot cell's models; that cell compiled
        # its evaluation too, so the few-shot cell found it in the persistent cache.
        assert any("cache hit for 'jit_few_shot'" in m for m in messages), \
            [m for m in messages if "few_shot" in m]
        cells = [os.path.join(out, "point_robot", "medium", "dt", mode, "results.json")
                 for mode in ("zero_shot", "few_shot")]
        assert all(os.path.exists(c) for c in cells)
        index = json.load(open(os.path.join(out, "sweep.json")))
        assert [c["state"] for c in index["cells"]] == ["ran", "ran"]
        first = open(cells[0]).read()
        mtime = os.path.getmtime(cells[0])
        # An interrupted sweep: the second cell's results are gone; the rerun redoes only it.
        os.remove(cells[1])
        capsys.readouterr()
        assert main(argv) == 0
        log = capsys.readouterr().out
        assert "point_robot medium dt zero_shot: finished earlier, not rerun" in log
        assert "point_robot medium dt few_shot: test return" in log
        assert os.path.getmtime(cells[0]) == mtime and open(cells[0]).read() == first
        assert os.path.exists(cells[1])
        # A cell whose config changed is not "finished": --set changes every cell.
        assert main(argv + ["--set", "eval.zero_shot_episodes=1"]) == 0
        assert json.load(open(cells[0]))["config"]["eval"]["zero_shot_episodes"] == 1


def test_bad_cell_fails_before_any_run(tmp_path, capsys):
    out = tmp_path / "sweep"
    assert main(["--envs", "point_robot", "--algos", "dt,bogus", "--out", str(out),
                 "--cache", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown algo 'bogus'" in err[0]
    assert not out.exists()
    assert main(["--envs", "point_robot", "--study", "depth", "--out", str(out)]) == 2
    assert "unknown study 'depth'" in capsys.readouterr().err
    (tmp_path / "file").write_text("x")
    assert main(["--envs", "point_robot", "--out", str(out), "--cache",
                 str(tmp_path / "file")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: --cache {tmp_path / 'file'} is a file; expected a directory (new or "
                   "existing)"]
    assert not out.exists()


def test_a_cell_knows_the_later_cells_that_only_evaluate_its_models(tmp_path):
    args = argparse.Namespace(envs="point_robot", datasets="medium", algos="meta_dt,dt",
                              modes="zero_shot,few_shot", study=None, preset="smoke", seed=0,
                              num_seeds=1)
    cells = plan(args, {})
    assert [later_modes(cells[i + 1:], cfg, str(tmp_path)) for i, (_, cfg) in
            enumerate(cells)] == [["few_shot"], [], ["few_shot"], []]
    # A finished later cell needs nothing compiled.
    (cell, cfg) = cells[1]
    os.makedirs(cell.path(str(tmp_path)))
    with open(os.path.join(cell.path(str(tmp_path)), "results.json"), "w") as f:
        json.dump({"config": cfg.to_dict()}, f)
    assert later_modes(cells[1:], cells[0][1], str(tmp_path)) == []


def test_a_cell_saved_before_a_new_default_field_is_still_finished(tmp_path):
    """Results written before data.medium_checkpoint_steps existed (their config lacks it, or
    holds the retired data.medium_checkpoint_step at its default 0) are this config's while it
    holds the field's default, and not another value's."""
    args = argparse.Namespace(envs="point_robot", datasets="medium", algos="dt",
                              modes="zero_shot", study=None, preset="smoke", seed=0, num_seeds=1)
    ((cell, cfg),) = plan(args, {})
    path = cell.path(str(tmp_path))
    os.makedirs(path)
    old = cfg.to_dict()
    del old["data"]["medium_checkpoint_steps"]
    for retired, finished in ((None, True), (0, True), (80, False)):
        if retired is not None:
            old["data"]["medium_checkpoint_step"] = retired
        with open(os.path.join(path, "results.json"), "w") as f:
            json.dump({"config": old}, f)
        assert is_finished(path, cfg) == finished, retired
    ((_, fixed),) = plan(args, {"data": {"medium_checkpoint_steps": [80]}})
    assert not is_finished(path, fixed)
