"""The autopilot's own health records (issue 22 item 2): detectors with hand-checked sequences, the streaming
monitor on real pymavlink messages, tlog assembly (fast path = decoding path), and the shared real logs."""

from __future__ import annotations

from pathlib import Path

import mavgen
import pytest

from mdk_mav.config import Config
from mdk_mav.state.health import (
    CRITICAL,
    INFO,
    NOTICE,
    WARNING,
    Counter,
    EkfCheck,
    GpsCheck,
    HealthEvent,
    Level,
)
from mdk_mav.state.health_mavlink import HealthMonitor
from mdk_mav.state.logs import assemble_log, assemble_mavlink, tlog_channels

mav = mavgen.mav
SHARED = Path(__file__).resolve().parents[2] / "shared" / "logs"
needs_shared = pytest.mark.skipif(not SHARED.is_dir(), reason="needs ../shared")


def test_level_rises_once_per_threshold_and_rearms_with_hysteresis():
    lv = Level("vibration", "VIBE", [(30.0, WARNING, "vibration"), (60.0, CRITICAL, "vibration")], " m/s/s")
    out: list[HealthEvent] = []
    for t, v in enumerate([10, 31, 35, 29, 61, 70, 40, 23, 25, 31]):
        lv.update(float(t), float(v), out)
    # 31 -> WARNING; 29 is above 0.8 x 30 = 24: still armed; 61 -> CRITICAL; 40 < 48 re-arms the 60 level;
    # 23 < 24 -> back to normal; 31 -> WARNING again
    assert [(e.t, e.severity) for e in out] == [(1.0, WARNING), (4.0, CRITICAL), (7.0, INFO), (9.0, WARNING)]
    assert out[0].text == "vibration 31 m/s/s >= 30 m/s/s" and out[0].value == 31.0


def test_counter_reports_a_clipping_episode_once():
    c = Counter("clipping", "VIBE.Clip0", "accelerometer clipping")
    out: list[HealthEvent] = []
    for t, v in [(0.0, 0), (1.0, 0), (2.0, 3), (3.0, 5), (4.0, 5), (20.0, 6)]:
        c.update(t, float(v), out)
    assert [(e.t, e.value) for e in out] == [(2.0, 3.0), (20.0, 1.0)]  # 3.0 s: same episode (< 5 s)


def test_ekf_check_is_arducopters_rule():
    chk = EkfCheck("XKF4", 0.8)
    out: list[HealthEvent] = []
    # velocity alone high: a WARNING, no failsafe; then velocity and position high for 1 s: the rule
    for k in range(30):
        t = k * 0.1
        vel = 1.0 if k >= 5 else 0.1
        pos = 0.9 if k >= 10 else 0.1
        chk.update(t, vel, pos, 0.1, 0.1, out)
    kinds = [(round(e.t, 1), e.severity, e.source) for e in out]
    assert kinds[:2] == [(0.5, WARNING, "XKF4.vel"), (1.0, WARNING, "XKF4.pos")]
    assert kinds[2] == (2.0, CRITICAL, "XKF4") and "2 of compass/velocity/position" in out[2].text
    assert len(out) == 3


def test_gps_check_fix_lost_and_back_and_hdop():
    g = GpsCheck("GPS", hdop_good=1.4)
    out: list[HealthEvent] = []
    for t, (fix, hdop, sats) in enumerate([(1, 99, 0), (3, 1.0, 9), (3, 1.6, 9), (0, 99, 0), (3, 1.0, 5)]):
        g.update(float(t), fix, hdop, sats, out)
    assert [(e.t, e.severity, e.text) for e in out] == [
        (2.0, NOTICE, "GPS HDOP 1.6 >= 1.4"), (3.0, WARNING, "GPS fix lost (type 0)"),
        (4.0, INFO, "GPS 3D fix back (type 3)"), (4.0, INFO, "GPS HDOP back to 1"),
        (4.0, NOTICE, "GPS satellites 5 < 6")]


def _health_messages(t0: float) -> list[tuple[float, object]]:
    """Real messages of an ArduCopter in trouble, on top of a flight."""
    hb = mavgen.heartbeat
    return [
        (t0 + 1.0, hb(custom_mode=5, armed=True)),  # LOITER
        (t0 + 2.0, mavgen.statustext("EKF variance", severity=mav.MAV_SEVERITY_CRITICAL)),
        (t0 + 2.5, mav.MAVLink_sys_status_message(0x20 | 0x200000, 0x20 | 0x200000, 0x200000, 0, 11000, 0, 50,
                                                  0, 0, 0, 0, 0, 0)),  # GPS present, enabled, unhealthy
        (t0 + 3.0, mav.MAVLink_vibration_message(0, 35.0, 5.0, 5.0, 0, 0, 0)),
        (t0 + 3.5, mav.MAVLink_vibration_message(0, 65.0, 5.0, 5.0, 4, 0, 0)),
        (t0 + 4.0, mav.MAVLink_gps_raw_int_message(0, 3, 0, 0, 0, 90, 100, 0, 0, 10)),
        (t0 + 4.5, mav.MAVLink_gps_raw_int_message(0, 1, 0, 0, 0, 9999, 100, 0, 0, 3)),
        (t0 + 5.0, mav.MAVLink_battery_status_message(0, 0, 0, 0, [11100] + [65535] * 9, 1000, 500, 0, 18, 0,
                                                      mav.MAV_BATTERY_CHARGE_STATE_LOW)),
        (t0 + 6.0, hb(custom_mode=9, armed=True)),  # LAND
    ] + [(t0 + 7.0 + 0.1 * k, mav.MAVLink_ekf_status_report_message(0, 1.2, 0.9, 0.1, 0.1, 0.0))
         for k in range(12)]


def test_monitor_on_real_messages():
    m = HealthMonitor()
    for t, msg in sorted(_health_messages(100.0), key=lambda r: r[0]):
        m.push(t, msg)
    got = [(e.t, e.kind, e.severity, e.text) for e in m.events]
    assert (101.0, "mode", INFO, "mode LOITER") in got and (106.0, "mode", INFO, "mode LAND") in got
    assert (101.0, "event", INFO, "armed") in got
    assert (102.0, "message", CRITICAL, "EKF variance") in got
    assert (102.5, "gps", WARNING, "GPS unhealthy") in got
    assert (103.0, "vibration", WARNING, "vibration 35 m/s/s >= 30 m/s/s") in got
    assert (103.5, "vibration", CRITICAL, "vibration 65 m/s/s >= 60 m/s/s") in got
    assert (103.5, "clipping", WARNING, "accelerometer 0 clipping +4") in got
    assert (104.5, "gps", WARNING, "GPS fix lost (type 1)") in got
    assert (105.0, "battery", WARNING, "battery 0 LOW (18 % left)") in got
    rule = [e for e in m.events if e.kind == "ekf" and e.severity == CRITICAL]
    assert len(rule) == 1 and rule[0].t == pytest.approx(108.0)  # 1 s after both were over 0.8


def test_tlog_health_fast_equals_decoding_and_ignores_other_systems(tmp_path):
    recs = mavgen.flight_records(duration_s=20, rate_hz=20, seed=1)
    t0 = recs[0][0]
    recs += _health_messages(t0)
    recs += [(t0 + 3.3, mavgen.statustext("not the vehicle", sysid=9))]  # another system's text
    p = mavgen.write_tlog(tmp_path / "h.tlog", sorted(recs, key=lambda r: r[0]))
    cfg, _ = tlog_channels(p, Config().state)
    fast, slow = assemble_mavlink(p, cfg, fast=True), assemble_mavlink(p, cfg, fast=False)
    assert fast.health == slow.health and fast.health
    assert not any("not the vehicle" in e.text for e in fast.health)
    assert [e.t for e in fast.health] == sorted(e.t for e in fast.health)
    assert assemble_log(p, Config().state).health == fast.health


def test_cache_keeps_health(tmp_path):
    from mdk_mav.state.cache import SegmentCache, content_hash, entry_key

    recs = mavgen.flight_records(duration_s=12, rate_hz=20) + _health_messages(1_700_000_000.0)
    p = mavgen.write_tlog(tmp_path / "h.tlog", sorted(recs, key=lambda r: r[0]))
    s = assemble_log(p, Config().state)
    c = SegmentCache(tmp_path / "c")
    key = entry_key(content_hash(p), Config().state)
    c.put(key, s)
    assert c.load(key).health == s.health and s.health


@needs_shared
@pytest.mark.parametrize("name,glitch_at,crash_at", [("6-11-2014_GPS_issues1.BIN", 97.6, 131.9),
                                                      ("6-11-2014_GPS_issues2.BIN", 58.4, 125.5)])
def test_erle_gps_flights_show_their_gps_trouble_before_the_crash(name, glitch_at, crash_at):
    s = assemble_log(SHARED / "ardupilot_erle" / name, Config().state)
    glitch = next(e for e in s.health if e.text == "GPS glitch")
    assert glitch.t == pytest.approx(glitch_at, abs=0.2) and glitch.kind == "gps" and glitch.source == "ERR"
    assert any(e.kind == "gps" and e.text.startswith("GPS fix lost") and e.t < crash_at for e in s.health)
    fs = [e for e in s.health if e.text == "gps failsafe triggered" and e.t > glitch.t]
    assert fs and fs[0].t - glitch.t < 5.0
    crash = next(e for e in s.health if e.text == "crash detected")
    assert crash.t == pytest.approx(crash_at, abs=0.2) and crash.t - glitch.t > 30.0


@needs_shared
def test_erle_gps_issues2_meets_the_ekf_failsafe_rule():
    s = assemble_log(SHARED / "ardupilot_erle" / "6-11-2014_GPS_issues2.BIN", Config().state)
    rule = [e for e in s.health if e.kind == "ekf" and e.severity == CRITICAL]
    assert rule and rule[0].source == "EKF4"


@needs_shared
def test_sitl_motor_stop_gives_thrust_loss_and_healthy_cuav_flights_stay_quiet():
    s = assemble_log(SHARED / "ardupilot_sitl" / "hexa-x_m2.bin", Config().state)
    loss = next(e for e in s.health if e.text == "potential thrust loss")
    assert 79.0 < loss.t < 84.0  # the motor stops at ~79.2 s boot (18.1 s into the log)
    for name in ("hover_good_1.BIN", "hover_good_2.BIN", "line_good_1.BIN", "line_good_2.BIN"):
        s = assemble_log(SHARED / "ardupilot_cuav" / name, Config().state)
        assert s.health and all(e.severity >= NOTICE for e in s.health), name


@needs_shared
def test_ulog_health_from_messages_and_vehicle_status():
    s = assemble_log(SHARED / "px4" / "sitl_px4_events.ulg", Config().state)
    assert any(e.kind == "message" and e.severity == WARNING and "GPS fix too low" in e.text
               for e in s.health)
    assert any(e.kind == "mode" for e in s.health) and any(e.kind == "radio" for e in s.health)


def test_battery_status_without_charge_state_under_mavlink1_is_read_not_raised(tmp_path):
    """BATTERY_STATUS's charge_state is a MAVLink 2 extension: the MAVLink 1 dialect's message has no such
    attribute (it raised AttributeError at health_mavlink.py:111 on a real tlog); it now says nothing."""
    from pymavlink.dialects.v10 import ardupilotmega as v1

    msg = v1.MAVLink_battery_status_message(0, 0, 0, 32767, [12600] + [65535] * 9, 0, 0, 0, 100)
    assert not hasattr(msg, "charge_state")
    m = HealthMonitor()
    assert m.push(1.0, msg) == [] and m.events == []


REAL_TLOGS = Path(__file__).resolve().parents[2] / "shared" / "tlogs" / "real"


@pytest.mark.skipif(not (REAL_TLOGS / "arducopter_sitl_esc.tlog").exists(), reason="needs ../shared")
def test_the_real_esc_tlog_assembles_with_its_health_records():
    s = assemble_log(REAL_TLOGS / "arducopter_sitl_esc.tlog", Config().state)
    assert s.health and all(e.source for e in s.health)
    assert any(e.kind == "mode" for e in s.health)
