"""Simulated flights: frame conventions, plan continuity, and short real rotorpy flights written as tlogs."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import mavgen
import numpy as np
import pytest

from mdk_mav.cli import main
from mdk_mav.sim import frames

rotorpy = pytest.importorskip("rotorpy")


# ----------------------------------------------------------------------------------------- conventions


def _quat_z(angle):  # rotation about the world/body z axis, scalar-last
    return np.array([0.0, 0.0, math.sin(angle / 2), math.cos(angle / 2)])


def _quat_axis(axis, angle):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.concatenate([a * math.sin(angle / 2), [math.cos(angle / 2)]])


def test_identity_attitude_faces_east_in_ned():
    # rotorpy identity: body x along world x = east, so ArduPilot yaw is +90 deg.
    roll, pitch, yaw = frames.rotorpy_quat_to_ned_euler(np.array([0.0, 0.0, 0.0, 1.0]))
    assert roll == pytest.approx(0.0, abs=1e-12)
    assert pitch == pytest.approx(0.0, abs=1e-12)
    assert yaw == pytest.approx(math.pi / 2)


def test_enu_yaw_north_is_ned_yaw_zero_and_counterclockwise_is_negative():
    assert frames.rotorpy_quat_to_ned_euler(_quat_z(math.pi / 2))[2] == pytest.approx(0.0, abs=1e-12)
    # ENU yaw 135 deg (north-west) -> NED yaw -45 deg
    assert frames.rotorpy_quat_to_ned_euler(_quat_z(3 * math.pi / 4))[2] == pytest.approx(-math.pi / 4)


def test_nose_up_and_right_wing_down_are_positive():
    # FLU: nose up = rotation about +y (left) by a negative angle.
    r, p, _ = frames.rotorpy_quat_to_ned_euler(_quat_axis([0, 1, 0], -0.2))
    assert p == pytest.approx(0.2) and r == pytest.approx(0.0, abs=1e-12)
    # FLU: rotation about +x (forward) by +angle lifts the left wing = right wing down = +roll.
    r, p, _ = frames.rotorpy_quat_to_ned_euler(_quat_axis([1, 0, 0], 0.3))
    assert r == pytest.approx(0.3) and p == pytest.approx(0.0, abs=1e-12)


def test_vectors_and_rates():
    np.testing.assert_allclose(frames.enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    np.testing.assert_allclose(frames.flu_to_frd([0.1, 0.2, 0.3]), [0.1, -0.2, -0.3])


def test_euler_roundtrip_matches_zyx_definition():
    def rx(a):
        return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])

    def ry(a):
        return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])

    def rz(a):
        return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])

    R = rz(-2.0) @ ry(0.3) @ rx(-0.4)
    np.testing.assert_allclose(frames.euler_zyx(R), [-0.4, 0.3, -2.0], atol=1e-12)


def test_motor_order_matches_ardupilot_quad_x():
    from mdk_mav.sim.flight import vehicle_params

    p = vehicle_params()
    pos = [p["rotor_pos"][k] for k in ("r1", "r2", "r3", "r4")]
    expect = {1: (+1, +1, -1), 2: (-1, -1, -1), 3: (+1, -1, +1), 4: (-1, +1, +1)}  # FRD x, y; spin (+1 = CW)
    for ap, (sx, sy, spin) in expect.items():
        i = frames.ROTORPY_INDEX_FOR_AP_MOTOR[ap - 1]
        frd = frames.flu_to_frd(pos[i])
        assert np.sign(frd[0]) == sx and np.sign(frd[1]) == sy, ap
        assert p["rotor_directions"][i] == spin, ap  # rotorpy +1 = yaw moment +z up = spins clockwise
        assert frames.AP_MOTOR_FOR_ROTORPY_INDEX[i] == ap
    np.testing.assert_array_equal(frames.rotorpy_to_ap_order(np.array([10, 20, 30, 40])), [20, 40, 10, 30])


def test_pwm_mapping():
    np.testing.assert_array_equal(frames.pwm_from_fraction([-0.1, 0.0, 0.4704, 0.5, 1.0, 1.3]),
                                  [1000, 1000, 1470, 1500, 2000, 2000])


def test_fault_models():
    from mdk_mav.sim.faults import BatterySag, MotorFault, WindGust, ramp01

    assert ramp01(4.9, 5.0, 0.0) == 0.0 and ramp01(5.0, 5.0, 0.0) == 1.0
    assert ramp01(7.5, 5.0, 5.0) == pytest.approx(0.5)
    f = MotorFault(rotor=2, magnitude=0.36, onset=10.0, ramp_s=0.0)
    np.testing.assert_allclose(f.thrust_scale(9.0), [1, 1, 1, 1])
    np.testing.assert_allclose(f.thrust_scale(10.0), [1, 1, 0.64, 1])
    np.testing.assert_allclose(f.speed_scale(10.0), [1, 1, 0.8, 1])
    s = BatterySag(magnitude=0.3, onset=10.0, ramp_s=20.0)
    assert s.fraction(5.0) == 0.0 and s.fraction(20.0) == pytest.approx(0.15) and s.fraction(99.0) == 0.3
    w = WindGust(mean_enu=(3.0, 4.0, 0.0), sigma=(1.0, 1.0, 0.3), onset=10.0, ramp_s=4.0)
    assert w.weight(9.9) == 0.0 and w.weight(12.0) == pytest.approx(0.5) and w.weight(14.0) == 1.0


# ----------------------------------------------------------------------------------------- plans


def test_plan_is_continuous_inside_the_box_and_covers_every_kind():
    from mdk_mav.sim.trajectory import ALT_MIN, BOX_XY, build_plan

    plan = build_plan(150.0, 2, "mixed")
    assert plan.duration == pytest.approx(150.0)
    kinds = {p.kind for p in plan.pieces}
    assert {"hover", "lissajous", "minsnap", "circle", "takeoff", "landing"} <= kinds
    dt = 0.02
    ts = np.arange(0.0, plan.duration, dt)
    out = [plan.update(t) for t in ts]
    x = np.array([o["x"] for o in out])
    v = np.array([o["x_dot"] for o in out])
    yaw = np.array([o["yaw"] for o in out])
    assert np.abs(np.diff(x, axis=0)).max() < 6.0 * dt  # no jumps between pieces (< 6 m/s)
    np.testing.assert_allclose(np.diff(x, axis=0) / dt, (v[1:] + v[:-1]) / 2, atol=0.05)
    assert np.abs(np.diff(yaw)).max() < 2.0 * dt
    assert np.abs(x[:, :2]).max() <= BOX_XY + 0.1
    cruise = np.array([plan.piece_at(t).kind not in ("ground", "takeoff", "landing") for t in ts])
    assert x[cruise, 2].min() >= ALT_MIN - 0.05
    assert x[0, 2] == 0.0 and x[-1, 2] == pytest.approx(0.0, abs=1e-6)
    assert not plan.armed(0.0) and not plan.armed(plan.duration - 0.01)


# ----------------------------------------------------------------------------------------- flights


def _read(path):
    return mavgen.read_tlog(path)


def _by_type(msgs, name):
    return [m for m in msgs if m.get_type() == name]


def _sim(tmp_path, name, *extra, duration=12, seed=3):
    out = tmp_path / f"{name}.tlog"
    rc = main(["simulate", "--duration", str(duration), "--seed", str(seed), "-o", str(out), "--no-progress",
               *extra])
    assert rc == 0
    return out, json.loads(out.with_suffix(".json").read_text())


@pytest.fixture(scope="module")
def nominal(tmp_path_factory):
    return _sim(tmp_path_factory.mktemp("sim"), "nominal", "--scenario", "nominal")


def test_tlog_parses_with_expected_rates_and_clock(nominal):
    path, side = nominal
    raw = path.read_bytes()
    assert raw[8] == 0xFD  # MAVLink 2 frame after the first 8-byte timestamp
    msgs = _read(path)
    counts = {k: len(_by_type(msgs, k)) for k in side["stream_hz"]}
    assert counts == side["messages"]
    dur = side["duration_s"]
    for name, hz in side["stream_hz"].items():
        assert abs(counts[name] - hz * dur) <= max(2, 0.03 * hz * dur), (name, counts[name])
    t = np.array([m._timestamp for m in msgs])
    assert np.all(np.diff(t) >= 0)
    assert t[0] == pytest.approx(side["time"]["first_tlog"], abs=1e-6)
    seq = np.array([m.get_seq() for m in msgs])
    assert np.all(np.diff(seq) % 256 == 1)
    att = _by_type(msgs, "ATTITUDE")
    ta = np.array([m._timestamp for m in att])
    lag = ta - np.array([m.time_boot_ms for m in att]) / 1000.0
    assert lag.max() - lag.min() < 0.02  # autopilot clock and tlog clock agree to a few ms
    assert 0.001 < np.median(lag - lag.min() + 0.0015) < 0.01
    gaps = np.diff(ta)
    assert 0.012 < np.median(gaps) < 0.028 and gaps.std() > 1e-4  # 50 Hz, with jitter


def test_heartbeat_and_armed_flag(nominal):
    path, side = nominal
    msgs = _read(path)
    hb = _by_type(msgs, "HEARTBEAT")
    assert all(m.type == 2 and m.autopilot == 3 for m in hb)  # MAV_TYPE_QUADROTOR, ARDUPILOTMEGA
    armed = [bool(m.base_mode & 128) for m in hb]
    assert not armed[0] and not armed[-1] and any(armed)


def test_positions_are_ned_and_attitude_faces_east_after_takeoff(nominal):
    path, side = nominal
    msgs = _read(path)
    lp = _by_type(msgs, "LOCAL_POSITION_NED")
    t = np.array([m._timestamp for m in lp]) - side["time"]["first_tlog"]
    z = np.array([m.z for m in lp])
    climb = next(p for p in side["pieces"] if p["kind"] == "takeoff")
    h0 = climb["waypoints"][-1][2]
    assert abs(z[t < climb["start_s"]]).max() < 0.08  # on the ground: z ~ 0
    mid = (t > climb["start_s"]) & (t < climb["end_s"])
    assert np.all(np.diff(z[mid]) < 0.06) and z[mid][-1] < z[mid][0] - 1.0  # climbing = z more negative
    assert z.min() == pytest.approx(-h0, abs=0.15)
    vz = np.array([m.vz for m in lp])
    assert vz[mid].mean() < -0.3
    # The plan starts at ENU yaw 0 (nose east), which is ArduPilot yaw +90 deg.
    att = _by_type(msgs, "ATTITUDE")
    ta = np.array([m._timestamp for m in att]) - side["time"]["first_tlog"]
    yaw = np.array([m.yaw for m in att])
    assert np.abs(yaw[ta < climb["end_s"]] - math.pi / 2).max() < 0.05
    servo = _by_type(msgs, "SERVO_OUTPUT_RAW")
    pwm = np.array([[m.servo1_raw, m.servo2_raw, m.servo3_raw, m.servo4_raw] for m in servo])
    assert pwm.min() == 1000 and 1350 < np.median(pwm[pwm > 1000]) < 1600 and pwm.max() < 2000
    assert pwm[pwm > 1000].std() > 10  # outputs move with the manoeuvres


def test_sidecar_content(nominal):
    path, side = nominal
    assert side["format"] == "mdk-mav-sim/1" and side["tlog"] == path.name
    assert side["scenario"] == "nominal" and side["seed"] == 3 and side["duration_s"] == 12
    assert side["fault"] is None and side["wind"] is None
    assert side["pieces"][0]["kind"] == "ground" and side["pieces"][-1]["kind"] == "ground"
    assert side["checks"]["min_altitude_cruise_m"] > 1.0
    assert "mdk-mav simulate --scenario nominal --duration 12 --seed 3" in side["command"]
    assert side["size_bytes"] == path.stat().st_size


def test_same_seed_same_bytes(tmp_path, nominal):
    path, _ = nominal
    np.random.seed(12345)  # the caller's global generator: a flight seeds rotorpy's draws, then hands it back
    before = np.random.get_state()
    again, _ = _sim(tmp_path, "again", "--scenario", "nominal")
    assert again.read_bytes() == path.read_bytes()
    after = np.random.get_state()
    assert before[0] == after[0] and np.array_equal(before[1], after[1]) and before[2:] == after[2:]
    from mdk_mav.sim.trajectory import build_plan

    assert build_plan(12, 3).describe() != build_plan(12, 4).describe()  # the seed matters


def _servo_matrix(msgs, first):
    servo = _by_type(msgs, "SERVO_OUTPUT_RAW")
    t = np.array([m._timestamp for m in servo]) - first
    pwm = np.array([[m.servo1_raw, m.servo2_raw, m.servo3_raw, m.servo4_raw] for m in servo], float)
    return t, pwm


def test_motor_fault_raises_the_faulty_rotors_output(tmp_path):
    path, side = _sim(tmp_path, "motor", "--scenario", "motor-degradation", "--fault-onset", "6",
                      "--fault-magnitude", "0.35", "--fault-rotor", "3", "--fault-profile", "abrupt",
                      duration=13)
    f = side["fault"]
    assert f["kind"] == "motor-degradation" and f["rotor"]["ardupilot_motor"] == 3
    assert f["rotor"]["rotorpy_index"] == 0 and f["profile"] == "abrupt" and f["magnitude"] == 0.35
    assert f["onset_s"] == pytest.approx(6.0, abs=0.01)
    assert f["onset_tlog"] == pytest.approx(side["time"]["first_tlog"] + f["onset_s"], abs=1e-5)
    t, pwm = _servo_matrix(_read(path), side["time"]["first_tlog"])
    land = side["time"]["landing_start_s"]
    before = (t > 4.0) & (t < 6.0)
    after = (t > 7.0) & (t < land)
    excess = pwm[:, 2] - pwm[:, [0, 1, 3]].mean(axis=1)  # motor 3 relative to the others
    assert abs(excess[before].mean()) < 15
    assert excess[after].mean() > 60  # the autopilot pushes the weak rotor harder


def test_battery_sag_drops_voltage_and_raises_outputs(tmp_path):
    path, side = _sim(tmp_path, "sag", "--scenario", "battery-sag", "--fault-onset", "5",
                      "--fault-magnitude", "0.3", duration=12)
    assert side["fault"]["kind"] == "battery-sag"
    msgs = _read(path)
    first = side["time"]["first_tlog"]
    ss = _by_type(msgs, "SYS_STATUS")
    ts = np.array([m._timestamp for m in ss]) - first
    v = np.array([m.voltage_battery for m in ss]) / 1000.0
    land = side["time"]["landing_start_s"]
    assert v[(ts > 3) & (ts < 5)].mean() - v[(ts > land - 2) & (ts < land)].mean() > 2.0
    t, pwm = _servo_matrix(msgs, first)
    assert pwm[(t > land - 2) & (t < land)].mean() - pwm[(t > 3) & (t < 5)].mean() > 100


def test_bad_scenario_is_one_line_exit_2(tmp_path, capsys):
    rc = main(["simulate", "--scenario", "meteor", "-o", str(tmp_path / "x.tlog")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "meteor" in err and "nominal" in err
    assert not (tmp_path / "x.tlog").exists()


@pytest.mark.parametrize("args, needle", [
    (["--trajectory", "zigzag"], "zigzag"),
    (["--duration", "3"], "--duration"),
    (["--scenario", "wind", "--duration", "30"], "--fault-onset"),
    (["--scenario", "motor-degradation", "--fault-rotor", "7", "--fault-onset", "5"], "--fault-rotor"),
])
def test_bad_arguments_are_one_line_exit_2(tmp_path, capsys, args, needle):
    rc = main(["simulate", "-o", str(tmp_path / "x.tlog"), *args])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and needle in err


def test_missing_rotorpy_says_how_to_install(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "rotorpy", None)  # makes `import rotorpy` raise ImportError
    rc = main(["simulate", "-o", str(tmp_path / "x.tlog")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "pip install mdk-mav[sim]" in err


def test_cli_does_not_import_rotorpy_until_run():
    code = "import sys, mdk_mav.cli as c; c.build_parser(); print('rotorpy' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
