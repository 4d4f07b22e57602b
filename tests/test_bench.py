"""experiments.bench's data-stage breakdown on a tiny config (the figures themselves come from
the device machine; here: every part is timed and SAC's projection adds up)."""
from experiments.bench import bench_data


def test_data_stage_parts_are_timed():
    rows = bench_data("point_robot", "smoke")
    assert [r["part"] for r in rows] == ["sac", "scoring", "rollouts", "writes"]
    sac = rows[0]
    # Smoke SAC: save_every 40 env steps of one env per task, one update per env step.
    assert sac["updates_per_call"] == 40 and sac["tasks"] == 50
    # Warm-up (100 steps) takes three calls of 40 steps; the seven left cost about one timed
    # call each, so the projection exceeds the warm-up by seven times the timed call.
    timed_call_s = sac["ms_per_update"] * sac["updates_per_call"] / 1e3
    assert abs(sac["projected_s"] - sac["compile_and_warmup_s"] - 7 * timed_call_s) < 1e-6
    assert all(r["seconds"] > 0 for r in rows[1:])
    assert rows[-1]["mb"] > 0
