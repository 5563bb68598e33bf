"""state.checks: the plausibility check and the grid-rate rule that live and offline share."""

import numpy as np

from mdk_mav.state.checks import grid_rate, sample_problem


def test_sample_problem_hand_checked():
    ok = np.array([0.5, 0.5, 0.5, 0.5, 1.0, 2.0, -3.0, 0.1, -0.1, 40.0])  # yaw unwrapped: any sane size
    assert sample_problem(ok) is None
    for i, v, why in ((0, np.nan, "non-finite"), (4, np.inf, "non-finite"), (2, 1.7, "motor"),
                      (5, 2e5, "position"), (8, 3.3, "attitude"),
                      (7, 1e30, "attitude"), (9, 1e30, "attitude")):
        x = ok.copy()
        x[i] = v
        assert why in sample_problem(x), (i, v)
    hexa = np.r_[np.full(6, 0.4), ok[4:]]
    assert sample_problem(hexa, n_motors=6) is None
    assert "shape" in sample_problem(hexa)  # a 12-D sample is not a quad's


def test_grid_rate():
    assert grid_rate("auto", 20.0, 50.0) == (20.0, None)  # the model's grid when the log is fast enough
    assert grid_rate("auto", 50.2, 50.0) == (50.2, None)  # within 1 %: the model's grid
    rate, warn = grid_rate("auto", 50.0, 4.0)
    assert rate == 4.0 and "below the model" in warn
    assert grid_rate(10.0, 20.0, 50.0) == (10.0, None)  # an explicit state.rate_hz is kept
    assert grid_rate("auto", None, 50.0) == (50.0, None)
    assert grid_rate("auto", 30.0, None) == (30.0, None)  # live: streams not measured yet
    assert grid_rate("auto", None, None, fallback=50.0) == (50.0, None)
