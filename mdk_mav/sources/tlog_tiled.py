"""Whole-file shortcuts of the tlog fast path for a clean file (issue 22 item 6), each taken only where it
gives what :mod:`mdk_mav.sources.tlog_scan`'s reader-exact walk and :mod:`mdk_mav.sources.tlog`'s header
pre-scan give (tests/test_ingest_fast.py compares them on every tlog):

* :func:`tiled_reading` - a file that is one good frame after another to its last byte: the frame chain for
  all candidate start bytes at once (:func:`frame_chain`, pointer doubling), every CRC at once
  (:func:`crc_many`), instead of the reader's frame-by-frame loop;
* :func:`walk_file` keeps the last file's walk, so the pre-scan and the assembly walk it once;
* :func:`prescan_walked` - ``tlog._prescan``'s result from that walk.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mdk_mav.sources.lock import VehicleLock, is_autopilot
from mdk_mav.sources.tlog_scan import _V1, _V2, Unsupported, Walk, fields, walk

_WALK_CACHE: dict = {}  # the last file's walk: the pre-scan and the assembly read it once


def walk_file(path) -> Walk:
    """:func:`walk` of a file up to where its content ends (a zero tail is not walked: tlog_bounds.data_end),
    kept (keyed by path, size and mtime) until :func:`forget`."""
    from mdk_mav.sources.tlog_bounds import data_end

    p = Path(path)
    st = p.stat()
    key = (str(p.resolve()), st.st_size, st.st_mtime_ns)
    hit = _WALK_CACHE.get(key)
    if hit is None:
        _WALK_CACHE.clear()
        end = data_end(p)
        try:
            with open(p, "rb") as f:
                hit = walk(f.read(end), fast=tiled_reading)
        except Unsupported as e:
            hit = e
        _WALK_CACHE[key] = hit
    if isinstance(hit, Unsupported):
        raise hit
    return hit


def forget() -> None:
    _WALK_CACHE.clear()


def tiled(w: Walk) -> bool:
    """Every byte of the file is in a good frame read on the fast path (no damage, no junk, no frame for
    pymavlink's parser): what a headers-only walk finds is then exactly these frames."""
    return w.n_bad == 0 and bool((w.q >= 0).all()) and int(w.size.sum()) + 8 * len(w.q) == len(w.data)


def first_u32(w: Walk, rows: np.ndarray) -> np.ndarray:
    """The first uint32 of each frame's payload (MAVLink 2 trims trailing zero bytes: missing bytes are 0)."""
    D = np.frombuffer(w.data, dtype=np.uint8)
    q = w.q[rows]
    pay = q + np.where(D[q] == _V2, 10, 6)
    plen = D[q + 1].astype(np.int64)
    out = np.zeros(len(q), dtype=np.int64)
    for k in range(4):
        b = D[np.minimum(pay + k, len(D) - 1)].astype(np.int64)
        out |= np.where(plen > k, b, 0) << (8 * k)
    return out


def tiled_reading(data: bytes, mav) -> Walk | None:
    """:func:`_reading` from a fresh reader for a file that is one good frame after another to its last
    byte - the case where every frame takes the fast branch: the frame chain in a tight loop, then each of
    that branch's conditions checked for all frames at once (start byte, the parser's expected length,
    incompat flags, CRC). None as soon as one frame would need more (then :func:`_reading` does it all)."""
    n = len(data)
    D = np.frombuffer(data, dtype=np.uint8)
    Q = frame_chain(D)
    if Q is None:
        return None
    m0 = D[Q]
    v2 = m0 == _V2
    if not (v2 | (m0 == _V1)).all():
        return None
    L = D[Q + 1].astype(np.int64) + np.where(v2, 12 + 13 * (D[Q + 2] & 1).astype(np.int64), 8)
    E = np.concatenate([[_mavlink_parser_expected(mav)], np.where(v2[:-1], 12, 8)])
    if not ((L >= E) & (Q + E <= n)).all() or (v2 & ((D[Q + 2] & 0xFE) != 0)).any():
        return None
    mid = np.where(v2, D[Q + 7].astype(np.int64) | (D[Q + 8].astype(np.int64) << 8)
                   | (D[Q + 9].astype(np.int64) << 16), D[Q + 5])
    ids, inv = np.unique(mid, return_inverse=True)  # CRC_EXTRA by message id, -1: unknown (no check)
    x = np.array([mav.mavlink_map[m].crc_extra if m in mav.mavlink_map else -1 for m in ids.tolist()],
                 dtype=np.int64)[inv]
    e = Q + L - 2 - np.where(v2, 13 * (D[Q + 2] & 1).astype(np.int64), 0)  # where the CRC sits
    known = np.flatnonzero(x >= 0)
    got = crc_many(D, Q[known] + 1, e[known], x[known])
    if not (got == (D[e[known]].astype(np.int64) | (D[e[known] + 1].astype(np.int64) << 8))).all():
        return None
    return Walk(data=data, q=Q, msgs=[], n_bad=0)


def _crc_table() -> np.ndarray:
    t = np.zeros(256, dtype=np.int64)
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0x8408 if c & 1 else c >> 1
        t[i] = c
    return t


_CRC_TABLE = _crc_table()


def _crc_table2(t: np.ndarray) -> np.ndarray:
    """Two bytes at a time: for a 16-bit reflected CRC the register after bytes b0, b1 depends only on
    x = crc ^ (b0 | b1 << 8): T2[x] = (T[x & 0xFF] >> 8) ^ T[(T[x & 0xFF] & 0xFF) ^ (x >> 8)]."""
    x = np.arange(1 << 16, dtype=np.int64)
    a = t[x & 0xFF]
    return ((a >> 8) ^ t[(a & 0xFF) ^ (x >> 8)]).astype(np.uint16)


_CRC_TABLE2 = _crc_table2(_CRC_TABLE)


def crc_many(D: np.ndarray, start: np.ndarray, end: np.ndarray, extra: np.ndarray) -> np.ndarray:
    """MAVLink's CRC-16/MCRF4XX (pymavlink's x25crc: reflected 0x1021, init 0xFFFF) of D[start:end] then
    the CRC_EXTRA byte, for many frames at once: frames of one length together, two bytes per step
    (table-driven, :func:`_crc_table2`), instead of one call per frame."""
    t1, t2 = _CRC_TABLE.astype(np.uint16), _CRC_TABLE2
    out = np.empty(len(start), dtype=np.int64)
    n = end - start
    for length in np.unique(n).tolist():
        sel = np.flatnonzero(n == length)
        rows = np.lib.stride_tricks.sliding_window_view(D, length)[start[sel]] if length else \
            np.zeros((len(sel), 0), np.uint8)  # (frames, length): each frame's bytes, one copy
        b = np.concatenate([rows, extra[sel].astype(np.uint8)[:, None]], axis=1).astype(np.uint16)
        crc = np.full(len(sel), 0xFFFF, dtype=np.uint16)
        m = b.shape[1] // 2
        words = np.ascontiguousarray((b[:, 0:2 * m:2] | (b[:, 1:2 * m:2] << 8)).T)  # (m, frames)
        for k in range(m):
            crc = t2[crc ^ words[k]]
        if b.shape[1] % 2:
            crc = (crc >> 8) ^ t1[(crc ^ b[:, -1]) & 0xFF]
        out[sel] = crc
    return out


def frame_chain(D: np.ndarray) -> np.ndarray | None:
    """The start bytes of a tlog's frames when they follow one another from the first record to the last
    byte of the file (each frame: 8 bytes of timestamp, then a MAVLink 1 / 2 frame of the length its
    header says), found for all candidate start bytes at once by pointer doubling; None if they do not."""
    n = len(D)
    if n < 9:
        return None
    cand = np.flatnonzero((D[8:] == _V2) | (D[8:] == _V1)) + 8
    if not len(cand) or cand[0] != 8:
        return None
    Dp = np.concatenate([D, np.zeros(3, np.uint8)])
    v2 = Dp[cand] == _V2
    tail = np.where(v2, 20 + 13 * (Dp[cand + 2] & 1).astype(np.int64), 16)
    nxt_pos = cand + Dp[cand + 1].astype(np.int64) + tail
    end = len(cand)  # one node past the last: "stop"
    j = np.searchsorted(cand, nxt_pos)
    hit = (j < end) & (cand[np.minimum(j, end - 1)] == nxt_pos)
    jump = np.append(np.where(hit, j, end), end)
    path = np.zeros(1, dtype=np.int64)
    while path[-1] != end:  # path: the nodes at distance 0 .. 2^k - 1 from the first frame, in order
        path = np.concatenate([path, jump[path]])
        jump = jump[jump]
    stop = int(np.argmax(path == end))
    Q = cand[path[:stop]]
    return Q if int(nxt_pos[path[stop - 1]]) == n + 8 else None


def _mavlink_parser_expected(mav) -> int:
    return mav.MAVLink(None).expected_length



def prescan_walked(path: str | Path, sysid: int, scan_ids: tuple, lock_buffer: int, relock_s: float):
    """:func:`_prescan`'s result from the fast walk (kept for the assembly, which walks the file anyway),
    for a file whose every byte is in a good frame - then the headers-only walk meets exactly those frames;
    None otherwise (or when no vehicle is confirmed), and the headers are walked."""
    try:
        w = walk_file(path)
    except Unsupported:
        return None
    if not len(w.q) or not tiled(w):
        return None
    D = np.frombuffer(w.data, dtype=np.uint8)
    plen = D[w.q + 1]
    lock = VehicleLock(sysid, relock_s, source=Path(path).name, quiet=True)
    chosen = None
    rel = np.flatnonzero(np.isin(w.mid, scan_ids) | ((w.mid == 0) & (plen >= 6)))
    head = rel[:lock_buffer]  # a vehicle confirms within its first frames; else the headers are walked
    srcs, mids, ts = w.src[head].tolist(), w.mid[head].tolist(), w.t[head].tolist()
    hbs = rel[w.mid[rel] == 0]
    hb = fields(w, 0, ["type", "autopilot"], hbs)
    hb_of = dict(zip(hbs.tolist(), zip(hb["type"].tolist(), hb["autopilot"].tolist(), strict=True),
                     strict=True))
    for i, s, m, t in zip(head.tolist(), srcs, mids, ts, strict=True):
        src = (s >> 8, s & 0xFF)
        if m == 0:
            lock.heartbeat(0.0, src, is_autopilot(*hb_of[i]))
            continue
        lock.telemetry(t, src)
        if lock.confirmed:
            chosen = lock.locked
            break
    if chosen is None:
        return None
    code = (chosen[0] << 8) | chosen[1]
    mine = rel[w.src[rel] == code]
    times = {}
    for mid in scan_ids:
        r = mine[w.mid[mine] == mid]
        if len(r):
            times[mid] = first_u32(w, r)  # an array; the header walk gives a list (same values)
    first_hb = mine[w.mid[mine] == 0]
    mav_type = hb_of[int(first_hb[0])][0] if len(first_hb) else None
    return chosen[0], times, {"compid": chosen[1], "mav_type": mav_type}


