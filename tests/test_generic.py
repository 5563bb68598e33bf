"""The generic twin's model (model/generic.py): its maths on hand-checked numbers, the Forecaster API with and
without extras, any frame and rate, its registration, and a real log through the Twin."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mdk_mav import layout
from mdk_mav.config import ModelConfig
from mdk_mav.model import checkpoint
from mdk_mav.model.generic import LABEL, Generic, euler_rates, glide, loop_matrix, trim_offsets

SHARED = Path(__file__).resolve().parents[2] / "shared"
needs_shared = pytest.mark.skipif(not (SHARED / "logs").is_dir(), reason="needs ../shared")
CV = {"tau_pos": 1e9, "tau_att": 1e9, "w_vel": 0.0, "w_rate": 0.0, "yaw_des": 0.0, "trim_s": 0.0}


def test_glide_and_loop_by_hand():
    assert glide(0.1, 1e9) == pytest.approx(0.1)  # no decay: constant velocity
    assert glide(0.1, 0.1) == pytest.approx(0.1 * (1 - math.exp(-1)))  # 0.0632
    # critically damped (zeta 1, omega 2): e(t) = (1 + 2t) e^-2t for e(0) = 1, e'(0) = 0
    P = loop_matrix(0.5, 2.0, 1.0)
    assert P[0, 0] == pytest.approx(2 * math.exp(-1.0), rel=1e-12)  # (1 + 1) e^-1
    assert P[0, 1] == pytest.approx(0.5 * math.exp(-1.0), rel=1e-12)  # t e^-2t
    half = loop_matrix(0.02, 12.0, 0.8)
    assert np.allclose(half @ half, loop_matrix(0.04, 12.0, 0.8))  # a step of 2 dt = two steps of dt


def test_euler_rates_level_and_banked():
    pqr = np.array([[0.1, 0.2, 0.3]])
    assert np.allclose(euler_rates(np.zeros((1, 3)), pqr), pqr)  # level: Euler rates = body rates
    # rolled 90 deg: pitching the body (q) turns the heading
    out = euler_rates(np.array([[math.pi / 2, 0.0, 0.0]]), np.array([[0.0, 0.2, 0.0]]))
    assert np.allclose(out, [[0.0, 0.0, 0.2]], atol=1e-12)


def _line(n: int = 30, rate: float = 20.0, motors: int = 4) -> np.ndarray:
    t = np.arange(n) / rate
    X = np.zeros((n, motors + 6))
    X[:, :motors] = 0.5
    X[:, motors] = 3.0 * t  # x at 3 m/s
    X[:, motors + 5] = 0.2 * t + 3.0  # yaw turning at 0.2 rad/s across +-pi (unwrapped)
    return X


@pytest.mark.parametrize("motors", [4, 6, 8])
@pytest.mark.parametrize("rate", [10.0, 50.0])
def test_constant_velocity_is_exact_without_decay(motors, rate):
    X = _line(motors=motors, rate=rate)
    g = Generic(n_motors=motors, rate_hz=rate, params=CV)
    Y = g.predict(X)
    assert np.isnan(Y[:2]).all() and np.allclose(Y[2:], X[2:], atol=1e-6)
    R = g.rollout(X, [1, 5], 10)
    assert np.allclose(R[0], X[2:12], atol=1e-5) and np.allclose(R[1], X[6:16], atol=1e-5)
    assert np.allclose(g.predict_one(X[3:5]), X[5], atol=1e-6)


def test_decay_follows_dt_not_the_rate():
    """The same flight at 10 and 50 Hz: after 0.5 s both rollouts are at the same place."""
    p = {**CV, "tau_pos": 1.0}
    out = []
    for rate in (10.0, 50.0):
        X = _line(n=60, rate=rate)
        h = int(0.5 * rate)
        out.append(Generic(rate_hz=rate, params=p).rollout(X, [1], h)[0, -1, 4])
    # x(0.5 s) = x(dt) + v tau (1 - e^-0.5): equal up to the first step's difference estimate
    assert out[0] == pytest.approx(out[1], abs=1e-9 + 3.0 * (0.1 - 0.02))
    assert out[1] == pytest.approx(3.0 * 0.02 + 3.0 * (1 - math.exp(-0.5)), rel=1e-9)


def test_setpoint_pulls_the_attitude_and_rollout_reads_recorded_commands():
    rate, n = 20.0, 40
    X = np.zeros((n, 10))
    E = np.full((n, layout.N_EXTRA), np.nan)
    E[:, 0] = 0.2  # roll setpoint 0.2 rad, the vehicle still level
    g = Generic(rate_hz=rate, params={**CV, "omega": 8.0, "zeta": 0.9})
    y = g.predict(np.hstack([X, E]))  # rows: the state and its extras (model/forecaster.py)
    P = loop_matrix(1 / rate, 8.0, 0.9)
    assert y[5, 7] == pytest.approx(0.2 + P[0, 0] * (0.0 - 0.2))  # e' = 0: the loop's first column
    assert np.allclose(g.predict(X)[2:], 0.0)  # without extras: nothing moves
    R = g.rollout(np.hstack([X, E]), [1], 30)[0, :, 7]
    assert R[-1] == pytest.approx(0.2, abs=0.01) and np.all(np.diff(R[:5]) > 0)  # settles on the setpoint
    assert g.width == 10 + layout.N_EXTRA and g.check_states(X).shape == (n, g.width)


def test_trim_offsets_by_hand_and_a_trimmed_vehicle_is_not_pulled():
    att = np.array([[0.1, 0, 0], [0.3, 0, 0], [0.5, 0, 0]], dtype=float)
    des = np.array([[0.0, np.nan, 0], [0.0, np.nan, 0], [0.0, np.nan, 0]])
    off = trim_offsets(att, des, 2)  # means over the last two rows with a setpoint
    assert np.allclose(off[:, 0], [0.1, 0.2, 0.4]) and np.allclose(off[:, 1], 0.0)
    X = np.zeros((40, 10))
    X[:, 7] = 0.05  # holds 0.05 rad of roll against a 0 setpoint (a CG offset)
    E = np.full((40, layout.N_EXTRA), np.nan)
    E[:, 0] = 0.0
    R = np.hstack([X, E])
    pulled = Generic(rate_hz=20.0, params={**CV, "omega": 8.0}).predict(R)[20, 7]
    trimmed = Generic(rate_hz=20.0, params={**CV, "omega": 8.0, "trim_s": 1.0}).predict(R)[20, 7]
    assert pulled < 0.05 - 1e-3 and trimmed == pytest.approx(0.05)


def test_levels_from_the_log_itself():
    X = _line(n=200)
    X[:, 4] += 0.01 * np.random.default_rng(0).standard_normal(200)
    g = Generic(rate_hz=20.0, params=CV).levels_from([X], (15,))
    lv = g.meta["val_error_level"]
    assert lv["pose"]["mean"] > 0 and lv["n"] == 198
    assert g.meta["val_horizon_error_level"]["15"]["horizon"] == 15
    assert g.meta["val_horizon_error_level"]["15"]["position"]["mean"] > lv["pose"]["mean"]
    with pytest.raises(ValueError):
        g.levels_from([X[:2]])


def test_measured_rates_and_velocity_are_blended():
    X = _line()
    E = np.full((len(X), layout.N_EXTRA), np.nan)
    E[:, 9] = 5.0  # the EKF says 5 m/s, the differences 3 m/s
    g = Generic(rate_hz=20.0, params={**CV, "w_vel": 0.5})
    assert g.predict(np.hstack([X, E]))[10, 4] == pytest.approx(X[9, 4] + 4.0 / 20.0)
    with pytest.raises(ValueError, match="expected states of shape"):
        g.predict(np.hstack([X, E[:, :5]]))  # neither the state, nor the state + the 12 extras


def test_meta_scales_registration_and_checkpoint(tmp_path):
    g = checkpoint.build(ModelConfig(kind="generic"), 6)
    assert isinstance(g, Generic) and g.n_motors == 6 and g.kind == "generic"
    assert "generic" in checkpoint.kinds()
    g.at_rate(10.0, (15,))
    assert g.meta["label"] == LABEL and g.meta["rate_hz"] == 10.0 and g.dt == pytest.approx(0.1)
    z = g.normalize(np.ones((1, 12)))
    assert z[0, 0] == pytest.approx(1 / 0.05) and z[0, 6] == pytest.approx(1 / 4.0)
    if g.meta.get("val_error_level"):  # the levels of generic.LEVELS at this rate
        assert g.meta["val_error_level"]["pose"]["mean"] > 0
        assert g.meta["val_horizon_error_level"]["15"]["position"]["mean"] > 0
    path = checkpoint.save(g, tmp_path / "g.pt")
    back = checkpoint.load(path)
    assert isinstance(back, Generic) and back.params == g.params and back.n_motors == 6
    with pytest.raises(ValueError):
        g.at_rate(0.0)


@needs_shared
def test_a_real_10hz_log_through_the_twin():
    """The CUAV hover at 10 Hz, a rate no bundled model runs at: the generic twin scores it."""
    from mdk_mav.config import Config
    from mdk_mav.offline.runner import replay_config
    from mdk_mav.state.logs import assemble_log
    from mdk_mav.twin.batch import run_twin

    cfg = replay_config(Config(), no_evolve=True)
    s = assemble_log(SHARED / "logs" / "ardupilot_cuav" / "hover_good_1.BIN", cfg.state)
    g = Generic(rate_hz=s.rate_hz).at_rate(s.rate_hz, (cfg.credibility.horizon,))
    if not g.meta.get("val_error_level"):
        pytest.skip("generic.LEVELS not filled (bench/generic.py --levels)")
    run = run_twin(g, cfg, s)
    C = np.asarray(run.C, dtype=float)
    assert np.isfinite(C).sum() > 300


def test_a_window_of_history_rows_predicts_what_the_batch_predicts():
    """Live (predict_one on the last ``history`` rows, the trim window) == replay (predict over the block),
    with setpoints, rates and velocity in the rows; and the Twin stepping == run_segment."""
    from mdk_mav.config import Config
    from mdk_mav.offline.runner import replay_config
    from mdk_mav.twin.runtime import Twin

    rng = np.random.default_rng(3)
    n, rate = 120, 20.0
    X = _line(n=n, rate=rate)
    X[:, 6:9] += 0.02 * rng.standard_normal((n, 3)).cumsum(0)
    E = np.full((n, layout.N_EXTRA), np.nan)
    E[:, 0:3] = X[:, 6:9] + 0.03 * rng.standard_normal((n, 3))  # setpoints near the attitude
    E[:, 3:6] = 0.1 * rng.standard_normal((n, 3))
    E[:, 9:12] = [3.0, 0.0, 0.0]
    g = Generic(rate_hz=rate)
    assert g.history == round(g.params["trim_s"] * rate)  # 2 s of rows
    R = np.hstack([X, E])
    Y = g.predict(R)
    for k in range(g.history, n):
        assert np.allclose(g.predict_one(R[k - g.history : k]), Y[k], atol=1e-12)
    cfg = replay_config(Config(), no_evolve=True)
    t = np.arange(n) / rate
    batch = Twin(g, cfg).run_segment(t, X, E)
    tw = Twin(g, cfg)
    stepped = [tw.step(t[k], X[k], k == 0, E[k]) for k in range(n)]
    c = np.array([np.nan if r.C is None else r.C for r in stepped])
    assert np.isfinite(c).sum() > 20
    assert np.allclose(np.asarray(batch["C"], dtype=float), c, equal_nan=True, atol=1e-9)
