"""Read a .tlog (8-byte big-endian usec timestamp before each MAVLink 1 or 2 frame) for one vehicle.

``iter_tlog(path, sysid=0)`` yields ``(t_tlog_seconds, msg)`` for the locked vehicle only. Lock rule (shared
with the live link, see :func:`is_autopilot_heartbeat`): the given sysid, else the first HEARTBEAT from an
autopilot (autopilot != MAV_AUTOPILOT_INVALID and not a GCS / onboard computer / peripheral), else - when
no such heartbeat ever comes - the first sysid that sends ATTITUDE. Messages before the lock is known are
buffered (bounded) so nothing at the start of the log is lost.

Damage is survived, not hidden: pymavlink's BAD_DATA frames are skipped, and ``bytes_total`` /
``bytes_bad`` (file size minus the bytes of frames that decoded, timestamps included) let callers warn
"N of M bytes unreadable".
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

from mdk_mav import log
from mdk_mav.errors import InputError

logger = log.get(__name__)

MAV_AUTOPILOT_INVALID = 8
# MAV_TYPE values that are never "the vehicle": GCS, onboard controller, gimbal, ADSB, camera, servo,
# ODID, battery, log, OSD, IMU, GPS, winch, generic (MAVLink common.xml).
NON_VEHICLE_TYPES = frozenset({6, 18, 26, 27, 30, 31, 34, 35, 36, 37, 38, 39, 40, 41, 42})
_LOCK_BUFFER = 20000  # messages kept while waiting for the vehicle's heartbeat


def is_autopilot_heartbeat(msg) -> bool:
    return msg.autopilot != MAV_AUTOPILOT_INVALID and msg.type not in NON_VEHICLE_TYPES


def check_file(path: str | Path) -> Path:
    """One-line InputError for the file problems a user can fix (missing, directory, empty, unreadable)."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: no such file")
    if p.is_dir():
        raise InputError(f"{p}: is a directory, expected a log file (.tlog, .bin, .log, .ulg)")
    try:
        size = p.stat().st_size
        with open(p, "rb"):
            pass
    except OSError as e:
        raise InputError(f"{p}: cannot read: {e.strerror or e}") from None
    if size == 0:
        raise InputError(f"{p}: empty file")
    return p


class TlogStream:
    """Iterator of ``(t, msg)`` for one vehicle, with read statistics filled in as it goes."""

    def __init__(self, path: str | Path, sysid: int = 0):
        self.path = check_file(path)
        self.sysid = int(sysid)  # 0 until locked
        self.compid: int | None = None  # the autopilot's component (from its heartbeat)
        self.bytes_total = os.path.getsize(self.path)
        self.bytes_good = 0
        self.n_good = 0
        self.n_bad = 0
        self.sources: Counter = Counter()  # (sysid, compid) -> frames, every system in the log
        self.heartbeats: dict[tuple[int, int], tuple[int, int]] = {}  # (sysid, compid) -> (type, autopilot)
        self.errors: list[str] = []
        self.t_first: float | None = None  # tlog time span of every readable frame, all systems
        self.t_last: float | None = None
        self._used = False

    @property
    def bytes_bad(self) -> int:
        return max(0, self.bytes_total - self.bytes_good)

    def damage_warning(self) -> str | None:
        if self.bytes_bad == 0:
            return None
        pct = 100.0 * self.bytes_bad / max(1, self.bytes_total)
        return f"{self.path.name}: {self.bytes_bad} of {self.bytes_total} bytes unreadable ({pct:.1f}%)"

    def __iter__(self) -> Iterator[tuple[float, object]]:
        if self._used:
            raise RuntimeError("a TlogStream can be iterated once")
        self._used = True
        return self._run()

    def _frames(self) -> Iterator[object]:
        from pymavlink import mavutil

        try:
            # The reader mavlink_connection picks for a plain file, chosen here directly: mavlink_connection
            # picks by name, so a tlog called .bin / .log would go to the DataFlash reader, and a path
            # containing "/bin/" would be executed as a child process.
            conn = mavutil.mavmmaplog(str(self.path))
        except Exception as e:  # pymavlink reports unreadable files in many ways
            raise InputError(f"{self.path}: cannot open as a MAVLink log: {e}") from None
        failures = 0
        try:
            while True:
                try:
                    msg = conn.recv_msg()
                except Exception as e:  # a decoder bug on damaged bytes: skip on, but not forever
                    failures += 1
                    if failures > 1000:
                        self.errors.append(f"stopped after repeated decode errors ({type(e).__name__})")
                        return
                    continue
                if msg is None:
                    return
                yield msg
        finally:
            conn.close()

    def _run(self) -> Iterator[tuple[float, object]]:
        sources = self.sources
        heartbeats = self.heartbeats
        pending: list[tuple[float, object]] | None = None if self.sysid else []
        att_sender = 0
        for msg in self._frames():
            mtype = msg.get_type()
            if mtype == "BAD_DATA":
                self.n_bad += 1
                continue
            src = (msg.get_srcSystem(), msg.get_srcComponent())
            self.bytes_good += len(msg.get_msgbuf()) + 8
            self.n_good += 1
            sources[src] += 1
            ts = msg._timestamp
            if self.t_first is None:
                self.t_first = ts
            self.t_last = ts
            if mtype == "HEARTBEAT":
                heartbeats[src] = (msg.type, msg.autopilot)
                if not self.sysid and is_autopilot_heartbeat(msg):
                    self.sysid = src[0]
                if src[0] == self.sysid and self.compid is None and is_autopilot_heartbeat(msg):
                    self.compid = src[1]
            if not self.sysid:
                if mtype == "ATTITUDE" and not att_sender:
                    att_sender = src[0]
                pending.append((msg._timestamp, msg))
                if len(pending) >= _LOCK_BUFFER and att_sender:
                    self.sysid = att_sender
                    logger.info("tlog_lock_without_heartbeat", sysid=att_sender)
                continue
            if pending is not None:
                for t, m in pending:
                    if m.get_srcSystem() == self.sysid:
                        yield t, m
                pending = None
            if src[0] == self.sysid:
                yield msg._timestamp, msg
        if pending:
            if not att_sender:
                return
            self.sysid = att_sender
            logger.info("tlog_lock_without_heartbeat", sysid=att_sender)
            for t, m in pending:
                if m.get_srcSystem() == self.sysid:
                    yield t, m

    def require_messages(self) -> None:
        """After iterating: InputError when nothing readable was found at all."""
        if self.n_good == 0:
            raise InputError(f"{self.path}: no MAVLink messages found (not a .tlog, or entirely damaged)")


def iter_tlog(path: str | Path, sysid: int = 0) -> TlogStream:
    """``(t_tlog, msg)`` for the locked vehicle; the returned stream also carries the read statistics."""
    return TlogStream(path, sysid)


# ---- fast header pre-scan ----------------------------------------------------------------------------

ATTITUDE_ID, GLOBAL_POSITION_INT_ID, LOCAL_POSITION_NED_ID, SERVO_OUTPUT_RAW_ID = 30, 33, 32, 36
_SCAN_IDS = (ATTITUDE_ID, GLOBAL_POSITION_INT_ID, LOCAL_POSITION_NED_ID, SERVO_OUTPUT_RAW_ID)


def prescan(path: str | Path, sysid: int = 0) -> tuple[int, dict[int, list[int]]]:
    """Headers-only pass over a tlog, ~20x faster than decoding: ``(sysid, {msgid: [autopilot time]})``.

    Autopilot times are the first uint32 of the payload (time_boot_ms, or time_usec for SERVO_OUTPUT_RAW),
    which is where MAVLink's field ordering puts them for these four messages. CRCs are not checked, so the
    result is only good for statistics (rates, which streams exist), never for values. The sysid rule is the
    one :class:`TlogStream` uses.
    """
    data = check_file(path).read_bytes()
    n = len(data)
    times: dict[tuple[int, int], list[int]] = {}
    first_autopilot = 0
    first_att = 0
    p = 0
    while p + 16 <= n:
        magic = data[p + 8]
        if magic == 0xFD:
            if p + 18 > n:
                break
            ln = data[p + 9]
            src = data[p + 13]
            msgid = data[p + 15] | (data[p + 16] << 8) | (data[p + 17] << 16)
            pay = p + 18
            end = pay + ln + 2 + (13 if data[p + 10] & 1 else 0)
        elif magic == 0xFE:
            ln = data[p + 9]
            src = data[p + 11]
            msgid = data[p + 13]
            pay = p + 14
            end = pay + ln + 2
        else:  # damage: resume at the next start-of-frame byte (its timestamp sits 8 bytes before it)
            a = data.find(b"\xfd", p + 9)
            b = data.find(b"\xfe", p + 9)
            q = min(x for x in (a, b, n) if x >= 0)
            p = q - 8
            continue
        if end > n:
            break
        if msgid in _SCAN_IDS:
            key = (src, msgid)
            lst = times.get(key)
            if lst is None:
                lst = times[key] = []
            if ln >= 4:
                lst.append(data[pay] | (data[pay + 1] << 8) | (data[pay + 2] << 16) | (data[pay + 3] << 24))
            else:  # MAVLink 2 drops trailing zero bytes of the payload, even inside the time field
                lst.append(int.from_bytes(data[pay:pay + ln], "little"))
            if msgid == ATTITUDE_ID and not first_att:
                first_att = src
        elif msgid == 0 and not first_autopilot and ln >= 6:
            mtype, autopilot = data[pay + 4], data[pay + 5]
            if autopilot != MAV_AUTOPILOT_INVALID and mtype not in NON_VEHICLE_TYPES:
                first_autopilot = src
        p = end
    locked = sysid or first_autopilot or first_att
    return locked, {mid: lst for (s, mid), lst in times.items() if s == locked}
