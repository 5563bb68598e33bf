"""The signed per-channel bias test: hand-checked alarm times, rate independence, gaps, the cap, the
calibration on healthy series; and on the shared CUAV logs the leave-one-out of bench/propeller.py."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from mdk_mav.credibility import bias
from mdk_mav.credibility.finding import MAX_TEXT_BYTES

SHARED = Path(__file__).parents[1].parent / "shared"
CUAV = SHARED / "logs" / "ardupilot_cuav"


def _cal(h=2.0, k=0.5, channels=("x",), mean=None, std=None):
    n = len(channels)
    return bias.BiasCalibration(tuple(channels), tuple(mean or [0.0] * n), tuple(std or [1.0] * n),
                                (h,) * n if np.isscalar(h) else tuple(h), k)


def _first_alarm(t, z, cal):
    det = bias.BiasDetector(cal)
    for ti, zi in zip(t, z, strict=True):
        if det.update(ti, None if zi is None else np.atleast_1d(zi)):
            return ti, det
    return None, det


def test_step_of_one_std_alarms_after_h_over_d_minus_k_seconds():
    # 10 Hz, z = 0 then 1 from t = 10 s; S gains (1 - 0.5) * 0.1 = 0.05 a sample from t = 10.0, so it
    # reaches h = 2 at the 40th sample: t = 13.9 (h / (d - k) = 4 s)
    t = np.round(np.arange(0, 30, 0.1), 10)
    z = np.where(t >= 10.0, 1.0, 0.0)
    ta, det = _first_alarm(t, z, _cal())
    assert ta == pytest.approx(13.9)
    f = det.finding()
    assert f["kind"] == "persistent_change" and f["started"] == pytest.approx(9.9)
    assert f["numbers"]["sign"] == 1 and f["numbers"]["mean_z"][0] == pytest.approx(1.0)
    assert f["text"] == "x bias +1" and len(f["text"].encode()) <= MAX_TEXT_BYTES


def test_negative_shift_and_units_in_the_text():
    t = np.round(np.arange(0, 30, 0.1), 10)
    r = np.where(t >= 5.0, -0.01, 0.0)  # roll residual -0.01 rad = -0.57 deg, std 0.005 rad: z = -2
    ta, det = _first_alarm(t, r, _cal(channels=("roll",), std=[0.005]))
    # S- gains (2 - 0.5) * 0.1 = 0.15 a sample: >= 2 at the 14th sample from t = 5.0 -> t = 6.3
    assert ta == pytest.approx(6.3)
    f = det.finding()
    assert f["numbers"]["sign"] == -1 and f["text"] == "roll bias -0.57 deg"


def test_the_threshold_means_the_same_at_10_and_50_hz():
    times = {}
    for hz in (10, 50):
        t = np.round(np.arange(0, 30, 1.0 / hz), 10)
        times[hz] = _first_alarm(t, np.where(t >= 10.0, 1.0, 0.0), _cal())[0]
    assert times[10] == pytest.approx(13.9) and times[50] == pytest.approx(13.98)


def test_below_k_is_never_found_and_a_gap_restarts():
    t = np.round(np.arange(0, 60, 0.1), 10)
    assert _first_alarm(t, np.full(len(t), 0.45), _cal())[0] is None
    # 3 s of z = 1 (S = 1.5), a not-scored sample, 3 s more: no alarm (each run stays below h = 2)
    z = [1.0] * 30 + [None] + [1.0] * 30
    assert _first_alarm(t[:61], z, _cal())[0] is None
    assert _first_alarm(t[:61], [1.0] * 61, _cal())[0] == pytest.approx(4.0)


def test_episode_ends_within_h_over_k_after_the_bias_goes():
    t = np.round(np.arange(0, 40, 0.1), 10)
    z = np.where((t >= 5.0) & (t < 20.0), 3.0, 0.0)
    ratio, on = bias.episodes(t, z, _cal())
    ratio, on = ratio[:, 0], on[:, 0]
    assert ratio.max() == pytest.approx(1.0)  # capped at h while on
    off = t[on].max()
    assert 20.0 < off <= 20.0 + 2.0 / 0.5 + 1e-9  # S = h = 2 works off at k = 0.5 per second: 4 s
    assert np.count_nonzero(np.diff(on.astype(int)) == 1) == 1


def test_choose_bias_on_healthy_series():
    rng = np.random.default_rng(3)
    series = []
    for _ in range(3):
        t = np.arange(0, 120, 0.1)
        R = np.column_stack([3.0 + 2.0 * rng.standard_normal(len(t)), 0.01 * rng.standard_normal(len(t))])
        R[:5] = np.nan  # not scored
        series.append((t, R))
    res = bias.choose_bias(series, ("a", "b"), k=0.5, margin=1.2)
    cal = res["calibration"]
    assert cal.mean == pytest.approx((3.0, 0.0), abs=0.1) and cal.std == pytest.approx((2.0, 0.01), rel=0.05)
    assert res["alarms"] == [0, 0, 0] and res["allowed_per_channel"] == 0  # 0.1 h x 1 per h -> 0
    # the grid count and the streaming detector agree: just below the chosen h (/ margin) it is quiet,
    # one grid step below that it alarms on at least one series
    h0 = np.asarray(cal.h) / 1.2
    lower = bias.BiasCalibration(cal.channels, cal.mean, cal.std, tuple(h0 / 2 ** (1 / 8)), cal.k)
    assert sum(np.any(bias.episodes(t, R, lower)[1]) for t, R in series) >= 1
    same = bias.BiasCalibration(cal.channels, cal.mean, cal.std, tuple(h0), cal.k)
    assert not any(np.any(bias.episodes(t, R, same)[1]) for t, R in series)
    # a 0.8-std shift of channel a in a new series is found
    t = np.arange(0, 60, 0.1)
    R = np.column_stack([3.0 + 1.6 + 2.0 * rng.standard_normal(len(t)), 0.01 * rng.standard_normal(len(t))])
    assert np.any(bias.episodes(t, R, cal)[1][:, 0])


def test_boxcar_averages_a_manoeuvre_out_and_keeps_a_bias():
    box = bias.Boxcar([1.0, 0.0])
    # channel 0: sum of z dt over the last 1 s / 1 s (the first sample has dt 0, the unfilled part counts
    # 0): +20 for 0.5 s then -20 then +20. At t = 0.4: 0.1..0.4 weigh 0.1 x 20 each = 8; at 0.9: 0.1..0.4
    # at +20, 0.5..0.9 at -20 = -2; at 1.4 the window (0.4, 1.4] is five -20 and five +20 = 0.
    # Channel 1 is the raw sample.
    z = [20.0] * 5 + [-20.0] * 5 + [20.0] * 5
    out = [box.update(round(i / 10, 10), np.array([v, v])) for i, v in enumerate(z)]
    assert out[4] == pytest.approx([8.0, 20.0]) and out[9] == pytest.approx([-2.0, -20.0])
    assert out[14][0] == pytest.approx(0.0, abs=1e-9)  # 0.5..0.9 at -20, 1.0..1.4 at +20
    # the detector fed the same: a zero-mean swing of 20 std at 1 Hz never alarms with a 1 s boxcar; a
    # steady 3 std from t = 5 fills the boxcar 0.3 a sample (0.3, 0.6, ... 3.0 at 5.9), S gains
    # (z - k) 0.1 = 0.01, 0.04, 0.07, 0.1 at 5.6..5.9 and 0.1 a sample after: h = 2 at t = 7.7
    t = np.round(np.arange(0, 20, 0.1), 10)
    swing = 20.0 * np.sign(np.sin(2 * np.pi * (t + 0.05)))
    cal = _cal(h=2.0, k=2.0)
    smooth = bias.BiasCalibration(cal.channels, cal.mean, cal.std, cal.h, cal.k, 1.0)
    assert _first_alarm(t, swing, cal)[0] is not None and _first_alarm(t, swing, smooth)[0] is None
    assert _first_alarm(t, np.where(t >= 5.0, 3.0, 0.0), smooth)[0] == pytest.approx(7.7)


def test_calibration_meta_round_trip_and_bad_input():
    cal = bias.BiasCalibration(("roll", "pitch"), (0.0, 1.0), (1.0, 2.0), (3.0, 4.0), (0.5, 2.0), (0.0, 1.0))
    assert bias.BiasCalibration.from_meta(cal.to_meta()).to_meta() == cal.to_meta()
    assert cal.to_meta()["smooth_s"] == [0.0, 1.0]
    assert bias.BiasCalibration.from_meta({**cal.to_meta(), "k": 0.7}).ks == (0.7, 0.7)
    with pytest.raises(ValueError):
        bias.BiasCalibration.from_meta({**cal.to_meta(), "std": [1.0, 0.0]})
    with pytest.raises(ValueError):
        bias.choose_bias([(np.arange(3.0), np.full((3, 1), np.nan))], ("x",))


@pytest.mark.skipif(not (CUAV / "hover_good_1.BIN").exists(), reason="no ../shared/logs/ardupilot_cuav")
def test_cuav_leave_one_out_quiet_on_healthy_and_motor_1_within_10_s():
    """bench/propeller.py with the product's defaults (thrust.DEFAULTS: residual + output channels), two of
    its four folds: the held-out healthy flight raises nothing; each 20 mm flight alarms within 10 s of
    take-off naming motor 1."""
    sys.path.insert(0, str(Path(__file__).parents[1] / "bench"))
    import propeller

    flights = {n: propeller.dc.load_flight(CUAV / f"{n}.BIN") for n in propeller.HEALTHY + propeller.DAMAGED}
    for held in ("hover_good_2", "line_good_1"):
        rows = propeller.fold(flights, held, "both", {})  # thrust.DEFAULTS
        assert all(r["ok"] for r in rows), rows
