"""The tlog reader's frames without decoding them: what :class:`~mdk_mav.sources.tlog.TlogStream` would read,
found by walking the bytes, with only the few messages the state needs decoded (numpy, on the payloads).

:func:`walk` reproduces, frame for frame, what pymavlink's ``mavmmaplog.recv_msg`` returns for the file, as
``TlogStream`` reads it: the 8-byte timestamp read before each frame, the parser's buffer and expected length,
its resync on a bad start byte, the BAD_DATA of a frame whose CRC (pymavlink's CRC_EXTRA, x25crc) or
incompat flags are wrong, the timestamp re-scan after damage, and even the state the reader's opening index
pass (``init_arrays``) leaves behind. The common case (parser buffer empty, a whole frame where the next one
is expected) is handled here with a header look and one CRC call; anything else - damage, a short MAVLink 1
frame after a MAVLink 2 one, the end of the file - is handed to pymavlink's own parser, fed exactly the reads
``mavlogfile`` would make, until its buffer is empty again. So the same frames are accepted, with the same
timestamps, as by the reader (tests/test_ingest_fast.py checks it on every project and real tlog and fuzzed
variants of them). ``walk`` raises :class:`Unsupported` when it cannot promise that (a dialect other than
MAVLink 2, an index pass or a parse that pymavlink itself fails on); the caller then uses the decoding reader.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

_V1, _V2 = 0xFE, 0xFD
_SCAN_BACK_S = 3 * 24 * 60 * 60  # mavlogfile.scan_timestamp's "reasonable range" after BAD_DATA
_UNKNOWN = -2  # MAVLink_unknown's id; such frames are good, with source (0, 0)
_NP = {"B": "u1", "b": "i1", "H": "<u2", "h": "<i2", "I": "<u4", "i": "<i4", "Q": "<u8", "q": "<i8",
       "f": "<f4", "d": "<f8"}


class Unsupported(Exception):
    """The fast walk cannot promise the decoding reader's result for this file."""


@dataclass
class Walk:
    """Every frame the reader would return as a message (BAD_DATA excluded), in order."""

    data: bytes
    q: np.ndarray            # frame start in ``data`` (fast frames) or -1 - index into ``msgs``
    msgs: list = field(default_factory=list)  # (timestamp, pymavlink message) parsed by pymavlink itself
    n_bad: int = 0
    # per good frame, filled by ``_columns``
    t: np.ndarray | None = None
    mid: np.ndarray | None = None
    src: np.ndarray | None = None  # sysid << 8 | compid
    size: np.ndarray | None = None  # frame bytes (the reader's len(msg.get_msgbuf()))


def _mavlink():
    from pymavlink import mavutil

    mav = mavutil.mavlink
    if mav.WIRE_PROTOCOL_VERSION != "2.0":  # mavutil would switch dialects on the first frame
        raise Unsupported("pymavlink dialect is not MAVLink 2")
    return mav


def _crc_fn(mav):
    """pymavlink's CRC-16/MCRF4XX as ``crc(data, start)`` (fastcrc, as the dialect uses when installed)."""
    try:
        from pymavlink.generator.mavcrc import mcrf4xx
    except ImportError:  # pragma: no cover - older pymavlink
        mcrf4xx = None
    if mcrf4xx is not None:
        return mcrf4xx

    def crc(data, start: int = 0xFFFF) -> int:
        c = mav.x25crc()
        c.crc = start
        c.accumulate(bytes(data))
        return c.crc
    return crc


class _Reader:
    """``mavlogfile.recv_msg`` on ``data``: pre_message's timestamp read, then pymavlink's parser fed
    ``bytes_needed()`` at a time. Only used where the fast path cannot be sure."""

    def __init__(self, data: bytes, mav):
        self.data, self.n, self.pos = data, len(data), 0
        self.mav = mav.MAVLink(None)
        self.mav.robust_parsing = True
        self.ts: float | None = None  # None: mavlogfile's wall-clock start value, never a log time
        self.last_ts: float | None = None  # the last good message's timestamp
        self.last_bad = False

    def read(self, k: int) -> bytes:
        s = self.data[self.pos:self.pos + k]
        self.pos += len(s)
        return s

    def timestamp(self, tbuf: bytes) -> float:
        t = int.from_bytes(tbuf, "big") * 1.0e-6
        if self.last_ts is not None and self.last_bad and abs(t - self.last_ts) > _SCAN_BACK_S:
            while abs(t - self.last_ts) > _SCAN_BACK_S:
                c = self.read(1)
                if len(c) != 1:
                    break
                tbuf = tbuf[1:] + c
                t = int.from_bytes(tbuf, "big") * 1.0e-6
        return t

    def recv(self):
        tbuf = self.read(8)
        if len(tbuf) == 8:
            self.ts = self.timestamp(tbuf)
        mav = self.mav
        while True:
            s = self.read(mav.bytes_needed())
            try:
                m = mav.parse_char(s)
            except Exception as e:  # the reader skips on after a decoder error; not reproduced here
                raise Unsupported(f"pymavlink's parser failed: {type(e).__name__}") from None
            if m is not None:
                self.post(m)
                return m
            if not s:
                return None

    def post(self, m) -> None:
        self.last_bad = m.get_type() == "BAD_DATA"
        if not self.last_bad:
            if self.ts is None:
                raise Unsupported("a frame before any timestamp (the reader would use the wall clock)")
            self.last_ts = self.ts


def _index_pass(rd: _Reader, mav, runs: dict | None = None) -> None:
    """``mavmmaplog.init_arrays``: decodes the first frame of every message type it finds (its own header
    walk, resyncing byte by byte), which leaves the parser, the timestamp and the BAD_DATA flag as the real
    reading then starts with them. ``runs`` (:func:`_runs`): stretches of whole frames back to back, which
    its walk steps through frame by frame - jumped over, only their first frame of each type looked at."""
    data, n, known = rd.data, rd.n, mav.mavlink_map
    seen: set[int] = set()
    instanced: set[int] = set()
    ofs = 0
    runs = runs or {}
    while ofs + 14 < n:
        run = runs.get(ofs)
        if run is not None:
            for start, mtype in run[1]:
                if mtype in known and mtype not in seen:
                    seen.add(mtype)
                    rd.pos = start
                    m = rd.recv()
                    if m is None:
                        raise Unsupported("the reader's index pass fails on this file")
                    if m._instance_field is not None:
                        instanced.add(mtype)
            ofs = run[0]
            continue
        marker = data[ofs + 8]
        plen = data[ofs + 9]
        if marker == _V1:
            mtype, mlen, dofs = data[ofs + 13], plen + 16, 14
        elif marker == _V2:
            if ofs + 18 > n:
                break
            mtype = data[ofs + 15] | (data[ofs + 16] << 8) | (data[ofs + 17] << 16)
            mlen, dofs = plen + 20 + (13 if data[ofs + 10] & 1 else 0), 18
        else:
            ofs += 1
            continue
        if mtype not in seen:
            if mtype not in known:
                ofs += mlen
                continue
            seen.add(mtype)
            rd.pos = ofs
            m = rd.recv()
            if m is None:  # pymavlink's init_arrays raises here: let the decoding reader report it
                raise Unsupported("the reader's index pass fails on this file")
            if m._instance_field is not None:
                instanced.add(mtype)
        if mtype in instanced and ofs + dofs + plen > n:
            break
        ofs += mlen
    rd.pos = 0


def _ts(data: bytes, q: int) -> float:
    return int.from_bytes(data[q - 8:q], "big") * 1.0e-6


def walk(data: bytes, fast=None) -> Walk:
    """All good frames of a tlog as the reader returns them (see the module docstring); raises Unsupported.

    The reading is walked first as if the index pass had left a fresh reader; the index pass then jumps
    over the frames found (:func:`_runs`). When the state it leaves could change the reading's first frame
    (junk or a bad frame first, a short MAVLink 1 frame first), the reading is walked again from it.
    ``fast(data, mav)``: a reading of a clean file in one tight pass, or None for the reader's own loop
    (``tlog_tiled.walk`` passes its ``tiled_reading``)."""
    mav = _mavlink()
    w = fast(data, mav) if fast is not None else None
    bad_q: list[int] = []
    if w is None:
        w, bad_q = _reading(_Reader(data, mav), mav)
    rd = _Reader(data, mav)
    _index_pass(rd, mav, _runs(data, np.concatenate([w.q[w.q >= 0], np.asarray(bad_q, np.int64)])))
    # From the first good frame on (the file's first record, whole), both states read the same.
    L = 0
    if len(w.q) and w.q[0] == 8:
        L = data[9] + (12 + 13 * (data[10] & 1) if data[8] == _V2 else 8)
    if not (L and L >= rd.mav.expected_length and rd.mav.buf_len() == 0 and not rd.last_bad):
        rd.pos = 0
        w, _ = _reading(rd, mav)
    _columns(w, mav)
    return w


def _runs(data: bytes, q: np.ndarray) -> dict[int, tuple[int, list[tuple[int, int]]]]:
    """Frames found at ``q`` (any order), as stretches back to back: {first record start: (end, [(record
    start, message id) of the first frame of each id, in order])}."""
    q = np.sort(q)
    if not len(q):
        return {}
    D = np.frombuffer(data, dtype=np.uint8)
    v2 = D[q] == _V2
    L = D[q + 1].astype(np.int64) + np.where(v2, 12 + 13 * (D[q + 2] & 1).astype(np.int64), 8)
    mid = np.where(v2, D[q + 7].astype(np.int64) | (D[q + 8].astype(np.int64) << 8)
                   | (D[q + 9].astype(np.int64) << 16), D[q + 5])
    end = q + L
    cut = np.flatnonzero(q[1:] != end[:-1] + 8) + 1  # the next frame starts after its timestamp
    out = {}
    for a, b in zip(np.r_[0, cut].tolist(), np.r_[cut, len(q)].tolist(), strict=True):
        _, first = np.unique(mid[a:b], return_index=True)
        first = np.sort(first) + a
        heads = list(zip((q[first] - 8).tolist(), mid[first].tolist(), strict=True))
        out[int(q[a]) - 8] = (int(end[b - 1]), heads)
    return out


def _reading(rd: _Reader, mav) -> tuple[Walk, list[int]]:
    """The reader's recv_msg loop from ``rd``'s state: the good frames, and where fast frames were bad."""
    data = rd.data
    crc = _crc_fn(mav)
    extra = {mid: bytes((cls.crc_extra,)) for mid, cls in mav.mavlink_map.items()}
    view = memoryview(data)
    parser = rd.mav
    n = len(data)
    qs: list[int] = []
    bad_q: list[int] = []
    msgs: list = []
    n_bad = 0
    pos = rd.pos
    E = parser.expected_length
    # The fast path needs the parser's buffer empty and no timestamp re-scan due (the last frame good).
    ok = parser.buf_len() == 0 and not rd.last_bad
    rec_q = good_q = -1  # the last fast frame and the last good one since the slow path ran
    while True:
        q = pos + 8
        # A whole frame at q at least as long as the parser's next read (a shorter one would leave bytes in
        # its buffer): read here.
        if ok and q + E <= n:
            m0 = data[q]
            if m0 == _V2:
                flags = data[q + 2]
                sig = 13 if flags & 1 else 0
                L = data[q + 1] + 12 + sig
                hl = 12
            elif m0 == _V1:
                flags = sig = 0
                L = data[q + 1] + 8
                hl = 8
            else:
                L = 0
            if L >= E and q + L <= n:
                pos = q + L
                E = hl  # what the parser expects after a frame of this version
                rec_q = q
                if flags & 0xFE:  # MAVLink 2 incompat flags other than "signed"
                    n_bad += 1
                    ok = False
                    bad_q.append(q)
                    continue
                mid = (data[q + 7] | (data[q + 8] << 8) | (data[q + 9] << 16)) if m0 == _V2 else data[q + 5]
                x = extra.get(mid)
                if x is not None:
                    e = pos - 2 - sig
                    if crc(x, crc(view[q + 1:e])) != data[e] | (data[e + 1] << 8):
                        n_bad += 1
                        ok = False
                        bad_q.append(q)
                        continue
                qs.append(q)
                good_q = q
                continue
        if rec_q >= 0:  # hand the slow path the reader state the fast frames left
            rd.ts = _ts(data, rec_q)
            if good_q >= 0:
                rd.last_ts = _ts(data, good_q)
            rd.last_bad = good_q != rec_q
            rec_q = good_q = -1
        parser.expected_length = E
        rd.pos = pos
        m = rd.recv()
        pos = rd.pos
        E = parser.expected_length
        ok = parser.buf_len() == 0 and not rd.last_bad
        if m is None:
            break
        if rd.last_bad:
            n_bad += 1
        else:
            qs.append(-1 - len(msgs))
            msgs.append((rd.ts, m))
    return Walk(data=data, q=np.asarray(qs, dtype=np.int64), msgs=msgs, n_bad=n_bad), bad_q


def _columns(w: Walk, mav) -> None:
    """Timestamp, message id, source and frame size of every good frame (numpy on the headers)."""
    D = np.frombuffer(w.data, dtype=np.uint8)
    q = w.q
    fast = q >= 0
    qf = q[fast]
    v2 = D[qf] == _V2
    plen = D[qf + 1].astype(np.int64)
    size = plen + np.where(v2, 12 + 13 * (D[qf + 2] & 1).astype(np.int64), 8)
    mid = np.where(v2, D[qf + 7].astype(np.int64) | (D[qf + 8].astype(np.int64) << 8)
                   | (D[qf + 9].astype(np.int64) << 16), D[qf + 5])
    known = np.isin(mid, np.fromiter(mav.mavlink_map.keys(), dtype=np.int64))
    src = np.where(v2, (D[qf + 5].astype(np.int64) << 8) | D[qf + 6],
                   (D[qf + 3].astype(np.int64) << 8) | D[qf + 4])
    src = np.where(known, src, 0)  # pymavlink gives an unknown message no header: source (0, 0)
    mid = np.where(known, mid, _UNKNOWN)
    tus = np.zeros(len(qf), dtype=np.uint64)
    for k in range(8):
        tus |= D[qf - 8 + k].astype(np.uint64) << np.uint64(56 - 8 * k)
    t = tus.astype(np.float64) * 1.0e-6
    big = np.flatnonzero(tus >= np.uint64(1 << 53))  # beyond float64's integers: convert as Python does
    for i in big.tolist():
        t[i] = int(tus[i]) * 1.0e-6
    n = len(q)
    w.t, w.mid, w.src, w.size = (np.empty(n, np.float64), np.empty(n, np.int64), np.empty(n, np.int64),
                                 np.empty(n, np.int64))
    w.t[fast], w.mid[fast], w.src[fast], w.size[fast] = t, mid, src, size
    slow = np.flatnonzero(~fast)
    for i, (ts, m) in zip(slow.tolist(), w.msgs, strict=True):
        w.t[i] = ts
        w.mid[i] = m.get_msgId()
        w.src[i] = (m.get_srcSystem() << 8) | m.get_srcComponent()
        w.size[i] = len(m.get_msgbuf())


def _layout(cls) -> list[tuple[str, int]]:
    """The wire fields of a message class as (struct code, count): ``"<I4fffffB"`` -> [("I", 1), ("f", 4),
    ...]; a char array is ("s", length)."""
    import re

    out = []
    for count, ch in re.findall(r"(\d*)([a-zA-Z])", cls.unpacker.format.lstrip("<")):
        if ch != "s" and ch not in _NP:
            raise Unsupported(f"{cls.msgname}: struct code {ch!r} is not decoded here")
        out.append((ch, int(count or 1)))
    return out


def fields(w: Walk, mid: int, names: list[str], rows: np.ndarray) -> dict[str, np.ndarray]:
    """The named fields of the good frames ``rows`` (all of message ``mid``), decoded as pymavlink does:
    its struct layout and field order, a short (MAVLink 2 zero-trimmed) payload padded with zeros; an array
    field is an (n, length) array, a char array an object array of the str pymavlink makes of it (cut at
    the first NUL, ASCII with replacement characters)."""
    from pymavlink import mavutil

    cls = mavutil.mavlink.mavlink_map[mid]
    lay = _layout(cls)
    size = cls.unpacker.size
    sizes = [count * (1 if ch == "s" else np.dtype(_NP[ch]).itemsize) for ch, count in lay]
    offs = np.cumsum([0] + sizes)
    formats = [f"S{count}" if ch == "s" else (_NP[ch] if count == 1 else (_NP[ch], (count,)))
               for ch, count in lay]
    col = {name: cls.orders[i] for i, name in enumerate(cls.fieldnames)}
    dt = np.dtype({"names": [f"f{j}" for j in range(len(lay))], "formats": formats,
                   "offsets": offs[:-1].tolist(), "itemsize": size})
    q = w.q[rows]
    fast = q >= 0
    qf = q[fast]
    D = np.frombuffer(w.data, dtype=np.uint8)
    v2 = D[qf] == _V2
    start = qf + np.where(v2, 10, 6)
    plen = D[qf + 1].astype(np.int64)
    if len(start) and int(start.max()) + size > len(D):  # a short payload near the end: pad the file
        D = np.concatenate([D, np.zeros(size, np.uint8)])
    pay = np.lib.stride_tricks.sliding_window_view(D, size)[start]  # a copy: (frames, size) from each start
    short = np.flatnonzero(plen < size)  # MAVLink 2 trimmed the trailing zeros: put them back
    if len(short):
        pay[short] = np.where(np.arange(size) < plen[short, None], pay[short], 0)
    rec = pay.view(dt).reshape(-1)
    out = {}
    for name in names:
        j = col[name]
        a = rec[f"f{j}"]
        if lay[j][0] == "s":  # as the dialect's message class does with the NUL-padded bytes
            a = np.array([b.split(b"\x00", 1)[0].decode("ascii", errors="replace") for b in a.tolist()],
                         dtype=object)
        full = np.empty((len(q),) + a.shape[1:], dtype=a.dtype)
        full[fast] = a
        for i in np.flatnonzero(~fast).tolist():
            full[i] = getattr(w.msgs[-1 - int(q[i])][1], name)
        out[name] = full
    return out
