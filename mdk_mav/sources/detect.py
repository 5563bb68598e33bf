"""Which kind of log a file is, from its first bytes (the extension is only a tie-breaker for damage).

* ``tlog``: an 8-byte big-endian microsecond timestamp, then a MAVLink 1 (0xFE) or 2 (0xFD) frame;
* ``dataflash``: ArduPilot DataFlash binary, records start 0xA3 0x95 and the first one is FMT (type 0x80);
* ``dataflash-text``: the text form of the same (``mavlogdump`` / Mission Planner .log), lines ``FMT, ...``
  (ArduCopter 3.0 / 3.1 text logs: after a few plain header lines);
* ``ulog``: PX4 ULog, magic ``ULog\\x01\\x12\\x35``.

A tlog whose first bytes are damaged is still found when a timestamped frame follows within the first 64 KB,
or when its name ends in .tlog (the tlog reader then reports the damage itself).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from mdk_mav.errors import InputError
from mdk_mav.sources.inputs import check_file
from mdk_mav.sources.tlog_bounds import raw_capture

ULOG_MAGIC = b"ULog\x01\x12\x35"
DF_HEAD = b"\xa3\x95"
DF_FMT = 0x80
NAMES = {"tlog": "MAVLink telemetry log (.tlog)", "dataflash": "ArduPilot DataFlash log (binary .bin)",
         "dataflash-text": "ArduPilot DataFlash log (text .log)", "ulog": "PX4 ULog (.ulg)"}
_EXT = {".tlog": "tlog", ".bin": "dataflash", ".log": "dataflash-text", ".ulg": "ulog"}
_USEC_2000, _USEC_2100 = 946684800 * 10**6, 4102444800 * 10**6
_SNIFF = 65536
_SCAN_LIMIT = 8 << 20  # a .tlog with no record in its first 8 MB is not read further


@dataclass
class Detected:
    path: Path
    kind: str  # one of NAMES
    note: str | None = None  # e.g. the content disagrees with the extension

    @property
    def name(self) -> str:
        return NAMES[self.kind]


def _tlog_like(head: bytes, start: int = 0) -> bool:
    """A plausible tlog record at ``start``: a MAVLink magic byte after a 21st-century timestamp, or after
    any timestamp when the next record follows where the frame's length says (a replay of an onboard log
    writes seconds since boot)."""
    if len(head) < start + 10 or head[start + 8] not in (0xFE, 0xFD):
        return False
    t = int.from_bytes(head[start:start + 8], "big")
    if _USEC_2000 <= t < _USEC_2100:
        return True
    f = start + 8
    n = head[f + 1] + (8 if head[f] == 0xFE else 12 + (13 if len(head) > f + 2 and head[f + 2] & 1 else 0))
    nxt = f + n
    return t < _USEC_2100 and len(head) > nxt + 8 and head[nxt + 8] in (0xFE, 0xFD)


def _kind(head: bytes) -> str | None:
    if head.startswith(ULOG_MAGIC):
        return "ulog"
    if head.startswith(DF_HEAD) and len(head) > 2 and head[2] == DF_FMT:
        return "dataflash"
    text = head.lstrip(b"\xef\xbb\xbf \t\r\n")
    if text.startswith(b"FMT,") or _text_log_after_header(text):
        return "dataflash-text"
    if _tlog_like(head):
        return "tlog"
    return None


_FMT_LINE = re.compile(rb"^FMT, *\d+, *\d+, *[A-Za-z0-9_]+, ")


def _text_log_after_header(text: bytes, max_lines: int = 12) -> bool:
    """ArduCopter 3.0 / 3.1 text logs (ArduPilot's LogAnalyzer examples) start with a few plain lines - the
    log number, the firmware, ``Free RAM: 1044`` - before the first FMT line: printable lines, then
    ``FMT, 128, 89, FMT, ...`` within the first ``max_lines``."""
    lines = text[:4096].split(b"\n")[:max_lines]
    for line in lines:
        line = line.rstrip(b"\r")
        if _FMT_LINE.match(line):
            return True
        if any(c < 0x20 and c != 0x09 or c > 0x7E for c in line):
            return False
    return False


def detect(path: str | Path) -> Detected:
    """The kind of ``path`` by content; a one-line InputError naming what was found if it is none of them."""
    p = check_file(path)
    try:
        with open(p, "rb") as f:
            head = f.read(_SNIFF)
    except OSError as e:
        raise InputError(f"{p}: cannot read: {e.strerror or e}") from None
    by_ext = _EXT.get(p.suffix.lower())
    kind = _kind(head)
    if kind is None:
        # Damage at the very start: a tlog resynchronises on its next record, the others cannot.
        if any(_tlog_like(head, i) for i in _candidates(head)) or (by_ext == "tlog" and _frame_within(p)):
            kind = "tlog"
        elif raw_capture(head):
            raise InputError(f"{p}: MAVLink frames without a tlog's 8-byte timestamps (a raw stream "
                             "capture); record a .tlog with a GCS or MAVProxy (--logfile) instead")
        elif by_ext == "tlog":
            raise InputError(f"{p}: no MAVLink frame in the first {_SCAN_LIMIT >> 20} MB (starts with bytes "
                             f"{head[:8].hex(' ')}); not a telemetry log, or damaged beyond reading")
        elif head.startswith(DF_HEAD):
            raise InputError(f"{p}: DataFlash records without the FMT record first (the start of the log is "
                             "missing or damaged); cannot decode it")
        elif head.startswith(ULOG_MAGIC[:4]):
            raise InputError(f"{p}: a damaged ULog header ('ULog' then {head[4:8].hex(' ') or 'nothing'}, "
                             "expected 01 12 35 and the version)")
        else:
            raise InputError(f"{p}: not a recognised log (starts with bytes {head[:8].hex(' ')}); "
                             "expected a .tlog, an ArduPilot DataFlash .bin/.log or a PX4 .ulg")
    note = None
    if by_ext is not None and by_ext != kind and {by_ext, kind} != {"dataflash", "dataflash-text"}:
        note = (f"{p.name}: the content is a {NAMES[kind]}, not what the extension {p.suffix} suggests; "
                "read by content")
    return Detected(p, kind, note)


def _frame_within(p: Path, limit: int = _SCAN_LIMIT) -> bool:
    """A .tlog whose first 64 KB are damaged: is there a tlog record anywhere in its first ``limit`` bytes?
    Without one it is refused at once: a 200 MB all-zero (sparse) file would otherwise be scanned to its
    end byte by byte."""
    with open(p, "rb") as f:
        data = f.read(limit)
    return any(_tlog_like(data, i) for i in _candidates(data, limit_n=10_000))


def _candidates(head: bytes, limit_n: int = 400):
    """Offsets 8 bytes before each MAVLink magic byte (0xFE, 0xFD) in ``head``, in order, at most
    ``limit_n`` + 1 of them (found with bytes.find: an all-zero megabyte costs next to nothing)."""
    n = 0
    i = 8
    end = len(head) - 2
    while n <= limit_n and i < end:
        hits = [x for x in (head.find(b"\xfe", i, end), head.find(b"\xfd", i, end)) if x >= 0]
        if not hits:
            return
        nxt = min(hits)
        yield nxt - 8
        n += 1
        i = nxt + 1

