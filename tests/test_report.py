"""sinks/report.py, sinks/plot.py and sinks/annotate.py on hand-built arrays and hand-built tlogs (real
pymavlink frames)."""

from __future__ import annotations

import csv
import json
import math
import struct
from collections import Counter
from pathlib import Path

import mavgen
import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from mdk_mav import STATE_FIELDS
from mdk_mav.config import Config
from mdk_mav.sinks import annotate, plot, report
from mdk_mav.sinks.gcs import TwinMessages
from mdk_mav.twin.alerts import replay_policy
from mdk_mav.twin.batch import TwinRun

# ---- RMSE and baselines ------------------------------------------------------------------------------


def test_rmse_per_channel_by_hand():
    Y = np.zeros((5, 10))
    Yh = np.zeros((5, 10))
    Yh[:4, 0] = [1, -1, 1, -1]  # RMSE 1
    Yh[:4, 4] = [3, 4, 0, 0]  # sqrt((9 + 16) / 4) = 2.5
    Yh[4] = np.nan  # no prediction: left out
    r = report.rmse_per_channel(Yh, Y)
    assert r[0] == pytest.approx(1.0)
    assert r[4] == pytest.approx(2.5)
    assert r[1] == 0.0
    # normalized: channel 4 with std 0.5 -> 5.0
    scale = np.ones(10)
    scale[4] = 0.5
    assert report.rmse_per_channel(Yh, Y, scale=scale)[4] == pytest.approx(5.0)
    # explicit mask: only the first two rows
    m = np.array([True, True, False, False, False])
    assert report.rmse_per_channel(Yh, Y, m)[4] == pytest.approx(math.sqrt(12.5))
    # overall of channels with RMSE 3 and 4: sqrt((9 + 16) / 2)
    assert report.rmse_overall(np.array([3.0, 4.0])) == pytest.approx(math.sqrt(12.5))


def test_yaw_residual_is_wrapped():
    Y = np.zeros((1, 10))
    Yh = np.zeros((1, 10))
    Y[0, 9], Yh[0, 9] = -3.1, 3.1
    assert report.rmse_per_channel(Yh, Y)[9] == pytest.approx(2 * math.pi - 6.2)


def test_persistence_and_constvel_by_hand():
    X = np.zeros((4, 10))
    X[:, 0] = [0.1, 0.2, 0.4, 0.5]  # motor: constvel persists it
    X[:, 4] = [0.0, 1.0, 3.0, 6.0]
    X[:, 9] = [3.0, -3.2, 2.9, 0.0]  # wrapped step: -3.2 - 3.0 = -6.2 -> +0.0832
    P = report.persistence_pred(X)
    assert np.isnan(P[0]).all()
    assert P[1:, 4].tolist() == [0.0, 1.0, 3.0]
    V = report.constvel_pred(X)
    assert np.isnan(V[:2]).all()
    assert V[2:, 4].tolist() == [2.0, 5.0]  # 1 + (1 - 0), 3 + (3 - 1)
    assert V[2:, 0].tolist() == [0.2, 0.4]
    assert V[2, 9] == pytest.approx(-3.2 + (2 * math.pi - 6.2))
    # per segment: no prediction across the boundary
    both = report.per_segment(report.persistence_pred, [X, X])
    assert np.isnan(both[4]).all() and both.shape == (8, 10)
    # the common mask is where every forecaster predicts
    assert report.common_mask(P, V).tolist() == [False, False, True, True]


def test_inverse_std_of_affine_normalize():
    mean, std = np.arange(10.0), np.linspace(0.5, 5.0, 10)
    inv = report.inverse_std(lambda X: (X - mean) / std)
    assert np.allclose(inv, 1 / std)


def test_rmse_block_keys_and_values():
    Y = np.zeros((3, 10))
    Yh = np.ones((3, 10)) * 2.0
    b = report.rmse_block(Yh, Y, np.ones(3, bool), inv_std=np.full(10, 0.5))
    assert b["physical"]["x"] == pytest.approx(2.0)
    assert b["normalized"]["yaw"] == pytest.approx(1.0)
    assert b["normalized_pose"] == pytest.approx(1.0)
    assert set(b["physical"]) == set(STATE_FIELDS)


def test_detection_latency_and_time_below():
    t = np.arange(10.0)
    C = np.array([1, 0.5, 1, 1, 1, 0.95, 0.8, 0.7, np.nan, 1])
    assert report.detection_latency(t, C, 0.9, onset=3.5) == pytest.approx(6 - 3.5)  # 0.5 at t=1 is before
    assert report.detection_latency(t, C, 0.5, onset=3.5) is None
    assert report.detection_latency(t, C, 0.9, onset=None) is None
    assert report.time_below(t, C, 0.9, dt=0.1) == pytest.approx(0.3)


# ---- files -------------------------------------------------------------------------------------------


def test_csv_columns_rows_and_missing_values(tmp_path):
    n = 4
    Y = np.arange(n * 10, dtype=float).reshape(n, 10)
    Yh = Y + 0.5
    Yh[0] = np.nan
    C = np.array([np.nan, 0.9, 0.8, 0.95])
    flags = {"horizon": False, "combined": False, "cusum": False}  # no H-step term, the window detector
    p = report.write_csv(tmp_path / "c.csv", TwinRun.of(np.arange(n) * 0.1, Y, flags, y_hat=Yh, C=C, error=C,
                                                        seq=C, triggered=[0, 1, 0, 0], evolved=[0, 0, 1, 0]))
    rows = list(csv.DictReader(open(p)))
    assert len(rows) == n
    assert list(rows[0]) == report.csv_columns()
    # + out_of_envelope, envelope_features, alarm, cusum; thrust_alarm, thrust, event_alarm, event,
    # finding_kind, finding (the detectors: empty where the twin did not run them)
    assert len(report.csv_columns()) == 13 + 6 + 20
    assert rows[1]["alarm"] == "" and rows[1]["cusum"] == ""
    assert rows[1]["thrust"] == "" and rows[1]["finding"] == "" and rows[1]["finding_kind"] == ""
    assert rows[0]["C"] == "" and rows[0]["m1_pred"] == ""
    assert float(rows[2]["yaw_true"]) == Y[2, 9] and float(rows[2]["yaw_pred"]) == Y[2, 9] + 0.5
    assert rows[1]["triggered"] == "1" and rows[2]["evolved"] == "1"
    assert rows[1]["Error_H"] == "" and rows[1]["ground"] == "0" and rows[1]["reverted"] == "0"
    run = TwinRun.of(np.arange(n) * 0.1, Y, y_hat=Yh, C=C, error=C, seq=C, error_h=C * 2,
                     reverted=[0, 0, 0, 1], ground=[1, 0, 0, 0], alarm=[np.nan, 0.0, 1.0, 0.0],
                     alarm_level=[np.nan, 0.25, 1.5, 0.0])
    p2 = report.write_csv(tmp_path / "d.csv", run)
    rows2 = list(csv.DictReader(open(p2)))
    assert [r["alarm"] for r in rows2] == ["", "0", "1", "0"] and float(rows2[2]["cusum"]) == 1.5
    assert rows2[0]["ground"] == "1" and rows2[3]["reverted"] == "1" and float(rows2[1]["Error_H"]) == 1.8


def test_summary_json_has_no_nan(tmp_path):
    p = report.write_summary(tmp_path / "s.json", {"a": float("nan"), "b": np.float32(1.5),
                                                   "c": [np.int64(2)], "d": np.array([1.0, np.inf]),
                                                   "e": Path("/x")})
    d = json.loads(p.read_text())
    assert d == {"a": None, "b": 1.5, "c": [2], "d": [1.0, None], "e": "/x"}


def test_plot_is_a_png(tmp_path):
    n = 300
    t = 1_700_000_000.0 + np.arange(n) * 0.02
    t[150:] += 3.0  # a gap
    Y = np.zeros((n, 10))
    Y[:, 4] = np.sin(np.arange(n) / 20)
    Yh = Y + 0.01
    Yh[:5] = np.nan
    C = np.clip(1 - np.arange(n) / n, 0, 1)
    p = plot.plot_report(tmp_path / "r.png", t, Y, Yh, C, 0.9, dt=0.02, Y_frozen=Y - 0.01,
                           accepted_t=[t[100]], rolled_back_t=[t[200]], fault_onset=float(t[90]), title="x")
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert p.stat().st_size > 20_000


def test_truth_limits():
    assert plot.truth_limits(np.array([0.0, 4.0, np.nan]), floor=0.5) == (-1.0, 5.0)
    assert plot.truth_limits(np.array([1.0, 1.0]), floor=0.5) == (0.5, 1.5)
    assert plot.truth_limits(np.array([np.nan]), floor=0.5) is None


def test_format_table_mentions_every_number():
    blk = {"physical": dict.fromkeys(STATE_FIELDS, 0.1), "normalized_pose": 0.25, "normalized_all": 0.3}
    s = {"rmse": {"with_evolution": blk, "without_evolution": blk, "persistence": blk, "constvel": blk},
         "evolution": {"gamma": 0.9, "triggers": 3, "accepted": 2, "rolled_back": 1,
                       "time_below_gamma_s": 4.5},
         "samples": 100, "duration_s": 2.0, "scored_samples": 90, "fault": {"onset": 1},
         "detection_latency_s": 0.4}
    out = report.format_table(s)
    for text in ("persistence", "constant velocity", "0.2500", "triggers 3", "accepted 2", "rolled back 1",
                 "4.5 s", "0.40 s"):
        assert text in out


# ---- annotate ----------------------------------------------------------------------------------------


def _v20_counts(data: bytes) -> Counter:
    """Independent decode: pymavlink's own parser over each record's frame bytes."""
    rx = mavlink2.MAVLink(None)
    rx.robust_parsing = True
    c: Counter = Counter()
    for m in rx.parse_buffer(data) or []:
        c[m.get_type()] += 1
    return c


def test_split_records_roundtrips_bytes_and_headers(tmp_path):
    recs = mavgen.flight_records(duration_s=2.0, rate_hz=20.0)
    recs.append((recs[-1][0] + 0.01, mavgen.attitude(1, sysid=3, mavlink1=True)))
    path = mavgen.write_tlog(tmp_path / "a.tlog", recs)
    data = path.read_bytes()
    frames = annotate.read_frames(path)
    assert len(frames) == len(recs) and all(f.kind == "orig" for f in frames)
    assert b"".join(struct.pack(">Q", f.t_us) + f.frame for f in frames) == data
    assert frames[-1].sysid == 3 and frames[-1].msgid == 30 and frames[-1].frame[0] == annotate.MAGIC_V1
    assert Counter(f.msgid for f in frames)[36] == 40
    assert annotate.vehicle_sysid(frames) == 1  # the GCS heartbeat (sysid 255) is not the vehicle
    assert not annotate.uses_mavlink1_only(frames)


def test_junk_passes_through_untouched(tmp_path):
    recs = mavgen.flight_records(duration_s=1.0, rate_hz=10.0)
    data = mavgen.tlog_bytes(recs)
    cut = len(mavgen.tlog_bytes(recs[:7]))
    bad = data[:cut] + b"\x00\x11garbage\xfe\x33" + data[cut:]
    frames = list(annotate.split_records(bad))
    assert [f.kind for f in frames].count("junk") == 1
    assert sum(f.kind == "orig" for f in frames) == len(recs)  # the frame before the junk is CRC-checked
    out = tmp_path / "o.tlog"
    annotate.write_tlog(out, annotate.annotated_stream(frames, []))
    assert out.read_bytes() == bad
    # a torn frame at the end is junk too
    torn = list(annotate.split_records(data[:-5]))
    assert torn[-1].kind == "junk" and sum(f.kind == "orig" for f in torn) == len(recs) - 1


def test_send_mask_and_boot_clock():
    t = np.arange(100) * 0.02  # 50 Hz grid
    m = annotate.send_mask(t, 5.0)
    assert np.flatnonzero(m).tolist() == list(range(0, 100, 10))
    t30 = np.arange(3000) / 30.303  # the grid step does not divide the period: the mean rate still holds
    assert np.count_nonzero(annotate.send_mask(t30, 5.0)) / (t30[-1] - t30[0]) == pytest.approx(5.0, rel=0.01)
    seg = np.zeros(100, bool)
    seg[55] = True
    assert annotate.send_mask(t, 5.0, seg)[55]
    clock = annotate.BootClock(np.array([10.0, 20.0]), np.array([5000.0, 100.0]))  # reboot at t=20
    assert clock(12.5) == 7500 and clock(21.0) == 1100 and clock(5.0) == 0


def test_twin_records_interleave_in_time_order(tmp_path):
    recs = sorted(mavgen.flight_records(duration_s=4.0, rate_hz=50.0), key=lambda r: r[0])
    frames = list(annotate.split_records(mavgen.tlog_bytes(recs)))
    sysid = annotate.vehicle_sysid(frames)
    clock = annotate.BootClock.from_frames(frames, sysid)
    t = np.array([r.t_us for r in frames if r.msgid == 30]) * 1e-6
    n = len(t)
    C = np.linspace(1.0, 0.2, n)
    C[:10] = np.nan
    ev = [None] * n
    ev[150] = "rolled_back"
    tm = TwinMessages(mavlink2.MAVLink(None), sysid, 191)
    said = replay_policy(t, C, Config().replace("gcs", alert_after_s=0.5), events=ev, start=True)
    alerts = [()] * n
    for tk, sev, text in said[1:]:
        k = int(np.flatnonzero(t == tk)[0])
        alerts[k] = alerts[k] + ((sev, text),)
    run = TwinRun.of(t, np.zeros((n, 10)), C=C, error=C, seq=C, lat_ms=np.full(n, 0.2), event=ev,
                     alerts=alerts)
    run.started = ((said[0][1], said[0][2]),)
    twin = annotate.twin_records(run, tm, 5.0, clock)
    kinds = Counter(r.msgid for r in twin)
    assert kinds[mavlink2.MAVLINK_MSG_ID_STATUSTEXT] >= 2  # start + warning
    stream = list(annotate.annotated_stream(frames, twin))
    ts = [r.t_us for r in stream]
    assert ts == sorted(ts)
    out = tmp_path / "o.tlog"
    counts = annotate.write_tlog(out, stream)
    assert counts["orig"] == len(frames) and counts["twin"] == len(twin)
    frames2 = annotate.read_frames(out)
    payload = b"".join(r.frame for r in frames2)
    got = _v20_counts(payload)
    want = _v20_counts(b"".join(r.frame for r in frames))
    assert all(got[k] == v for k, v in want.items() if k != "NAMED_VALUE_FLOAT")
    rx = mavlink2.MAVLink(None)
    cred = [m for m in rx.parse_buffer(payload)
            if m.get_type() == "NAMED_VALUE_FLOAT" and m.name == "MDK_CRED"]
    assert len(cred) == pytest.approx(4.0 * 5, abs=2)
    assert all(m.get_srcComponent() == 191 and m.get_srcSystem() == sysid for m in cred)
    # time_boot_ms follows the vehicle's clock (mavgen boots 100 s before the log starts)
    assert 100_000 <= cred[0].time_boot_ms < 100_500


def test_yaw_is_plotted_wrapped_with_no_stroke_across_the_panel():
    deg = np.array([170.0, 179.0, 181.0, 190.0, -2000.0, -2001.0])
    w = plot.wrap_deg(deg)
    assert np.all((w[np.isfinite(w)] >= -180) & (w[np.isfinite(w)] < 180))
    assert w[0] == 170 and w[1] == 179 and np.isnan(w[2])  # the wrap 179 -> -179: a break, not a line
    assert w[3] == pytest.approx(-170) and np.isnan(w[4]) and w[5] == pytest.approx(159)
    # the panel data: radians -> degrees for the angles, yaw wrapped, motors and positions untouched
    Y = np.zeros((3, 10))
    Y[:, 0] = 0.4
    Y[:, 4] = 7.0
    Y[:, 9] = np.radians([-2000.0, -2001.0, -2002.0])
    P, _, F = plot._panel_data(Y, Y, None)
    assert F is None and P[0, 0] == 0.4 and P[0, 4] == 7.0
    np.testing.assert_allclose(P[:, 9], [160.0, 159.0, 158.0])


def test_plot_with_motor_panels_and_a_note(tmp_path):
    n = 400
    t = 1_700_000_000.0 + np.arange(n) * 0.033
    Y = np.zeros((n, 10))
    Y[:, :4] = 0.5 + 0.05 * np.sin(np.arange(n)[:, None] / 15.0 + np.arange(4))
    Y[:, 9] = -np.arange(n) * 0.1  # ~ -2300 deg unwrapped by the end
    p = plot.plot_report(tmp_path / "r.png", t, Y, Y + 0.01, np.full(n, np.nan), 0.9, dt=0.033,
                           note="C was never computed: 400 of 400 samples gated as on the ground")
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 20_000


def test_format_table_says_why_c_is_missing():
    blk = {"physical": dict.fromkeys(STATE_FIELDS, 0.1), "normalized_pose": 0.25, "normalized_all": 0.3}
    s = {"rmse": {"with_evolution": blk}, "samples": 628, "duration_s": 20.7, "scored_samples": 628,
         "evolution": {"gamma": 0.9, "triggers": 0, "accepted": 0, "rolled_back": 0,
                       "time_below_gamma_s": 0.0},
         "credibility": {"undefined_reason": ("C was never computed: 628 of 628 samples gated as on "
                                              "the ground")},
         "input_twin_frames_dropped": 12}
    out = report.format_table(s)
    assert "credibility: C was never computed: 628 of 628 samples gated as on the ground" in out
    assert "12 twin frames of an earlier run dropped" in out
    s["credibility"]["undefined_reason"] = None
    s["input_twin_frames_dropped"] = 0
    assert "credibility:" not in report.format_table(s) and "dropped" not in report.format_table(s)
