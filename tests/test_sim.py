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
    from mdk_mav.sim.trajectory import build_plan

    plan = build_plan(150.0, 2, "mixed")
    kinds = {p.kind for p in plan.pieces}
    assert {"hover", "lissajous", "minsnap", "circle", "takeoff", "landing"} <= kinds
    assert "figure8" not in kinds  # mixed keeps its old kinds (and bytes)
    _check_plan(plan, 150.0)


def _check_plan(plan, duration):
    from mdk_mav.sim.trajectory import ALT_MIN, BOX_XY

    assert plan.duration == pytest.approx(duration)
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
    return x, v


def test_figure_eight_crosses_itself_and_its_derivatives_agree():
    from mdk_mav.sim.pieces import FigureEight

    f = FigureEight(A=3.0, B=1.2, H=0.5, w=0.4, heading=0.7)
    period = 2 * math.pi / 0.4
    ts = np.linspace(0.0, period, 4001)
    out = [f.update(t) for t in ts]
    x = np.array([o["x"] for o in out])
    v = np.array([o["x_dot"] for o in out])
    a = np.array([o["x_ddot"] for o in out])
    dt = ts[1] - ts[0]
    np.testing.assert_allclose(np.gradient(x, dt, axis=0)[1:-1], v[1:-1], atol=1e-4)
    np.testing.assert_allclose(np.gradient(v, dt, axis=0)[1:-1], a[1:-1], atol=1e-4)
    # an eight: through the centre at t = 0 and half a period, heading along the long axis both times,
    # with one lobe on each side of the centre
    np.testing.assert_allclose(x[[0, 2000]], 0.0, atol=1e-9)
    axis = np.array([math.cos(0.7), math.sin(0.7), 0.0])
    along = x @ axis
    assert along.max() == pytest.approx(3.0, abs=1e-3) and along.min() == pytest.approx(-3.0, abs=1e-3)
    assert np.ptp(x[:, 2]) == pytest.approx(1.0, abs=1e-3)


def test_all_mode_adds_figure_eights_within_the_box():
    from mdk_mav.sim.trajectory import build_plan

    plan = build_plan(200.0, 4, "all")
    assert {"hover", "lissajous", "minsnap", "circle", "figure8"} <= {p.kind for p in plan.pieces}
    _check_plan(plan, 200.0)
    only = build_plan(90.0, 5, "figure8")
    moving = {p.kind for p in only.pieces} - {"ground", "takeoff", "landing", "transfer", "hover"}
    assert moving == {"figure8"}


def test_speed_scale_scales_the_plan_and_one_keeps_it():
    from mdk_mav.sim.trajectory import build_plan

    assert build_plan(150.0, 2, "mixed", 1.0).describe() == build_plan(150.0, 2, "mixed").describe()
    periodic, speed = {}, {}
    for scale in (0.5, 1.0, 1.6):
        plan = build_plan(150.0, 2, "mixed", scale)
        _, v = _check_plan(plan, 150.0)
        pieces = [p for p in plan.pieces if p.kind in ("circle", "lissajous")]
        periodic[scale] = [p.params["speed_mps"] for p in pieces]
        # the flown speed inside the first (same shape, same envelope; tours have their own peak caps)
        ts = np.arange(pieces[0].t0, pieces[0].t0 + pieces[0].T, 0.05)
        speed[scale] = np.mean([np.linalg.norm(plan.update(t)["x_dot"]) for t in ts])
    for scale in (0.5, 1.6):  # below the centripetal cap the periodic pieces fly exactly scale x as fast
        n = min(len(periodic[scale]), len(periodic[1.0]))  # slower transfers leave room for fewer pieces
        assert n >= 1
        np.testing.assert_allclose(periodic[scale][:n], np.multiply(periodic[1.0][:n], scale))
    assert speed[0.5] < 0.65 * speed[1.0] and speed[1.6] > 1.35 * speed[1.0]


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
    (["--speed-scale", "9"], "--speed-scale"),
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


# ----------------------------------------------------------------------------------------- airframes

# sha256 of `simulate --duration 12 --seed 3 --scenario nominal` (the `nominal` fixture) as written before
# frames existed, with these library versions; --frame must not change a quad's bytes.
QUAD_12S_SEED3_SHA256 = "91b7cb275b78806c6486f5364b2b7ac820ab5978a052a32d6ad6295d76d0d898"
QUAD_HASH_VERSIONS = {"rotorpy": "3.0.0", "numpy": "2.4.6", "scipy": "1.17.1", "pymavlink": "2.4.50"}

# ArduPilot AP_MotorsMatrix.cpp, MOTOR_FRAME_TYPE_X: motor n -> (angle deg clockwise from the nose, CW?)
AP_X_LAYOUT = {
    "hexa": {1: (90, True), 2: (-90, False), 3: (-30, True), 4: (150, False), 5: (30, False),
             6: (-150, True)},
    "octa": {1: (22.5, True), 2: (-157.5, True), 3: (67.5, False), 4: (157.5, False), 5: (-22.5, False),
             6: (-112.5, False), 7: (-67.5, True), 8: (112.5, True)},
}


def test_quad_bytes_are_the_ones_from_before_frames(tmp_path, nominal):
    import hashlib
    from importlib import metadata

    path, side = nominal
    assert side["frame"] == "quad" and side["motors"] == 4 and "--frame" not in side["command"]
    explicit, _ = _sim(tmp_path, "explicit", "--scenario", "nominal", "--frame", "quad")
    assert explicit.read_bytes() == path.read_bytes()
    assert not _by_type(_read(path), "PARAM_VALUE")  # quad logs keep their old message set
    if {p: metadata.version(p) for p in QUAD_HASH_VERSIONS} != QUAD_HASH_VERSIONS:
        pytest.skip("the recorded quad hash is for other numpy/scipy/rotorpy/pymavlink versions")
    assert hashlib.sha256(path.read_bytes()).hexdigest() == QUAD_12S_SEED3_SHA256


@pytest.mark.parametrize("name", ["hexa", "octa"])
def test_airframe_layout_matches_ardupilot_x(name):
    from mdk_mav.sim import airframes, nrotor
    from mdk_mav.sim.flight import OMEGA_MAX_NOMINAL, vehicle_params

    f = airframes.get(name)
    p = vehicle_params(frame=f)
    assert p["num_rotors"] == f.n_rotors == len(AP_X_LAYOUT[name])
    pos = list(p["rotor_pos"].values())
    for ap, (angle, cw) in AP_X_LAYOUT[name].items():
        i = f.ap_to_rotorpy[ap - 1]
        frd = frames.flu_to_frd(pos[i])
        a = math.radians(angle)  # clockwise from the nose = towards +y (right) in FRD
        np.testing.assert_allclose(frd[:2] / np.linalg.norm(frd[:2]), [math.cos(a), math.sin(a)], atol=1e-12)
        assert p["rotor_directions"][i] == (1 if cw else -1), ap  # rotorpy +1 = yaw moment up = spins CW
    # props (radius 0.1 m) do not overlap; the mixer is a right inverse; hover is an even ~47 % split
    hubs = np.array(pos)
    gaps = np.linalg.norm(hubs[:, None] - hubs[None], axis=2) + np.eye(len(hubs)) * 9
    assert gaps.min() > 2 * p["rotor_radius"]
    f_to_tm, tm_to_f = nrotor.mixer(p)
    np.testing.assert_allclose(f_to_tm @ tm_to_f, np.eye(4), atol=1e-9)
    hover = tm_to_f @ [p["mass"] * 9.81, 0, 0, 0]
    u = np.sqrt(hover / p["k_eta"]) / OMEGA_MAX_NOMINAL
    np.testing.assert_allclose(u, 0.469, atol=0.01)
    assert p["Izz"] > p["Ixx"] > vehicle_params()["Ixx"]


def test_octa_fault_motor_is_drawn_from_all_eight():
    from mdk_mav.sim.scenario import SimRequest, draw_disturbances
    from mdk_mav.sim.trajectory import build_plan

    plan = build_plan(150.0, 1, "hover")
    seen = set()
    for seed in range(40):
        req = SimRequest(scenario="motor-degradation", duration=150.0, seed=seed, output=None, frame="octa")
        dist, info = draw_disturbances(req, plan)
        ap = info["rotor"]["ardupilot_motor"]
        assert dist.motor.rotor == ap - 1 and len(dist.motor.thrust_scale(1e9)) == 8
        seen.add(ap)
    assert seen == set(range(1, 9))


@pytest.fixture(scope="module", params=["hexa", "octa"])
def multi(request, tmp_path_factory):
    name = request.param
    return name, *_sim(tmp_path_factory.mktemp(name), name, "--frame", name, "--scenario", "nominal",
                       duration=16, seed=5)


def test_multirotor_flight_decodes_with_n_motor_channels(multi):
    name, path, side = multi
    n = {"hexa": 6, "octa": 8}[name]
    assert side["frame"] == name and side["motors"] == n and "--frame " + name in side["command"]
    assert side["vehicle"]["frame"]["motors"] == n and side["vehicle"]["frame"]["frame_class"] == n // 2 - 1
    c = side["checks"]
    assert c["max_tilt_deg"] < 20 and c["min_altitude_cruise_m"] > 1.0 and c["max_tracking_error_m"] < 0.3
    assert len(c["motor_output_mean"]) == n
    msgs = _read(path)
    assert {m.type for m in _by_type(msgs, "HEARTBEAT")} == {13 if n == 6 else 14}
    params = {m.param_id: m.param_value for m in _by_type(msgs, "PARAM_VALUE")}
    assert params["FRAME_CLASS"] == n // 2 - 1 and params["FRAME_TYPE"] == 1  # 2 hexa, 3 octa; X
    assert side["messages"]["PARAM_VALUE"] == len(params)
    servo = _by_type(msgs, "SERVO_OUTPUT_RAW")
    pwm = np.array([[getattr(m, f"servo{i}_raw") for i in range(1, 9)] for m in servo])
    flying = pwm[:, 0] > 1000
    assert flying.any() and not flying[0] and not flying[-1]
    assert np.all(pwm[flying, :n] >= 1080) and np.all(pwm[:, n:] == 0)
    assert np.all(pwm[flying, :n].std(axis=0) > 10)  # every motor's output moves
    assert 1400 < np.median(pwm[flying, :n]) < 1550


def test_hexa_motor_fault_raises_its_output_and_lowers_the_opposite_one(tmp_path):
    path, side = _sim(tmp_path, "hexa_motor", "--frame", "hexa", "--scenario", "motor-degradation",
                      "--fault-onset", "6", "--fault-magnitude", "0.35", "--fault-rotor", "5",
                      "--fault-profile", "abrupt", duration=14)
    f = side["fault"]
    assert f["rotor"]["ardupilot_motor"] == 5 and f["rotor"]["rotorpy_index"] == 4
    assert f["rotor"]["position"].startswith("front-right")  # HEXA/X motor 5 sits at +30 deg
    assert side["checks"]["max_tilt_deg"] < 20
    msgs = _read(path)
    servo = _by_type(msgs, "SERVO_OUTPUT_RAW")
    t = np.array([m._timestamp for m in servo]) - side["time"]["first_tlog"]
    pwm = np.array([[getattr(m, f"servo{i}_raw") for i in range(1, 7)] for m in servo], float)
    before = (t > 4.0) & (t < 6.0)
    after = (t > 7.0) & (t < side["time"]["landing_start_s"])
    others = pwm[:, [0, 1, 2, 3]].mean(axis=1)
    assert abs((pwm[before, 4] - others[before]).mean()) < 15
    assert (pwm[after, 4] - others[after]).mean() > 30  # the weak rotor is pushed harder
    assert (pwm[after, 5] - others[after]).mean() < -30  # motor 6 (-150 deg) sits opposite it


def test_fault_rotor_must_exist_on_the_frame(tmp_path, capsys):
    rc = main(["simulate", "-o", str(tmp_path / "x.tlog"), "--frame", "hexa", "--scenario",
               "motor-degradation", "--fault-rotor", "7", "--fault-onset", "5"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "1..6" in err
    rc = main(["simulate", "-o", str(tmp_path / "x.tlog"), "--frame", "dodeca"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "dodeca" in err and "octa" in err


# ------------------------------------------------------------------------------- stream rates, noise


def _hover_record(duration=10.0, hz=100.0):
    from mdk_mav.sim.flight import FlightRecord

    t = np.arange(0.0, duration, 1.0 / hz)
    n = len(t)
    z = np.zeros((n, 3))
    pos = z.copy()
    pos[:, 2] = 2.0
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    return FlightRecord(t=t, pos=pos, vel=z.copy(), quat=quat, rates=z.copy(), rotor=np.full((n, 4), 500.0),
                        u=np.full((n, 4), 0.5), armed=np.ones(n, bool), wind=z.copy(), ref=pos.copy(),
                        voltage=np.full(n, 12.0), current=np.full(n, 5.0), soc=np.ones(n),
                        omega_max=np.full(n, 1000.0))


def _write(tmp_path, name, **kw):
    from mdk_mav.sim.mavwriter import Timing, write_tlog

    out = tmp_path / f"{name}.tlog"
    stats = write_tlog(_hover_record(), out, seed=7, timing=Timing(epoch0=1.7e9, boot_offset_s=20.0), **kw)
    return out, stats


def test_stream_rates_override_some_streams_and_defaults_keep_the_bytes(tmp_path):
    from mdk_mav.sim.mavwriter import STREAM_HZ

    base, s0 = _write(tmp_path, "base")
    same, _ = _write(tmp_path, "same", stream_hz={})
    assert same.read_bytes() == base.read_bytes() and s0["stream_hz"] == STREAM_HZ
    slow, s1 = _write(tmp_path, "slow", stream_hz={"ATTITUDE": 40.0, "LOCAL_POSITION_NED": 20.0,
                                                   "SERVO_OUTPUT_RAW": 25.0})
    msgs = _read(slow)
    dur = 10.0
    expect = (("ATTITUDE", 40), ("LOCAL_POSITION_NED", 20), ("SERVO_OUTPUT_RAW", 25), ("HEARTBEAT", 1))
    for name, hz in expect:
        assert abs(len(_by_type(msgs, name)) - hz * dur) <= 2, name
        assert s1["counts"][name] == len(_by_type(msgs, name))
    t = np.array([m._timestamp for m in _by_type(msgs, "LOCAL_POSITION_NED")])
    assert 0.045 < np.median(np.diff(t)) < 0.055  # 20 Hz


def test_noise_scale_multiplies_every_sigma(tmp_path):
    from mdk_mav.sim.mavwriter import scaled_noise

    quiet, _ = _write(tmp_path, "quiet", noise=scaled_noise(0.0))
    loud, stats = _write(tmp_path, "loud", noise=scaled_noise(4.0))
    assert stats["noise"]["pos_xy_m"] == pytest.approx(0.04)
    assert stats["noise"]["att_rad"] == pytest.approx(0.008)

    def north(path):
        return np.array([m.x for m in _by_type(_read(path), "LOCAL_POSITION_NED")])

    assert np.all(north(quiet) == 0.0)  # the hover record holds x = 0: only noise moves it
    assert 0.03 < north(loud).std() < 0.05


@pytest.mark.parametrize("field, value, needle", [
    ("stream_hz", {"GPS_RAW_INT": 5.0}, "unknown stream 'GPS_RAW_INT'"),
    ("stream_hz", {"ATTITUDE": 0.0}, "ATTITUDE rate 0 Hz is outside"),
    ("noise_scale", -1.0, "noise scale must be within 0..50"),
])
def test_bad_stream_rates_and_noise_are_one_line_errors(tmp_path, field, value, needle):
    from mdk_mav.errors import MdkError
    from mdk_mav.sim.scenario import SimRequest, validate

    req = SimRequest(scenario="nominal", duration=20, seed=1, output=tmp_path / "x.tlog", **{field: value})
    with pytest.raises(MdkError, match=needle):
        validate(req)


def test_wind_magnitude_is_metres_per_second_and_the_others_a_fraction(tmp_path):
    from mdk_mav.errors import MdkError
    from mdk_mav.sim.scenario import SimRequest, validate

    def req(scenario, mag):
        return SimRequest(scenario=scenario, duration=60, seed=1, output=tmp_path / "x.tlog",
                          fault_onset=20.0, fault_magnitude=mag)

    validate(req("wind", 5.0))  # the help's "wind: mean m/s"; 5 m/s used to be refused as > 0.9
    with pytest.raises(MdkError, match=r"within \(0, 15\) m/s for wind, got 20"):
        validate(req("wind", 20.0))
    with pytest.raises(MdkError, match=r"within \(0, 0.9\) for motor-degradation"):
        validate(req("motor-degradation", 5.0))


# ------------------------------------------------------------------ the control loop's streams (issue 21)


def test_euler_to_quaternion_hand_checked_and_inverse_of_euler_zyx():
    h = math.sqrt(0.5)
    np.testing.assert_allclose(frames.euler_to_quat_wxyz([math.pi / 2, 0, 0]), [h, h, 0, 0], atol=1e-12)
    np.testing.assert_allclose(frames.euler_to_quat_wxyz([0, 0, math.pi / 2]), [h, 0, 0, h], atol=1e-12)
    e = np.array([[-0.4, 0.3, -2.0], [0.1, -0.2, 3.0]])
    q = frames.euler_to_quat_wxyz(e)
    R = frames.quat_to_matrix(q[:, [1, 2, 3, 0]])  # quat_to_matrix is scalar-last
    np.testing.assert_allclose(frames.euler_zyx(R), e, atol=1e-12)


@pytest.fixture(scope="module")
def with_control(tmp_path_factory):
    return _sim(tmp_path_factory.mktemp("simctl"), "ctl", "--scenario", "nominal", "--control-rates", "20,10")


def test_control_streams_are_off_by_default(nominal):
    path, side = nominal
    names = {m.get_type() for m in _read(path)}
    assert not names & {"ATTITUDE_TARGET", "NAV_CONTROLLER_OUTPUT"}
    assert "ATTITUDE_TARGET" not in side["stream_hz"] and "ATTITUDE_TARGET" not in side["messages"]


def test_control_streams_carry_the_controllers_target_and_leave_other_messages(nominal, with_control):
    path, side = with_control
    msgs = _read(path)
    dur = side["duration_s"]
    at, nav = _by_type(msgs, "ATTITUDE_TARGET"), _by_type(msgs, "NAV_CONTROLLER_OUTPUT")
    assert abs(len(at) - 20 * dur) <= 2 and abs(len(nav) - 10 * dur) <= 2
    assert side["messages"]["ATTITUDE_TARGET"] == len(at) and side["stream_hz"]["NAV_CONTROLLER_OUTPUT"] == 10
    assert "--control-rates 20,10" in side["command"]
    seq = np.array([m.get_seq() for m in msgs])
    assert np.all(np.diff(seq) % 256 == 1)  # one sequence through the file, the new frames included
    # the quaternion is a unit [w x y z] and says the same roll / pitch as NAV_CONTROLLER_OUTPUT (degrees)
    q = np.array([m.q for m in at])
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6)
    e = frames.euler_zyx(frames.quat_to_matrix(q[:, [1, 2, 3, 0]]))
    t_at = np.array([m._timestamp for m in at])  # NAV_CONTROLLER_OUTPUT has no time field: reception time
    t_nav = np.array([m._timestamp for m in nav])
    j = np.clip(np.searchsorted(t_at, t_nav), 0, len(at) - 1)
    close = np.abs(t_at[j] - t_nav) < 0.004  # the same 10 ms controller step
    assert close.sum() > 5
    roll_nav = np.array([m.nav_roll for m in nav])
    assert np.max(np.abs(np.degrees(e[j[close], 0]) - roll_nav[close])) < 1.0
    # airborne, the target leads the attitude the vehicle then has (hover-ish flight: within a few degrees)
    att = _by_type(msgs, "ATTITUDE")
    t_att = np.array([m._timestamp for m in att])
    armed = np.array([m.thrust for m in at]) > 0.2
    k = np.clip(np.searchsorted(t_att, t_at[armed]), 0, len(att) - 1)
    pitch_att = np.array([att[i].pitch for i in k])
    assert np.median(np.abs(e[armed, 1] - pitch_att)) < math.radians(3)
    assert 0.2 < np.median(np.array([m.thrust for m in at])[armed]) < 0.6  # hover near mid-throttle
    # every message the default flight has is there with the same fields (only sequence numbers moved)
    base = [m for m in _read(nominal[0])]
    mine = [m for m in msgs if m.get_type() not in ("ATTITUDE_TARGET", "NAV_CONTROLLER_OUTPUT")]
    assert len(base) == len(mine)
    for a, b in zip(base, mine, strict=True):
        assert a.get_type() == b.get_type() and a.get_payload() == b.get_payload()


def test_control_rates_flag_checks_its_values(tmp_path, capsys):
    rc = main(["simulate", "-o", str(tmp_path / "x.tlog"), "--control-rates", "20"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "--control-rates" in err
