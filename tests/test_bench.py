"""experiments.bench's data-stage breakdown on a tiny config (the figures themselves come from
the device machine; here: every part is timed and SAC's projection adds up)."""
from experiments.bench import bench_data, main, summary_line


def test_data_stage_parts_are_timed():
    # With an override as --set gives it (the same updates, unrolled by 2 in the loop).
    rows = bench_data("point_robot", "smoke", overrides={"sac": {"update_unroll": 2}})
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


def test_a_bad_set_is_one_error_line_before_any_bench(capsys):
    for argv, match in ((["--set", "sac.update_unroll=0"],
                         "sac.update_unroll must be an integer >= 1; got 0"),
                        (["--set", "sac.unroll=2"], "unknown sac field(s) ['unroll']"),
                        (["--set", "unroll"], "--set takes STAGE.FIELD=VALUE; got 'unroll'"),
                        (["--what", "train", "--set", "sac.update_unroll=2"],
                         "--set applies to the data and pipeline benches")):
        assert main(["--what", "data", "--envs", "cheetah_vel", *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: ") and match in err[0], err


def test_pipeline_rows_read_as_summary_lines():
    row = {"bench": "pipeline", "env": "cheetah_vel", "mode": "zero_shot", "seeds": 5,
           "wall_s": 612.4, "stage_seconds": {"datasets": 420.2, "meta_dt": 330.0},
           "device": "gpu"}
    assert summary_line(row) == ("| pipeline | cheetah_vel zero_shot (5 seeds) | 612 s "
                                 "(datasets 420 s, meta_dt 330 s) | gpu |")
    total = {"bench": "pipeline", "env": "cheetah_vel", "mode": "total", "seeds": 5,
             "wall_s": 650.0, "device": "gpu"}
    assert summary_line(total) == "| pipeline | cheetah_vel total (5 seeds) | 650 s | gpu |"


def test_kernel_summary_by_hand():
    """Two steps of a device with two streams: kernels overlap across streams, so busy time is
    the union of their intervals; host events and the device's derived lines are not kernels."""
    from experiments.kernel_profile import kernel_category, kernel_summary, summary_lines
    meta = [{"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/device:GPU:0"}},
            {"ph": "M", "name": "process_name", "pid": 2, "args": {"name": "/host:CPU"}},
            {"ph": "M", "name": "thread_name", "pid": 1, "tid": 0, "args": {"name": "Stream #13"}},
            {"ph": "M", "name": "thread_name", "pid": 1, "tid": 1, "args": {"name": "Stream #14"}},
            {"ph": "M", "name": "thread_name", "pid": 1, "tid": 9, "args": {"name": "XLA Ops"}}]
    k = lambda name, ts, dur, tid=0: {"ph": "X", "pid": 1, "tid": tid, "name": name, "ts": ts,
                                      "dur": dur}
    events = meta + [k("loop_add_fusion_2", 0, 10), k("loop_add_fusion_49", 5, 10, tid=1),
                     k("gemm_fusion_dot_7", 30, 20),
                     {"ph": "X", "pid": 2, "tid": 0, "name": "PjitFunction", "ts": 0, "dur": 99},
                     k("fusion.3", 0, 50, tid=9)]
    s = kernel_summary(events, steps=2)
    assert s["kernels_per_step"] == 1.5
    assert s["span_us_per_step"] == 25.0          # 0 .. 50
    assert s["busy_us_per_step"] == 17.5          # [0, 15) and [30, 50)
    assert s["mean_kernel_us"] == 40 / 3
    assert s["by_category"] == [{"name": "gemm_fusion_dot", "us_per_step": 10.0, "per_step": 0.5},
                                {"name": "loop_add_fusion", "us_per_step": 10.0, "per_step": 1.0}]
    assert s["top_kernels"][0]["name"] == "gemm_fusion_dot_7"
    assert kernel_category("nvjet_sm90_tst_128x160_64x5_1x2_h_bz_NNT") == \
        "nvjet_sm#_tst_#x#_#x#_#x#_h_bz_NNT"
    assert summary_lines("x", s)[0] == ("x: span 25.0 us/step, busy 17.5 us/step, 1.5 "
                                        "kernels/step, mean 13.33 us")
    assert kernel_summary(meta, 2)["kernels_per_step"] == 0


def test_a_traced_cpu_program_has_no_device_kernels(tmp_path):
    import jax
    import jax.numpy as jnp
    from experiments.kernel_profile import summary_lines, trace_kernels
    f = jax.jit(lambda x: jnp.tanh(x @ x).sum())
    x = jnp.ones((8, 8))
    f(x)
    out, s = trace_kernels(f, (x,), 1, str(tmp_path / "trace"))
    assert float(out) == float(f(x))
    assert s == {"kernels_per_step": 0, "note": "no device kernels in the trace (CPU backend)"}
    assert summary_lines("f", s) == ["f: no device kernels in the trace (CPU backend)"]
