"""mdk_mav.credibility.detector: CUSUM, alarm hysteresis and thresholds on hand-checked numbers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mdk_mav.credibility import detector as det

nan = math.nan


def test_cusum_by_hand():
    # S = max(0, S + z - 0.25): 0.25, 0.5, 0.25, 1.0; NaN restarts; then 0.75
    S = det.cusum(np.array([0.5, 0.5, 0.0, 1.0, nan, 1.0]), 0.25)
    np.testing.assert_allclose(S[:4], [0.25, 0.5, 0.25, 1.0])
    assert math.isnan(S[4])
    assert S[5] == pytest.approx(0.75)


def test_cusum_never_negative_and_reset_mask():
    S = det.cusum(np.array([0.0, 0.0, 2.0, 2.0, 2.0]), 0.5, reset=np.array([0, 0, 0, 1, 0], dtype=bool))
    np.testing.assert_allclose(S, [0.0, 0.0, 1.5, 1.5, 3.0])  # the reset drops the 1.5 before adding


def test_step_alarms_after_h_over_jump_minus_k_samples():
    # a jump of d = 2 over k = 0.5 adds 1.5 per sample: h = 3 is reached at the 2nd sample of the step
    z = np.r_[np.zeros(10), np.full(10, 2.0)]
    on = det.alarm(det.cusum(z, 0.5), 3.0)
    assert np.flatnonzero(on)[0] == 11
    assert det.first_alarm(np.arange(20) * 0.1, on) == pytest.approx(1.1)
    assert det.first_alarm(np.arange(20) * 0.1, on, after=5.0) is None


def test_alarm_hysteresis_until_zero_and_nan_ends_episode():
    S = np.array([0.0, 1.0, 2.0, 1.0, 0.5, 0.0, 2.0, nan, 1.0])
    on = det.alarm(S, 2.0)
    assert on.tolist() == [False, False, True, True, True, False, True, False, False]
    # with a release level the episode ends earlier
    assert det.alarm(S, 2.0, release=0.6).tolist()[3:5] == [True, False]


def test_zero_alarm_threshold_is_the_nominal_peak_with_margin():
    stats = [np.array([1.0, 2.0, nan]), np.array([3.0]), np.array([nan])]
    h = det.zero_alarm_threshold(stats)
    assert h == pytest.approx(3.15)
    assert not any(det.alarm(s, h).any() for s in stats)
    assert det.zero_alarm_threshold([np.array([nan])]) == pytest.approx(1e-9)


def test_scaled_residual_is_max_of_the_scaled_terms():
    z = det.scaled_residual(np.array([0.1, 0.2]), 0.5, np.array([1.0, nan]), 2.0)
    np.testing.assert_allclose(z, [0.5, 0.4])  # max(0.2, 0.5); no H-step error: the one-step 0.4
    np.testing.assert_allclose(det.scaled_residual(np.array([0.1]), 0.5), [0.2])


def test_cusum_alarm_is_the_or_of_its_channels():
    a = np.array([0.0, 5.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # S: 0 4 3 2 1 0 0
    b = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 5.0])  # S: 0 ... 0 4
    on = det.cusum_alarm([(a, 1.0, 3.0), (b, 1.0, 3.0)])
    assert on.tolist() == [False, True, True, True, True, False, True]
    assert det.cusum_alarm([]).tolist() == []
