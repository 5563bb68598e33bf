"""The extra signals beside the state (issue 21 item 1): setpoints, body rates, velocities on the grid.

The contract: an extra rides on the grid with the same zero-order hold and staleness as the state fields,
never drops or adds a sample (NaN instead), never changes X; one assembler for tlog and live, the fast tlog
path equal to the decoding one; DataFlash / ULog readers fill the same groups; the cache keeps them.
"""

from __future__ import annotations

import math
from pathlib import Path

import mavgen
import numpy as np
import pytest

from mdk_mav import layout
from mdk_mav.config import Config
from mdk_mav.state.extras import ExtraHold, near, quat_euler
from mdk_mav.state.logs import assemble_log, assemble_mavlink, tlog_channels

SHARED = Path(__file__).resolve().parents[2] / "shared" / "logs"
CUAV = SHARED / "ardupilot_cuav" / "hover_good_1.BIN"
ERLE = SHARED / "ardupilot_erle" / "22-12-2014_37.BIN"
PX4 = SHARED / "px4" / "sitl_px4_events.ulg"


def test_layout_contract():
    assert layout.EXTRA_FIELDS == ("roll_des", "pitch_des", "yaw_des", "p", "q", "r", "p_des", "q_des",
                                   "r_des", "vn", "ve", "vd")
    assert layout.extra_slice("rates") == slice(3, 6) and layout.extra_slice("velocity") == slice(9, 12)


def test_quaternion_and_yaw_branch_hand_checked():
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)
    assert quat_euler(c, 0.0, 0.0, s) == pytest.approx((0.0, 0.0, math.pi / 2))  # 90 deg yaw
    assert quat_euler(c, s, 0.0, 0.0) == pytest.approx((math.pi / 2, 0.0, 0.0))  # 90 deg roll
    assert quat_euler(math.cos(0.1), 0.0, math.sin(0.1), 0.0) == pytest.approx((0.0, 0.2, 0.0))
    # yaw_des on the unwrapped yaw's branch: yaw 6.2 rad (one turn + 6.2 - 2 pi), setpoint 0 -> 2 pi
    assert near(6.2, 0.0) == pytest.approx(2 * math.pi)
    assert near(-3.0, 3.0) == pytest.approx(3.0 - 2 * math.pi)
    assert near(0.5, 0.4) == pytest.approx(0.4)


def test_hold_is_the_state_rule_latest_at_or_before_within_staleness():
    h = ExtraHold(max_staleness_s=0.5)
    h.add(1, 10.00, 1.0, 2.0, 3.0)
    h.add(1, 10.05, 4.0, 5.0, 6.0)
    h.add(1, 10.05, 9.0, 9.0, 9.0)  # not newer: dropped, counted
    h.add(3, 10.02, math.nan, 0.0, 0.0)  # NaN: dropped, counted
    assert h.counters == {"extra_nonfinite": 1, "extra_out_of_order": 1}
    e = h.at(10.04, 0.0)
    assert e.shape == (12,) and list(e[3:6]) == [1.0, 2.0, 3.0] and np.isnan(e[[0, 1, 2, 6, 9]]).all()
    assert list(h.at(10.05, 0.0)[3:6]) == [4.0, 5.0, 6.0]  # exactly on the point belongs to it
    assert list(h.at(10.55, 0.0)[3:6]) == [4.0, 5.0, 6.0]  # 0.5 s old: still fresh
    assert np.isnan(h.at(10.6, 0.0)[3:6]).all()  # stale
    assert h.groups == ("rates",)


def _flight(with_targets: bool, nav: bool = False, target_from: float = 0.0):
    """A 20 Hz flight; setpoints (when asked) sent 7 ms *ahead* of the state messages of the same instant,
    so a setpoint newer than a grid point is always waiting when the point is emitted."""
    recs = mavgen.flight_records(duration_s=12, rate_hz=20, seed=3)
    out = []
    for t, m in recs:
        out.append((t, m))
        if m.get_type() != "ATTITUDE":
            continue
        ms = m.time_boot_ms
        if with_targets and ms / 1000.0 - 100.0 >= target_from:
            half = 0.5 * (m.yaw + 0.05)  # yaw setpoint 0.05 rad ahead of the yaw
            q = (math.cos(half), 0.0, 0.0, math.sin(half))
            out.append((t + 0.007, mavgen.attitude_target(ms + 7, q, rates=(0.1, -0.2, 0.3))))
        if nav:
            out.append((t + 0.001, mavgen.nav_controller_output(2.0, -3.0, 45)))
    return sorted(out, key=lambda r: r[0])


def test_setpoints_never_change_the_state(tmp_path):
    cfg = Config().state
    a = assemble_log(mavgen.write_tlog(tmp_path / "plain.tlog", _flight(False)), cfg)
    b = assemble_log(mavgen.write_tlog(tmp_path / "targets.tlog", _flight(True, nav=True)), cfg)
    assert [len(s) for s in a.segments] == [len(s) for s in b.segments]
    for sa, sb in zip(a.segments, b.segments, strict=True):
        assert np.array_equal(sa.t, sb.t) and np.array_equal(sa.X, sb.X)
    assert a.extras == ("rates", "velocity")
    assert b.extras == ("att_target", "rates", "rates_target", "velocity")
    assert b.extras_from["att_target"].startswith("ATTITUDE_TARGET.q")
    E = b.concat_extras()
    _, X, _ = b.concat()
    # yaw_des = the ATTITUDE_TARGET quaternion's yaw, on the unwrapped yaw's branch (the flight turns past pi)
    assert np.nanmax(np.abs(E[:, 2] - X[:, -1] - 0.05)) < 0.06  # within one 20 Hz step of yaw (0.015 rad)
    assert X[:, -1].max() > math.pi  # the unwrapped yaw went past pi (the raw one wrapped to -pi)
    assert np.allclose(E[:, 6:9], [0.1, -0.2, 0.3], atol=1e-6)  # float32 on the wire


def test_nav_controller_output_until_attitude_target_streams(tmp_path):
    p = mavgen.write_tlog(tmp_path / "nav.tlog", _flight(True, nav=True, target_from=6.0))
    s = assemble_log(p, Config().state)
    t, _, _ = s.concat()
    E = s.concat_extras()
    early, late = t < t[0] + 5.0, t > t[0] + 7.0
    assert np.allclose(E[early, 0:2], np.radians([2.0, -3.0]), atol=1e-6)
    assert np.allclose(E[early, 2] % (2 * math.pi), math.radians(45.0), atol=1e-6)
    assert np.isnan(E[early, 6]).all()  # NAV_CONTROLLER_OUTPUT has no rate setpoint
    assert np.allclose(E[late, 0:2], 0.0, atol=1e-6)
    assert np.allclose(E[late, 6:9], [0.1, -0.2, 0.3], atol=1e-6)
    assert s.extras_from["att_target"].startswith("ATTITUDE_TARGET")  # it took over


def test_stale_setpoints_are_nan_and_keep_every_sample(tmp_path):
    recs = [(t, m) for t, m in _flight(True) if not (m.get_type() == "ATTITUDE_TARGET"
                                                      and 104.0 < m.time_boot_ms / 1000.0 < 107.0)]
    s = assemble_log(mavgen.write_tlog(tmp_path / "gap.tlog", recs), Config().state)
    plain = assemble_log(mavgen.write_tlog(tmp_path / "plain.tlog", _flight(False)), Config().state)
    assert s.n_samples == plain.n_samples
    t, _, _ = s.concat()
    E = s.concat_extras()
    boot = t - t[0]
    assert np.isnan(E[(boot > 4.6) & (boot < 6.9), 0]).all()  # > max_staleness_s after the last one
    assert np.isfinite(E[(boot > 1.0) & (boot < 3.9), 0]).all()


def test_fast_path_equals_decoding_path_with_setpoints_and_a_second_vehicle(tmp_path):
    recs = _flight(True, nav=True)
    # another autopilot's setpoints on the same link: never the locked vehicle's extras
    recs += [(t + 0.003, mavgen.attitude_target(int((t - 1_700_000_000.0) * 1000), (0.0, 1.0, 0.0, 0.0),
                                                sysid=7)) for t, m in recs[::9]]
    p = mavgen.write_tlog(tmp_path / "two.tlog", sorted(recs, key=lambda r: r[0]))
    cfg, _ = tlog_channels(p, Config().state)
    fast, slow = assemble_mavlink(p, cfg, fast=True), assemble_mavlink(p, cfg, fast=False)
    assert len(fast.segments) == len(slow.segments)
    for a, b in zip(fast.segments, slow.segments, strict=True):
        assert np.array_equal(a.X, b.X) and np.array_equal(a.E, b.E, equal_nan=True)
    assert fast.extras == slow.extras and fast.extras_from == slow.extras_from
    assert np.nanmax(np.abs(fast.concat_extras()[:, 0])) < 0.01  # the other vehicle's 180 deg roll is not in


def test_live_push_gives_the_offline_extras(tmp_path):
    """One assembler: message by message (the daemon's way) gives the samples assemble_log gives."""
    from mdk_mav.state.assembly import StateAssembler

    recs = _flight(True, nav=True)
    p = mavgen.write_tlog(tmp_path / "f.tlog", recs)
    off = assemble_log(p, Config().state)
    asm = StateAssembler(Config().state, off.rate_hz, "local")
    got = []
    for m in mavgen.read_tlog(p):
        got += asm.push(m._timestamp, m)
    got += asm.flush()
    assert len(got) == off.n_samples
    assert np.array_equal(np.vstack([s.e for s in got]), off.concat_extras(), equal_nan=True)


def test_cache_keeps_the_extras(tmp_path):
    from mdk_mav.state.cache import SegmentCache, content_hash, entry_key

    p = mavgen.write_tlog(tmp_path / "f.tlog", _flight(True))
    s = assemble_log(p, Config().state)
    cache = SegmentCache(tmp_path / "c")
    key = entry_key(content_hash(p), Config().state)
    cache.put(key, s)
    back = cache.load(key)
    assert back.extras == s.extras and back.extras_from == s.extras_from
    for a, b in zip(back.segments, s.segments, strict=True):
        assert np.array_equal(a.E, b.E, equal_nan=True)


@pytest.mark.skipif(not CUAV.exists(), reason="needs ../shared")
def test_dataflash_4x_setpoints_rates_and_ekf_velocity():
    from mdk_mav.sources.dataflash_records import _Records

    s = assemble_log(CUAV, Config().state)
    assert s.extras == ("att_target", "rates", "rates_target", "velocity")
    assert s.extras_from == {"att_target": "ATT.DesRoll/DesPitch/DesYaw (degrees)",
                             "rates": "RATE.R/P/Y (deg/s)", "rates_target": "RATE.RDes/PDes/YDes (deg/s)",
                             "velocity": "XKF1.VN/VE/VD (core 0)"}
    t, X, _ = s.concat()
    E = s.concat_extras()
    assert np.isfinite(E).all()
    rec = _Records(CUAV, text=False)
    _, att = rec.get("ATT", ["TimeUS", "DesRoll", "DesPitch"])
    k = len(t) // 2  # the ATT record at or before a mid-flight grid point is what E holds there
    j = np.searchsorted(att[:, 0] * 1e-6, t[k] + 1e-6) - 1
    assert E[k, 0:2] == pytest.approx(np.radians(att[j, 1:3]))
    assert np.abs(E[:, 2] - X[:, -1]).max() < math.pi  # yaw_des next to yaw


@pytest.mark.skipif(not ERLE.exists(), reason="needs ../shared")
def test_dataflash_33_has_setpoints_and_gyro_rates_not_rate_setpoints():
    s = assemble_log(ERLE, Config().state)
    assert s.extras == ("att_target", "rates", "velocity")
    assert s.extras_from["rates"].startswith("IMU.GyrX") and s.extras_from["velocity"] == "EKF1.VN/VE/VD"
    assert np.isnan(s.concat_extras()[:, 6:9]).all()


@pytest.mark.skipif(not PX4.exists(), reason="needs ../shared")
def test_ulog_setpoints_rates_and_velocity():
    s = assemble_log(PX4, Config().state)
    assert s.extras == ("att_target", "rates", "rates_target", "velocity")
    assert s.extras_from["att_target"].startswith("vehicle_attitude_setpoint.q_d")
    assert s.extras_from["rates"] == "vehicle_angular_velocity.xyz"
    E = s.concat_extras()
    assert np.isfinite(E[:, 3:6]).all() and np.isfinite(E[:, 9:12]).all()
