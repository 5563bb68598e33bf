"""state.motor_channels: auto - N from the vehicle's frame (sources/frame.py), offline and at the daemon's
link-up over real UDP; export-state and summary.json name the N motors."""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path

import mavgen
import numpy as np
import pytest
from pymavlink import mavutil

from mdk_mav import config, layout
from mdk_mav.errors import ConfigError, InputError
from mdk_mav.model import checkpoint
from mdk_mav.sources import frame
from mdk_mav.state.logs import assemble_log, plan_log

ROOT = Path(__file__).resolve().parents[1]
HEXA, OCTA, QUAD = ROOT / "tlogs" / "sample_hexa.tlog", ROOT / "tlogs" / "sample_octa.tlog", \
    ROOT / "tlogs" / "sample_short.tlog"
MAV = mavutil.mavlink


def test_config_auto_is_the_default_and_is_validated():
    assert config.Config().state.motor_channels == "auto"
    six = [1, 2, 3, 4, 5, 6]
    assert config.from_dict({"state": {"motor_channels": six}}).state.motor_channels == six
    with pytest.raises(ConfigError, match=r"^config: state.motor_channels: expected 'auto' or a list"):
        config.from_dict({"state": {"motor_channels": "hexa"}})
    with pytest.raises(ConfigError, match=r"^config: state.motor_channels"):
        config.from_dict({"state": {"motor_channels": 6}})
    with pytest.raises(ConfigError, match=r"^config: state.motor_channels: need 4 to 8 distinct"):
        config.from_dict({"state": {"motor_channels": [1, 2, 3]}})


def test_decide_hand_checked():
    assert frame.declared_by_mav_type(MAV.MAV_TYPE_HEXAROTOR) == (6, "HEARTBEAT MAV_TYPE_HEXAROTOR")
    assert frame.declared_by_mav_type(None) == (None, "no autopilot HEARTBEAT")
    d = frame.decide(8, "FRAME_CLASS=3", "x.bin")
    assert (d["motors"], d["channels"], d["from"], d["warning"], d["refusal"]) == (
        8, [1, 2, 3, 4, 5, 6, 7, 8], "FRAME_CLASS=3", None, None)
    d = frame.decide(None, "HEARTBEAT MAV_TYPE_GENERIC", "x.tlog")
    assert d["motors"] == 4 and d["from"] == "default (HEARTBEAT MAV_TYPE_GENERIC)"
    assert "4 motors assumed" in d["warning"] and "state.motor_channels" in d["warning"]
    for n, declared in ((3, "HEARTBEAT MAV_TYPE_TRICOPTER"), (12, "HEARTBEAT MAV_TYPE_DODECAROTOR"),
                        (2, "HEARTBEAT MAV_TYPE_COAXIAL")):
        r = frame.decide(n, declared, "x.tlog")["refusal"]
        assert r.startswith(f"x.tlog: the vehicle has {n} rotor(s) ({declared})")
        assert "state.motor_channels" in r
        with pytest.raises(InputError):
            frame.require(frame.decide(n, declared, "x.tlog"))
    cfg = config.from_dict({"state": {"motor_channels": [5, 6, 7, 8]}}).state
    assert frame.resolve(cfg, 6, "HEARTBEAT MAV_TYPE_HEXAROTOR", "x")[1]["channels"] == [5, 6, 7, 8]  # wins


@pytest.mark.parametrize("path,n,mav", [(HEXA, 6, "HEXAROTOR"), (OCTA, 8, "OCTOROTOR"),
                                        (QUAD, 4, "QUADROTOR")])
def test_sample_tlogs_give_their_motors(path, n, mav):
    cfg = config.Config().state
    plan = plan_log(path, cfg)
    assert plan["mav_type"] == getattr(MAV, f"MAV_TYPE_{mav}") and plan["frame"]["motors"] == n
    s = assemble_log(path, cfg)
    assert s.segments[0].X.shape[1] == layout.state_dim(n)
    assert s.motor_channels == list(range(1, n + 1)) and s.motors_from == f"HEARTBEAT MAV_TYPE_{mav}"
    # every motor moves in flight: channel 5/6 are really read, not zeros
    assert (np.ptp(s.segments[0].X[:, :n], axis=0) > 0.05).all()
    # an explicit list still wins
    s4 = assemble_log(path, config.from_dict({"state": {"motor_channels": [1, 2, 3, 4]}}).state)
    assert s4.segments[0].X.shape[1] == 10 and s4.motors_from == "state.motor_channels"


def test_tricopter_and_generic_tlogs(tmp_path):
    tri = mavgen.sample_flight(tmp_path / "tri.tlog", 6.0, vehicle_type=MAV.MAV_TYPE_TRICOPTER)
    with pytest.raises(InputError, match=r"^tri.tlog: the vehicle has 3 rotor\(s\) \(HEARTBEAT "
                                         r"MAV_TYPE_TRICOPTER\); mdk-mav models 4 to 8 motors"):
        assemble_log(tri, config.Config().state)
    gen = mavgen.sample_flight(tmp_path / "gen.tlog", 6.0, vehicle_type=MAV.MAV_TYPE_GENERIC)
    s = assemble_log(gen, config.Config().state)
    assert s.segments[0].X.shape[1] == 10 and s.motors_from == "default (HEARTBEAT MAV_TYPE_GENERIC)"
    assert any("4 motors assumed" in w for w in s.warnings)


def _cli(capsys, *argv):
    from mdk_mav.cli import main

    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def test_quad_model_refuses_the_hexa_in_replay_with_one_line(tmp_path, capsys):
    """A quad model named with --model refuses a hexa; without --model the generic twin runs it."""
    rc, out, err = _cli(capsys, "replay", HEXA, "-o", tmp_path / "g", "--no-plot", "-q", "--no-evolve")
    assert rc == 0, err
    s = json.loads((tmp_path / "g" / "summary.json").read_text())
    assert s["model"]["kind"] == "generic" and s["model"]["n_motors"] == 6
    assert s["generic"]["why"] == "the bundled model is for 4 motors, this vehicle has 6"
    rc, out, err = _cli(capsys, "replay", HEXA, "-o", tmp_path / "o", "--no-plot", "-q", "--no-evolve",
                        "--model", checkpoint.default_model_path())
    assert rc == 2
    assert err.strip().splitlines() == [
        f"mdk-mav: error: model {checkpoint.default_model_path()} is for 4 motors, the log's vehicle "
        f"(HEARTBEAT MAV_TYPE_HEXAROTOR) has 6: train a model for this frame with "
        f"`mdk-mav train {HEXA} -o model.pt`"]


def test_export_state_names_n_motor_columns(tmp_path, capsys):
    rc, _, err = _cli(capsys, "export-state", HEXA, "-o", tmp_path / "s.csv", "--no-progress")
    assert rc == 0 and "6 motors (HEARTBEAT MAV_TYPE_HEXAROTOR)" in err
    with open(tmp_path / "s.csv") as fh:
        rows = list(csv.reader(fh))
    extras = [f for g in ("rates", "velocity") for f in layout.EXTRA_GROUPS[g]]  # what the simulator streams
    assert rows[0][:14] == ["t", "segment", *layout.state_fields(6)] and len(rows[1]) == len(rows[0])
    assert [c for c in rows[0][14:] if c in extras] == extras
    rc, _, _ = _cli(capsys, "export-state", HEXA, "-o", tmp_path / "s.npz", "--no-progress")
    z = np.load(tmp_path / "s.npz")
    assert list(z["fields"]) == list(layout.state_fields(6)) and z["X"].shape[1] == 12
    assert list(z["motor_channels"]) == [1, 2, 3, 4, 5, 6]
    assert str(z["motors_from"]) == "HEARTBEAT MAV_TYPE_HEXAROTOR"


def test_summary_input_block(tmp_path, capsys):
    rc, _, err = _cli(capsys, "replay", QUAD, "-o", tmp_path / "o", "--no-plot", "-q", "--no-evolve")
    assert rc == 0, err
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["input"] == str(QUAD)  # the path, as before
    b = s["input_log"]
    assert b == {"format": "tlog", "motors": 4, "motor_channels": [1, 2, 3, 4],
                 "motors_from": "HEARTBEAT MAV_TYPE_QUADROTOR", "grid_rate_hz": 30.303,
                 "model_rate_hz": 30.303,
                 "slowest_stream_hz": b["slowest_stream_hz"], "resampled": False, "rate_forced": False}
    assert b["slowest_stream_hz"] == pytest.approx(30.303, rel=0.01)  # LOCAL_POSITION_NED at 30 Hz


# ---- the daemon at link-up, over real UDP ------------------------------------------------------------------


def test_daemon_refuses_a_hexa_at_link_up_and_stays_up(tmp_path):
    """auto + the bundled quad model given with --model (without it the generic twin takes over:
    tests/test_daemon.py) + a fake hexa (HEARTBEAT MAV_TYPE_HEXAROTOR) over UDP: one
    frame_mismatch line, an ERROR STATUSTEXT to the GCS, no twin step, the process alive until SIGTERM
    (exit 0). link.stream_hz 10 is raised to the model's 30.303 Hz in the stream request."""
    from daemonkit import Gcs, daemon, vehicle, write_cfg

    port, gport = mavgen.free_udp_port(), mavgen.free_udp_port()
    cfg = write_cfg(tmp_path / "cfg.yaml", tmp_path / "state", link={"stream_hz": 10.0},
                    gcs={"extra_output": f"udpout:127.0.0.1:{gport}"})
    gcs = Gcs(gport)
    d = daemon(cfg, f"udpin:127.0.0.1:{port}", model=checkpoint.default_model_path())
    v = None
    try:
        d.wait_event("link_connecting", timeout=30)
        v = vehicle(HEXA, f"udpout:127.0.0.1:{port}", "--speed", 2, "--start-delay", 0.3,
                    "--mav-type", MAV.MAV_TYPE_HEXAROTOR, "--start-at", 5, "--end-at", 15)
        d.wait_event("link_up", timeout=15)
        e = d.wait_event("frame_mismatch", timeout=15)
        cmd = v.wait_event("command", which="out", timeout=15, command=MAV.MAV_CMD_SET_MESSAGE_INTERVAL)
        v.wait_event("done", which="out", timeout=30)
        time.sleep(1.0)
        alive = d.p.poll() is None
        rc = d.stop()
    finally:
        d.kill()
        if v is not None:
            v.kill()
        gcs.close()
    assert alive and rc == 0
    assert e["level"] == "error" and e["error"] == (
        f"model {checkpoint.default_model_path()} is for 4 motors, the vehicle has 6 (HEARTBEAT "
        "MAV_TYPE_HEXAROTOR): the twin is off; train a 6-motor model (mdk-mav train LOG -o model.pt) and run "
        "with --model, or set state.motor_channels")
    events = d.events()
    assert len([x for x in events if x.get("event") == "frame_mismatch"]) == 1
    assert not [x for x in events if x.get("event") in ("twin_step_failed", "twin_stalled")]
    assert (MAV.MAV_SEVERITY_ERROR, "MDK: model 4 motors, vehicle has 6: twin off") in \
        [(s, t) for _, s, t in gcs.texts()]
    assert gcs.named() == []  # the twin never stepped: no MDK_CRED
    assert cmd["param2"] == pytest.approx(1e6 / 30.303, rel=1e-3)  # >= the model's rate, not 10 Hz
    req = [x for x in events if x.get("event") == "streams_requested"]
    assert req and req[0]["because"] == "the model's grid rate (above link.stream_hz)"
