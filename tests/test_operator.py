"""mdk_mav.offline.operator: what the operator receives, fault times from sidecars, per-flight figures."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from mdk_mav import config
from mdk_mav.offline import operator as op
from mdk_mav.sim.faults import BatterySag, MotorFault
from mdk_mav.sinks.gcs import CRITICAL, NOTICE, WARNING

TLOGS = Path(__file__).resolve().parents[1] / "tlogs"


def _sidecar(name: str) -> dict:
    return json.loads((TLOGS / f"{name}.json").read_text())


def _trace(C, t0=100.0, dt=0.1, events=None) -> op.Trace:
    C = np.asarray(C, dtype=float)
    n = len(C)
    return op.Trace(t0 + dt * np.arange(n), C, list(events or [None] * n), np.r_[True, np.zeros(n - 1, bool)],
                    ~np.isfinite(C), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n, bool))


def test_fault_times_gradual_motor_follows_the_sim_ramp():
    side = _sidecar("fault_motor")
    f = side["fault"]
    ft = op.fault_times(side, 0.0)
    assert ft.is_fault and ft.kind == "motor-degradation"
    assert ft.onset == pytest.approx(f["onset_tlog"])
    assert ft.reach - ft.onset == pytest.approx(6.14544, abs=1e-4)  # 16.981 s * 0.1 / 0.2763
    assert ft.steady - ft.onset == pytest.approx(f["ramp_s"])
    # the simulator's own fault model: 10 % thrust lost exactly then (sim clock = offset from onset)
    mf = MotorFault(rotor=2, magnitude=f["magnitude"], onset=f["onset_s"], ramp_s=f["ramp_s"])
    assert mf.thrust_scale(f["onset_s"] + ft.reach - ft.onset)[2] == pytest.approx(0.9)


def test_fault_times_battery_abrupt_wind_nominal():
    side = _sidecar("fault_battery")
    ft = op.fault_times(side, 0.0)
    assert ft.reach - ft.onset == pytest.approx(19.9311, abs=1e-3)
    f = side["fault"]
    sag = BatterySag(f["magnitude"], f["onset_s"], f["ramp_s"])
    assert sag.fraction(f["onset_s"] + ft.reach - ft.onset) == pytest.approx(0.1)  # voltage x 0.9
    ab = op.fault_times(_sidecar("fault_motor_abrupt"), 0.0)
    assert ab.reach == ab.onset == ab.steady and ab.profile == "abrupt"
    wind = op.fault_times(_sidecar("fault_wind"), 0.0)
    assert not wind.is_fault and wind.reach is None
    assert wind.steady - wind.onset == pytest.approx(3.972126, abs=1e-5)
    assert op.fault_times(_sidecar("val_nominal"), 0.0) is None
    assert op.fault_times(None, 0.0) is None
    # a fault smaller than the set level never reaches it
    small = {"fault": {"kind": "battery-sag", "magnitude": 0.05, "ramp_s": 10.0, "onset_s": 5.0}}
    assert op.fault_times(small, 1000.0).reach is None
    assert op.fault_times(small, 1000.0).onset == pytest.approx(1005.0)


def test_operator_messages_follow_the_alert_policy_timing():
    cfg = config.load(None)  # threshold (gamma) 0.9, after 2 s, min interval 2 s
    # 1 s high, 3 s low, 3 s high at 10 Hz
    C = np.r_[np.full(10, 0.95), np.full(30, 0.5), np.full(30, 0.95)]
    msgs = op.operator_messages(_trace(C), cfg)
    assert [m[1] for m in msgs] == [WARNING, NOTICE]
    assert msgs[0][0] == pytest.approx(100.0 + 1.0 + cfg.gcs.alert_after_s, abs=1e-6)
    assert msgs[1][0] == pytest.approx(100.0 + 4.0 + cfg.gcs.alert_after_s, abs=1e-6)
    assert "credibility low" in msgs[0][2]
    # a dip shorter than alert_after_s is not spoken
    short = np.r_[np.full(10, 0.95), np.full(15, 0.5), np.full(30, 0.95)]
    assert op.operator_messages(_trace(short), cfg) == []


def test_operator_messages_critical_after_failed_evolutions():
    cfg = config.load(None)
    n = 80
    C = np.full(n, 0.5)
    events = [None] * n
    for k in (30, 40, 50):
        events[k] = "rolled_back"
    msgs = op.operator_messages(_trace(C, events=events), cfg)
    crit = [m for m in msgs if m[1] == CRITICAL]
    assert len(crit) == 1 and crit[0][0] == pytest.approx(105.0, abs=1e-6)


def test_another_detectors_alarm_drives_the_same_policy():
    cfg = config.load(None).replace("gcs", alert_after_s=0.0)
    C = np.full(40, 0.97)
    C[0] = np.nan
    on = np.zeros(40, bool)
    on[20:30] = True
    msgs = op.operator_messages(_trace(C), cfg, alarm=on)
    assert [m[1] for m in msgs] == [WARNING, NOTICE]
    assert msgs[0][0] == pytest.approx(102.0, abs=1e-6) and msgs[0][2].startswith("MDK: dynamics changed")
    assert msgs[1][0] == pytest.approx(103.0, abs=1e-6)


def test_flight_row_counts_false_warnings_latency_and_recovery():
    tr = _trace(np.full(100, 0.95))
    ft = op.FaultTimes("motor-degradation", "gradual", onset=105.0, reach=106.0, steady=107.0,
                       magnitude=0.3, is_fault=True)
    msgs = [(101.0, WARNING, "x"), (106.5, WARNING, "y"), (108.0, CRITICAL, "z")]
    r = op.flight_row(tr, msgs, ft, 0.9, 2.0)
    assert r["false_warnings"] == 1 and r["warnings_after_onset"] == 1
    assert r["nominal_h"] == pytest.approx(50 * 0.1 / 3600)
    assert r["false_per_h"] == pytest.approx(1 / r["nominal_h"])
    assert r["latency_onset_s"] == pytest.approx(1.5) and r["latency_reach_s"] == pytest.approx(0.5)
    assert r["missed"] is False and r["criticals"] == 1 and r["criticals_nominal"] == 0
    assert r["recover_s"] == pytest.approx(0.0)  # C is above gamma the whole time
    # excluded window: the early WARNING is not on nominal time
    r2 = op.flight_row(tr, msgs, ft, 0.9, 2.0, exclude=[(100.5, 101.5)])
    assert r2["false_warnings"] == 0
    # no WARNING after the onset: missed; C never back: recover inf
    low = _trace(np.r_[np.full(50, 0.95), np.full(50, 0.5)])
    r3 = op.flight_row(low, msgs[:1], ft, 0.9, 2.0)
    assert r3["missed"] is True and math.isinf(r3["recover_s"])
    # wind is not a fault: never "missed"
    wind = op.FaultTimes("wind", "gradual", 105.0, None, 107.0, 4.5, False)
    assert op.flight_row(low, [], wind, 0.9, 2.0)["missed"] is False


def test_run_trace_is_the_replay_twin():
    """run_trace keeps the same C as twin.batch.run_twin (the replay loop) and residuals where C is."""
    from mdk_mav.offline import runner
    from mdk_mav.twin import batch

    cfg = runner.replay_config(config.load(None), no_evolve=True)
    prep = runner.prepare(TLOGS / "sample_short.tlog", cfg)
    ref = batch.run_twin(prep.model, prep.cfg, prep.series)
    tr = op.run_trace(prep.model, prep.cfg, prep.series)
    np.testing.assert_array_equal(np.isfinite(tr.C), np.isfinite(ref.C))
    np.testing.assert_allclose(tr.C[np.isfinite(tr.C)], ref.C[np.isfinite(ref.C)])
    scored = np.isfinite(tr.C)
    assert np.isfinite(tr.z1[scored]).all() and not np.isfinite(tr.z[~scored]).any()
    # the per-sample one-step residual averages to the twin's window Error (last full window)
    k = int(np.flatnonzero(scored)[-1])
    w = int(prep.cfg.credibility.window)
    meter_err = ref.error[k]
    from mdk_mav.credibility.meter import CredibilityMeter

    m = CredibilityMeter.from_model(prep.model, prep.cfg.credibility)
    assert np.mean(tr.z1[k - w + 1 : k + 1]) * m.error_scale == pytest.approx(meter_err, rel=1e-6)
    assert np.nanmax(tr.zh[scored]) > 0


def test_bench_prints_the_table_and_skips_what_it_cannot_read(tmp_path, capsys):
    """bench/operator.py end to end on one short flight: a row per readable flight, one `skipped:` line
    for a log the runner cannot prepare (a DataFlash .BIN today) and for a missing one."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("operator_bench", TLOGS.parent / "bench" / "operator.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    d = tmp_path / "tlogs"
    d.mkdir()
    (d / "val_nominal.tlog").symlink_to(TLOGS / "sample_short.tlog")
    bad = tmp_path / "flight.BIN"
    bad.write_bytes(b"\xa3\x95\x80\x80" * 64)
    md = tmp_path / "table.md"
    assert bench.main(["--tlogs", str(d), "--real", str(bad), "--twins", "frozen", "--kh", "0.1", "--k1",
                       "--md", str(md)]) == 0
    text = md.read_text()
    assert "skipped: flight: cannot read" in text
    assert "skipped: fault_motor:" in text and "not found" in text
    assert "| val_nominal | nominal |" in text
    assert "skipped: fault_stuck:" in text  # every fault kind is simulated now: a missing file is said
    assert "CUSUM (H-step k 0.1 h" in text
