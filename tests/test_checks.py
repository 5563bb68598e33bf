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
    """A model runs on its own grid or is refused (one line naming the fix); --force-rate only warns."""
    import pytest

    from mdk_mav.errors import ConfigError, InputError

    assert grid_rate("auto", 20.0, 50.0) == (20.0, None)  # the model's grid when the log is fast enough
    assert grid_rate("auto", 50.2, 50.0) == (50.2, None)  # within 1 %: the model's grid
    assert grid_rate("auto", 30.303, 30.0) == (30.303, None)  # a 30 Hz stream vs a 33 ms median
    with pytest.raises(InputError, match=r"^x.tlog: streams run at 29.9 Hz, below the model's 30.303 Hz "
                                         r"grid: train a model at this rate .* --force-rate runs it anyway$"):
        grid_rate("auto", 30.303, 29.9, where="x.tlog")  # 1.3 % slower: refused
    rate, warn = grid_rate("auto", 50.0, 4.0, force=True)
    assert rate == 4.0 and warn.startswith("RATE FORCED: the log: streams run at 4 Hz, below the model")
    with pytest.raises(ConfigError, match=r"^config: state.rate_hz is 10 Hz but the model's grid is 20 Hz"):
        grid_rate(10.0, 20.0, 50.0)
    assert grid_rate(20.1, 20.0, 50.0) == (20.0, None)  # within 1 %: the model's own grid
    rate, warn = grid_rate(10.0, 20.0, 50.0, force=True)
    assert rate == 10.0 and "RATE FORCED" in warn
    assert grid_rate(10.0, None, 50.0) == (10.0, None)  # a model without a stored rate: the user's
    assert grid_rate("auto", None, 50.0) == (50.0, None)
    assert grid_rate("auto", 30.0, None) == (30.0, None)  # live: streams not measured yet
    assert grid_rate("auto", None, None, fallback=50.0) == (50.0, None)
