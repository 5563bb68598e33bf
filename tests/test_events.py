"""The generic twin's "clear" rules: hand-built states, then the shared logs - every ArduPilot SITL motor
stop is found within 1 s with the right motor and nothing before it; the healthy real flights stay quiet."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mdk_mav import geometry
from mdk_mav.credibility.events import EventRules, MotorLimit, SetpointNotFollowed, Tumble
from mdk_mav.credibility.finding import MAX_TEXT_BYTES

SHARED = Path(__file__).parents[1].parent / "shared" / "logs"
SITL = sorted((SHARED / "ardupilot_sitl").glob("*.bin"))
QUAD_X = geometry.geometry(1, 1)


def _x(u, roll=0.0, pitch=0.0):
    return np.array([*u, 0.0, 0.0, -5.0, math.radians(roll), math.radians(pitch), 0.0])


def _fire_time(rule, rows, hz=10.0, **kw):
    for i, row in enumerate(rows):
        if rule.update(i / hz, row, **kw):
            return i / hz
    return None


def test_motor_stopped_in_flight_is_named_after_the_hold():
    rows = [_x([0.55, 0.5, 0.5, 0.5])] * 10 + [_x([0.6, 0.0, 0.6, 0.6])] * 10  # motor 2 at 1000 us from 1.0 s
    rule = MotorLimit(QUAD_X)
    assert _fire_time(rule, rows) == pytest.approx(1.2)  # held 0.2 s: samples 1.0, 1.1, 1.2
    f = rule.finding()
    assert f["kind"] == "motor_limit" and f["text"] == "motor 2 (rear-left) stopped"
    assert f["started"] == pytest.approx(1.0) and f["numbers"]["motor"] == 2


@pytest.mark.parametrize("hz", [10.0, 50.0])
def test_hold_is_in_seconds_at_10_and_50_hz(hz):
    n0 = int(hz)  # 1 s running, then motor 4 of a hexa at 1000 us
    geom = geometry.geometry(2, 1)
    rows = [_x([0.5] * 6)] * n0 + [_x([0.6, 0.6, 0.6, 0.0, 0.6, 0.6])] * n0
    rule = MotorLimit(geom)
    assert _fire_time(rule, rows, hz=hz) == pytest.approx(1.2, abs=0.5 / hz)
    assert rule.finding()["text"] == "motor 4 (rear-right) stopped"


def test_a_channel_that_never_ran_is_not_a_stopped_motor_and_idle_is_quiet():
    rows = [_x([0.6, 0.5, 0.0, 0.5])] * 30  # a VTOL's unused channel
    assert _fire_time(MotorLimit(QUAD_X), rows) is None
    rows = [_x([0.5] * 4)] * 10 + [_x([0.0] * 4)] * 10  # disarmed together: no motor is high
    assert _fire_time(MotorLimit(QUAD_X), rows) is None


def test_one_motor_saturated_while_the_others_are_not():
    rows = [_x([0.5] * 4)] * 5 + [_x([0.5, 0.5, 1.0, 0.55])] * 5
    rule = MotorLimit(QUAD_X)
    assert _fire_time(rule, rows) == pytest.approx(0.7)
    assert rule.finding()["text"] == "motor 3 (front-left) at max"
    assert _fire_time(MotorLimit(QUAD_X), [_x([1.0] * 4)] * 10) is None  # a full-power climb


def test_tumble_needs_running_motors():
    rows = [_x([0.5] * 4, roll=10)] * 3 + [_x([0.5] * 4, roll=70)] * 5
    rule = Tumble()
    assert _fire_time(rule, rows) == pytest.approx(0.5)
    assert rule.finding()["text"] == "tumble: roll +70 deg"
    assert _fire_time(Tumble(), [_x([0.05] * 4, roll=170)] * 10) is None  # lying on its back, idle


def test_setpoint_not_followed_after_a_second_and_only_with_a_setpoint():
    rows = [_x([0.5] * 4, roll=5)] * 25
    rule = SetpointNotFollowed()
    # error 35 deg > 30 from the first sample: fires once held 1.0 s
    assert _fire_time(rule, rows, roll_des=math.radians(40), pitch_des=0.0) == pytest.approx(1.0)
    assert rule.finding()["text"] == "setpoint not followed: roll 35 deg"
    assert _fire_time(SetpointNotFollowed(), rows, roll_des=math.radians(30), pitch_des=0.0) is None
    assert _fire_time(SetpointNotFollowed(), rows, roll_des=float("nan"), pitch_des=None) is None


def test_gap_restarts_a_hold_and_texts_fit_a_statustext():
    rule = MotorLimit(QUAD_X)
    rule.update(0.0, _x([0.6, 0.5, 0.5, 0.5]))
    rule.update(0.1, _x([0.6, 0.0, 0.6, 0.6]))
    assert not rule.update(2.5, _x([0.6, 0.0, 0.6, 0.6]))  # 2.4 s later: the hold starts again
    assert rule.update(2.7, _x([0.6, 0.0, 0.6, 0.6]))
    octa = geometry.geometry(3, 1)
    for m in octa.motors:
        r = MotorLimit(octa)
        u = [0.6] * 8
        r.update(0.0, _x(u))
        u[m.number - 1] = 0.0
        for i in range(1, 5):
            r.update(i / 10, _x(u))
        assert len(r.finding()["text"].encode()) <= MAX_TEXT_BYTES
    assert len(b"tumble: pitch -179 deg") <= MAX_TEXT_BYTES


def test_event_rules_keep_the_first_finding():
    ev = EventRules(QUAD_X)
    rows = [_x([0.6] * 4)] * 5 + [_x([0.7, 0.0, 0.7, 0.7])] * 3 + [_x([0.7, 0.0, 0.7, 0.7], roll=80)] * 5
    on = [ev.update(i / 10, r) for i, r in enumerate(rows)]
    assert any(on) and ev.finding()["kind"] == "motor_limit"
    assert {f["kind"] for f in ev.findings()} == {"motor_limit", "tumble"}
    ev.reset()
    assert ev.finding() is None and ev.findings() == []


def _series(path):  # the product's assembly, as the twin sees a log
    from mdk_mav.config import StateConfig
    from mdk_mav.state.logs import assemble_log

    s = assemble_log(path, StateConfig())
    t = np.concatenate([g.t for g in s.segments])
    X = np.concatenate([g.X for g in s.segments])
    return t, X, geometry.from_declared(X.shape[1] - 6, s.motors_from)


@pytest.mark.skipif(not SITL, reason="../shared/logs/ardupilot_sitl not present")
@pytest.mark.parametrize("path", SITL, ids=lambda p: p.stem)
def test_sitl_motor_stop_found_within_1_s_naming_the_motor(path):
    """SOURCES.md: one motor's output is set to 1000 us at 17-18 s; the file name says which, in ArduPilot
    numbering (SERVOn_FUNCTION of motor n). The first sample of the stop is taken from the log itself."""
    t, X, geom = _series(path)
    n = X.shape[1] - 6
    u = X[:, :n]
    stop = t[np.flatnonzero((u.min(axis=1) <= 0.01) & (u.max(axis=1) > 0.4))[0]]
    assert 16.5 < stop - t[0] < 18.5
    ev = EventRules(geom)
    first = next((ti for ti, x in zip(t, X, strict=True) if ev.update(ti, x)), None)
    assert first is not None and stop <= first <= stop + 1.0
    f = ev.finding()
    motor = int(path.stem.split("_m")[1])
    assert f["kind"] == "motor_limit" and f["numbers"]["motor"] == motor
    assert f["text"] == f"motor {motor} ({geom.motor(motor).position}) stopped"


CUAV = ("hover_good_1", "hover_good_2", "line_good_1", "line_good_2", "hover_cut20mm_1", "line_cut20mm_1")
HEALTHY = [SHARED / "ardupilot_cuav" / f"{n}.BIN" for n in CUAV]
HEALTHY += [SHARED / "ardupilot_erle" / n for n in ("5-12-2014_218.BIN", "19-10-2014_ALT_HOLD_test1.BIN",
                                                    "20-10-2014_land_mode_test1.BIN", "6-3-2014_6.BIN")]
HEALTHY = [p for p in HEALTHY if p.exists()]


@pytest.mark.skipif(not HEALTHY, reason="../shared/logs not present")
@pytest.mark.parametrize("path", HEALTHY, ids=lambda p: p.stem)
def test_flights_without_an_upset_raise_no_clear_event(path):
    """Real flights that never tip past 60 deg (the CUAV ones, damaged propeller included: no motor at its
    limit; the Erle flights SOURCES.md lists without a tip-over) give the generic twin nothing to warn on,
    with the autopilot's attitude setpoint (ATT.DesRoll / DesPitch, read by bench/detect_common.py with
    DataFlash's own reader) as with the state alone."""
    import sys

    sys.path.insert(0, str(Path(__file__).parents[1] / "bench"))
    import detect_common

    f = detect_common.load_flight(path)
    assert f.des is not None
    for with_setpoint in (False, True):
        ev = EventRules(f.geom)
        for i, (ti, x) in enumerate(zip(f.t, f.X, strict=True)):
            des = f.des[i] if with_setpoint else (None, None)
            assert not ev.update(ti, x, des[0], des[1]), (with_setpoint, ev.finding())
