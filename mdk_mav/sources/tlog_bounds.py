"""The bounds of a tlog read (issue 23): where its content ends (a zero tail is not walked) and whether it is
a tlog at all (a raw MAVLink capture is refused in one line). Used by every tlog reader in tlog.py."""

from __future__ import annotations

import os
from pathlib import Path

from mdk_mav.errors import InputError

ZERO_TAIL_MIN = 4096  # zero bytes at the end of a file shorter than this are not worth a note
_CHUNK = 1 << 20


def data_end(path: str | Path) -> int:
    """Where a tlog's content ends: the file size less the zero bytes at its end. An SD card after a power
    cut, a preallocated or sparse file end in megabytes of zeros, which pymavlink's reader walks a byte at
    a time (1.5 s per MB, 2026-12-23); the readers here stop at the last non-zero byte instead - the rule
    sources/detect.py applies to a file that is zeros from its start. Read backwards in 1 MB chunks (a hole
    of a sparse file costs no disk reads)."""
    p = Path(path)
    size = os.path.getsize(p)
    end = size
    with open(p, "rb") as f:
        while end > 0:
            start = max(0, end - _CHUNK)
            f.seek(start)
            chunk = f.read(end - start)
            kept = len(chunk.rstrip(b"\0"))
            if kept:
                return start + kept
            end = start
    return 0


def raw_capture(head: bytes) -> bool:
    """The file starts with MAVLink frames back to back and no 8-byte timestamps (a raw stream capture: a
    tlog's first byte is the top byte of a microsecond timestamp, 0x00 for any time before 2540)."""
    i = 0
    for _ in range(3):
        if i + 3 > len(head) or head[i] not in (0xFD, 0xFE):
            return False
        n = head[i + 1]
        i += (12 + n + (13 if head[i + 2] & 1 else 0)) if head[i] == 0xFD else 8 + n
    return True


def check_tlog(path: str | Path) -> tuple[Path, int]:
    """``check_file`` plus the tlog's own bounds: a raw capture is a one-line InputError; returns the path
    and where its content ends (``data_end``)."""
    from mdk_mav.sources.inputs import check_file

    p = check_file(path)
    try:
        with open(p, "rb") as f:
            head = f.read(512)
    except OSError as e:
        raise InputError(f"{p}: cannot read: {e.strerror or e}") from None
    if raw_capture(head):
        raise InputError(f"{p}: MAVLink frames without a tlog's 8-byte timestamps (a raw stream capture, "
                         "not a .tlog); record a .tlog with a GCS or MAVProxy (--logfile) instead")
    end = data_end(p)
    if end == 0:
        raise InputError(f"{p}: only zero bytes, no MAVLink frame (an empty or wiped file)")
    return p, end


def bounded_reader(path: Path, end: int):
    """pymavlink's mmap tlog reader that ends at byte ``end`` (the zero tail is never walked)."""
    from pymavlink import mavutil

    class Reader(mavutil.mavmmaplog):
        def init_arrays(self, progress_callback=None):
            self.data_len = min(self.data_len, end)
            super().init_arrays(progress_callback)

    conn = Reader(str(path))
    conn.f = _Bounded(conn.f, end)
    return conn


class _Bounded:
    """A read-only file that ends at ``end`` (for pymavlink's sequential reads)."""

    def __init__(self, f, end: int):
        self._f, self._end = f, end

    def read(self, n: int = -1) -> bytes:
        left = max(0, self._end - self._f.tell())
        return self._f.read(left if n is None or n < 0 else min(n, left))

    def __getattr__(self, name):
        return getattr(self._f, name)
