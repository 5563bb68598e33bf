"""DataFlash record access for mdk_mav.sources.dataflash: rows of the record types the state needs.

Binary logs use pymavlink's DFReader index (every record's file offset, by type) and unpack only the
needed types, one numpy step per type, with the reader's own FMT structs and multipliers; text logs go
through ``DFReader_text``. What pymavlink's C indexer prints about damaged bytes is captured and becomes
one warning instead of a line per byte on the terminal.
"""

from __future__ import annotations

import contextlib
import functools
import io
import re
from pathlib import Path

import numpy as np

EKF_TYPES = ("XKF1", "NKF1", "EKF1")
# what the text reader keeps: the state, the extra signals (RATE, IMU), the barometer (BARO, CTUN), MOT
# (3.1-era motors) and the health records (mdk_mav.sources.dataflash_health)
HEALTH_TYPES = ("ERR", "EV", "MSG", "MODE", "XKF4", "NKF4", "EKF4", "VIBE", "BAT", "CURR", "RAD", "RSSI")
NEEDED = ("ATT", *EKF_TYPES, "POS", "GPS", "RCOU", "MOT", "ARM", "PARM", "RATE", "IMU", "BARO", "CTUN",
          *HEALTH_TYPES)


class _Records:
    """Rows of chosen columns of one record type, with file positions (offsets or sequence numbers)."""

    def __init__(self, path: Path, text: bool):
        from pymavlink import DFReader

        self.text = text
        self._bytes: np.ndarray | None = None
        self.captured = io.StringIO()  # DFReader prints damage reports; they become warnings, not noise
        self.bad_lines = 0
        with contextlib.redirect_stdout(self.captured), contextlib.redirect_stderr(self.captured):
            if text:
                self.r = DFReader.DFReader_text(str(path), zero_time_base=True)
                self._text_rows()
            else:
                # pymavlink's compiled indexer prints one C-level line per damaged byte: catch the file
                # descriptors, not only sys.stdout
                with _quiet_fds() as printed:
                    self.r = _Binary(str(path), zero_time_base=True)
                self.captured.write(printed.text)
        if text:
            self.counts = {k: len(v[1]) for k, v in self._rows.items()}
            self.counts.update(self._other_counts)
        else:
            self.counts = {}
            for tid, n in enumerate(self.r.counts):
                name = self.r.id_to_name.get(tid)
                if n and name:
                    self.counts[name] = self.counts.get(name, 0) + n

    def _text_rows(self) -> None:
        rows: dict[str, tuple[list[str], list, list]] = {}
        other: dict[str, int] = {}
        r = self.r
        seq = 0
        while True:
            try:
                m = r.recv_msg()
            except Exception:  # a damaged line (DFReader has already moved past it): skip it, not forever
                self.bad_lines += 1
                if self.bad_lines > 10000:
                    break
                continue
            if m is None:
                break
            seq += 1
            name = m.get_type()
            if name not in NEEDED:
                other[name] = other.get(name, 0) + 1
                continue
            entry = rows.get(name)
            if entry is None:
                entry = rows[name] = (list(m._fieldnames), [], [])
            cols = entry[0]
            if list(m._fieldnames) != cols:
                continue
            try:  # DFMessage converts text to numbers on access: a damaged line fails here
                row = [getattr(m, c) for c in cols]
            except Exception:
                self.bad_lines += 1
                continue
            entry[1].append(seq)
            entry[2].append(row)
        self._rows = rows
        self._other_counts = other

    def columns(self, name: str) -> list[str] | None:
        if self.text:
            e = self._rows.get(name)
            return e[0] if e else None
        tid = self.r.name_to_id.get(name)
        return list(self.r.formats[tid].columns) if tid is not None else None

    def get(self, name: str, cols: list[str], numeric: bool = True) -> tuple[np.ndarray, list | np.ndarray]:
        """(positions (n,), rows): an (n, len(cols)) float array, or a list of tuples when not numeric."""
        if self.text:
            e = self._rows.get(name)
            if e is None:
                return np.zeros(0), (np.zeros((0, len(cols))) if numeric else [])
            idx = [e[0].index(c) for c in cols]
            rows = [tuple(row[i] for i in idx) for row in e[2]]
            pos = np.asarray(e[1], dtype=float)
        else:
            pos, colv = self._binary(name, cols)
            if not numeric:
                return pos, list(zip(*colv, strict=True)) if colv else []
            if not colv:
                return pos, np.zeros((0, len(cols)))
            return pos, np.column_stack([np.asarray(v, dtype=float) for v in colv])
        if not numeric:
            return pos, rows
        arr = np.asarray(rows, dtype=float) if rows else np.zeros((0, len(cols)))
        return pos, arr.reshape(len(rows), len(cols))

    def _binary(self, name: str, cols: list[str]):
        """All records of one type at once: the index's offsets gather the records' bytes into a numpy
        structured array built from the reader's own FMT struct (one vectorised step instead of one
        DFMessage per record)."""
        r = self.r
        tid = r.name_to_id.get(name)
        if tid is None:
            return np.zeros(0), []
        fmt = r.formats[tid]
        dtype = _numpy_dtype(fmt)
        if dtype is None or dtype.itemsize != fmt.len - 3:
            return np.zeros(0), []  # a FMT record that disagrees with itself: not decodable
        offs = np.asarray(r.offsets[tid], dtype=np.int64)
        offs = offs[offs <= r.data_len - fmt.len]
        if self._bytes is None:
            self._bytes = np.frombuffer(r.data_map, dtype=np.uint8)
        recs = self._bytes[(offs + 3)[:, None] + np.arange(dtype.itemsize)].view(dtype).reshape(len(offs))
        out = []
        for c in cols:
            i = fmt.colhash[c]
            v = recs[f"f{i}"]
            m = fmt.msg_mults[i]
            if m is not None:
                # as DFMessage does: dividing by 1e2 / 1e7 is more exact than multiplying by 1e-2 / 1e-7
                v = v / (1.0 / m) if 0.0 < m < 1.0 else v * m
            out.append(v)
        return offs.astype(float), out

    def bytes_good(self) -> int:
        if self.text:
            return self.r.data_len
        r = self.r
        return sum(n * r.formats[tid].len for tid, n in enumerate(r.counts) if n and tid in r.formats)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.r.close()


_NP = {"b": "i1", "B": "u1", "h": "<i2", "H": "<u2", "i": "<i4", "I": "<u4", "f": "<f4", "d": "<f8",
       "e": "<f2", "q": "<i8", "Q": "<u8"}


def _numpy_dtype(fmt) -> np.dtype | None:
    """The record layout of a DFFormat as a packed numpy dtype (fields f0, f1, ...), None if unknown."""
    parts = re.findall(r"(\d*)([a-zA-Z])", fmt.msg_struct.lstrip("<"))
    fields = []
    for i, (count, ch) in enumerate(parts):
        if ch == "s":
            fields.append((f"f{i}", f"S{int(count or 1)}"))
        elif ch in _NP and not count:
            fields.append((f"f{i}", _NP[ch]))
        else:
            return None
    return np.dtype(fields) if fields else None


class _Printed:
    text = ""


@contextlib.contextmanager
def _quiet_fds():
    """Send what C code prints on fds 1 and 2 to a temporary file for the duration; ``.text`` after."""
    import os
    import sys
    import tempfile

    out = _Printed()
    for stream in (sys.stdout, sys.stderr, sys.__stdout__, sys.__stderr__):
        with contextlib.suppress(Exception):
            stream.flush()
    try:
        saved = [os.dup(1), os.dup(2)]
    except OSError:  # no fds 1 / 2 (a detached process): nothing to keep quiet
        yield out
        return
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        try:
            os.dup2(tmp.fileno(), 1)
            os.dup2(tmp.fileno(), 2)
            yield out
        finally:
            for stream in (sys.__stdout__, sys.__stderr__):
                with contextlib.suppress(Exception):
                    stream.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])
            tmp.seek(0)
            out.text = tmp.read(1 << 20).decode("latin-1")


@functools.cache
def _binary_class():
    from pymavlink import DFReader

    class Binary(DFReader.DFReader_binary):
        # The state uses the log's own boot clock; pymavlink's GPS-based wall clock would cost a pass over
        # a log without GPS and is never used here.
        def init_clock(self):
            self.clock = None
            self._rewind(keep_messages=True)

    return Binary


def _Binary(path: str, zero_time_base: bool = True):
    return _binary_class()(path, zero_time_base=zero_time_base)


def _time_col(cols: list[str], prefer: tuple[str, ...] = ("TimeUS", "TimeMS")) -> tuple[str, float] | None:
    for c in prefer:
        if c in cols:
            return c, (1e-6 if c == "TimeUS" else 1e-3)
    return None


def _text(v) -> str:
    if isinstance(v, bytes):
        v = v.decode("latin-1")
    return str(v).split("\x00", 1)[0].strip()
