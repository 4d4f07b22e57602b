"""experiments.context_probe: the nearest-task-mean accuracy and the swapped latents by hand
(two tasks, two steps each, 2-d latents), and a cache without the run as one error line."""
import numpy as np
import pytest

from experiments.context_probe import (main, nearest_task_accuracy, next_task_latents,
                                       task_mean_latents)


def test_task_mean_latents_skip_the_padded_start():
    z = np.zeros((2, 1, 3, 2))
    z[0, 0] = [[9.0, 9.0], [1.0, 0.0], [3.0, 0.0]]    # step 0 (t < h = 1) left out
    z[1, 0] = [[9.0, 9.0], [0.0, 2.0], [0.0, 4.0]]
    assert task_mean_latents(z, h=1) == pytest.approx(np.array([[2.0, 0.0], [0.0, 3.0]]))


def test_nearest_task_accuracy_by_hand():
    means = np.array([[0.0, 0.0], [2.0, 0.0]])
    z = np.array([[[0.1, 0.0], [1.5, 0.0]],          # task 0: nearest 0, then 1 (0.25 < 2.25)
                  [[2.0, 0.0], [1.1, 0.0]]])         # task 1: nearest 1, 1 (0.81 < 1.21)
    assert nearest_task_accuracy(z, means) == pytest.approx(0.75)


def test_next_task_latents_give_every_step_the_next_tasks_mean():
    means = np.array([[1.0, 0.0], [0.0, 1.0], [5.0, 5.0]])
    out = next_task_latents(means, (3, 2, 4, 2))
    assert out.shape == (3, 2, 4, 2)
    assert (out[0] == [0.0, 1.0]).all() and (out[1] == [5.0, 5.0]).all()
    assert (out[2] == [1.0, 0.0]).all()


def test_a_cache_without_the_run_is_one_error_line(tmp_path, capsys):
    assert main(["--env", "point_robot", "--cache", str(tmp_path), "--preset", "smoke",
                 "--num-seeds", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "does not exist" in err[0]
