"""Training curves from metrics rows: the phase's own steps, the running mean."""
import numpy as np

from policy.task.actions import GRASP, PUSH
from policy.evaluation.curves import curve_points, running_mean


def test_curve_points_count_the_phases_own_steps():
    rows = [{"row": "eval", "step": 0, "phase": PUSH},
            {"row": "episode", "step": 4, "phase": PUSH, "actions": 4, "grasped": 0},
            {"row": "episode", "step": 6, "phase": PUSH, "actions": 2, "grasped": 0},
            {"row": "episode", "step": 9, "phase": GRASP, "actions": 3, "grasped": 3},
            {"row": "episode", "step": 13, "phase": GRASP, "actions": 4, "grasped": 1}]
    x, y = curve_points(rows, PUSH)
    assert x.tolist() == [4, 6] and y.tolist() == [4, 2]             # pushes per episode
    x, y = curve_points(rows, GRASP)
    assert x.tolist() == [3, 7] and y.tolist() == [1.0, 0.25]        # from the grasp phase's start
    mx, my = running_mean(np.arange(5), np.array([1.0, 2, 3, 4, 5]), window=2)
    assert mx.tolist() == [1, 2, 3, 4] and my.tolist() == [1.5, 2.5, 3.5, 4.5]
    mx, my = running_mean(np.arange(2), np.array([1.0, 3]), window=10)  # fewer than the window
    assert mx.tolist() == [1] and my.tolist() == [2.0]
    assert [len(a) for a in curve_points([], PUSH)] == [0, 0]
