"""experiments.bench's data-stage breakdown on a tiny config (the figures themselves come from
the device machine; here: every part is timed and SAC's projection adds up)."""
import logging

import jax

from experiments.bench import bench_data, bench_pipeline, summary_line


def test_data_stage_parts_are_timed():
    rows = bench_data("point_robot", "smoke")
    assert [r["part"] for r in rows] == ["sac", "sac_env_steps", "scoring", "rollouts", "writes"]
    sac = rows[0]
    # Smoke SAC: save_every 40 env steps of one env per task, one update per env step.
    assert sac["updates_per_call"] == 40 and sac["tasks"] == 50
    # Warm-up (100 steps) takes three calls of 40 steps; the seven left cost about one timed
    # call each, so the projection exceeds the warm-up by seven times the timed call.
    timed_call_s = sac["ms_per_update"] * sac["updates_per_call"] / 1e3
    assert abs(sac["projected_s"] - sac["compile_and_warmup_s"] - 7 * timed_call_s) < 1e-6
    # The env steps of one SAC call alone: 40 lock-step iterations of the 50 tasks' envs.
    assert rows[1]["envs"] == 50 and rows[1]["ms_per_iteration"] > 0 and rows[1]["share_of_sac"] > 0
    assert all(r["seconds"] > 0 for r in rows[2:])
    assert rows[-1]["mb"] > 0
    lines = [summary_line(dict(r, device="cpu")) for r in rows]
    assert lines[0].startswith("| data | point_robot sac | ") and "projected" in lines[0]
    assert "ms per step of 50 envs" in lines[1] and lines[2].endswith(" s | cpu |")


def test_pipeline_bench_runs_both_modes_and_the_second_finds_its_evaluation_compiled():
    # The persistent XLA cache logs its hits at DEBUG. Every program is cached here: the smoke
    # programs may compile faster than the default 1 s threshold.
    messages = []
    handler = logging.Handler(logging.DEBUG)
    handler.emit = lambda record: messages.append(record.getMessage())
    logger = logging.getLogger("jax._src.compiler")
    level, min_compile_s = logger.level, jax.config.jax_persistent_cache_min_compile_time_secs
    cache_dir = jax.config.jax_compilation_cache_dir
    logger.addHandler(handler)
    logger.setLevel(logging.DEBUG)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    try:
        rows = bench_pipeline("point_robot", 1, preset="smoke")
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", min_compile_s)
    assert [r["mode"] for r in rows] == ["zero_shot", "few_shot", "total"]
    assert rows[2]["wall_s"] >= rows[0]["wall_s"] + rows[1]["wall_s"]
    # Its few-shot evaluation was compiled during the first run, into the persistent cache.
    assert any("cache hit for 'jit_few_shot'" in m for m in messages), \
        [m for m in messages if "few_shot" in m]
    line = summary_line(dict(rows[0], device="cpu"))
    assert line.startswith("| pipeline | point_robot zero_shot (1 seeds) | ") and "meta_dt" in line
    assert summary_line(dict(rows[2], device="cpu")).endswith(" s | cpu |")
    assert jax.config.jax_compilation_cache_dir == cache_dir   # the bench's cache is closed
