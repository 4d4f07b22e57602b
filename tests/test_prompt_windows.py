"""experiments.prompt_windows: where the argmax windows fall, and the error's mass shares, by
hand on three trajectories of 6 windows (h = 2, start-up until step 4)."""
import numpy as np
import pytest

from experiments.prompt_windows import window_placement


def test_window_placement_by_hand():
    sums = np.array([[[9.0, 1.0, 1.0, 5.0, 1.0, 3.0],     # argmax 0; from h: 3
                      [1.0, 1.0, 2.0, 1.0, 4.0, 1.0]],    # argmax 4
                     [[1.0, 8.0, 6.0, 1.0, 1.0, 1.0],     # argmax 1; from h: 2
                      [0.0, 0.0, 0.0, 0.0, 0.0, 2.0]]])   # argmax 5
    out = window_placement(sums, h=2, early=4)
    assert out["demos"] == 4 and out["argmax_before_h"] == 2
    assert out["argmax_from_h_quartiles"] == pytest.approx(
        np.percentile([3, 4, 2, 5], [0, 25, 50, 75, 100]).round(1).tolist())
    # mass in windows 0-1: 10/20, 2/10, 9/18, 0/2 -> median 0.35
    assert out["mass_before_h_median"] == pytest.approx(0.35)
    # from h, mass in windows 2-3: 6/10, 3/8, 7/9, 0/2 -> median (0.375 + 0.6) / 2
    assert out["mass_from_h_before_4_median"] == pytest.approx(round((0.375 + 0.6) / 2, 4))
