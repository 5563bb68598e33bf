"""Read a .tlog (8-byte big-endian usec timestamp before each MAVLink 1 or 2 frame) for one vehicle.

``iter_tlog(path, sysid=0)`` yields ``(t_tlog_seconds, msg)`` for the locked vehicle only: one (sysid,
compid), by the rule the live link uses (:mod:`mdk_mav.sources.lock`): the autopilot component (from its
HEARTBEAT) whose telemetry arrives, within the given sysid if any; a re-lock when it goes silent for
RELOCK_S while another streams; when no autopilot heartbeat ever comes, the first ATTITUDE sender.
Messages before the lock is confirmed are buffered (bounded) so nothing at the start of the log is lost.

Damage is survived, not hidden: pymavlink's BAD_DATA frames are skipped, and ``bytes_total`` /
``bytes_bad`` (file size minus the bytes of frames that decoded, timestamps included) let callers warn
"N of M bytes unreadable".
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from mdk_mav import log
from mdk_mav.errors import InputError
from mdk_mav.sources.inputs import check_file
from mdk_mav.sources.lock import (  # noqa: F401  (re-exported: the lock rule's names)
    MAV_AUTOPILOT_INVALID,
    NON_VEHICLE_TYPES,
    TELEMETRY_IDS,
    VehicleLock,
    is_autopilot,
    is_autopilot_heartbeat,
)
from mdk_mav.sources.tlog_bounds import ZERO_TAIL_MIN, bounded_reader, check_tlog

logger = log.get(__name__)

_LOCK_BUFFER = 20000  # messages kept while waiting for the vehicle's telemetry
_TEL_IDS = np.array(sorted(TELEMETRY_IDS))
RELOCK_S = 2.0  # tlog seconds a locked vehicle may be silent before another streaming autopilot takes over


class TlogStream:
    """Iterator of ``(t, msg)`` for one vehicle, with read statistics filled in as it goes."""

    def __init__(self, path: str | Path, sysid: int = 0):
        self.path, self.end = check_tlog(path)
        self.lock = VehicleLock(sysid, RELOCK_S, source=self.path.name, quiet=True)
        self.bytes_total = os.path.getsize(self.path)
        self.zero_tail = self.bytes_total - self.end  # zero bytes after the content, not read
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
    def sysid(self) -> int:
        """The locked vehicle's sysid (0 until locked); setting it before iterating fixes the system."""
        return self.lock.sysid or self.lock.want

    @sysid.setter
    def sysid(self, value: int) -> None:
        self.lock.want = int(value)

    @property
    def compid(self) -> int | None:
        """The locked autopilot component (from its heartbeat)."""
        return self.lock.compid

    @property
    def bytes_bad(self) -> int:
        return max(0, self.bytes_total - self.bytes_good)

    def damage_warning(self) -> str | None:
        if self.bytes_bad == 0:
            return None
        pct = 100.0 * self.bytes_bad / max(1, self.bytes_total)
        tail = (f", {self.zero_tail} of them zero bytes at the end (not read)"
                if self.zero_tail >= ZERO_TAIL_MIN else "")
        return f"{self.path.name}: {self.bytes_bad} of {self.bytes_total} bytes unreadable ({pct:.1f}%){tail}"

    def __iter__(self) -> Iterator[tuple[float, object]]:
        if self._used:
            raise RuntimeError("a TlogStream can be iterated once")
        self._used = True
        return self._run()

    def _frames(self) -> Iterator[object]:
        try:
            # The reader mavlink_connection picks for a plain file, chosen here directly: mavlink_connection
            # picks by name, so a tlog called .bin / .log would go to the DataFlash reader, and a path
            # containing "/bin/" would be executed as a child process.
            conn = bounded_reader(self.path, self.end)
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
        """The lock rule of :mod:`mdk_mav.sources.lock`; frames wait in ``pending`` until the locked
        vehicle's telemetry confirms it (bounded; then the first ATTITUDE sender is taken, as for a log
        without any autopilot heartbeat)."""
        sources = self.sources
        heartbeats = self.heartbeats
        lock = self.lock
        pending: list[tuple[float, object]] | None = []
        att_sender: tuple[int, int] | None = None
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
            lock.observe(ts, msg)
            if pending is not None:
                if mtype == "ATTITUDE" and att_sender is None and (not lock.want or src[0] == lock.want):
                    att_sender = src
                pending.append((ts, msg))
                if not lock.confirmed and len(pending) < _LOCK_BUFFER:
                    continue
                if not lock.confirmed:
                    self._fallback(att_sender)
                yield from ((t, m) for t, m in pending if lock.accepts(m))
                pending = None
                continue
            if lock.accepts(msg):
                yield ts, msg
        if pending:
            if not lock.confirmed:
                self._fallback(att_sender)
            yield from ((t, m) for t, m in pending if lock.accepts(m))

    def telemetry_rows(self):
        """Instead of iterating: ``(walk, rows)``, the locked vehicle's telemetry frames (the good-frame
        indices of :func:`mdk_mav.sources.tlog_scan.walk`) that iterating would yield, in order, with the
        same statistics filled in; None when the fast walk cannot promise that (iterate instead)."""
        from mdk_mav.sources import tlog_scan, tlog_tiled

        if self._used:
            raise RuntimeError("a TlogStream can be iterated once")
        try:
            w = tlog_tiled.walk_file(self.path)  # the pre-scan's walk when it had one, to the content's end
        except tlog_scan.Unsupported as e:
            logger.debug("tlog_fast_walk_unsupported", path=str(self.path), reason=str(e))
            return None
        self._used = True
        n = len(w.q)
        self.n_good, self.n_bad = n, w.n_bad
        self.bytes_good = int(w.size.sum()) + 8 * n
        if n:
            self.t_first, self.t_last = float(w.t[0]), float(w.t[-1])
        codes, counts = np.unique(w.src, return_counts=True)
        for c, k in zip(codes.tolist(), counts.tolist(), strict=True):
            self.sources[(c >> 8, c & 0xFF)] = k
        hb = np.flatnonzero(w.mid == 0)
        f = tlog_scan.fields(w, 0, ["type", "autopilot"], hb)
        hb_src = w.src[hb].tolist()
        hb_val = list(zip(f["type"].tolist(), f["autopilot"].tolist(), strict=True))
        for s, v in zip(hb_src, hb_val, strict=True):
            self.heartbeats[(s >> 8, s & 0xFF)] = v
        return w, self._select(w, hb, hb_val)

    def _select(self, w, hb: np.ndarray, hb_val: list[tuple[int, int]]) -> list[int]:
        """``_run``'s lock rule on the frames that can move the lock (heartbeats, telemetry)."""
        lock = self.lock
        rel = np.flatnonzero(np.isin(w.mid, _TEL_IDS) | (w.mid == 0)).tolist()
        is_hb = dict(zip(hb.tolist(), hb_val, strict=True))
        mids, srcs, ts = w.mid.tolist(), w.src.tolist(), w.t.tolist()
        pend: list[int] = []  # pending telemetry frames, until the lock is confirmed or the buffer full
        att_sender: tuple[int, int] | None = None
        last = _LOCK_BUFFER - 1  # the good frame at which the buffer is full and flushed anyway
        rows: list[int] | None = None
        j = 0
        for j, i in enumerate(rel):
            if i > last:
                break
            src = (srcs[i] >> 8, srcs[i] & 0xFF)
            v = is_hb.get(i)
            if v is not None:
                lock.heartbeat(ts[i], src, is_autopilot(*v))
                continue
            lock.telemetry(ts[i], src, mids[i] == ATTITUDE_ID)
            pend.append(i)
            if mids[i] == ATTITUDE_ID and att_sender is None and (not lock.want or src[0] == lock.want):
                att_sender = src
            if lock.confirmed or i == last:
                rows = self._flush(pend, srcs, att_sender)
                j += 1
                break
        else:
            j = len(rel)
        if rows is None:
            if not mids:
                return []
            rows = self._flush(pend, srcs, att_sender)
        # After the flush: the locked vehicle's telemetry is taken at once; its frames (which cannot move
        # the lock) are handed to the lock in one batch before anything else (a heartbeat, another sender)
        # can move it.
        code = (lock.locked[0] << 8) | lock.locked[1] if lock.locked else -1
        rest = np.asarray(rel[j:], dtype=np.int64)
        tel = rest[w.mid[rest] != 0]
        if code >= 0 and bool((w.src[tel] == code).all()):
            # every later telemetry frame is the locked vehicle's: nothing can move the lock (a re-lock needs
            # another sender's streaming telemetry), so the loop below would take them all - at once here,
            # handed to the lock as it would have been
            rows.extend(tel.tolist())
            if len(tel):
                self._hand_over(tel.tolist(), ts, mids)
            return rows
        held: list[int] = []
        for i in rel[j:]:
            s = srcs[i]
            if s == code and mids[i]:
                rows.append(i)
                held.append(i)
                continue
            if held:
                self._hand_over(held, ts, mids)
            src = (s >> 8, s & 0xFF)
            v = is_hb.get(i)
            if v is not None:
                lock.heartbeat(ts[i], src, is_autopilot(*v))
            else:
                lock.telemetry(ts[i], src, mids[i] == ATTITUDE_ID)
            if lock.locked:
                code = (lock.locked[0] << 8) | lock.locked[1]
                if v is None and s == code:
                    rows.append(i)
        if held:
            self._hand_over(held, ts, mids)
        return rows

    def _hand_over(self, held: list[int], ts: list[float], mids: list[int]) -> None:
        self.lock.telemetry_many([ts[i] for i in held], self.lock.locked,
                                 [mids[i] == ATTITUDE_ID for i in held])
        held.clear()

    def _flush(self, pend: list[int], srcs: list[int], att_sender) -> list[int]:
        if not self.lock.confirmed:
            self._fallback(att_sender)
        if self.lock.locked is None:
            return []
        code = (self.lock.locked[0] << 8) | self.lock.locked[1]
        return [i for i in pend if srcs[i] == code]

    def _fallback(self, att_sender: tuple[int, int] | None) -> None:
        """No locked vehicle streamed within the buffer: a heartbeat-only lock stands if there is one,
        else the first ATTITUDE sender (a log without any autopilot heartbeat)."""
        if self.lock.locked is None and att_sender is not None:
            self.lock.force(att_sender, "no autopilot heartbeat: first ATTITUDE sender")
            logger.info("tlog_lock_without_heartbeat", sysid=att_sender[0], compid=att_sender[1])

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


_PRESCAN_CACHE: dict = {}  # the last file's result: plan_log runs before assemble_log's own plan


def prescan(path: str | Path, sysid: int = 0, info: dict | None = None) -> tuple[int, dict[int, list[int]]]:
    """Headers-only pass over a tlog, ~20x faster than decoding: ``(sysid, {msgid: [autopilot time]})``.

    Autopilot times are the first uint32 of the payload (time_boot_ms, or time_usec for SERVO_OUTPUT_RAW),
    which is where MAVLink's field ordering puts them for these four messages. CRCs are not checked, so the
    result is only good for statistics (rates, which streams exist), never for values. The sysid rule is the
    one :class:`TlogStream` uses. ``info``, when given, receives ``compid`` and ``mav_type`` (the chosen
    vehicle's first HEARTBEAT type, None without one: ``state.motor_channels: auto``, sources/frame.py).

    The result of the last file scanned is kept (keyed by path, size and mtime) until
    :func:`forget_prescan`, so replay's plan, the frame decision and the assembly read the log once.
    """
    from mdk_mav.sources import tlog_tiled

    st = check_file(path).stat()
    key = (str(Path(path).resolve()), st.st_size, st.st_mtime_ns, int(sysid))
    hit = _PRESCAN_CACHE.get(key)
    if hit is None:
        hit = (tlog_tiled.prescan_walked(path, sysid, _SCAN_IDS, _LOCK_BUFFER, RELOCK_S)
               or _prescan(path, sysid))
        _PRESCAN_CACHE.clear()
        _PRESCAN_CACHE[key] = hit
    if info is not None:
        info.update(hit[2])
    return hit[0], hit[1]


def forget_prescan() -> None:
    """Drop the kept result (a big log's stream times are worth hundreds of MB) and the kept walk."""
    from mdk_mav.sources import tlog_tiled

    _PRESCAN_CACHE.clear()
    tlog_tiled.forget()


def _prescan(path: str | Path, sysid: int) -> tuple[int, dict[int, list[int]], dict]:
    p, end = check_tlog(path)
    with open(p, "rb") as f:
        data = f.read(end)
    n = len(data)
    times: dict[tuple[int, int, int], list[int]] = {}
    lock = VehicleLock(sysid, RELOCK_S, source=Path(path).name, quiet=True)
    first_att: tuple[int, int] | None = None
    chosen: tuple[int, int] | None = None  # the first confirmed lock: what TlogStream starts with
    hb_type: dict[tuple[int, int], int] = {}  # (sysid, compid) -> its first HEARTBEAT type
    p = 0
    while p + 16 <= n:
        magic = data[p + 8]
        if magic == 0xFD:
            if p + 18 > n:
                break
            ln = data[p + 9]
            src = data[p + 13]
            comp = data[p + 14]
            msgid = data[p + 15] | (data[p + 16] << 8) | (data[p + 17] << 16)
            pay = p + 18
            end = pay + ln + 2 + (13 if data[p + 10] & 1 else 0)
        elif magic == 0xFE:
            ln = data[p + 9]
            src = data[p + 11]
            comp = data[p + 12]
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
            key = (src, comp, msgid)
            lst = times.get(key)
            if lst is None:
                lst = times[key] = []
            if ln >= 4:
                lst.append(data[pay] | (data[pay + 1] << 8) | (data[pay + 2] << 16) | (data[pay + 3] << 24))
            else:  # MAVLink 2 drops trailing zero bytes of the payload, even inside the time field
                lst.append(int.from_bytes(data[pay:pay + ln], "little"))
            if msgid == ATTITUDE_ID and first_att is None and (not sysid or src == sysid):
                first_att = (src, comp)
            if chosen is None:
                lock.telemetry(_tlog_time(data, p), (src, comp), msgid == ATTITUDE_ID)
                if lock.confirmed:
                    chosen = lock.locked
        elif msgid == 0 and ln >= 6:
            hb_type.setdefault((src, comp), data[pay + 4])
            if chosen is None:
                lock.heartbeat(0.0, (src, comp), is_autopilot(data[pay + 4], data[pay + 5]))
        p = end
    chosen = chosen or lock.locked or first_att
    if chosen is None:
        return sysid, {}, {"compid": None, "mav_type": None}
    info = {"compid": chosen[1], "mav_type": hb_type.get(chosen)}
    return chosen[0], {mid: lst for (s, c, mid), lst in times.items() if (s, c) == chosen}, info


def _tlog_time(data: bytes, p: int) -> float:
    return int.from_bytes(data[p:p + 8], "big") * 1e-6
