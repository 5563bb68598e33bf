"""The WARNING from the twin's own CUSUM (credibility.detector cusum): the streaming detector equals the
array functions, the twin's alarm is the CUSUM of its H-step residual, where h comes from, the policy
warns at once on it, and replay reports what the operator received."""

from __future__ import annotations

import copy
import json
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from mdk_mav import config
from mdk_mav.config import Config
from mdk_mav.credibility import detector as det
from mdk_mav.credibility.scales import DEFAULT_CUSUM_H, cusum_params, signature
from mdk_mav.errors import ConfigError
from mdk_mav.offline import runner
from mdk_mav.sinks import gcs
from mdk_mav.training import calibrate as calibration
from mdk_mav.twin import batch
from mdk_mav.twin.alerts import AlertPolicy

torch.set_num_threads(1)
TLOGS = Path(__file__).resolve().parents[1] / "tlogs"


@pytest.fixture(scope="module")
def bundled():
    model, _ = runner.load_model(None)
    return model


def test_streaming_cusum_by_hand_and_its_cap():
    # k 1, h 3: S 2, 4 -> on and capped at 3, stays 3 while z = 3, then 2, 1, 0 -> off; uncapped S would
    # have been 2, 4, 6, 8, 7, 6, ... (the alarm 6 samples longer)
    c = det.Cusum(1.0, 3.0)
    got = [(c.update(0.1 * i, v), c.s) for i, v in enumerate((3.0, 3.0, 3.0, 3.0, 0.0, 0.0, 0.0))]
    assert got == [(False, 2.0), (True, 3.0), (True, 3.0), (True, 3.0), (True, 2.0), (True, 1.0),
                   (False, 0.0)]
    # the finding: said at the rising edge, the run's mean z (3, 3) since it left 0 at t = 0
    f = c.finding()
    assert f["kind"] == "dynamics_changed" and f["text"] == "dynamics changed: H-step error 3.0x"
    assert f["started"] == 0.0 and f["numbers"]["samples"] == 2 and c.evidence == 0.0
    assert isinstance(c, det.Detector)
    assert c.update(1.0, None) is False and c.s == 0.0 and c.finding() is f  # the last finding is kept
    c.reset()
    assert c.finding() is None
    with pytest.raises(ValueError):
        det.Cusum(1.0, 0.0)


def test_alarm_episodes_is_the_streaming_cusum_and_starts_with_the_plain_one():
    rng = np.random.default_rng(3)
    z = rng.exponential(1.0, 400)
    z[[50, 51, 200]] = np.nan
    z[120:160] += 3.0  # an episode
    k, h = 1.2, 6.0
    S, on = det.alarm_episodes(z, k, h)
    c = det.Cusum(k, h)
    assert [c.update(i, None if math.isnan(v) else v) for i, v in enumerate(z)] == on.tolist() and on.any()
    plain = det.alarm(det.cusum(z, k), h)
    first = int(np.flatnonzero(on)[0])
    assert first == int(np.flatnonzero(plain)[0]) and on.sum() <= plain.sum()
    assert np.nanmax(S) <= h and np.isnan(S[50])


def test_cusum_params_where_h_comes_from(bundled):
    cfg = Config()
    # 2026-12-23: the bundled model carries a calibration (h 70.43 on its held-out flight): it is the source
    cal = bundled.meta["calibration"]["detector"]["cusum"]
    assert cusum_params(bundled, cfg.credibility)["h"] == pytest.approx(cal["h"]) and cal["h"] > 0
    assert cusum_params(bundled, cfg.credibility)["source"] == "calibration"
    m = copy.deepcopy(bundled)
    m.meta.pop("calibration")  # an uncalibrated model: the built-in h
    p = cusum_params(m, cfg.credibility)
    unit = m.meta["val_horizon_error_level"]["15"]["position"]["mean"]
    assert p == {"k": 2.0, "h": DEFAULT_CUSUM_H, "unit": pytest.approx(unit), "source": "default"}
    assert cusum_params(m, cfg.replace("credibility", cusum_h=40.0).credibility)["source"] == "config"
    m.meta["calibration"] = {"signature": signature(cfg.credibility), "scales": {},
                             "detector": {"cusum": {"k": 2.0, "h": 55.0}}}
    p = cusum_params(m, cfg.credibility)
    assert (p["h"], p["source"]) == (55.0, "calibration")
    assert cusum_params(m, cfg.replace("credibility", cusum_k=3.0).credibility)["source"] == "default"
    assert cusum_params(m, cfg.replace("credibility", window=40).credibility)["source"] == "default"
    assert cusum_params(m, cfg.replace("credibility", detector="window").credibility) is None
    assert cusum_params(m, cfg.replace("credibility", horizon=1).credibility) is None
    paper = config.load(None, preset="paper")
    assert paper.credibility.detector == "window" and cusum_params(m, paper.credibility) is None


def test_config_names_the_key():
    with pytest.raises(ConfigError, match="credibility.cusum_h"):
        config.from_dict({"credibility": {"cusum_h": -1.0}})
    with pytest.raises(ConfigError, match="credibility.cusum_h"):
        config.from_dict({"credibility": {"cusum_h": "auto"}})
    with pytest.raises(ConfigError, match="credibility.detector"):
        config.from_dict({"credibility": {"detector": "glr"}})


def test_the_twins_alarm_is_the_cusum_of_its_h_step_residual(bundled):
    """Replay's per-sample alarm == detector.alarm(detector.cusum(z_H)) on calibration's own residual."""
    cfg = runner.replay_config(config.load(None), no_evolve=True).replace("credibility", cusum_h=4.0)
    prep = runner.prepare(TLOGS / "sample_short.tlog", cfg, model=bundled)
    run = batch.run_twin(prep.model, prep.cfg, prep.series)
    fl = calibration.nominal_flight(prep.model, prep.cfg, prep.series, "s")
    S, on = det.alarm_episodes(fl.z_h, 2.0, 4.0, fl.new_segment)
    scored = np.isfinite(run.C)
    assert np.array_equal(np.isfinite(run.alarm), scored)
    assert np.array_equal(run.alarm[scored] == 1.0, on[scored]) and on.any() and not on.all()
    both = np.isfinite(S) & scored
    np.testing.assert_allclose(run.cusum[both], S[both], rtol=1e-9, atol=1e-12)
    assert run.detector["source"] == "config"


def test_policy_warns_at_once_on_the_alarm_and_waits_for_c():
    pol = AlertPolicy(Config())  # alert_after_s 2
    assert pol.update(0.0, 0.95, alarm=False) == []
    out = pol.update(0.1, 0.95, alarm=True)
    assert out == [(gcs.WARNING, "dynamics changed")]  # a caller without the CUSUM's finding; never C
    assert pol.update(0.2, 0.95, alarm=False) == []  # the all-clear waits alert_after_s
    assert pol.update(2.3, 0.95, alarm=False) == [(gcs.NOTICE, "residual back 0.95")]
    pol = AlertPolicy(Config())
    assert pol.update(0.0, 0.5) == [] and pol.update(1.9, 0.5) == []  # the window rule: C for 2 s
    assert pol.update(2.0, 0.5) == [(gcs.WARNING, "credibility low C=0.50")]
    pol = AlertPolicy(Config())
    assert pol.update(0.0, None, alarm=True) == []  # no C: no verdict either way


def test_replay_warns_within_a_second_of_an_abrupt_motor_loss(tmp_path, mdk_mav_exe):
    """The quick-start model, default config: what annotated.tlog carries, as summary.json counts it."""
    out = tmp_path / "o"
    r = subprocess.run([str(mdk_mav_exe), "replay", str(TLOGS / "fault_motor_abrupt.tlog"), "-o", str(out),
                        "--no-plot"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    a = s["alerts"]
    # 2026-12-23: the bundled model is calibrated now (h 70.43 from its held-out flight; default h 171.5)
    assert a["detector"]["source"] == "calibration" and "GCS alerts:" in r.stdout
    assert 0.0 <= a["first_warning_after_onset_s"] < 1.0
    assert not any(x["severity"] == "WARNING" and x["t_rel_s"] + s["evolution"]["events"][0]["t"]
                   - s["evolution"]["events"][0]["t_rel_s"] < s["fault_onset_t"] for x in a["statustexts"])
    rows = (out / "credibility.csv").read_text().splitlines()
    assert rows[0].split(",")[11:13] == ["alarm", "cusum"]


def test_an_evolution_cannot_raise_an_alarm_the_base_model_would_not(bundled):
    """After a (deliberately poor) model is swapped in, the CUSUM runs on min(current, base) H-step
    error: its statistic is the frozen twin's, sample for sample, while C follows the poor model."""
    from mdk_mav.twin.finetune import FinetuneResult
    from mdk_mav.twin.runtime import Twin

    cfg = runner.replay_config(config.load(None), no_evolve=True).replace(
        "credibility", cusum_h=30.0).replace("evolution", probation_s=0.0)
    prep = runner.prepare(TLOGS / "sample_short.tlog", cfg, model=bundled)
    t, X, _ = prep.series.concat()
    n = min(len(t), 900)
    poor = copy.deepcopy(bundled)
    with torch.no_grad():
        for p in poor.parameters():
            p.mul_(1.3)
    runs = {}
    for name in ("frozen", "swapped"):
        tw = Twin(copy.deepcopy(bundled), cfg)
        S, C = [], []
        for k in range(n):
            if name == "swapped" and k == 400:
                tw.swap.accept(FinetuneResult("accepted", poor, 0.0, 0.5, float(t[k]), 0, 0, 0, 0, 0))
            r = tw.step(t[k], X[k], new_segment=k == 0)
            S.append(np.nan if r.cusum is None else r.cusum)
            C.append(np.nan if r.C is None else r.C)
        runs[name] = (np.array(S), np.array(C))
    (s0, c0), (s1, c1) = runs["frozen"], runs["swapped"]
    assert np.isfinite(s0[400:]).sum() > 300
    np.testing.assert_allclose(s1, s0, rtol=1e-9, atol=1e-9, equal_nan=True)
    assert np.nanmax(np.abs(c1[420:] - c0[420:])) > 1e-3  # C is the poor model's
