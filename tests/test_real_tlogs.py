"""Every real log in ../shared/tlogs/real inspects and assembles; facts checked against SOURCES.md."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mdk_mav.config import Config
from mdk_mav.sources.detect import detect
from mdk_mav.state.inspect import inspect_tlog
from mdk_mav.state.logs import assemble_log

SHARED = Path(__file__).resolve().parents[2] / "shared"
REAL = SHARED / "tlogs" / "real"
LOGS = sorted(REAL.glob("*.tlog")) if REAL.is_dir() else []
# file stem -> (duration s from SOURCES.md, vehicle type)
FACTS = {
    "arducopter_sitl_sysid": (65, "MAV_TYPE_QUADROTOR"),
    "arducopter_sitl_esc": (137, "MAV_TYPE_QUADROTOR"),
    "arduplane_no_localpos": (84, "MAV_TYPE_FIXED_WING"),
    "arducopter_old_no_localpos": (52, "MAV_TYPE_QUADROTOR"),
}

pytestmark = pytest.mark.skipif(not LOGS, reason="../shared/tlogs/real not present")


@pytest.mark.parametrize("path", LOGS, ids=[p.stem for p in LOGS])
def test_real_log(path):
    cfg = Config().state
    r = inspect_tlog(path, cfg)
    s = assemble_log(path, cfg)
    no_local = path.stem.endswith("_no_localpos")
    assert ("LOCAL_POSITION_NED" in r["messages"]) == (not no_local)
    assert s.position_source == ("global" if no_local else "local")
    assert r["vehicle"]["sysid"] == 1 and r["vehicle"]["autopilot"] == "MAV_AUTOPILOT_ARDUPILOTMEGA"
    assert detect(path).kind == "tlog" and detect(path).note is None
    assert r["frame"]["source"] == f"HEARTBEAT type {r['vehicle']['type']}"
    if path.stem in FACTS:
        dur, vtype = FACTS[path.stem]
        assert r["duration_s"] == pytest.approx(dur, abs=2)
        assert r["vehicle"]["type"] == vtype
    assert 1.5 <= s.rate_hz <= 5.0  # the GCS asked for 2-4 Hz streams
    t, X, _ = s.concat()
    assert s.n_samples > 20 and np.isfinite(X).all()
    assert ((X[:, :4] >= 0) & (X[:, :4] <= 1)).all()
    for seg in s.segments:
        assert np.all(np.diff(seg.t) > 0)
        assert np.all(np.abs(np.diff(seg.X[:, 9])) < np.pi)  # yaw unwrapped


def test_armed_flight_is_armed():
    p = REAL / "arducopter_sitl_esc.tlog"
    if not p.exists():
        pytest.skip("arducopter_sitl_esc.tlog not present")
    r = inspect_tlog(p, Config().state)
    assert 30 < r["armed_s"] <= r["duration_s"]
    assert inspect_tlog(REAL / "arducopter_sitl_sysid.tlog", Config().state)["armed_s"] == 0.0
