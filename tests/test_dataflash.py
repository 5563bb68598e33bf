"""ArduPilot DataFlash logs (.bin, text .log) through detection, the reader, the assembler and the CLI."""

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
from mdk_mav.state.inspect import inspect_log
from mdk_mav.state.logs import assemble_log, plan_log

ERLE = Path(__file__).resolve().parents[2] / "shared" / "logs" / "ardupilot_erle"
ERLE_FILES = sorted(ERLE.glob("*.[bB][iI][nN]")) if ERLE.is_dir() else []


def _cli(*args: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(list(args))
    return rc, out.getvalue(), err.getvalue()


def _expected(t: np.ndarray) -> np.ndarray:
    """The state the generator's flight has at grid times ``t`` (ATT/XKF1 at 50 Hz hold the grid point
    itself: it is a record time)."""
    tr = onboardgen.truth(t)
    yaw = np.unwrap(np.deg2rad(tr["yaw"]))
    yaw = yaw - yaw[0] + ((math.radians(tr["yaw"][0]) + math.pi) % (2 * math.pi) - math.pi)
    return np.column_stack([(tr["pwm"] - 1000.0) / 1000.0, tr["pn"], tr["pe"], tr["pd"],
                            np.deg2rad(tr["roll"]), np.deg2rad(tr["pitch"]), yaw])


@pytest.mark.parametrize("legacy", [False, True], ids=["modern", "copter33"])
def test_bin_assembles_to_the_flight(tmp_path, legacy):
    p = tmp_path / "f.bin"
    p.write_bytes(onboardgen.dataflash_bytes(duration_s=20, legacy=legacy))
    assert detect(p).kind == "dataflash"
    s = assemble_log(p, Config().state)
    assert s.rate_hz == 10.0 and s.position_source == "local"
    (seg,) = s.segments
    # RCOU at 10 Hz is the slowest stream: grid points are RCOU record times, 0.5 .. 20.4 s
    assert seg.t[0] == pytest.approx(0.5) and len(seg) == 200
    np.testing.assert_allclose(seg.X, _expected(seg.t), atol=2e-4)  # ATT is in centidegrees
    assert any("mixed rates" in w for w in s.warnings)
    assert not any("going back in time" in w for w in s.warnings)


def test_core_1_and_ekf_choice(tmp_path):
    """XKF1 core 1 sits 100 m away in the generator: only core 0 may reach the state."""
    p = tmp_path / "f.bin"
    p.write_bytes(onboardgen.dataflash_bytes(duration_s=5))
    X = assemble_log(p, Config().state).segments[0].X
    assert np.abs(X[:, 4]).max() < 1.0
    r = inspect_log(p, Config().state)
    assert r["fields"]["x"]["source"] == "XKF1.PN (core 0)"


def test_text_log_matches_binary_values(tmp_path):
    p = tmp_path / "f.log"
    p.write_text(onboardgen.dataflash_text(duration_s=10))
    assert detect(p).kind == "dataflash-text"
    s = assemble_log(p, Config().state)
    assert s.rate_hz == 5.0
    seg = s.segments[0]
    np.testing.assert_allclose(seg.X, _expected(seg.t), atol=2e-4)


def test_plan_and_inspect_report_frame_and_arming(tmp_path):
    p = tmp_path / "f.bin"
    p.write_bytes(onboardgen.dataflash_bytes(duration_s=10))
    plan = plan_log(p, Config().state)
    assert plan["format"] == "dataflash"
    assert plan["frame"] == {"motors": 4, "source": "FRAME_CLASS=1, FRAME_TYPE=1"}
    assert plan["stream_rates"] == {"motors": pytest.approx(10.0), "position": pytest.approx(50.0),
                                    "attitude": pytest.approx(50.0)}
    rc, out, _ = _cli("inspect", str(p), "--json")
    assert rc == 0
    r = json.loads(out)
    assert r["format"] == "dataflash" and r["frame"]["motors"] == 4
    assert r["armed_s"] == pytest.approx(10.5 - 1.0, abs=0.05)  # EV ARMED at 1 s, log ends at 10.48 s
    assert r["messages"]["ATT"]["count"] == 500
    assert r["assembly"]["assemblable"] and r["assembly"]["rate_hz"] == 10.0
    assert "grid 10 Hz from the slowest stream (motors 10 Hz)" in r["assembly"]["rate_note"]
    p33 = tmp_path / "old.bin"
    p33.write_bytes(onboardgen.dataflash_bytes(duration_s=5, legacy=True, frame_class=None))
    assert plan_log(p33, Config().state)["frame"] == {"motors": 4, "source": "MSG 'Frame: QUAD'"}


def test_no_att_is_one_line_exit_2(tmp_path):
    p = tmp_path / "noatt.bin"
    p.write_bytes(onboardgen.dataflash_bytes(duration_s=5, with_att=False))
    with pytest.raises(InputError, match="no ATT records"):
        assemble_log(p, Config().state)
    rc, _, err = _cli("export-state", str(p), "-o", str(tmp_path / "o.csv"))
    assert rc == 2
    assert err.strip().splitlines() == [f"mdk-mav: error: {p}: no ATT records (attitude is required)"]


def test_content_wins_over_extension(tmp_path):
    """A .tlog that is really a DataFlash log is read as one, and inspect says so."""
    p = tmp_path / "really_a_bin.tlog"
    p.write_bytes(onboardgen.dataflash_bytes(duration_s=5))
    r = inspect_log(p, Config().state)
    assert r["format"] == "dataflash"
    assert "the content is a ArduPilot DataFlash log (binary .bin)" in r["warnings"][0]
    assert assemble_log(p, Config().state).n_samples == 50


def test_export_state_csv_of_a_bin(tmp_path):
    p = tmp_path / "f.bin"
    p.write_bytes(onboardgen.dataflash_bytes(duration_s=5))
    out = tmp_path / "s.csv"
    rc, _, err = _cli("export-state", str(p), "-o", str(out))
    assert rc == 0, err
    rows = out.read_text().splitlines()
    assert rows[0].startswith("t,segment,m1") and len(rows) == 1 + 50


def test_replay_of_a_bin_writes_a_tlog_that_assembles_the_same(tmp_path):
    """replay turns the .bin's streams into MAVLink: annotated.tlog assembles to the same state."""
    p = tmp_path / "f.bin"
    p.write_bytes(onboardgen.dataflash_bytes(duration_s=30))
    out = tmp_path / "out"
    # --force-rate: the .bin streams at 10 Hz, the bundled model's grid is 30.303 Hz (refused otherwise,
    # tests/test_rates.py); this test is about annotated.tlog
    rc, _, err = _cli("replay", str(p), "-o", str(out), "--no-plot", "--quiet", "--no-evolve", "--force-rate")
    assert rc == 0, err
    a = assemble_log(p, Config().state)
    b = assemble_log(out / "annotated.tlog", Config().state)
    assert [len(s) for s in a.segments] == [len(s) for s in b.segments]
    np.testing.assert_allclose(b.segments[0].X, a.segments[0].X, atol=1e-6)  # float32 on the wire
    np.testing.assert_allclose(b.segments[0].t, a.segments[0].t, atol=1e-3)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["vehicle_sysid"] == 1


@pytest.mark.skipif(not ERLE_FILES, reason="../shared/logs/ardupilot_erle not present")
def test_every_erle_log_assembles():
    cfg = Config().state
    for p in ERLE_FILES:
        s = assemble_log(p, cfg)
        assert s.n_samples > 500 and s.rate_hz == 10.0, p.name
        assert all(np.isfinite(seg.X).all() for seg in s.segments)
        r = inspect_log(p, cfg)
        assert r["assembly"]["assemblable"] and r["format"] == "dataflash", p.name
        assert r["vehicle"]["firmware"].startswith("ArduCopter V3.3"), p.name
        if p.name.startswith(("22-12", "15-12", "6-3-")):  # 50 / 50 / 10 Hz
            assert r["assembly"]["stream_rates_hz"]["attitude"] == pytest.approx(50.0, rel=0.02)
            assert "mixed rates" in r["assembly"]["rate_note"]
    # EKF1 all zeros (no position at all): z from the barometer, x and y marked missing (issue 22 item 5)
    nogps = assemble_log(ERLE / "19-10-2014_ALT_HOLD_test1.BIN", cfg)
    assert any("z from the barometer (BARO.Alt)" in w for w in nogps.warnings) and nogps.missing == ("x", "y")
    X = np.concatenate([seg.X for seg in nogps.segments])
    assert np.all(X[:, 4:6] == 0.0) and np.ptp(X[:, 6]) > 3.0  # the flight climbs a few metres
    nohoriz = assemble_log(ERLE / "6-3-2014_7.BIN", cfg)  # no GPS, but the EKF height moves
    assert any("PN/PE stay 0" in w for w in nohoriz.warnings) and nohoriz.missing == ("x", "y")
    assert np.all(nohoriz.segments[0].X[:, 4:6] == 0.0) and np.ptp(nohoriz.segments[0].X[:, 6]) > 1.0
