"""Every log a user has (issue 22 item 5): ArduCopter 3.0/3.1 text logs, logs without an EKF position (z
from the barometer, x and y missing) that must be airborne-scorable, and 4.x logs without arming records."""

from __future__ import annotations

from pathlib import Path

import mavgen
import numpy as np
import onboardgen
import pytest

from mdk_mav.config import Config
from mdk_mav.sources.dataflash_compat import armed_from_motors
from mdk_mav.sources.detect import detect
from mdk_mav.state import segments as sg
from mdk_mav.state.inspect import inspect_log
from mdk_mav.state.logs import assemble_log

SHARED = Path(__file__).resolve().parents[2] / "shared" / "logs"
needs_shared = pytest.mark.skipif(not SHARED.is_dir(), reason="needs ../shared")


def _airborne_s(series) -> float:
    c = sg.count(sg.label_series(series.segments, sg.AirborneGate.from_config(Config().credibility)))
    return c[sg.AIRBORNE] / series.rate_hz


def test_31_text_log_is_detected_by_content_after_its_header(tmp_path):
    p = tmp_path / "flight.log"
    p.write_text(onboardgen.dataflash_text_31(20))
    assert detect(p).kind == "dataflash-text"
    q = tmp_path / "renamed.txt"  # by content, not by name
    q.write_text(onboardgen.dataflash_text_31(5))
    assert detect(q).kind == "dataflash-text"
    junk = tmp_path / "notes.log"  # plain text that is not a log: refused, one line
    junk.write_text("9\n\nsome notes\nFMT is a word here\n")
    with pytest.raises(Exception, match="not a recognised log"):
        detect(junk)


def test_31_text_log_assembles_with_gps_times_mot_motors_and_setpoints(tmp_path):
    p = tmp_path / "flight.log"
    p.write_text(onboardgen.dataflash_text_31(20))
    s = assemble_log(p, Config().state)
    # GPS at 5 Hz is the slowest stream: the 5 Hz grid; ATT at 10 Hz sampled at its points
    assert s.rate_hz == 5.0 and s.position_source == "global" and s.n_samples >= 95
    t, X, _ = s.concat()
    assert t[0] == pytest.approx(66.937, abs=0.25)  # boot seconds from GPS.T
    # ATT record k (10 Hz) is at 66.937 + k / 10: the grid point at t holds the record at or before it
    k = np.floor((t - 66.937) * 10 + 1e-6).astype(int)
    tr = onboardgen.truth(k / 10.0)
    assert np.allclose(X[:, 7], np.radians(np.round(tr["roll"], 2)), atol=1e-6)
    assert np.allclose(X[:, 0], (tr["pwm"][:, 0] - 1000) / 1000, atol=1e-6)  # MOT.Mot1
    assert s.motors_from.startswith("MOT record with 4 motor columns")
    E = s.concat_extras()
    assert s.extras == ("att_target", "velocity")
    assert np.allclose(E[:, 0], np.radians(np.round(tr["roll"], 2) + 1.0), atol=1e-6)  # ATT.RollIn
    assert any(e.text == "GPS glitch" for e in s.health) and any(e.text == "mode STABILIZE" for e in s.health)
    r = inspect_log(p, Config().state)
    assert r["armed_s"] > 19.0 and r["fields"]["roll"]["source"].endswith("time from GPS.T")


def test_31_text_log_without_gps_fix_takes_z_from_ctun_baralt(tmp_path):
    p = tmp_path / "nofix.log"
    p.write_text(onboardgen.dataflash_text_31(20, gps=False))
    s = assemble_log(p, Config().state)
    assert s.missing == ("x", "y") and s.position_source == "local"
    assert any("z from the barometer (CTUN.BarAlt)" in w for w in s.warnings)
    _, X, _ = s.concat()
    assert np.all(X[:, 4:6] == 0.0)
    assert X[:, 6].min() == pytest.approx(-2.0, abs=0.05) and X[0, 6] == pytest.approx(0.0, abs=0.05)


def test_gps_clock_spreads_untimed_records_between_gps_records():
    """Two GPS records 0.2 s apart with two ATT between them: ATT at T0 and T0 + 0.1 (pymavlink's rule)."""
    from mdk_mav.sources.dataflash_compat import gps_clock

    class Rec:  # the record-access interface of dataflash_records._Records, on a hand-made table
        counts = {"GPS": 3}

        def columns(self, name):
            return ["Status", "T"] if name == "GPS" else None

        def get(self, name, cols):
            return np.array([10.0, 13.0, 16.0]), np.array([[1000.0], [1200.0], [1400.0]])

    times = gps_clock(Rec())
    got = times("ATT", np.array([9.0, 11.0, 12.0, 14.0, 15.0, 17.0, 18.0]))
    assert got == pytest.approx([0.9, 1.0, 1.1, 1.2, 1.3, 1.4, 1.5])


def test_arming_from_motor_outputs_hand_checked():
    t = np.arange(6) * 0.1
    pwm = np.array([[1000, 1000], [1000, 1000], [1120, 1100], [1500, 1480], [1000, 1040], [1000, 1000]],
                   dtype=float)
    # MOT_SPIN_ARM 0.10 of 1000..2000: armed above 1050
    assert armed_from_motors(t, pwm, {}, 1000.0, 2000.0) == [(pytest.approx(0.2), True), (pytest.approx(0.4),
                                                                                          False)]


def test_tlog_without_a_gps_fix_marks_x_y_missing(tmp_path):
    recs = [(t, m) for t, m in mavgen.flight_records(duration_s=10, rate_hz=20, local=False)
            if m.get_type() != "GLOBAL_POSITION_INT"]
    recs += [(t0, mavgen.global_position_int(int((t0 - 1_700_000_000.0 + 100.0) * 1000), 0.0, 0.0, 0.0,
                                             relative_alt_m=2.0 + 0.1 * k))
             for k, t0 in enumerate(np.arange(1_700_000_000.0, 1_700_000_010.0, 0.1))]
    s = assemble_log(mavgen.write_tlog(tmp_path / "nofix.tlog", sorted(recs, key=lambda r: r[0])),
                     Config().state)
    assert s.position_source == "global" and s.missing == ("x", "y")


@needs_shared
@pytest.mark.parametrize("name", ["19-10-2014_ALT_HOLD_test1.BIN", "20-10-2014_land_mode_test1.BIN"])
def test_erle_flights_without_ekf_position_are_airborne_scorable(name):
    s = assemble_log(SHARED / "ardupilot_erle" / name, Config().state)
    assert s.missing == ("x", "y") and s.position_source == "local"
    assert _airborne_s(s) > 100.0  # they read 0 s airborne when z was EKF1's constant 0


@needs_shared
def test_erle_flights_with_ekf_position_unchanged():
    """z from the barometer only where the EKF has none: a flight with an EKF position keeps it."""
    s = assemble_log(SHARED / "ardupilot_erle" / "5-12-2014_218.BIN", Config().state)
    assert s.missing == () and not any("barometer" in w for w in s.warnings)


@needs_shared
def test_sitl_42_log_without_arming_records_is_armed_from_its_motors():
    r = inspect_log(SHARED / "ardupilot_sitl" / "hexa-x_m2.bin", Config().state)
    assert r["armed_s"] > 28.0  # airborne ~28 s; "armed 0.0 s" before
    assert any("armed from the motor outputs" in n for n in r["assembly"]["notes"])
    # 4.1: one ARM record, the disarm at the end (logging began at arming): armed from the log's start
    cuav = inspect_log(SHARED / "ardupilot_cuav" / "hover_good_1.BIN", Config().state)
    assert not any("armed from the motor outputs" in n for n in cuav["assembly"]["notes"])
    assert cuav["armed_s"] == pytest.approx(147.54 - 63.13, abs=0.2)
