"""experiments/sac_schedule.py: its task choice, its input checks, and one small run."""
import dataclasses
import json

import numpy as np

import envs
from experiments import sac_schedule
from metadt_jax.configs import resolve


def test_default_task_is_the_fastest_training_task():
    split = envs.make("cheetah_vel").task_split()
    (task,) = sac_schedule.default_task_ids(split)
    velocity = np.asarray(split.tasks["velocity"])
    assert task in split.train_ids
    assert velocity[task] == velocity[split.train_ids].max()


def test_checks_after_parsing_print_one_error_line(capsys):
    assert sac_schedule.main(["--task-ids", "50"]) == 2
    assert sac_schedule.main(["--total-steps", "150000"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: --task-ids must be below 50 (the cheetah_vel task count); got 50",
                   "error: --total-steps must be a multiple of 100000 (10 checkpoints x 50 envs "
                   "x 200 steps); got 150000"]


def test_one_schedule_on_a_small_point_robot_config():
    env = envs.make("point_robot")
    split = env.task_split()
    cfg = dataclasses.replace(resolve("point_robot", "smoke").sac, total_steps=400,
                              save_every=40)
    tasks = {k: np.asarray(v)[[0, 1]] for k, v in split.tasks.items()}
    rows = sac_schedule.schedule_run(env, tasks, cfg, updates=2)
    head, policies = rows[0], rows[1:]
    assert head["updates_per_iteration"] == 2 and np.shape(head["scores_by_checkpoint"]) == (2, 10)
    assert [(r["policy"], r["task"]) for r in policies] == \
        [("stochastic", 0), ("stochastic", 1), ("deterministic", 0), ("deterministic", 1)]
    for r in policies:
        assert np.isfinite(r["return"]) and r["sum_sq_action"] >= 0
    json.dumps(rows)                                 # the CLI prints each row as a JSON line
