"""experiments.bench's data-stage breakdown on a tiny config (the figures themselves come from
the device machine; here: every part is timed and SAC's projection adds up)."""
from experiments.bench import bench_data, summary_line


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


def test_pipeline_rows_read_as_summary_lines():
    row = {"bench": "pipeline", "env": "cheetah_vel", "mode": "zero_shot", "seeds": 5,
           "wall_s": 612.4, "stage_seconds": {"datasets": 420.2, "meta_dt": 330.0},
           "device": "gpu"}
    assert summary_line(row) == ("| pipeline | cheetah_vel zero_shot (5 seeds) | 612 s "
                                 "(datasets 420 s, meta_dt 330 s) | gpu |")
    total = {"bench": "pipeline", "env": "cheetah_vel", "mode": "total", "seeds": 5,
             "wall_s": 650.0, "device": "gpu"}
    assert summary_line(total) == "| pipeline | cheetah_vel total (5 seeds) | 650 s | gpu |"
