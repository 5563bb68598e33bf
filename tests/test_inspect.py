"""`mdk-mav inspect` and `export-state` through the real CLI entry point, including bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import mavgen
import numpy as np
import pytest

from mdk_mav.cli import main
from mdk_mav.state.inspect import armed_seconds, find_gaps


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    return mavgen.sample_flight(tmp_path_factory.mktemp("f") / "flight.tlog", duration_s=10, rate_hz=20)


def run(capsys, *argv):
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def test_pure_helpers():
    assert armed_seconds([(0, True), (1, True), (2, False), (3, True), (20, False)]) == 2.0 + 5.0
    assert find_gaps([0, 0.5, 3.0, 3.2], 1.0) == [(0.5, 2.5)]


def test_inspect_json(capsys, flight):
    rc, out, err = run(capsys, "inspect", str(flight), "--json")
    assert rc == 0
    r = json.loads(out)
    assert r["messages"]["ATTITUDE"]["count"] == 200
    assert r["messages"]["ATTITUDE"]["rate_hz"] == pytest.approx(20, rel=0.02)
    assert r["vehicle"] == {"sysid": 1, "compid": 1, "type": "MAV_TYPE_QUADROTOR",
                            "autopilot": "MAV_AUTOPILOT_ARDUPILOTMEGA"}
    assert r["armed_s"] == pytest.approx(9.0, abs=0.1)  # 10 heartbeats, 1 s apart, all armed
    assert r["duration_s"] == pytest.approx(9.95, abs=0.01)
    assert {(s["sysid"], s["compid"]) for s in r["sources"]} == {(1, 1), (255, 190)}
    assert all(f["available"] for f in r["fields"].values())
    assert r["fields"]["x"]["source"] == "LOCAL_POSITION_NED.x"
    assert r["assembly"]["rate_hz"] == 20.0 and r["assembly"]["position_source"] == "local"
    assert r["bytes_unreadable"] == 0 and r["warnings"] == []
    assert r["format"] == "tlog" and r["format_name"] == "MAVLink telemetry log (.tlog)"
    assert r["frame"] == {"motors": 4, "source": "HEARTBEAT type MAV_TYPE_QUADROTOR"}


def test_tlog_is_found_by_content_whatever_its_name(capsys, tmp_path, flight):
    """A tlog called .bin is still a tlog (and inspect says the extension is wrong); an unknown file is
    one line naming the bytes it starts with."""
    p = tmp_path / "flight.bin"
    p.write_bytes(flight.read_bytes())
    rc, out, _ = run(capsys, "inspect", str(p), "--json")
    r = json.loads(out)
    assert rc == 0 and r["format"] == "tlog" and "not what the extension .bin suggests" in r["warnings"][0]
    q = tmp_path / "notes.txt"
    q.write_text("hello, this is not a flight log\n")
    rc, _, err = run(capsys, "inspect", str(q))
    assert rc == 2 and err.strip() == (f"mdk-mav: error: {q}: not a recognised log (starts with bytes "
                                       "68 65 6c 6c 6f 2c 20 74); expected a .tlog, an ArduPilot DataFlash "
                                       ".bin/.log or a PX4 .ulg")


def test_inspect_table(capsys, flight):
    rc, out, _ = run(capsys, "inspect", str(flight))
    assert rc == 0
    assert "ATTITUDE" in out and "MAV_TYPE_QUADROTOR" in out and "median rate of the slowest" in out


def test_export_csv_and_npz(capsys, flight, tmp_path):
    rc, _, err = run(capsys, "export-state", str(flight), "-o", str(tmp_path / "s.csv"))
    assert rc == 0, err
    lines = (tmp_path / "s.csv").read_text().splitlines()
    # the state, then the extra signals the tlog has: ATTITUDE's body rates, LOCAL_POSITION_NED's velocity
    assert lines[0] == "t,segment,m1,m2,m3,m4,x,y,z,roll,pitch,yaw,p,q,r,vn,ve,vd"
    rc, _, err = run(capsys, "export-state", str(flight), "-o", str(tmp_path / "s.npz"))
    assert rc == 0, err
    d = np.load(tmp_path / "s.npz")
    assert set(d.files) == {"t", "X", "segment", "fields", "rate_hz", "position_source", "motor_channels",
                            "motors_from", "E", "extra_fields", "extras", "missing"}
    assert d["X"].shape == (len(lines) - 1, 10) and np.isfinite(d["X"]).all()
    assert str(d["position_source"]) == "local" and float(d["rate_hz"]) == 20.0
    assert list(d["fields"]) == ["m1", "m2", "m3", "m4", "x", "y", "z", "roll", "pitch", "yaw"]
    assert list(d["extras"]) == ["rates", "velocity"] and d["E"].shape == (len(lines) - 1, 12)
    assert list(d["extra_fields"][3:6]) == ["p", "q", "r"] and np.isnan(d["E"][:, 0:3]).all()
    csv = np.loadtxt(tmp_path / "s.csv", delimiter=",", skiprows=1)
    assert np.allclose(csv[:, 2:12], d["X"], atol=1e-6) and np.allclose(csv[:, 0], d["t"], atol=1e-5)
    assert np.allclose(csv[:, 12:15], d["E"][:, 3:6], atol=1e-6)
    assert np.allclose(csv[:, 15:18], d["E"][:, 9:12], atol=1e-6)


def bad_files(tmp_path, flight):
    good = flight.read_bytes()
    recs = mavgen.flight_records(5, 10)
    (tmp_path / "dir.tlog").mkdir()
    (tmp_path / "empty.tlog").write_bytes(b"")
    (tmp_path / "text.tlog").write_text("hello\n" * 100)
    (tmp_path / "garbage.tlog").write_bytes(np.random.default_rng(0).bytes(5000))
    mavgen.write_tlog(tmp_path / "noservo.tlog", [r for r in recs if r[1].get_type() != "SERVO_OUTPUT_RAW"])
    mavgen.write_tlog(tmp_path / "noatt.tlog", [r for r in recs if r[1].get_type() != "ATTITUDE"])
    (tmp_path / "trunc.tlog").write_bytes(good[: len(good) // 2 + 7])
    return {"missing.tlog": "no such file", "dir.tlog": "directory", "empty.tlog": "empty",
            "text.tlog": "no MAVLink", "garbage.tlog": "", "noservo.tlog": "SERVO_OUTPUT_RAW",
            "noatt.tlog": "ATTITUDE"}


def test_bad_input_one_line_exit_2(capsys, tmp_path, flight):
    for name, words in bad_files(tmp_path, flight).items():
        rc, _, err = run(capsys, "export-state", str(tmp_path / name), "-o", str(tmp_path / "o.csv"))
        assert rc == 2, (name, err)
        assert len(err.strip().splitlines()) == 1 and err.startswith("mdk-mav: error: "), (name, err)
        assert words in err, (name, err)
        assert "Traceback" not in err


def test_damaged_log_warns_how_much_was_lost(capsys, tmp_path, flight):
    bad_files(tmp_path, flight)
    rc, _, err = run(capsys, "export-state", str(tmp_path / "trunc.tlog"), "-o", str(tmp_path / "o.npz"))
    assert rc == 0 and "bytes unreadable" in err
    good = bytearray(flight.read_bytes())
    good[5000:5400] = bytes(400)
    (tmp_path / "hole.tlog").write_bytes(bytes(good))
    rc, out, err = run(capsys, "inspect", "--json", str(tmp_path / "hole.tlog"))
    assert rc == 0
    r = json.loads(out)
    assert 400 <= r["bytes_unreadable"] < 600 and "unreadable" in r["warnings"][0]


def test_bad_output_name(capsys, tmp_path, flight):
    rc, _, err = run(capsys, "export-state", str(flight), "-o", str(tmp_path / "s.txt"))
    assert rc == 2 and "use .csv or .npz" in err


def test_subprocess_inspect(flight, mdk_mav_exe):
    # `python -m mdk_mav` and the console script, as README calls them: by path, no venv activated
    r = subprocess.run([sys.executable, "-m", "mdk_mav", "inspect", "--json", str(flight)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["vehicle"]["sysid"] == 1
    r = subprocess.run([str(mdk_mav_exe), "inspect", str(flight) + ".nope"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "no such file" in r.stderr
