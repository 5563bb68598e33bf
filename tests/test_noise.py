"""Sensor noise (credibility/noise.py): the estimator on hand-made signals, the streaming form against the
batch one, the deflation on hand numbers, the meter's one-step Error term with 4x noise, the envelope's flag
and the model's measured sensitivity on the bundled model."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from mdk_mav.config import Config, CredibilityConfig
from mdk_mav.credibility import envelope as ev
from mdk_mav.credibility import noise
from mdk_mav.credibility.meter import CredibilityMeter

RATE = 20.0


def _pose(n=4000, sigma=(0.01, 0.01, 0.02, 0.002, 0.002, 0.004), seed=0):
    """A smooth manoeuvre (a 5 m circle at 0.2 rad/s, rolling 10 deg) plus white noise of ``sigma``."""
    t = np.arange(n) / RATE
    Z = np.zeros((n, 6))
    Z[:, 0], Z[:, 1], Z[:, 2] = 5 * np.cos(0.2 * t), 5 * np.sin(0.2 * t), -10 + np.sin(0.1 * t)
    Z[:, 3] = math.radians(10) * np.sin(0.5 * t)
    Z[:, 4] = math.radians(5) * np.cos(0.3 * t)
    Z[:, 5] = np.arctan2(np.sin(0.2 * t), np.cos(0.2 * t))  # wraps through +-pi every 31 s
    rng = np.random.default_rng(seed)
    return Z + rng.normal(0.0, 1.0, Z.shape) * np.asarray(sigma), Z


def test_estimator_reads_the_noise_not_the_manoeuvre():
    sigma = np.array([0.01, 0.01, 0.02, 0.002, 0.002, 0.004])
    noisy, clean = _pose(sigma=sigma)
    var = noise.noise_var(noisy)
    assert var == pytest.approx(sigma ** 2, rel=0.15)  # yaw too: its wrap through +-pi is no jump
    # the smooth manoeuvre alone: nothing (its second differences are tiny and positively correlated)
    assert np.all(noise.noise_var(clean) < 1e-3 * sigma ** 2)


def test_meter_streaming_equals_the_batch_estimate_over_its_window():
    noisy, _ = _pose(n=600)
    win = 200
    m = noise.NoiseMeter(np.ones(6) * 1e-4, np.ones(6), win)
    assert m.level() is None
    for k, z in enumerate(noisy):
        m.update(z)
        if k == 2 + int(noise.MIN_FILL * win) - 1:  # products start at the 4th sample (k = 3)
            assert not m.known
        if k == 2 + int(noise.MIN_FILL * win):
            assert m.known
    # the last `win` products are those of the last win + 3 samples
    assert m.level() == pytest.approx(noise.noise_var(noisy[-(win + 3):]), rel=1e-9)
    m.reset()
    assert m.level() is None and m.ratio() is None


def test_deflation_and_ratio_by_hand():
    assert noise.deflation(1.0, 3.0) == pytest.approx(0.5)  # sqrt(1 / (1 + 3))
    assert noise.deflation(0.02, 0.0) == 1.0
    # ratio: sqrt(sum w var / sum w ref) = sqrt((1 * 4 + 2 * 9) / (1 * 1 + 2 * 1))
    assert noise.ratio(np.array([4.0, 9.0]), np.array([1.0, 1.0]), np.array([1.0, 2.0])) == \
        pytest.approx(math.sqrt(22 / 3))


def _meter(with_noise: bool, ref, e2):
    kw = {}
    if with_noise:
        kw = {"noise": noise.NoiseMeter(ref, np.ones(6), 200, kappa=2.0, e2=e2, index=tuple(range(4, 10)))}
    return CredibilityMeter(window=80, alpha=0.5, error_scale=1.0, seq_scale=1.0,
                            channels=tuple(range(4, 10)), inv_std=np.ones(6), min_motion=1e-3,
                            mode="increment", **kw)


def _run(meter, sigma_scale, seed=1):
    """A perfect dynamics model fed the noisy last sample: y_hat_k = y_{k-1} + the true increment, so the
    one-step error is the noise alone, n_k - n_{k-1}: 2 x the noise variance per channel."""
    base = np.array([0.01, 0.01, 0.02, 0.002, 0.002, 0.004])
    noisy, clean = _pose(n=1200, sigma=base * sigma_scale, seed=seed)
    X = np.zeros((len(noisy), 10))
    X[:, :4] = 0.5
    X[:, 4:] = noisy
    out = None
    for k in range(1, len(X)):
        y_hat = X[k - 1].copy()
        y_hat[4:] += clean[k] - clean[k - 1]
        out = meter.update(X[k], y_hat)
    return out[1], meter


def test_one_step_error_term_loses_the_excess_noise_only():
    base = np.array([0.01, 0.01, 0.02, 0.002, 0.002, 0.004])
    ref = base ** 2
    e2 = 2.0 * float(np.sum(ref))  # persistence at the training noise: 2 x sigma^2 per channel
    err_ref, _ = _run(_meter(False, ref, e2), 1.0)
    err_raw, _ = _run(_meter(False, ref, e2), 4.0)
    err_fix, m = _run(_meter(True, ref, e2), 4.0)
    assert err_raw / err_ref > 3.0  # 4x noise: the raw term grows about 4x
    assert err_fix / err_ref == pytest.approx(1.0, abs=0.25)  # deflated back to the training level
    assert m.noise_ratio == pytest.approx(4.0, rel=0.15)
    # at the training noise the deflation does (almost) nothing
    err_same, _ = _run(_meter(True, ref, e2), 1.0)
    assert err_same / err_ref == pytest.approx(1.0, abs=0.08)


def test_envelope_flags_noise_beyond_its_limit_as_a_flight_condition():
    t = np.arange(100) / 10.0
    X = np.zeros((100, 10))
    X[:, :4] = 0.5
    X[:, 4] = 2.0 * t
    X[:, 6] = -10.0
    env = ev.fit([type("S", (), {"t": t, "X": X})()], 10.0)
    env["features"]["noise"] = {"lo": 0.0, "hi": 1.9}
    check = ev.EnvelopeCheck(env)
    for k in range(5):
        found = check.update(t[k], X[k], noise_ratio=1.2)
    assert found == ()
    found = check.update(t[5], X[5], noise_ratio=4.04)
    assert ev.names(found) == "noise" and ev.verdict(found) == ev.CONDITIONS
    assert found[0].text() == "sensor noise 4.0 x training > 1.9"
    assert check.update(t[6], X[6], judge=False, noise_ratio=9.0) is None  # gated: not judged


def test_noise_floor_is_on_by_default_and_off_in_the_paper_preset():
    assert CredibilityConfig().noise_floor is True
    from mdk_mav import config

    assert config.from_dict({"preset": "paper"}).credibility.noise_floor is False
    assert config.from_dict({"credibility": {"noise_floor": False}}).credibility.noise_floor is False


def test_bundled_model_sensitivity_is_about_two():
    """KAPPA measured on the bundled model over a stretch of its validation flight: a one-step predictor
    carries the noise of its target and (persistence-like) of the last sample, so about 2 (2.2 on the
    20 Hz varied-set models, 2026-12-19)."""
    from pathlib import Path

    from mdk_mav.model import checkpoint
    from mdk_mav.state.logs import assemble_log
    from mdk_mav.training.data import airborne_parts

    root = Path(__file__).resolve().parents[1]
    model = checkpoint.load(checkpoint.default_model_path())
    cfg = Config()
    scfg = dataclasses.replace(cfg.state, rate_hz=float(model.meta["rate_hz"]))
    series = assemble_log(root / "tlogs" / "val_nominal.tlog", scfg)
    segs, _ = airborne_parts(series, cfg)
    X = segs[0].X[:1500]
    nz = ev.fit([X], float(model.meta["rate_hz"]))["noise"]
    kappa, e2 = noise.sensitivity(model, [X], nz["var"])
    assert 1.5 < kappa < 3.5 and e2 > 0
    assert noise.sensitivity(model, [X], nz["var"]) == (kappa, e2)  # seeded


def test_twin_on_a_noisier_flight_keeps_its_credibility_and_says_why():
    """The bundled model's twin on its validation flight with white noise 4x the simulator's sensor noise
    added to the pose: with the noise floor C stays mostly >= gamma and the envelope names the noise;
    without it (the paper's one-step Error) C drops."""
    from pathlib import Path

    from mdk_mav.model import checkpoint
    from mdk_mav.state.logs import assemble_log
    from mdk_mav.training.data import airborne_parts
    from mdk_mav.twin.batch import run_twin

    root = Path(__file__).resolve().parents[1]
    model = checkpoint.load(checkpoint.default_model_path())
    nz = model.meta["envelope"]["noise"]
    cfg = Config().replace("evolution", enabled=False)
    rate = float(model.meta["rate_hz"])
    series = assemble_log(root / "tlogs" / "val_nominal.tlog", dataclasses.replace(cfg.state, rate_hz=rate))
    seg = airborne_parts(series, cfg)[0][0]
    t, X, E = seg.t[:1800], seg.X[:1800].copy(), seg.E[:1800]  # E: the extras the bundled model reads
    rng = np.random.default_rng(3)
    X[:, 4:10] += rng.normal(0.0, 1.0, (len(X), 6)) * np.sqrt(15.0 * np.asarray(nz["var"]))  # 4x in std
    on = run_twin(model, cfg, [(t, X, E)])
    off = run_twin(model, cfg.replace("credibility", noise_floor=False), [(t, X, E)])
    ok = np.isfinite(on.C)
    frac_on, frac_off = float(np.mean(on.C[ok] >= 0.9)), float(np.mean(off.C[ok] >= 0.9))
    assert frac_off < 0.1 and frac_on > 0.75  # 0.0 and 0.93 (2026-12-23, the retrained model; 0.87 before)
    flagged = [e for e in on.envelope if e and "noise" in ev.names(e)]
    assert len(flagged) > 0.5 * ok.sum()
