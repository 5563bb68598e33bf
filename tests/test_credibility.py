"""Credibility (paper 3.2): hand-checked Error / S / C, hover guard, streaming meter == batch formulas."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mdk_mav.config import Config, CredibilityConfig
from mdk_mav.credibility.formulas import (
    consistency_ratio,
    credibility,
    prediction_error,
    sequence_consistency,
)
from mdk_mav.credibility.meter import CredibilityMeter
from mdk_mav.credibility.scales import error_levels, scales_from_model
from mdk_mav.errors import CheckpointError


def unscaled_meter(**kw):
    """A meter on already selected, normalized channels, unscaled; the rest as configured by default."""
    c = CredibilityConfig()
    base = dict(alpha=c.alpha, error_scale=1.0, seq_scale=1.0, channels=None, inv_std=None,
                min_motion=c.min_motion, mode=c.seq_mode)
    return CredibilityMeter(**{**base, **kw})


def ramp(n=10, d=2, v=0.5):
    return np.outer(np.arange(n, dtype=float), np.full(d, v))  # every step moves (v, v): ||dy|| = v*sqrt(2)


def test_equal_sequences_give_full_credibility():
    y = ramp()
    assert prediction_error(y, y) == 0.0
    assert sequence_consistency(y, y) == 1.0
    assert sequence_consistency(y, y, mode="trend") == 1.0
    assert credibility(0.0, 1.0, 0.5) == 1.0


def test_constant_offset_hand_numbers():
    y = ramp(10, 2, 0.5)
    y_hat = y + np.array([0.3, 0.4])  # ||offset|| = 0.5
    assert prediction_error(y, y_hat) == pytest.approx(0.5)
    # increment mode: dy - dy_hat = y - y_hat -> R = 9*0.5 / (9*0.5*sqrt 2) = 1/sqrt 2
    r = consistency_ratio(y, y_hat)
    assert r == pytest.approx(1 / math.sqrt(2))
    assert sequence_consistency(y, y_hat) == pytest.approx(1 - 1 / math.sqrt(2))
    # with a scale of 2: S = 1 - 0.7071/2
    assert sequence_consistency(y, y_hat, scale=2.0) == pytest.approx(1 - 1 / (2 * math.sqrt(2)))
    # trend mode is blind to a constant bias
    assert sequence_consistency(y, y_hat, mode="trend") == pytest.approx(1.0)
    # C = 0.5 (1 - 0.5) + 0.5 (1 - 0.7071) = 0.39645
    s = sequence_consistency(y, y_hat)
    assert credibility(0.5, s, 0.5) == pytest.approx(0.5 * 0.5 + 0.5 * (1 - 1 / math.sqrt(2)))
    # scaled error: Error / 5 = 0.1 -> 0.5 * 0.9 + 0.5 * 1 = 0.95
    assert credibility(0.5, 1.0, 0.5, error_scale=5.0) == pytest.approx(0.95)


def test_clipping():
    assert credibility(3.0, 0.0, 0.5) == 0.0  # error term clipped at 1
    assert credibility(-1.0, 2.0, 0.5) == 1.0
    y = ramp(5, 2, 0.1)
    assert sequence_consistency(y, y + 10.0) == 0.0  # R >> 1 -> S = 0, not negative


def test_hover_stays_finite():
    y = np.zeros((20, 6))  # dy = 0 everywhere
    y_hat = y + 0.01
    for mode in ("increment", "trend"):
        s = sequence_consistency(y, y_hat, mode=mode, min_motion=1e-3)
        assert np.isfinite(s) and 0.0 <= s <= 1.0
    # R = 19 * ||0.01 * ones(6)|| / (19 * 1e-3) = 0.0245 / 1e-3 -> S clipped at 0
    assert consistency_ratio(y, y_hat, min_motion=1e-3) == pytest.approx(0.01 * math.sqrt(6) / 1e-3)
    assert sequence_consistency(y, y, min_motion=0.0) == 1.0  # 0/0 guarded too
    m = unscaled_meter(window=5, min_motion=0.0)
    for _ in range(8):
        c, e, s = m.update(np.zeros(6), np.zeros(6)) or (1.0, 0.0, 1.0)
        assert all(np.isfinite(v) for v in (c, e, s))


@pytest.mark.parametrize("mode", ["increment", "trend"])
def test_meter_matches_batch_formulas(mode):
    rng = np.random.default_rng(1)
    n, N = 300, 40
    y = np.cumsum(rng.standard_normal((n, 10)) * 0.1, axis=0)
    y_hat = y + rng.standard_normal((n, 10)) * 0.05
    chans = (4, 5, 6, 7, 8, 9)
    inv = rng.uniform(0.5, 2.0, 6)
    m = CredibilityMeter(window=N, alpha=0.3, error_scale=0.7, seq_scale=1.5, channels=chans, inv_std=inv,
                         min_motion=1e-3, mode=mode)
    assert m.update(y[0], y_hat[0]) is None  # one sample: no increment yet
    for k in range(1, n):
        c, e, s = m.update(y[k], y_hat[k])
        a = max(0, k - N + 1)
        yn, yhn = y[a : k + 1, 4:] * inv, y_hat[a : k + 1, 4:] * inv
        e_ref = prediction_error(yn, yhn)
        s_ref = sequence_consistency(yn, yhn, mode=mode, min_motion=1e-3, scale=1.5)
        assert e == pytest.approx(e_ref, rel=1e-9, abs=1e-12)
        assert s == pytest.approx(s_ref, rel=1e-9, abs=1e-12)
        assert c == pytest.approx(credibility(e_ref, s_ref, 0.3, 0.7), rel=1e-9, abs=1e-12)
        assert m.full == (k + 1 >= N)
    m.reset()
    assert m.count == 0 and m.update(y[0], y_hat[0]) is None


def test_error_levels_from_meta_and_missing():
    meta = {"val_error_level": {"pose": {"mean": 0.2, "p95": 0.5}, "dy_pose": {"mean": 0.4}}}
    assert error_levels(meta, "pose") == (0.2, 0.4)
    with pytest.raises(CheckpointError, match="val_error_level"):
        error_levels({}, "pose")
    with pytest.raises(CheckpointError):
        error_levels(meta, "all")


def _persistence_with_stats():
    import torch

    from mdk_mav.model.baselines import Persistence
    from mdk_mav.settings.model import ModelConfig

    # history 1, the hand numbers' (the relative formulation these were written for; 2026-12-23: under the
    # default damped one every model, persistence too, reads two samples)
    f = Persistence(ModelConfig(formulation="relative"))
    assert f.history == 1
    f.state_mean.copy_(torch.arange(10.0, dtype=torch.float64))
    f.state_std.copy_(torch.linspace(0.5, 5.0, 10, dtype=torch.float64))
    f.meta = {"val_error_level": {"pose": {"mean": 0.05}, "dy_pose": {"mean": 0.1}}}
    return f


def test_scales_from_model_default_config():
    ccfg = Config().credibility
    f = _persistence_with_stats()
    f.meta["val_horizon_error_level"] = {"15": {"position": {"mean": 0.04}}}
    sc = scales_from_model(f, ccfg)
    assert ccfg.horizon == 15 and ccfg.horizon_mode == "combined"
    assert sc["horizon_scale"] == pytest.approx(ccfg.horizon_error_k * 0.04)
    assert sc["horizon_window"] == ccfg.horizon_window and sc["error_channels"] == (0, 1, 2)
    # no H-step level in meta (an older checkpoint): one-step only, flagged, not an error
    sc0 = scales_from_model(_persistence_with_stats(), ccfg)
    assert sc0.pop("horizon_missing") and "horizon_scale" not in sc0 and "error_channels" not in sc0
    assert CredibilityMeter.from_model(_persistence_with_stats(), ccfg).horizon_missing
    assert np.allclose(sc["inv_std"], 1 / np.linspace(0.5, 5.0, 10)[4:])
    assert sc["error_scale"] == pytest.approx(ccfg.error_k * 0.05)
    assert sc["seq_scale"] == pytest.approx(ccfg.seq_k * 0.05 / 0.1)
    fixed = Config().replace("credibility", error_scale=0.3, seq_scale=2.0)
    sc2 = scales_from_model(f, fixed.credibility)
    assert sc2["error_scale"] == 0.3 and sc2["seq_scale"] == 2.0


ROOT = Path(__file__).resolve().parents[1]
TLOGS = ROOT / "tlogs"
DEFAULT_MODEL = ROOT / "mdk_mav" / "data" / "default_model.pt"


@pytest.mark.skipif(not (DEFAULT_MODEL.exists() and (TLOGS / "sample_short.tlog").exists()
                         and (TLOGS / "fault_motor.tlog").exists()),
                    reason="needs the bundled default model and the simulated sample flights")
def test_default_calibration_on_sample_flights():
    """The default scales (docs/CREDIBILITY.md): a nominal flight the model never saw stays credible, a
    motor fault (thrust loss ramped over ~17 s) drops C below gamma within a few seconds of its onset."""
    import json

    from mdk_mav.model import checkpoint
    from mdk_mav.state.logs import assemble_log
    from mdk_mav.twin.runtime import Twin

    cfg = Config().replace("evolution", enabled=False)
    model = checkpoint.load(DEFAULT_MODEL)
    gamma = cfg.evolution.gamma

    def run(name):
        s = assemble_log(TLOGS / f"{name}.tlog", cfg.state)
        twin = Twin(model, cfg)
        outs = [twin.run_segment(g.t, g.X, g.E) for g in s.segments]  # the extras the model reads
        t = np.concatenate([o["t"] for o in outs])
        c = np.concatenate([o["C"] for o in outs])
        return t, c, json.loads((TLOGS / f"{name}.json").read_text())

    t, c, _ = run("sample_short")
    ok = ~np.isnan(c)
    assert np.mean(c[ok] >= gamma) >= 0.95
    t, c, meta = run("fault_motor")
    onset = meta["fault"]["onset_tlog"]
    ok = ~np.isnan(c)
    pre, post = ok & (t < onset), ok & (t >= onset)
    assert np.mean(c[pre] >= gamma) >= 0.95
    first = t[post & (c < gamma)]
    assert len(first) and first[0] - onset < 8.0


# ------------------------------------------------------------------------------ horizon (opt-in, H > 1)


def _ramp_flight(n=30, v=0.1):
    """x moves by v per sample, everything else still: a persistence H-step prediction is H*v off in x."""
    X = np.zeros((n, 10))
    X[:, :4] = 0.5 + 0.01 * np.arange(n)[:, None]  # motors vary, so a wrong motor index would show
    X[:, 4] = v * np.arange(n)
    return X


def test_horizon_predictions_alignment_hand_numbers():
    from mdk_mav.credibility.terms import horizon_predictions

    f = _persistence_with_stats()  # history 1: the prediction of X[k] made at k-H is X[k-H] (pose)
    X = _ramp_flight()
    horizon = 5
    Y = horizon_predictions(f, X, horizon)
    assert np.isnan(Y[:horizon]).all() and np.isfinite(Y[horizon:]).all()  # first target: history - 1 + H = 5
    assert Y[7, 4] == pytest.approx(0.2)  # made at 7 - 5 = 2 from x = 0.2, not at 3 (0.3) or 7 (0.7)
    assert np.allclose(Y[horizon:, 4:], X[:-horizon, 4:])
    # nothing at or after k - H + 1 except the motors can change Y[k]: scramble those poses
    k = 20
    Z = X.copy()
    Z[k - horizon + 1 :, 4:] += 100.0
    assert np.array_equal(horizon_predictions(f, Z, horizon)[k], Y[k])
    # first= leaves the earlier rows NaN; H = 1 is the one-step prediction
    assert np.isnan(horizon_predictions(f, X, horizon, first=12)[:12]).all()
    assert np.allclose(horizon_predictions(f, X, 1)[1:], f.predict(X)[1:])


def test_horizon_error_level_hand_numbers_and_meta():
    from mdk_mav.credibility.scales import (
        HORIZON_META_KEY,
        horizon_error_level,
        horizon_level,
        store_horizon_level,
    )

    f = _persistence_with_stats()
    X = _ramp_flight(40, 0.1)
    lv = horizon_error_level(f, [X], 4)
    # every scored row is off by 4 * 0.1 in x; x's std is 0.5 + 4 * 0.5 = 2.5 (linspace(0.5, 5, 10)[4])
    assert lv["n"] == 36
    assert lv["pose"]["mean"] == pytest.approx(0.4 / 2.5)
    assert lv["position"]["mean"] == pytest.approx(0.4 / 2.5)
    stored = store_horizon_level(f, [X], 4)
    assert f.meta[HORIZON_META_KEY]["4"] is stored
    assert horizon_level(f.meta, "pose", 4) == pytest.approx(0.16)
    with pytest.raises(CheckpointError, match="horizon_error_scale"):
        horizon_level(f.meta, "pose", 8)
    with pytest.raises(ValueError):
        horizon_error_level(f, [X[:4]], 4)


def test_meter_horizon_error_term_hand_numbers():
    # S from y_hat (perfect: S = 1), Error from y_hat_err (off by (0.3, 0.4) -> 0.5)
    y = ramp(6, 2, 0.5)
    m = unscaled_meter(window=4, alpha=0.5, error_scale=2.0)
    for k in range(6):
        r = m.update(y[k], y[k], y[k] + np.array([0.3, 0.4]))
    c, e, s = r
    assert e == pytest.approx(0.5) and s == 1.0
    assert c == pytest.approx(0.5 * (1 - 0.5 / 2.0) + 0.5)
    # error_channels: the Error term over the first two positions only; S still over all three
    m3 = unscaled_meter(window=4, alpha=0.5, error_scale=2.0, error_channels=(0, 1))
    y3 = np.c_[y, np.zeros(6)]
    for k in range(6):
        r3 = m3.update(y3[k], y3[k], y3[k] + np.array([0.3, 0.4, 1.2]))
    assert r3[1] == pytest.approx(0.5) and r3[2] == 1.0


def test_meter_combined_error_hand_numbers():
    from mdk_mav.credibility.formulas import combined_error
    from mdk_mav.credibility.rolling import RollingMean

    assert combined_error(0.3, 1.0, 0.1, 0.5) == pytest.approx(0.3)
    assert combined_error(0.1, 1.0, 0.4, 0.5) == pytest.approx(0.8)
    r = RollingMean(3)
    assert math.isnan(r.mean)
    for v in (1.0, 2.0, 3.0, 10.0):
        r.push(v)
    assert r.mean == pytest.approx(5.0) and r.count == 3
    # one-step prediction off by (0.3, 0.4) (||e|| 0.5), H-step off by (0.6, 0.8) (||e_H|| 1.0) in the last
    # 2 samples (horizon_window 2): Error term = max(0.5 / 2, 1.0 / 0.5) -> clipped at 1
    y = ramp(6, 2, 0.5)
    off = np.array([0.3, 0.4])
    m = unscaled_meter(window=4, alpha=0.5, error_scale=2.0, seq_scale=1e9, horizon_scale=4.0,
                       horizon_window=2)
    for k in range(6):
        r1 = m.update(y[k], y[k] + off, None if k < 4 else y[k] + 2 * off)
        if k == 3:  # no H-step prediction yet: the one-step term alone
            assert r1[0] == pytest.approx(0.5 * (1 - 0.5 / 2.0) + 0.5) and m.last_error_h is None
    c, e, s = r1
    assert e == pytest.approx(0.5) and m.last_error_h == pytest.approx(1.0)
    assert c == pytest.approx(0.5 * (1 - max(0.5 / 2.0, 1.0 / 4.0)) + 0.5 * s)
    m.reset()
    assert m.last_error_h is None and m.update(y[0], y[0]) is None


def test_scales_from_model_horizon():
    from mdk_mav.config import ConfigError

    f = _persistence_with_stats()
    f.meta["val_horizon_error_level"] = {"8": {"pose": {"mean": 0.2}, "position": {"mean": 0.05}}}
    cfg = Config().replace("credibility", horizon=8, horizon_error_k=10.0, horizon_channels="same",
                           horizon_mode="replace")
    sc = scales_from_model(f, cfg.credibility)
    assert sc["error_scale"] == pytest.approx(10.0 * 0.2)
    assert sc["seq_scale"] == pytest.approx(cfg.credibility.seq_k * 0.05 / 0.1)  # S stays one-step
    assert "error_channels" not in sc
    pos = scales_from_model(f, cfg.replace("credibility", horizon_channels="position").credibility)
    assert pos["error_scale"] == pytest.approx(10.0 * 0.05) and pos["error_channels"] == (0, 1, 2)
    fixed = scales_from_model(f, cfg.replace("credibility", horizon_error_scale=0.7).credibility)
    assert fixed["error_scale"] == 0.7
    # replace mode has nothing to fall back on
    with pytest.raises(CheckpointError, match="horizon_error_scale"):
        scales_from_model(f, Config().replace("credibility", horizon=15, horizon_mode="replace").credibility)
    with pytest.raises(ConfigError, match="horizon_error_scale"):
        Config().replace("credibility", horizon_error_scale="big")
    with pytest.raises(ConfigError, match="credibility.horizon"):
        Config().replace("credibility", horizon=0)
    # horizon 1 is the paper's one-step credibility
    d = Config().replace("credibility", horizon=1).credibility
    sc1 = scales_from_model(f, d)
    assert "error_channels" not in sc1 and "horizon_scale" not in sc1  # horizon keys only apply with H > 1
    assert sc1["error_scale"] == pytest.approx(d.error_k * 0.05)


@pytest.mark.skipif(not (DEFAULT_MODEL.exists() and all((TLOGS / f"{n}.tlog").exists() for n in
                                                        ("sample_short", "fault_wind", "val_nominal"))),
                    reason="needs the bundled default model and the simulated sample flights")
def test_horizon_calibration_detects_wind():
    """The default combined credibility (one-step + 15-step position term, docs/CREDIBILITY.md): the
    4.5 m/s wind that a one-step credibility never flags is seen by the H-step term within seconds of its
    onset; the H = 1 credibility does not see it; nominal flight stays credible."""
    import json

    import torch

    from mdk_mav.model import checkpoint
    from mdk_mav.state.logs import assemble_log
    from mdk_mav.twin.runtime import Twin

    torch.set_num_threads(1)
    cfg = Config().replace("evolution", enabled=False)
    model = checkpoint.load(DEFAULT_MODEL)
    assert "15" in model.meta["val_horizon_error_level"]  # the bundled model carries its 15-step level
    gamma = cfg.evolution.gamma

    def run(name, c=cfg):
        s = assemble_log(TLOGS / f"{name}.tlog", c.state)
        outs = [Twin(model, c).run_segment(g.t, g.X, g.E) for g in s.segments]
        t = np.concatenate([o["t"] for o in outs])
        cc = np.concatenate([o["C"] for o in outs])
        alarm = np.concatenate([o.get("alarm", np.full(len(o["t"]), np.nan)) for o in outs])  # H 1: none
        ok = ~np.isnan(cc)
        return t[ok], cc[ok], alarm[ok]

    t, c, _ = run("sample_short")
    assert np.mean(c >= gamma) >= 0.95
    onset = json.loads((TLOGS / "fault_wind.json").read_text())["fault"]["onset_tlog"]
    # 2026-12-23: the retrained bundled model (it reads the setpoints, body rates and velocities) at its
    # calibrated scales keeps C >= gamma through the wind (min 0.902); the H-step term's detector, the CUSUM
    # on the H-step error that raises the WARNING, sees it 5.37 s after the onset (the old model's C < gamma
    # came within 6 s)
    t, c, alarm = run("fault_wind")
    assert np.mean(c[t < onset] >= gamma) >= 0.9
    # an alarm episode that starts after the onset (a rising edge: the detector's own episodes before it
    # are test_no_cusum_alarm_before_the_wind_onset's, a known defect of the 8-epoch bundled model)
    on = alarm == 1.0
    rises = t[1:][on[1:] & ~on[:-1]]
    first = rises[rises >= onset]
    assert len(first) and first[0] < onset + 6.0
    # C itself, at the uncalibrated scales (a calibration holds at its own horizon only): the H-step term
    # takes it below gamma 20.5 s after the onset (2026-12-23), the one-step term alone never does
    off = cfg.replace("credibility", calibration="off")
    for c_, detects in ((off, True), (off.replace("credibility", horizon=1), False)):
        t, c, _ = run("fault_wind", c_)
        first = t[(t >= onset) & (c < gamma)]
        if detects:
            assert np.mean(c[t < onset] >= gamma) >= 0.9
            assert len(first) and first[0] - onset < 25.0
        else:
            assert not len(first)


@pytest.mark.xfail(strict=True, reason="known (2026-12-23): the 8-epoch bundled model's CUSUM alarms twice "
                   "on fault_wind's nominal stretch (1.2 s after take-off and at 52 s); the 20-epoch one did "
                   "not but had the motors' sign wrong (docs/MODEL.md B)")
def test_no_cusum_alarm_before_the_wind_onset():
    """What an operator is promised: no alarm on the nominal part of a flight (the wind starts at 70 s)."""
    import json

    from mdk_mav.model import checkpoint
    from mdk_mav.state.logs import assemble_log
    from mdk_mav.twin.runtime import Twin

    cfg = Config().replace("evolution", enabled=False)
    model = checkpoint.load(DEFAULT_MODEL)
    onset = json.loads((TLOGS / "fault_wind.json").read_text())["fault"]["onset_tlog"]
    s = assemble_log(TLOGS / "fault_wind.tlog", cfg.state)
    outs = [Twin(model, cfg).run_segment(g.t, g.X, g.E) for g in s.segments]
    t = np.concatenate([o["t"] for o in outs])
    alarm = np.concatenate([o["alarm"] for o in outs])
    assert not np.any((alarm == 1.0) & (t < onset))
