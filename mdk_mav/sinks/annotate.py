"""annotated.tlog: the input log with the twin's own MAVLink traffic interleaved in time order.

Every record of the input is copied byte for byte, with its original 8-byte timestamp, in its original
order; the twin's NAMED_VALUE_FLOAT (MDK_CRED, MDK_ERR, ...: mdk_mav/record.py) and STATUSTEXT frames are
inserted between records at the tlog time of the grid sample they describe, sent from the vehicle's
sysid and component 191 - so MAVProxy, MAVExplorer or a GCS replaying the file shows the twin as if it
had been flying on the companion computer.

The pieces, in data order:

    frames = read_frames(path)                      # the input split into records (no payload decoding)
    sysid = vehicle_sysid(frames)                    # whose telemetry it is
    clock = BootClock.from_frames(frames, sysid)     # tlog time -> the vehicle's time_boot_ms
    twin = twin_records(run, ...)                    # [Record]: the twin's record, encoded by sinks.gcs
    for rec in annotated_stream(frames, twin): ...   # one time-ordered stream of Records
    write_tlog(out_path, annotated_stream(frames, twin))

``annotated_stream`` is the seam for a realtime mode: it yields ``Record(t_us, frame, kind)`` in file
order, so a streaming sender can pace on ``t_us`` (sleep until ``(t_us - first_t_us) / 1e6 / speed``
after its start) and ``sendto`` each ``frame`` whose kind is not ``"junk"`` over UDP; ``write_tlog`` is
just the file consumer of the same stream.

Splitting works on the MAVLink framing alone (magic, length, incompat flags), which is why it is much
faster than decoding with pymavlink. A record counts as a record boundary only when the next record
also starts with a MAVLink magic byte (or the file ends); bytes that do not frame (a torn write, a
foreign blob) are passed through untouched as ``"junk"`` and nothing is inserted inside them.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
MSG_HEARTBEAT = 0
MSG_ATTITUDE = 30
MSG_SERVO_OUTPUT_RAW = 36
MSG_NAMED_VALUE_FLOAT = 251
MSG_STATUSTEXT = 253
MAV_TYPE_GCS = 6
MAV_AUTOPILOT_INVALID = 8
COMPID_TWIN = 191


@dataclass(frozen=True)
class Record:
    t_us: int  # tlog timestamp, microseconds since the Unix epoch
    frame: bytes  # one MAVLink frame; for "junk", the raw bytes as found (timestamp included)
    kind: str  # "orig" (input frame), "twin" (inserted by us), "junk" (input bytes that do not frame)
    sysid: int = -1
    compid: int = -1
    msgid: int = -1

    def payload(self) -> bytes:
        if self.kind == "junk" or not self.frame:
            return b""
        if self.frame[0] == MAGIC_V1:
            return self.frame[6 : 6 + self.frame[1]]
        return self.frame[10 : 10 + self.frame[1]]


def frame_length(buf: bytes, i: int) -> int | None:
    """Length of the MAVLink frame starting at buf[i] (v1: header 6 + payload + crc 2; v2: header 10 +
    payload + crc 2 + 13-byte signature when incompat flag 0x01 is set), or None if no frame starts there."""
    n = len(buf)
    if i + 2 > n:
        return None
    magic = buf[i]
    if magic == MAGIC_V1:
        return buf[i + 1] + 8
    if magic == MAGIC_V2:
        if i + 3 > n:
            return None
        return buf[i + 1] + 12 + (13 if buf[i + 2] & 0x01 else 0)
    return None


def _record_end(buf: bytes, pos: int) -> int | None:
    """End offset of the tlog record (8-byte timestamp + frame) at ``pos`` if it is a confirmed record."""
    flen = frame_length(buf, pos + 8)
    if flen is None:
        return None
    end = pos + 8 + flen
    n = len(buf)
    if end > n:
        return None
    if end == n:
        return end
    if end + 9 <= n and buf[end + 8] in (MAGIC_V1, MAGIC_V2):
        return end
    # Followed by damage (or a short tail): keep the frame only if its checksum proves it whole.
    return end if crc_ok(buf, pos + 8) else None


def crc_ok(buf: bytes, i: int) -> bool:
    """The X.25 checksum (with the message's CRC_EXTRA) of the frame at buf[i] matches; an unknown
    message id cannot be checked and counts as not ok."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2
    from pymavlink.generator.mavcrc import x25crc

    v1 = buf[i] == MAGIC_V1
    hdr = 6 if v1 else 10
    ln = buf[i + 1]
    if i + hdr + ln + 2 > len(buf):
        return False
    msgid = buf[i + 5] if v1 else buf[i + 7] | (buf[i + 8] << 8) | (buf[i + 9] << 16)
    cls = mavlink2.mavlink_map.get(msgid)
    if cls is None:
        return False
    crc = x25crc(bytes(buf[i + 1 : i + hdr + ln]))
    crc.accumulate(bytes([cls.crc_extra]))
    return crc.crc == struct.unpack_from("<H", buf, i + hdr + ln)[0]


def split_records(buf: bytes) -> Iterator[Record]:
    """The records of a tlog image, in file order (see the module docstring for junk handling)."""
    n = len(buf)
    pos = 0
    last_t = 0
    unpack = struct.unpack_from
    while pos < n:
        end = _record_end(buf, pos) if pos + 9 <= n else None
        if end is None:
            q = pos + 1
            while q + 9 <= n and _record_end(buf, q) is None:
                q += 1
            if q + 9 > n:
                q = n
            yield Record(last_t, bytes(buf[pos:q]), "junk")
            pos = q
            continue
        (t_us,) = unpack(">Q", buf, pos)
        f = pos + 8
        if buf[f] == MAGIC_V1:
            sysid, compid, msgid = buf[f + 3], buf[f + 4], buf[f + 5]
        else:
            sysid, compid = buf[f + 5], buf[f + 6]
            msgid = buf[f + 7] | (buf[f + 8] << 8) | (buf[f + 9] << 16)
        yield Record(t_us, bytes(buf[f:end]), "orig", sysid, compid, msgid)
        last_t = t_us
        pos = end


def read_frames(path: str | Path) -> list[Record]:
    return list(split_records(Path(path).read_bytes()))


def is_twin_frame(rec: Record) -> bool:
    """A frame the twin itself sent (the daemon, or a replay's annotated stream): from component 191, a
    NAMED_VALUE_FLOAT named ``MDK_*`` or a STATUSTEXT starting ``MDK:``. A GCS recording of the daemon or
    of ``replay --realtime`` carries them; replaying it must not write a second, conflicting series."""
    if rec.kind != "orig" or rec.compid != COMPID_TWIN:
        return False
    if rec.msgid == MSG_NAMED_VALUE_FLOAT:  # wire order: time_boot_ms u32, value f32, name char[10]
        return rec.payload().ljust(18, b"\0")[8:18].startswith(b"MDK_")
    if rec.msgid == MSG_STATUSTEXT:  # severity u8, text char[50]
        return rec.payload().ljust(51, b"\0")[1:51].startswith(b"MDK:")
    return False


def drop_twin_frames(frames: Iterable[Record]) -> tuple[list[Record], int]:
    """(the records without the twin's own frames, how many were dropped)."""
    frames = list(frames)
    kept = [r for r in frames if not is_twin_frame(r)]
    return kept, len(frames) - len(kept)


def vehicle_sysid(frames: Sequence[Record], prefer: int = 0) -> int:
    """The vehicle's sysid: ``prefer`` if non-zero, else the first heartbeat from an autopilot (not a GCS),
    else the sender of the first SERVO_OUTPUT_RAW, else 1."""
    if prefer:
        return int(prefer)
    for r in frames:
        if r.kind == "orig" and r.msgid == MSG_HEARTBEAT:
            p = r.payload().ljust(9, b"\0")  # MAVLink 2 trims trailing zero bytes
            if p[4] != MAV_TYPE_GCS and p[5] != MAV_AUTOPILOT_INVALID:
                return r.sysid
    for r in frames:
        if r.kind == "orig" and r.msgid == MSG_SERVO_OUTPUT_RAW:
            return r.sysid
    return 1


def uses_mavlink1_only(frames: Sequence[Record]) -> bool:
    """True when no input frame is MAVLink 2: then the twin writes MAVLink 1 too, so a v1-only reader
    (pymavlink without MAVLINK20) sees the whole file."""
    return not any(r.kind == "orig" and r.frame[0] == MAGIC_V2 for r in frames)


@dataclass
class BootClock:
    """Maps tlog time to the vehicle's time_boot_ms, from the ATTITUDE frames of that vehicle: the newest
    ATTITUDE at or before t plus the elapsed tlog time (so a reboot's clock reset carries over)."""

    t_s: np.ndarray  # tlog seconds of the reference frames
    boot_ms: np.ndarray

    @classmethod
    def from_frames(cls, frames: Sequence[Record], sysid: int) -> BootClock:
        ts, ms = [], []
        for r in frames:
            if r.kind == "orig" and r.msgid == MSG_ATTITUDE and r.sysid == sysid:
                p = r.payload().ljust(4, b"\0")
                ts.append(r.t_us * 1e-6)
                ms.append(struct.unpack_from("<I", p, 0)[0])
        return cls(np.asarray(ts, dtype=np.float64), np.asarray(ms, dtype=np.float64))

    def __call__(self, t: float) -> int:
        if len(self.t_s) == 0:
            return 0
        i = int(np.searchsorted(self.t_s, t, side="right")) - 1
        i = max(i, 0)
        return int(max(self.boot_ms[i] + (t - self.t_s[i]) * 1000.0, 0.0)) & 0xFFFFFFFF


def send_mask(t: np.ndarray, send_hz: float, new_segment: np.ndarray | None = None) -> np.ndarray:
    """Which grid samples carry NAMED_VALUE_FLOATs at ``send_hz`` (:class:`mdk_mav.sinks.gcs.SendSchedule`
    on the sample clock); the schedule restarts at every new segment."""
    from mdk_mav.sinks.gcs import SendSchedule

    sched = SendSchedule(send_hz)
    out = np.zeros(len(t), dtype=bool)
    for k, tk in enumerate(np.asarray(t, dtype=np.float64).tolist()):
        if new_segment is not None and new_segment[k]:
            sched.restart()
        out[k] = sched.due(tk)
    return out


class _Row:
    """Row ``k`` of a run's columns, read like a step result (``gcs.values``)."""

    __slots__ = ("run", "k")

    def __init__(self, run, k: int):
        self.run, self.k = run, k

    def __getattr__(self, name: str):
        col = getattr(self.run, name)
        return None if col is None else col[self.k]


def twin_records(run, messages, send_hz: float, boot_clock, mavlink1: bool = False) -> list[Record]:
    """The twin's frames for one replay, in time order: its record's NAMED_VALUE_FLOATs at ``send_hz``
    (``gcs.values`` of each sent sample; the schedule restarts at every segment) and the STATUSTEXTs the
    twin said (``run.started``, then ``run.alerts`` per sample), stamped with the sample's tlog time.
    ``run``: a twin.batch.TwinRun (``t`` in tlog seconds); ``messages`` a ``sinks.gcs.TwinMessages``."""
    from mdk_mav.sinks.gcs import values

    t_tlog = np.asarray(run.t, dtype=np.float64)
    out: list[Record] = []
    if len(t_tlog) == 0:
        return out
    sysid, compid = messages.sysid, messages.compid

    def emit(t: float, msg) -> None:
        frame = bytes(msg.pack(messages.mav, force_mavlink1=mavlink1))
        out.append(Record(int(round(t * 1e6)), frame, "twin", sysid, compid, msg.get_msgId()))

    for sev, text in run.started:
        emit(float(t_tlog[0]), messages.statustext(sev, text))
    sends = send_mask(t_tlog, send_hz, run.new_segment)
    for k in range(len(t_tlog)):
        tk = float(t_tlog[k])
        if sends[k]:
            for msg in messages.named_values(boot_clock(tk), values(_Row(run, k))):
                emit(tk, msg)
        for sev, text in run.alerts[k] or ():
            emit(tk, messages.statustext(sev, text))
    return out


def statustexts(records: Iterable[Record]) -> list[tuple[float, int, str]]:
    """(t seconds, severity, text) of the STATUSTEXT records among ``records``, decoded from their bytes:
    what a GCS shows of a replay."""
    out = []
    for r in records:
        if r.msgid != MSG_STATUSTEXT:
            continue
        p = r.payload().ljust(51, b"\0")
        out.append((r.t_us * 1e-6, int(p[0]), p[1:51].rstrip(b"\0").decode("utf-8", "replace")))
    return out


def annotated_stream(frames: Iterable[Record], twin: Iterable[Record]) -> Iterator[Record]:
    """The input records in file order with the twin records interleaved: each twin record goes right
    before the first input record with a later timestamp (input first on a tie, since the twin speaks
    about a sample only after the telemetry that made it). Twin records must be in time order."""
    twin_it = iter(twin)
    pending = next(twin_it, None)
    for rec in frames:
        while pending is not None and pending.t_us < rec.t_us:
            yield pending
            pending = next(twin_it, None)
        yield rec
    while pending is not None:
        yield pending
        pending = next(twin_it, None)


def write_tlog(path: str | Path, stream: Iterable[Record]) -> dict:
    """Write a stream of records as a .tlog (atomically); returns counts per kind."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    counts = {"orig": 0, "twin": 0, "junk": 0}
    pack = struct.Struct(">Q").pack
    with open(tmp, "wb") as fh:
        for rec in stream:
            if rec.kind == "junk":
                fh.write(rec.frame)
            else:
                fh.write(pack(rec.t_us))
                fh.write(rec.frame)
            counts[rec.kind] += 1
    os.replace(tmp, path)
    return counts
