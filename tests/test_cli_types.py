"""The benchmark CLIs reject bad values before any work: argparse's one error line naming the
flag and what it accepts, exit code 2 (experiments/cli_types.py)."""
import argparse

import pytest

from experiments import bench, bench_envs, bench_metaworld, physics_effect, sac_schedule, sweep
from experiments.cli_types import choice_list, positive_int, positive_int_list


def test_value_types_by_hand():
    assert positive_int("3") == 3
    assert positive_int_list("1024,8192") == (1024, 8192)
    assert choice_list("train,eval", ("envs", "train", "eval"), "bench") == ("train", "eval")
    for bad in ("0", "-2", "x", "1.5"):
        with pytest.raises(argparse.ArgumentTypeError, match="integer >= 1"):
            positive_int(bad)
    with pytest.raises(argparse.ArgumentTypeError, match="comma-separated integers >= 1"):
        positive_int_list("1024,,8")
    with pytest.raises(argparse.ArgumentTypeError, match="unknown bench 'foo'; valid: envs"):
        choice_list("train,foo", ("envs", "train", "eval"), "bench")


@pytest.mark.parametrize("main, argv, match", [
    (bench.main, ["--what", "foo"], "argument --what: unknown bench 'foo'; valid: envs, data, train"),
    (bench.main, ["--seeds", "0"], "argument --seeds: must be an integer >= 1; got '0'"),
    (bench.main, ["--dtypes", "float16"], "unknown dtype 'float16'; valid: float32, bfloat16"),
    (bench.main, ["--pipeline", "nope"], "argument --pipeline: unknown env 'nope'; valid: "),
    (bench.main, ["--envs", "point_robot"], "unknown MJX env 'point_robot'; valid: cheetah_vel"),
    (bench_envs.main, ["--batches", "x"], "argument --batches: must be comma-separated"),
    (bench_envs.main, ["--physics", "slow"], "argument --physics: invalid choice: 'slow'"),
    (bench_metaworld.main, ["--batches", "0"], "argument --batches: must be comma-separated"),
    (bench_metaworld.main, ["--env", "ant_dir"], "argument --env: invalid choice: 'ant_dir'"),
    (physics_effect.main, ["--envs", "ant_dir,reach"], "unknown MJX env 'reach'"),
    (physics_effect.main, ["--episodes", "-1"], "argument --episodes: must be an integer >= 1"),
    (sac_schedule.main, ["--env", "cheetah_vel,ant_dir"], "unknown MJX env 'cheetah_vel,ant_dir'"),
    (sac_schedule.main, ["--updates", "25,0"], "argument --updates: must be comma-separated"),
    (sac_schedule.main, ["--task-ids", "3,x"], "argument --task-ids: must be comma-separated task"),
    (bench.main, ["--out", "/"], "argument --out: must be a file to append to; '/' is a folder"),
    (bench.main, ["--out", "/no/such/folder/b.jsonl"],
     "argument --out: must be a file in an existing writable folder; got '/no/such/folder/b"),
    (sweep.main, ["--out", "s", "--envs", "point_robot", "--checkpoint-every", "-1"],
     "argument --checkpoint-every: must be a number of seconds >= 0; got '-1'"),
    (sweep.main, ["--out", "s", "--envs", "point_robot", "--checkpoint-every", "nan"],
     "argument --checkpoint-every: must be a number of seconds >= 0; got 'nan'"),
])
def test_bad_value_one_error_line_exit_2(capsys, main, argv, match):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("python -m experiments.") and match in err[-1]
    assert "Traceback" not in "\n".join(err)
