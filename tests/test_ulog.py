"""PX4 ULog (.ulg) through detection, pyulog, the assembler and the CLI."""

from __future__ import annotations

import contextlib
import io
import json
import math
from pathlib import Path

import numpy as np
import onboardgen
import pytest

from mdk_mav.cli import main
from mdk_mav.config import Config
from mdk_mav.errors import InputError
from mdk_mav.sources.detect import detect
from mdk_mav.sources.onboard import quat_to_euler
from mdk_mav.state.inspect import inspect_log
from mdk_mav.state.logs import assemble_log, plan_log

PX4 = Path(__file__).resolve().parents[2] / "shared" / "logs" / "px4"
PX4_FILES = sorted(PX4.glob("*.ulg")) if PX4.is_dir() else []


def _cli(*args: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(list(args))
    return rc, out.getvalue(), err.getvalue()


def test_quaternion_to_euler_round_trip():
    rng = np.random.default_rng(0)
    e = np.column_stack([rng.uniform(-3, 3, 200), rng.uniform(-1.5, 1.5, 200), rng.uniform(-3, 3, 200)])
    q = np.array([onboardgen.euler_to_quat(*row) for row in e])
    np.testing.assert_allclose(quat_to_euler(q), e, atol=1e-9)


@pytest.mark.parametrize("motors", ["outputs", "motors"])
def test_ulog_assembles_to_the_flight(tmp_path, motors):
    p = tmp_path / "f.ulg"
    p.write_bytes(onboardgen.ulog_bytes(duration_s=20, motors=motors))
    assert detect(p).kind == "ulog"
    s = assemble_log(p, Config().state)
    (seg,) = s.segments
    assert s.rate_hz == 10.0 and len(seg) == 200
    tr = onboardgen.truth(seg.t)
    np.testing.assert_allclose(seg.X[:, :4], (tr["pwm"] - 1000.0) / 1000.0, atol=1e-6)
    np.testing.assert_allclose(seg.X[:, 4:7], np.column_stack([tr["pn"], tr["pe"], tr["pd"]]), atol=1e-5)
    np.testing.assert_allclose(seg.X[:, 7], np.deg2rad(tr["roll"]), atol=1e-5)
    np.testing.assert_allclose(seg.X[:, 8], np.deg2rad(tr["pitch"]), atol=1e-5)
    yaw0 = (math.radians(tr["yaw"][0]) + math.pi) % (2 * math.pi) - math.pi
    np.testing.assert_allclose(np.diff(seg.X[:, 9]), np.deg2rad(20.0 * 0.1), atol=1e-5)  # unwrapped
    assert seg.X[0, 9] == pytest.approx(yaw0, abs=1e-5)


def test_outputs_instance_choice_and_frame(tmp_path):
    """Instance 1 of actuator_outputs is idle in the generator: instance 0 drives the motors."""
    p = tmp_path / "f.ulg"
    p.write_bytes(onboardgen.ulog_bytes(duration_s=5))
    r = inspect_log(p, Config().state)
    assert r["fields"]["m1"]["source"].startswith("actuator_outputs[0].output[0]")
    assert any("instance 0 used" in n for n in r["assembly"]["notes"])
    assert r["frame"] == {"motors": 4, "source": "MAV_TYPE=2"}
    assert r["armed_s"] == pytest.approx(4.0, abs=1.01)  # armed from the status at 1.5 s (1 Hz) to the end
    q = tmp_path / "m.ulg"
    q.write_bytes(onboardgen.ulog_bytes(duration_s=5, motors="motors"))
    assert plan_log(q, Config().state)["frame"] == {"motors": 4, "source": "CA_ROTOR_COUNT=4"}


def test_ulog_without_the_topics(tmp_path):
    p = tmp_path / "status_only.ulg"
    p.write_bytes(onboardgen.ulog_bytes(duration_s=5, topics=("vehicle_status",)))
    with pytest.raises(InputError, match="no vehicle_attitude topic"):
        assemble_log(p, Config().state)
    rc, out, _ = _cli("inspect", str(p))
    assert rc == 0 and "cannot assemble the state: no vehicle_attitude topic" in out
    rc, _, err = _cli("replay", str(p), "-o", str(tmp_path / "o"))
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "no vehicle_attitude topic" in err


def test_ulog_named_tlog_read_by_content(tmp_path):
    p = tmp_path / "flight.tlog"
    p.write_bytes(onboardgen.ulog_bytes(duration_s=5))
    rc, out, _ = _cli("inspect", str(p))
    assert rc == 0
    assert "format      PX4 ULog (.ulg)" in out and "the content is a PX4 ULog" in out


def test_train_on_ulog_and_bin(tmp_path):
    """train takes onboard logs like tlogs (all on the first file's grid)."""
    a = tmp_path / "a.ulg"
    a.write_bytes(onboardgen.ulog_bytes(duration_s=40))
    b = tmp_path / "b.bin"
    b.write_bytes(onboardgen.dataflash_bytes(duration_s=40))
    rc, out, err = _cli("train", str(a), str(b), "-o", str(tmp_path / "m.pt"), "--model", "dmdc", "--json",
                        "--no-progress")
    assert rc == 0, err
    r = json.loads(out)
    assert r["rate_hz"] == 10.0


@pytest.mark.skipif(not PX4_FILES, reason="../shared/logs/px4 not present")
def test_every_px4_log():
    cfg = Config().state
    for p in PX4_FILES:
        r = inspect_log(p, cfg)
        assert r["format"] == "ulog" and r["assembly"]["assemblable"], p.name
        s = assemble_log(p, cfg)
        assert s.n_samples >= 50, p.name
    r = inspect_log(PX4 / "cubeorange_short.ulg", cfg)
    assert r["fields"]["m1"]["source"].startswith("actuator_outputs[0]")
    assert r["airborne_s"] == pytest.approx(1.15, abs=0.2)
    r = inspect_log(PX4 / "sitl_px4_events.ulg", cfg)
    assert r["fields"]["m1"]["source"].startswith("actuator_motors.control[0]")
    assert r["frame"] == {"motors": 4, "source": "CA_ROTOR_COUNT=4"}
    assert inspect_log(PX4 / "auav_x21_bench_disarmed.ulg", cfg)["armed_s"] == 0.0
