"""Calibration of the credibility scales: the maths on hand numbers, C recomputed as the twin computes it,
`mdk-mav train` / `mdk-mav calibrate` end to end on small real files, same seed -> same scales, the
too-few-hours message, the paper preset untouched."""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from mdk_mav import config
from mdk_mav.config import Config
from mdk_mav.credibility.meter import CredibilityMeter
from mdk_mav.credibility.scales import scales_from_model, signature
from mdk_mav.model import checkpoint
from mdk_mav.offline import runner
from mdk_mav.training import calibrate as ca
from mdk_mav.training import calibrate as calibration
from mdk_mav.training import detectors as td
from mdk_mav.twin import batch

torch.set_num_threads(1)
TLOGS = Path(__file__).resolve().parents[1] / "tlogs"
SHORT = TLOGS / "sample_short.tlog"


def _flight(err, ratio=None, err_h=None, dt=0.1, name="f"):
    err = np.asarray(err, dtype=float)
    ratio = np.zeros(len(err)) if ratio is None else np.asarray(ratio, dtype=float)
    return ca.Flight(name, np.arange(len(err)) * dt, err, None if err_h is None else np.asarray(err_h), ratio)


def test_credibility_series_hand_numbers():
    f = _flight([0.1, 0.2, np.nan, 3.0], ratio=[0.5, 0.0, 0.0, 0.25], err_h=[np.nan, 0.6, 0.1, 0.0])
    # alpha 0.5, error_scale 1, seq_scale 1: C = 0.5 (1 - min(1, E)) + 0.5 (1 - R)
    c = ca.credibility_series(f, 0.5, 1.0, 1.0)
    assert c[0] == pytest.approx(0.5 * 0.9 + 0.5 * 0.5) and c[1] == pytest.approx(0.9)
    assert math.isnan(c[2]) and c[3] == pytest.approx(0.5 * 0.0 + 0.5 * 0.75)  # E clipped at 1
    # combined: the H-step term 0.6 / 2 = 0.3 beats 0.2 where it exists; NaN leaves the one-step term
    c = ca.credibility_series(f, 0.5, 1.0, 1.0, horizon_scale=2.0)
    assert c[0] == pytest.approx(0.7) and c[1] == pytest.approx(0.5 * 0.7 + 0.5)


def test_allowed_alarms_and_the_evidence_note():
    assert ca.allowed_alarms(1.0, 2.5) == 2 and ca.allowed_alarms(1.0, 0.9) == 0
    assert ca.allowed_alarms(2.0, 1.5) == 3
    assert ca.evidence_note(1.0, 5.0, 3) is None  # 3 / 5 h = 0.6 per h < 1: enough
    note = ca.evidence_note(1.0, 0.5, 3)
    assert "0.50 held-out airborne hours are too few" in note and "6.0 per hour at 95 %" in note
    assert "2.5 more hours" in note
    assert "one held-out flight" in ca.evidence_note(1.0, 5.0, 1)


def test_choose_scales_hand_numbers():
    """600 s at 10 Hz, the window error 0.09 with a 5 s bump to 0.5, S = 1 (R = 0), alpha 0.5, threshold
    0.9, 2 s: C = 0.5 (1 - err / f) + 0.5 < 0.9 <=> err / f > 0.2. The bump warns for f < 2.5, the
    nominal level for f < 0.45."""
    err = np.full(6000, 0.09)
    err[3000:3050] = 0.5
    fl = _flight(err)
    gcs = Config()
    base = {"error_scale": 1.0, "seq_scale": 1.0, "horizon_scale": None}
    # budget 1 / h on 1/6 h: none allowed -> the first grid step above 2.5 (2^(22/16)), x margin 1.2
    res = ca.choose_scales([fl], base, 0.5, gcs, budget_per_h=1.0, margin=1.2)
    assert res["allowed"] == 0 and res["factor_unmargined"] == pytest.approx(2 ** (22 / 16))
    assert res["factor"] == pytest.approx(1.2 * 2 ** (22 / 16))
    assert res["scales"]["error_scale"] == pytest.approx(res["factor"]) and res["alarms"] == {"f": 0}
    assert res["alarms_at_base"] == {"f": 1} and res["airborne_hours"] == pytest.approx(600 / 3600)
    assert any("too few" in n for n in res["notes"])
    # budget 6 / h: one alarm allowed -> the bump may warn, the nominal level may not (one WARNING, but
    # 10 minutes below the threshold: 11 alarms): 2^(-18/16) > 0.45
    t = fl.t
    assert ca.false_alarms(t, ca.credibility_series(fl, 0.5, 0.4, 1.0), gcs) == 11
    res = ca.choose_scales([fl], base, 0.5, gcs, budget_per_h=6.0, margin=1.0)
    assert res["allowed"] == 1 and res["factor"] == pytest.approx(2 ** (-18 / 16))
    assert res["alarms"] == {"f": 1}
    # deterministic: the same flights give the same numbers
    assert ca.choose_scales([fl], base, 0.5, gcs, 6.0, 1.0) == res


def test_choose_cusum_hand_numbers():
    """z = 1 (below k = 2: S stays 0) with 10 samples at 3: S climbs by 1 per sample to 10, one episode."""
    z = np.ones(300)
    z[100:110] = 3.0
    fl = ca.Flight("f", np.arange(300) * 0.1, np.zeros(300), None, np.zeros(300), z, np.zeros(300, bool))
    assert td.cusum_alarms(fl, 2.0, 10.0) == 1 and td.cusum_alarms(fl, 2.0, 10.01) == 0
    res = td.choose_cusum([fl], allowed=0, margin=1.0)
    assert res["h"] == pytest.approx(2 ** (27 / 8)) and res["alarms"] == {"f": 0} and res["k"] == 2.0
    assert td.choose_cusum([fl], allowed=1, margin=1.0)["h"] == pytest.approx(0.25)
    assert td.choose_cusum([_flight([0.1, 0.2])], 0, 1.2) is None  # no H-step residuals


def test_a_large_factor_is_said():
    """A window error of 1.0 needs f > 5 (C < 0.9 <=> err / f > 0.2): said, a poorly fitting twin."""
    base = {"error_scale": 1.0, "seq_scale": 1.0, "horizon_scale": None}
    res = ca.choose_scales([_flight(np.full(600, 1.0))], base, 0.5, Config(), 1.0, 1.0)
    assert res["factor"] > 5 and any("had to grow" in n for n in res["notes"])
    res = ca.choose_scales([_flight(np.full(600, 0.5))], base, 0.5, Config(), 1.0, 1.0)
    assert res["factor"] < 4 and not any("had to grow" in n for n in res["notes"])


def test_no_factor_meets_the_budget_is_said():
    fl = _flight(np.full(600, 1e6))
    res = ca.choose_scales([fl], {"error_scale": 1.0, "seq_scale": 1.0, "horizon_scale": None}, 0.5,
                           Config(), 1.0, 1.0)
    assert any("does not fit them" in n for n in res["notes"])


@pytest.fixture(scope="module")
def bundled():
    model, _ = runner.load_model(None)
    return model


def test_recomputed_c_is_the_twins(bundled):
    """The raw terms from the frozen twin give back its own C at its own scales."""
    cfg = runner.replay_config(config.load(None), no_evolve=True)
    prep = runner.prepare(SHORT, cfg, model=bundled)
    fl = calibration.nominal_flight(prep.model, prep.cfg, prep.series, "s")
    # the paper's C, which credibility_series recomputes: credibility.versus_prior's cap (a default since
    # 2026-12-23) bounds the twin's C by its error ratio to the kinematic prior, whatever the scales
    run = batch.run_twin(prep.model, prep.cfg.replace("credibility", versus_prior="off"), prep.series)
    capped = batch.run_twin(prep.model, prep.cfg, prep.series).C
    # the twin's own scales: the bundled model's calibrated ones since 2026-12-23 (base x its calibration
    # factor: 1.2 for the 20-epoch model, 1.1 for the 8-epoch one bundled that evening), not the base
    b = scales_from_model(prep.model, prep.cfg.credibility)
    assert CredibilityMeter.from_model(prep.model, prep.cfg.credibility).calibrated
    factor = float(bundled.meta["calibration"]["factor"])
    assert factor > 1.0 and b["error_scale"] == pytest.approx(
        factor * calibration.base_scales(bundled, cfg)["error_scale"])
    c = ca.credibility_series(fl, cfg.credibility.alpha, b["error_scale"], b["seq_scale"], b["horizon_scale"])
    assert np.array_equal(np.isfinite(c), np.isfinite(run.C)) and np.isfinite(c).sum() > 300
    assert np.nanmax(np.abs(c - run.C)) < 1e-9
    assert np.array_equal(np.isfinite(capped), np.isfinite(c)) and np.all(capped[np.isfinite(c)] <= c[
        np.isfinite(c)] + 1e-9) and np.any(capped < c - 1e-6)  # the cap only lowers C, and here it does


def test_meter_reads_the_calibration_and_the_paper_preset_does_not(bundled):
    import copy

    cfg = Config()
    # 2026-12-23: the bundled model is calibrated; its meter reads those scales
    cal = bundled.meta["calibration"]["scales"]
    assert scales_from_model(bundled, cfg.credibility)["error_scale"] == pytest.approx(cal["error_scale"])
    m = copy.deepcopy(bundled)
    m.meta.pop("calibration")  # the k x validation-level scales of an uncalibrated model
    base = scales_from_model(m, cfg.credibility)
    assert base["error_scale"] != pytest.approx(cal["error_scale"])
    m.meta["calibration"] = {"scales": {"error_scale": 7.0, "seq_scale": 8.0, "horizon_scale": 9.0},
                             "signature": signature(cfg.credibility)}
    sc = scales_from_model(m, cfg.credibility)
    assert (sc["error_scale"], sc["seq_scale"], sc["horizon_scale"]) == (7.0, 8.0, 9.0)
    assert CredibilityMeter.from_model(m, cfg.credibility).calibrated
    # a number in the config still wins; other credibility settings: the calibration does not apply
    assert scales_from_model(m, cfg.replace("credibility", error_scale=0.3).credibility)["error_scale"] == 0.3
    other = cfg.replace("credibility", window=40).credibility
    assert scales_from_model(m, other)["error_scale"] == pytest.approx(base["error_scale"])
    assert not CredibilityMeter.from_model(m, other).calibrated
    paper = config.load(None, preset="paper")
    assert paper.credibility.calibration == "off"
    ps = scales_from_model(m, paper.credibility)
    level = m.meta["val_error_level"]["pose"]["mean"]
    assert ps["error_scale"] == pytest.approx(paper.credibility.error_k * level)
    assert "horizon_scale" not in ps


def _cli(exe, *args):
    return subprocess.run([str(exe), *map(str, args)], capture_output=True, text=True, timeout=900)


@pytest.fixture(scope="module")
def dmdc_model(tmp_path_factory):
    """(model, its training flight): a DMDc twin (a ridge fit: no epochs) trained on tlogs/val_nominal.tlog,
    in process. Read only: a test that writes to it works on a copy. (2026-12-23, for the suite's time:
    `calibrate` on the bundled MDK spent ~40 s of the test in its H-step rollouts; what the command does
    with a model - scales, notes, CUSUM, the .bak, the refusals - is the same for any kind. A small 1-epoch
    MDK on a synthetic flight fitted sample_short.tlog too poorly: its CUSUM could not get to 0 alarms.)"""
    from mdk_mav import cli

    d = tmp_path_factory.mktemp("dmdc_model")
    flight = TLOGS / "val_nominal.tlog"
    model = d / "dmdc.pt"
    assert cli.main(["train", str(flight), "--model", "dmdc", "-o", str(model), "--no-progress",
                     "--threads", "1"]) == 0
    return model, flight


def test_calibrate_command_end_to_end(tmp_path, mdk_mav_exe, dmdc_model, capsys):
    from mdk_mav import cli

    src, trained_on = dmdc_model
    model = tmp_path / "m.pt"
    model.write_bytes(src.read_bytes())
    r = _cli(mdk_mav_exe, "calibrate", model, SHORT, "--json")  # the console script, as a user runs it
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["flights"] == ["sample_short.tlog"] and out["method"].startswith("calibrate")
    assert (tmp_path / "m.pt.bak").read_bytes() == src.read_bytes()  # in place: the old one kept
    cal = checkpoint.load(model).meta["calibration"]
    assert cal["scales"] == out["scales"] and cal["alarms"] == {"sample_short.tlog": 0}
    assert any("too few to show a false-alarm rate of 1 per hour" in n for n in cal["notes"])
    cu = cal["detector"]["cusum"]
    assert cu["k"] == 2.0 and cu["h"] > 0 and cu["alarms"] == {"sample_short.tlog": 0}

    # the refusals, in process (cli.main is what the console script runs): one line, exit 2, nothing written
    def refused(*argv):
        capsys.readouterr()
        rc = cli.main([*map(str, argv)])
        # the paper preset's info line about its research keys is a log line, not the error
        err = [x for x in capsys.readouterr().err.splitlines() if "config_research_keys" not in x]
        assert rc == 2 and len(err) == 1 and not (tmp_path / "x.pt").exists(), (rc, err)
        return err[0]

    # the model's own training flight
    assert "trained on this flight" in refused("calibrate", model, trained_on, "-o", tmp_path / "x.pt")
    assert "--budget" in refused("calibrate", model, SHORT, "--budget", "0", "-o", tmp_path / "x.pt")
    assert "credibility.calibration is off" in refused("--preset", "paper", "calibrate", model, SHORT, "-o",
                                                       tmp_path / "x.pt")


def test_train_calibrates_on_held_out_flights_same_seed_same_scales(tmp_path, capsys, monkeypatch,
                                                                     mdk_mav_exe):
    """Two flights: one trained on, one held out whole (train.val_split flights); the calibration is made
    on the held-out one only, and a second training with the same seed gives the same scales.
    What is checked is where the calibration comes from and that it is deterministic, not the model's size
    nor the flights' length, so (2026-12-23, for the suite's time): the first run in process, the second
    through the console script (determinism across processes, as before), a small MDK (latent / hidden
    16, as test_distributed's) and a 40 s synthetic second flight in place of the 4-minute
    val_nominal.tlog (the calibration replays the twin over the held-out flight: that replay, not the
    epoch, was most of the test's 67 s)."""
    import mavgen

    from mdk_mav import cli

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    small = tmp_path / "small.yaml"
    small.write_text("model:\n  latent: 16\n  hidden: 16\n")
    logs = [SHORT, mavgen.sample_flight(tmp_path / "other.tlog", duration_s=40, rate_hz=20, seed=5)]
    cals = []
    for name in ("a.pt", "b.pt"):
        argv = ["train", *map(str, logs), "-o", str(tmp_path / name), "--epochs", "1", "--seed", "4",
                "--no-progress", "--json", "-c", str(small)]
        if name == "a.pt":  # in process
            capsys.readouterr()
            rc = cli.main(argv)
            out = capsys.readouterr()
            assert rc == 0, out.err
            rep = json.loads(out.out)
        else:  # the console script, another process: same seed, same scales across processes too
            r = _cli(mdk_mav_exe, *argv)
            assert r.returncode == 0, r.stderr
            rep = json.loads(r.stdout)
        cals.append(checkpoint.load(tmp_path / name).meta["calibration"])
        assert rep["calibration"]["flights"] == rep["validation"]["flights"]
        assert rep["calibration"]["method"] == "held-out flights"
        trained = [d["file"] for d in checkpoint.load(tmp_path / name).meta["data"]["train"]]
        assert not set(trained) & set(cals[-1]["flights"])
    assert cals[0]["scales"] == cals[1]["scales"] and cals[0]["factor"] == cals[1]["factor"]
    assert cals[0]["signature"] == signature(Config().credibility)
