"""The tlog fast path (frames filtered on message id before decoding) against the decoding reader it replaces.

Three levels, each compared with pymavlink itself, so any difference fails:
* the walk (``tlog_scan.walk``) against ``mavutil.mavmmaplog.recv_msg``: every good frame's timestamp, id,
  source and size, the BAD_DATA count, and the decoded state fields;
* the stream (``TlogStream.telemetry_rows``) against iterating the same stream: the locked vehicle's
  telemetry in order and every statistic (bytes, sources, heartbeats, time span);
* the state (``assemble_mavlink(fast=True)`` vs ``fast=False``): the same segments bit for bit (X and the
  extra signals E), warnings, errors;
on every project and real tlog, on hand-built logs with the corner cases (MAVLink 1 and 2 mixed, short v1
frames after v2, signed frames, unknown ids, trimmed payloads, no autopilot heartbeat) and on damaged
variants: truncated, bytes flipped / inserted / deleted at seeded positions, zeroed runs, bad timestamps.
"""

from __future__ import annotations

from pathlib import Path

import mavgen
import numpy as np
import pytest

from mdk_mav.config import Config
from mdk_mav.errors import InputError
from mdk_mav.sources import tlog_scan, tlog_tiled
from mdk_mav.sources.tlog import TlogStream
from mdk_mav.state.logs import assemble_mavlink

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "tlogs" / "real"
PROJECT = sorted((ROOT / "tlogs").glob("*.tlog"))
REAL_LOGS = sorted(REAL.glob("*.tlog")) if REAL.is_dir() else []
STATE_IDS = {30: ["time_boot_ms", "roll", "pitch", "yaw", "rollspeed"],
             32: ["time_boot_ms", "x", "y", "z", "vx"],
             33: ["time_boot_ms", "lat", "lon", "alt", "relative_alt", "vz"],
             36: ["time_usec", "port", "servo1_raw", "servo4_raw"], 0: ["type", "autopilot", "custom_mode"],
             83: ["time_boot_ms", "type_mask", "q"], 62: ["nav_roll", "nav_bearing"],  # an array field, int16
             253: ["severity", "text"]}  # a char array


def reader_frames(path: Path):
    """What TlogStream's decoding reader gets from pymavlink: good messages and the BAD_DATA count."""
    from pymavlink import mavutil

    conn = mavutil.mavmmaplog(str(path))
    good, bad = [], 0
    try:
        while True:
            m = conn.recv_msg()
            if m is None:
                break
            if m.get_type() == "BAD_DATA":
                bad += 1
            else:
                good.append(m)
    finally:
        conn.close()
    return good, bad


def check_walk(path: Path) -> None:
    try:
        good, bad = reader_frames(path)
    except Exception:  # pymavlink's index pass fails: the fast walk must decline, not guess
        with pytest.raises(tlog_scan.Unsupported):
            tlog_scan.walk(path.read_bytes(), fast=tlog_tiled.tiled_reading)
        return
    w = tlog_scan.walk(path.read_bytes(), fast=tlog_tiled.tiled_reading)
    want = [(m._timestamp, m.get_msgId(), m.get_srcSystem(), m.get_srcComponent(), len(m.get_msgbuf()))
            for m in good]
    got = list(zip(w.t.tolist(), w.mid.tolist(), (w.src >> 8).tolist(), (w.src & 0xFF).tolist(),
                   w.size.tolist(), strict=True))
    assert w.n_bad == bad
    assert got == want
    for mid, names in STATE_IDS.items():
        rows = np.flatnonzero(w.mid == mid)
        f = tlog_scan.fields(w, mid, names, rows)
        msgs = [good[i] for i in rows.tolist()]
        for name in names:
            assert f[name].tolist() == [getattr(m, name) for m in msgs], (mid, name)


def check_stream(path: Path, sysid: int = 0) -> None:
    slow = TlogStream(path, sysid)
    want = [(t, m.get_type(), m.get_srcSystem(), m.get_srcComponent()) for t, m in slow
            if m.get_type() in ("ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "SERVO_OUTPUT_RAW")]
    fast = TlogStream(path, sysid)
    found = fast.telemetry_rows()
    assert found is not None
    w, rows = found
    names = {30: "ATTITUDE", 32: "LOCAL_POSITION_NED", 33: "GLOBAL_POSITION_INT", 36: "SERVO_OUTPUT_RAW"}
    got = [(w.t[i], names[int(w.mid[i])], int(w.src[i]) >> 8, int(w.src[i]) & 0xFF) for i in rows]
    assert got == want
    for a in ("bytes_good", "n_good", "n_bad", "sources", "heartbeats", "t_first", "t_last", "errors"):
        assert getattr(fast, a) == getattr(slow, a), a
    assert (fast.lock.locked, fast.lock.changes) == (slow.lock.locked, slow.lock.changes)


def check_state(path: Path, cfg=None) -> None:
    cfg = cfg or Config().state

    def run(fast: bool):
        try:
            return assemble_mavlink(path, cfg, fast=fast)
        except InputError as e:
            return str(e)

    a, b = run(True), run(False)
    if isinstance(b, str):
        assert a == b
        return
    assert not isinstance(a, str), a
    assert (a.rate_hz, a.position_source, a.warnings) == (b.rate_hz, b.position_source, b.warnings)
    assert len(a.segments) == len(b.segments)
    for x, y in zip(a.segments, b.segments, strict=True):
        assert np.array_equal(x.t, y.t) and np.array_equal(x.X, y.X)
        assert (x.E is None and y.E is None) or np.array_equal(x.E, y.E, equal_nan=True)  # the extras too
    assert (a.extras, a.extras_from) == (b.extras, b.extras_from)
    assert a.health == b.health  # the autopilot's health events (state/health_mavlink.py)


# ---- damage ------------------------------------------------------------------------------------------


def damaged(data: bytes, kind: str, seed: int) -> bytes:
    rng = np.random.default_rng(seed)
    b = bytearray(data)
    n = len(b)
    if kind == "truncate":
        return bytes(b[:int(rng.integers(n // 2, n))])
    if kind == "flip":
        for p in rng.integers(0, n, 25):
            b[p] ^= int(rng.integers(1, 256))
    elif kind == "insert":
        for p in sorted(rng.integers(0, n, 8).tolist(), reverse=True):
            b[p:p] = bytes(rng.integers(0, 256, int(rng.integers(1, 40))).astype(np.uint8))
    elif kind == "delete":
        for p in sorted(rng.integers(0, n - 100, 6).tolist(), reverse=True):
            del b[p:p + int(rng.integers(1, 60))]
    elif kind == "zero":
        p = int(rng.integers(0, n - 600))
        b[p:p + 500] = bytes(500)
    elif kind == "markers":  # stray start-of-frame bytes, the parser's resync case
        for p in rng.integers(0, n, 30):
            b[p] = 0xFD if rng.random() < 0.5 else 0xFE
    elif kind == "timestamps":  # a frame damaged, then a timestamp far off: the reader re-scans
        for p in rng.integers(0, n - 20, 6):
            b[p + 9] ^= 0x55
            b[p:p + 8] = b"\xff" * 8
    return bytes(b)


KINDS = ["truncate", "flip", "insert", "delete", "zero", "markers", "timestamps"]


def corner_records() -> list:
    """MAVLink 1 and 2 mixed (a 10-byte v1 frame after v2 ones leaves bytes in the parser's buffer), an
    unknown message id, a GCS, a second autopilot, heartbeats in both versions, zero-trimmed payloads."""
    recs = []
    t0 = 1_700_000_000.0
    for k in range(400):
        t = t0 + k * 0.02
        ms = 5000 + k * 20
        if k % 50 == 0:
            recs.append((t, mavgen.heartbeat(mavlink1=k % 100 == 0)))
            recs.append((t, mavgen.gcs_heartbeat()))
            recs.append((t, mavgen._src(mavgen.mav.MAVLink_param_request_list_message(1, 1), 255, 190, True)))
        recs.append((t, mavgen.attitude(ms, 0.1, -0.2, 3.0 if k % 7 else 0.0, mavlink1=k % 9 == 0)))
        recs.append((t + 1e-4, mavgen.local_position_ned(ms, 0.0 if k % 5 else 1.0, 2.0, -3.0)))
        pwm = (1500, 1400 + k, 0, 1600)
        recs.append((t + 2e-4, mavgen.servo_output_raw(ms * 1000, pwm, port=int(k % 11 == 0))))
        if k % 10 == 0:
            recs.append((t + 3e-4, mavgen.attitude(ms, 0.5, 0.5, 0.5, sysid=2)))
            recs.append((t + 3e-4, mavgen.heartbeat(sysid=2)))
    return recs


def unknown_frame(seq: int) -> bytes:
    body = bytes([0xFD, 3, 0, 0, seq, 7, 9, 0x11, 0xEA, 0x00, 1, 2, 3])  # msgid 59921: not in the dialect
    return body + b"\x12\x34"


@pytest.fixture(scope="module")
def corner(tmp_path_factory) -> Path:
    data = bytearray()
    for k, rec in enumerate(corner_records()):
        data += mavgen.tlog_bytes([rec])
        if k % 60 == 59:  # an unknown id between two records
            data += int(rec[0] * 1e6).to_bytes(8, "big") + unknown_frame(k % 256)
    path = tmp_path_factory.mktemp("corner") / "corner.tlog"
    path.write_bytes(bytes(data))
    return path


@pytest.fixture(scope="module")
def signed(tmp_path_factory) -> Path:
    enc = mavgen.mav.MAVLink(mavgen._Sink(), srcSystem=1, srcComponent=1)
    enc.signing.secret_key = bytes(range(32))
    enc.signing.sign_outgoing = True
    enc.signing.timestamp = 1
    out = bytearray()
    for k in range(300):
        m = (mavgen.heartbeat() if k % 50 == 0 else mavgen.attitude(1000 + 20 * k, 0.1, 0.2, 0.3))
        out += int(1.7e15 + k * 20_000).to_bytes(8, "big") + bytes(m.pack(enc))
    path = tmp_path_factory.mktemp("signed") / "signed.tlog"
    path.write_bytes(bytes(out))
    return path


# ---- tests --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("path", [*PROJECT, *REAL_LOGS], ids=lambda p: p.name)
def test_state_identical_on_every_log(path):
    check_state(path)


@pytest.mark.parametrize("path", [*REAL_LOGS, *PROJECT[:1]], ids=lambda p: p.name)
def test_walk_and_stream_match_the_reader(path):
    check_walk(path)
    check_stream(path)


def test_real_logs_with_a_given_sysid():
    if not REAL_LOGS:
        pytest.skip("no ../shared/tlogs/real")
    for path in REAL_LOGS:
        for sysid in (1, 2, 255):
            check_stream(path, sysid)


def test_corner_cases_match_the_reader(corner, signed):
    for path in (corner, signed):
        check_walk(path)
        check_stream(path)
        check_stream(path, 2)
    w = tlog_scan.walk(corner.read_bytes(), fast=tlog_tiled.tiled_reading)
    assert (w.mid == -2).sum() > 20 and len(w.msgs) > 0  # unknown ids seen; the slow path was needed
    assert (tlog_scan.walk(signed.read_bytes(), fast=tlog_tiled.tiled_reading).mid == 30).sum() > 200


@pytest.mark.parametrize("kind", KINDS)
def test_damaged_corner_logs_match_the_reader(corner, tmp_path, kind):
    for seed in range(4):
        p = tmp_path / f"{kind}{seed}.tlog"
        p.write_bytes(damaged(corner.read_bytes(), kind, seed))
        check_walk(p)
        if p.stat().st_size:
            check_stream(p)


@pytest.mark.parametrize("kind", KINDS)
def test_damaged_real_logs_match_the_reader(tmp_path, kind):
    logs = [p for p in REAL_LOGS if "esc" in p.name or "sysid" in p.name] or PROJECT[-1:]
    for i, src in enumerate(logs):
        p = tmp_path / f"{kind}_{src.name}"
        p.write_bytes(damaged(src.read_bytes()[:120_000], kind, 100 + i))
        check_walk(p)
        check_stream(p)


@pytest.mark.parametrize("kind", KINDS)
def test_damaged_flight_same_state(tmp_path, kind):
    p = tmp_path / f"{kind}.tlog"
    p.write_bytes(damaged(mavgen.tlog_bytes(mavgen.flight_records(30.0, 50.0)), kind, 7))
    check_state(p)


def test_no_autopilot_heartbeat_and_a_full_lock_buffer(tmp_path):
    """Nothing but a GCS heartbeat for longer than the lock buffer: the first ATTITUDE sender is taken."""
    recs = [(1.7e9, mavgen.gcs_heartbeat())]
    recs += [(1.7e9 + k * 0.01, mavgen.attitude(1000 + 10 * k, sysid=3 if k < 5 else 4))
             for k in range(20_400)]
    recs.append((1.7e9 + 205.0, mavgen.heartbeat(sysid=4)))
    recs += [(1.7e9 + 205.0 + k * 0.01, mavgen.attitude(300_000 + 10 * k, sysid=4)) for k in range(50)]
    p = mavgen.write_tlog(tmp_path / "nohb.tlog", recs)
    check_stream(p)
    q = mavgen.write_tlog(tmp_path / "short.tlog", recs[:300])
    check_stream(q)


def test_state_identical_with_other_settings():
    """A given sysid, a forced position source, other motor channels and PWM range: still the same state."""
    import dataclasses

    logs = [*REAL_LOGS, *(p for p in PROJECT if "hexa" in p.name)]
    variants = [dict(sysid=1), dict(position_source="global"), dict(position_source="local"),
                dict(motor_channels=[5, 6, 7, 8, 1, 2], pwm_min=1100.0, pwm_max=1900.0)]
    for path in logs:
        for v in variants:
            check_state(path, dataclasses.replace(Config().state, **v))


def test_first_record_odd(corner, tmp_path):
    """Where the walk must be redone from the index pass's state: junk before the first frame, a bad first
    CRC, a 10-byte MAVLink 1 first frame (shorter than the 12 bytes the parser reads after a v2 frame)."""
    data = corner.read_bytes()
    short = mavgen.tlog_bytes([(1.7e9, mavgen._src(mavgen.mav.MAVLink_param_request_list_message(1, 1),
                                                   255, 190, True))])
    flipped = bytearray(data)
    flipped[12] ^= 0xFF
    for k, variant in enumerate([b"\x00\x01\x02" + data, bytes(flipped), short + data, short * 3 + data]):
        p = tmp_path / f"odd{k}.tlog"
        p.write_bytes(variant)
        check_walk(p)
        check_stream(p)


# ---- the whole-log shortcuts (issue 22 item 6): each taken only where it gives the reader's result ------


@pytest.mark.parametrize("path", PROJECT + REAL_LOGS, ids=lambda p: p.name)
def test_prescan_from_the_walk_is_the_header_prescan(path):
    from mdk_mav.sources import tlog, tlog_tiled

    tlog.forget_prescan()
    got = tlog_tiled.prescan_walked(path, 0, tlog._SCAN_IDS, tlog._LOCK_BUFFER, tlog.RELOCK_S)
    want = tlog._prescan(path, 0)
    tlog.forget_prescan()
    if got is not None:
        assert (got[0], got[2]) == (want[0], want[2])
        assert {k: list(v) for k, v in got[1].items()} == want[1]


def test_clean_project_logs_take_the_tiled_walk_and_the_batch_assembly():
    """So that test_state_identical_on_every_log compares the shortcuts, not the fallbacks."""
    from mdk_mav.sources import tlog, tlog_tiled
    from mdk_mav.state import batch, tlog_decoded
    from mdk_mav.state.logs import plan_mavlink, tlog_channels

    p = ROOT / "tlogs" / "train_nominal.tlog"
    if not p.exists():
        pytest.skip("no project tlogs")
    data = p.read_bytes()
    assert tlog_tiled.tiled_reading(data, tlog_scan._mavlink()) is not None
    cfg, _ = tlog_channels(p, Config().state)
    found = TlogStream(p).telemetry_rows()
    plan = plan_mavlink(p, cfg)
    assert batch.assemble(tlog_decoded.arrays(*found, cfg), cfg, plan["rate_hz"], "local") is not None
    tlog.forget_prescan()
    damaged = bytearray(data)
    damaged[5000] ^= 0xFF  # one flipped byte: no more tiling or a bad CRC, the reader's own loop takes it
    assert tlog_tiled.tiled_reading(bytes(damaged), tlog_scan._mavlink()) is None


def test_crc_many_is_pymavlinks_x25crc():
    from pymavlink.generator.mavcrc import x25crc

    from mdk_mav.sources import tlog_tiled

    rng = np.random.default_rng(4)
    D = rng.integers(0, 256, 600, dtype=np.uint8)
    start = np.array([0, 10, 50, 300])
    end = np.array([9, 40, 80, 555])
    extra = np.array([50, 39, 185, 0])
    want = []
    for a, b, x in zip(start, end, extra, strict=True):
        c = x25crc(bytes(D[a:b]))
        c.accumulate(bytes([int(x)]))
        want.append(c.crc)
    assert tlog_tiled.crc_many(D, start, end, extra).tolist() == want
