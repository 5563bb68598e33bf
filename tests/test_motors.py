"""Motor geometry (ArduPilot's table), the mixer and the which-motor locator, with hand-checked numbers;
and on the shared real logs: the CUAV damaged-propeller flights point at motor 1."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mdk_mav import geometry
from mdk_mav.credibility import bias, motors, thrust
from mdk_mav.credibility.finding import MAX_TEXT_BYTES
from mdk_mav.sim import airframes

SHARED = Path(__file__).parents[1].parent / "shared"
CUAV = SHARED / "logs" / "ardupilot_cuav"
R2 = math.sqrt(0.5)


def test_quad_x_motor_1_is_front_right_ccw_with_arducopter_factors():
    q = geometry.geometry(1, 1)
    m1 = q.motor(1)
    assert (m1.angle_deg, m1.spin, m1.position, m1.test_order) == (45.0, "CCW", "front-right", 1)
    # AP_MotorsMatrix::add_motor: roll = cos(45 + 90) = -0.7071, pitch = cos(45) = 0.7071, yaw CCW = +1
    assert (m1.roll, m1.pitch, m1.yaw) == pytest.approx((-R2, R2, 1.0))
    assert [m.position for m in q.motors] == ["front-right", "rear-left", "front-left", "rear-right"]
    assert [m.spin for m in q.motors] == ["CCW", "CCW", "CW", "CW"]


def test_named_positions_of_other_frames():
    assert [m.position for m in geometry.geometry(1, 0).motors] == ["right", "left", "front", "rear"]
    hx = geometry.geometry(2, 1)
    assert (hx.motor(1).position, hx.motor(1).spin, hx.motor(2).position) == ("right", "CW", "left")
    # the SITL "hexa-x" logs run CW_X (FRAME_TYPE 14): motor 2 on the right, 3 rear-right
    cw = geometry.from_declared(6, "FRAME_CLASS=2, FRAME_TYPE=14")
    assert (cw.label, cw.motor(2).position, cw.motor(3).position, cw.assumed) == ("HEXA/CW_X", "right",
                                                                                   "rear-right", False)
    ox = geometry.geometry(3, 1)
    assert (ox.motor(1).position, ox.motor(3).position, ox.motor(6).position) == ("front-right",
                                                                                   "right-front", "left-rear")
    assert geometry.from_declared(4, "MSG 'Frame: QUAD'").assumed
    assert geometry.from_declared(8, "HEARTBEAT MAV_TYPE_OCTOROTOR").label == "OCTA/X"
    with pytest.raises(ValueError):
        geometry.geometry(2, 3)


def test_every_table_frame_is_balanced_and_the_sim_reads_it():
    for cls in (1, 2, 3):
        for typ in geometry.frame_types(cls):
            g = geometry.geometry(cls, typ)
            B = motors.mixer(g)
            assert np.allclose(B[1:].sum(axis=1), 0.0, atol=1e-12), g.label  # no net torque at equal outputs
            assert sorted(m.test_order for m in g.motors) == list(range(1, g.n_motors + 1))
    # airframes.CW / CCW are rotorpy directions (+1 = a CW propeller); ArduPilot's quad X written out
    assert airframes.QUAD.layout == ((45.0, -1), (-135.0, -1), (-45.0, 1), (135.0, 1))
    assert airframes.HEXA.layout[0] == (90.0, 1) and airframes.OCTA.layout[2] == (67.5, -1)


def test_wrench_of_a_motor_1_differential():
    q = geometry.geometry(1, 1)
    w = motors.wrench([0.55, 0.5, 0.5, 0.5], q) - motors.wrench([0.5] * 4, q)
    assert w == pytest.approx([-0.05 * R2, 0.05 * R2, 0.05])  # -0.035355, +0.035355, +0.05


def test_locator_names_motor_1_front_right_at_plus_10_percent():
    q = geometry.geometry(1, 1)
    v = motors.wrench([0.55, 0.5, 0.5, 0.5], q) - motors.wrench([0.5] * 4, q)  # motor 1 +10 % of 0.5
    loc = motors.locate(v, [0.01] * 3, q)
    assert (loc.motor, loc.position) == (1, "front-right")
    assert loc.confidence > 0.999 and loc.amplitude == pytest.approx(0.05)
    assert loc.strength == pytest.approx(math.sqrt(3.5355 ** 2 * 2 + 5 ** 2), rel=1e-4)  # |w| / 0.01
    text = motors.thrust_text(loc)
    assert text == "thrust low motor 1 (front-right) 99%" and len(text.encode()) <= MAX_TEXT_BYTES


def test_locator_every_motor_of_every_frame_and_the_autopilot_spread():
    for cls in (1, 2, 3):
        for typ in geometry.frame_types(cls):
            g = geometry.geometry(cls, typ)
            B = motors.mixer(g)
            for k in range(g.n_motors):
                u = np.full(g.n_motors, 0.5)
                u[k] += 0.04
                assert motors.locate(motors.wrench(u, g) - motors.wrench(np.full(g.n_motors, 0.5), g),
                                     [0.01] * 3, g).motor == k + 1, (g.label, k + 1)
                # N > 4: the autopilot answers a weak motor with a least-squares spread over all of them
                spread = np.linalg.pinv(B) @ (0.04 * B[:, k])
                assert motors.locate(motors.wrench(spread, g), [0.01] * 3, g).motor == k + 1
                # the torque the weak motor leaves unbalanced points the other way
                assert motors.locate(-0.04 * B[1:, k], [0.01] * 3, g, "residual").motor == k + 1


def test_locator_cannot_tell_from_roll_alone_or_from_nothing():
    q = geometry.geometry(1, 1)
    # a roll-right residual fits front-right (1) and rear-right (4) alike: w = (5, 0, 0) in noise units;
    # each fits a = 5 * 0.7071 / 2 = 1.77 of its signature, leaving |w - a s|^2 = 18.75; motors 2 and 3
    # fit nothing (a = 0), leaving 25: p1 = p4 = 1 / (2 + 2 exp(-3.125)) = 0.479 < 0.5
    loc = motors.locate([0.05, 0.0, 0.0], [0.01] * 3, q, "residual")
    assert loc.motor is None and loc.posterior == pytest.approx((0.479, 0.021, 0.021, 0.479), abs=1e-3)
    weak = motors.locate([0.01, -0.01, 0.0], [0.01] * 3, q)  # 1.4 noise units: below MIN_STRENGTH
    assert weak.motor is None and weak.text() == "motor ?"
    assert motors.thrust_text(weak) == "thrust asymmetry, motor ?"


def test_output_level_and_differential_since_a_time():
    q = geometry.geometry(1, 1)
    rng = np.random.default_rng(0)
    t = np.arange(0, 61, 0.1)
    U = 0.5 + 0.01 * rng.standard_normal((len(t), 4))
    lev = motors.output_level([(t, U)], q)
    assert lev.windows == (1.0, 3.0, 10.0, 30.0) and np.allclose(lev.mean, 0.0, atol=0.005)
    assert lev.noise(1.0)[0] > lev.noise(30.0)[0]  # white noise: longer means spread less
    std = np.asarray(lev.window_std)
    # log-log interpolation between the 3 s and 10 s windows, per axis
    expect = np.exp(np.log(std[1]) + (np.log(5.0) - np.log(3.0)) / (np.log(10.0) - np.log(3.0))
                    * (np.log(std[2]) - np.log(std[1])))
    assert lev.noise(5.0) == pytest.approx(expect) and np.all(lev.noise(100.0) == std[-1])
    assert motors.OutputLevel.from_meta(lev.to_meta()) == lev
    diff = motors.OutputDifferential(q, lev)
    for ti in t:
        u = np.full(4, 0.5)
        if ti >= 40:
            u[2] += 0.1  # motor 3 (front-left) works 0.1 harder from t = 40 s
        diff.update(ti, u)
    v, span = diff.since(40.0)
    assert span == pytest.approx(20.9) and v == pytest.approx(0.1 * motors.mixer(q)[1:, 2] - lev.mean)
    assert diff.locate(40.0).motor == 3
    diff.update(70.0, None)  # not scored: kept
    assert diff.since(40.0)[1] == pytest.approx(20.9)


def test_thrust_detector_warns_with_the_motor_and_its_start():
    q = geometry.geometry(1, 1)
    t = np.round(np.arange(0, 40, 0.1), 10)
    U0 = np.full((len(t), 4), 0.5) + 1e-3 * np.sin(t)[:, None]
    # calibrated by hand: the roll residual in units of 1, h = 2 std s; the output channels out of reach
    cal = bias.BiasCalibration(thrust.CHANNELS, (0.0,) * 5, (1.0,) * 5, (2.0, 2.0, 2.0, 1e6, 1e6),
                               (0.5, 0.5, 0.5, 2.0, 2.0), (0.0, 0.0, 0.0, 2.0, 2.0))
    det = thrust.ThrustDetector(cal, motors.output_level([(t, U0)], q), q)
    texts = []
    for ti in t:
        weak = ti >= 20.0
        u = np.array([0.55 if weak else 0.5, 0.5, 0.5, 0.5])  # the autopilot pushes motor 1 up
        r = np.array([1.0 if weak else 0.0, 0.0, 0.0])  # and the roll residual is 1 std from t = 20 s
        if det.update(ti, u, r):
            texts.append((round(ti, 1), det.finding()["text"]))
    # S grows 0.05 per 0.1 s sample from t = 20.0: reaches h = 2 at the 40th sample, t = 23.9
    assert texts[0] == (23.9, "thrust low motor 1 (front-right) 99%")
    f = det.finding()
    assert f["kind"] == "thrust_asymmetry" and f["started"] == pytest.approx(19.9)
    assert f["numbers"]["channel"] == "roll" and f["numbers"]["location"]["motor"] == 1
    assert not det.update(40.0, None, None)  # not airborne: not scored, the alarm ends
    det.reset()
    assert det.finding() is None and det.evidence == 0.0


def test_thrust_calibrate_meta_round_trip():
    q = geometry.geometry(2, 1)
    rng = np.random.default_rng(1)
    flights = []
    for _ in range(2):
        t = np.arange(0, 90, 0.05)
        U = 0.45 + 0.005 * rng.standard_normal((len(t), 6))
        R = 0.002 * rng.standard_normal((len(t), 3))
        flights.append((t, U, R))
    meta = thrust.calibrate(flights, q)
    assert meta["frame"] == {"class": 2, "type": 1, "label": "HEXA/X"} and meta["alarms"] == [0, 0]
    assert meta["bias"]["channels"] == list(thrust.CHANNELS)
    assert meta["bias"]["k"] == [0.5, 0.5, 0.5, 2.0, 2.0]
    assert meta["bias"]["smooth_s"] == [0.0, 0.0, 0.0, 2.0, 2.0]
    det = thrust.ThrustDetector.from_meta(meta, q)
    t, U, R = flights[0]
    assert not any(det.update(ti, u, r) for ti, u, r in zip(t, U, R, strict=True))
    # motor 5 (front-right, CCW) loses thrust: the autopilot raises it 0.05 from t = 30 s on a new flight
    det.reset()
    on = None
    for ti, u, r in zip(t, U, R, strict=True):
        u = u.copy()
        if ti >= 30.0:
            u[4] += 0.05
        if det.update(ti, u, r) and on is None:
            on = ti
    # roll / pitch demand move -0.025 / +0.043 (-0.5 and 0.866 x 0.05), ~3 and 5 healthy std: found as
    # the 2 s boxcar fills (31.2 s when written)
    assert on is not None and 30.0 < on < 32.0
    assert det.finding()["text"].startswith("thrust low motor 5 (front-right)")


@pytest.mark.skipif(not (CUAV / "hover_good_1.BIN").exists(), reason="no ../shared/logs/ardupilot_cuav")
def test_cuav_damaged_flights_point_at_motor_1_and_healthy_ones_at_none():
    """The research result the bench builds on: against the four healthy flights' output level, the
    whole-flight output differential of each 20 mm flight is motor 1 (front-right), >= 3.5 noise units
    (30 s means) away - measured 2026-12-23: 4.2 (hover) and 5.5 (line); the healthy flights' own, in
    the level they are part of, 0.8-2.0 units."""
    from mdk_mav.config import StateConfig
    from mdk_mav.state.logs import assemble_log
    from mdk_mav.state.segments import AIRBORNE, AirborneGate, label_series

    def outputs(name):
        s = assemble_log(CUAV / f"{name}.BIN", StateConfig())
        air = np.concatenate(label_series(s.segments, AirborneGate())) == AIRBORNE
        t = np.concatenate([g.t for g in s.segments])
        U = np.concatenate([g.X for g in s.segments])[:, :4].copy()
        U[~air] = np.nan
        return t, U, geometry.from_declared(4, s.motors_from)

    healthy = [outputs(n) for n in ("hover_good_1", "hover_good_2", "line_good_1", "line_good_2")]
    q = healthy[0][2]
    assert q.label == "QUAD/X" and not q.assumed
    lev = motors.output_level([(t, U) for t, U, _ in healthy], q)
    for name in ("hover_cut20mm_1", "line_cut20mm_1"):
        t, U, _ = outputs(name)
        w = motors.wrench(U, q)
        v = np.nanmean(w, axis=0) - np.asarray(lev.mean)
        loc = motors.locate(v, lev.noise(30.0), q)
        assert (loc.motor, loc.position) == (1, "front-right") and loc.strength >= 3.5, (name, loc)
    for _t, U, _ in healthy:
        v = np.nanmean(motors.wrench(U, q), axis=0) - np.asarray(lev.mean)
        assert np.linalg.norm(v / lev.noise(30.0)) < 2.5
