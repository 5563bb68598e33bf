"""The assembler's rules in numpy, for a whole clean tlog at once (the ingest fast path, issue 22 item 6).

:class:`~mdk_mav.state.assembly.StateAssembler` decides message by message; on a log without any of the
events that make its state machine branch - a NaN, a reboot, a message going back in time within its stream,
a gap longer than ``gap_s``, an implausible sample, a global position, a SERVO_OUTPUT_RAW clock that would
need its 71.6-minute unwrap, a grid point on the rounding edge of ``ceil((T - eps) * rate)`` - its result has
a closed form, computed here for all grid points at once:

* message i's time T_i = boot_i + offset (offset: the first state message's receive minus boot time);
* grid point k is *closed* by the first message i (arrival order) with k / rate < T_i - eps (the flush is one
  more message at max T + 2 eps), and emitted iff before message i all three fields are held, the newest held
  time is not after the point (k >= ceil((newest - eps) * rate)) and the oldest is fresh
  (k / rate <= oldest + max_staleness_s + eps); its values are the fields' latest messages before i;
* a segment starts at the first sample and wherever a grid point is skipped;
* the extras: per group the latest value that arrived before message i with time <= point + eps, at most
  max_staleness_s + eps old; ATTITUDE_TARGET's attitude takes over from NAV_CONTROLLER_OUTPUT once it came.

:func:`assemble` returns None whenever the log has one of those events, and the caller runs the assembler
itself; tests/test_ingest_fast.py checks that both give the same series, bit for bit, on every tlog.
"""

from __future__ import annotations

import math

import numpy as np

from mdk_mav.layout import N_EXTRA
from mdk_mav.state.assembly_inputs import IGNORE_ATTITUDE, IGNORE_RATES, SOURCES
from mdk_mav.state.checks import ANGLE_LIMIT, MOTOR_RANGE, POSITION_LIMIT_M, YAW_LIMIT
from mdk_mav.state.series import Segment

EPS = 1e-6  # the assembler's _EPS
_USEC_WRAP = 4294.967296
ATT, LOC, GLO, SRV, TGT, NAV = range(6)


def _quat_euler(q0, q1, q2, q3):
    """extras.quat_euler, elementwise (the same float operations)."""
    roll = np.arctan2(2.0 * (q0 * q1 + q2 * q3), 1.0 - 2.0 * (q1 * q1 + q2 * q2))
    s = 2.0 * (q0 * q2 - q3 * q1)
    pitch = np.arcsin(np.where(s < -1.0, -1.0, np.where(s > 1.0, 1.0, s)))
    yaw = np.arctan2(2.0 * (q0 * q3 + q1 * q2), 1.0 - 2.0 * (q2 * q2 + q3 * q3))
    return roll, pitch, yaw


def _latest(idx: np.ndarray, before: np.ndarray) -> np.ndarray:
    """Index into ``idx`` (sorted arrival indices of one kind) of its last message before each ``before``;
    -1 where none."""
    return np.searchsorted(idx, before, side="left") - 1


def assemble(a: dict, cfg, rate: float, position_source: str) -> dict | None:
    """The series of a clean log as {segments, counters, extras_from}, or None (run the assembler)."""
    if position_source != "local":
        return None
    order = a["order"]
    kinds = np.flatnonzero(np.isin(order, (ATT, LOC, SRV)))  # the state messages, arrival order
    if not len(kinds):
        return None
    at, lo, sv = a["ATTITUDE"], a["LOCAL_POSITION_NED"], a["SERVO_OUTPUT_RAW"]
    pos_of = [np.flatnonzero(order == c) for c in range(6)]  # arrival indices of each kind
    if (
        len(pos_of[ATT]) != len(at["t"])
        or len(pos_of[LOC]) != len(lo["t"])
        or len(pos_of[SRV]) != len(sv["t"])
    ):
        return None
    for s in (at["roll"] + at["pitch"] + at["yaw"], lo["x"] + lo["y"] + lo["z"], sv["m"].sum(axis=1)):
        if not np.isfinite(s).all():
            return None
    n = len(order)
    t_all, b_all = np.full(n, np.nan), np.full(n, np.nan)
    for c, d in ((ATT, at), (LOC, lo), (SRV, sv)):
        t_all[pos_of[c]], b_all[pos_of[c]] = d["t"], d["b"]
    ts, bs = t_all[kinds], b_all[kinds]
    if not (bs > 0.0).all():
        return None
    last = np.maximum.accumulate(bs)
    prev = np.concatenate([[-math.inf], last[:-1]])
    gap = float(cfg.gap_s)
    if (bs < prev - gap).any():  # a reboot
        return None
    srv = order[kinds] == SRV
    if ((prev[srv] > _USEC_WRAP / 2) & (np.abs(prev[srv] - bs[srv]) > _USEC_WRAP / 4)).any():
        return None  # the SERVO_OUTPUT_RAW unwrap would move a time
    offset = ts[0] - bs[0]
    T = bs + offset
    T_all = np.full(n, np.nan)
    T_all[kinds] = T
    for c in (ATT, LOC, SRV):
        tc = T_all[pos_of[c]]
        if len(tc) > 1 and not (np.diff(tc) > 0).all():
            return None  # a message not newer than its stream's last one
    tmax = np.maximum.accumulate(T)
    if (T[1:] - tmax[:-1] > gap).any():
        return None
    T_flush = float(tmax[-1]) + 2 * EPS
    lim = np.concatenate([T, [T_flush]]) - EPS
    acl = np.ceil(lim * rate).astype(np.int64)  # next_k after each message: ceil((T - eps) * rate)
    if not ((acl / rate >= lim).all() and ((acl - 1) / rate < lim).all()):
        return None  # a point on the rounding edge: the closed form's "closed by" could differ by one
    run = np.maximum.accumulate(acl)
    ks = np.arange(acl[0], run[-1], dtype=np.int64)
    g = ks / rate
    close = np.searchsorted(run, ks, side="right")  # position among (state messages + flush) closing k
    before = np.concatenate([kinds, [n]])[close]  # arrival index of the closing message
    j = [_latest(pos_of[c], before) for c in (ATT, LOC, SRV)]
    ok = (j[0] >= 0) & (j[1] >= 0) & (j[2] >= 0)
    ht = [
        np.where(jj >= 0, T_all[pos_of[c]][np.maximum(jj, 0)], -math.inf)
        for jj, c in zip(j, (ATT, LOC, SRV), strict=True)
    ]
    newest = np.maximum(np.maximum(ht[0], ht[1]), ht[2])
    oldest = np.minimum(np.minimum(ht[0], ht[1]), ht[2])
    ok &= ks >= np.ceil((newest - EPS) * rate)
    ok &= ~(g > oldest + float(cfg.max_staleness_s) + EPS)
    ks, g, before = ks[ok], g[ok], before[ok]
    ja, jl, jm = (jj[ok] for jj in j)
    d = (np.diff(at["yaw"]) + math.pi) % (2.0 * math.pi) - math.pi  # unwrap_step, elementwise
    yaw_u = np.cumsum(np.concatenate([at["yaw"][:1], d]))
    X = np.column_stack(
        [sv["m"][jm], lo["x"][jl], lo["y"][jl], lo["z"][jl], at["roll"][ja], at["pitch"][ja], yaw_u[ja]]
    )
    if len(X) and not _plausible(X, sv["m"].shape[1]):
        return None
    boot_before = (kinds, last)  # the assembler's boot_last after each state message, for _extra_time
    E = _extras(a, pos_of, T_all, offset, boot_before, gap, g, before, yaw_u[ja], float(cfg.max_staleness_s))
    if E is None:
        return None
    E, sources = E
    cut = np.flatnonzero(np.diff(ks) != 1) + 1
    segs = (
        [
            Segment(gt, x, e)
            for gt, x, e in zip(np.split(g, cut), np.split(X, cut), np.split(E, cut), strict=True)
        ]
        if len(ks)
        else []
    )
    counters = {
        "nonfinite": 0,
        "out_of_order": 0,
        "reboots": 0,
        "gaps": 0,
        "segments": len(segs),
        "samples": int(len(ks)),
        "used": int(len(kinds)),
        "no_fix": 0,
        "implausible": 0,
    }
    return {"segments": segs, "counters": counters, "extras_from": sources}


def _plausible(X: np.ndarray, n_motors: int) -> bool:
    """checks.sample_problem on every row is None."""
    lo, hi = MOTOR_RANGE
    m, p = X[:, :n_motors], X[:, n_motors:]
    return bool(
        np.isfinite(X).all()
        and (m >= lo).all()
        and (m <= hi).all()
        and (np.abs(p[:, :3]) <= POSITION_LIMIT_M).all()
        and (np.abs(p[:, 3:5]) <= ANGLE_LIMIT).all()
        and (np.abs(p[:, 5]) <= YAW_LIMIT).all()
    )


def _extras(a, pos_of, T_all, offset, boot_before, gap, g, before, yaw, stale):
    """E (n, 12) at the emitted points, and where each group came from; None when the log needs the
    assembler (an extra going back in time)."""
    at, lo, tg, nv = a["ATTITUDE"], a["LOCAL_POSITION_NED"], a["ATTITUDE_TARGET"], a["NAV_CONTROLLER_OUTPUT"]
    vals: dict[int, list] = {0: [], 1: [], 2: [], 3: []}  # group -> [(arrival idx, T, a, b, c, source)]
    vals[1].append(
        (pos_of[ATT], T_all[pos_of[ATT]], at["rollspeed"], at["pitchspeed"], at["yawspeed"], "ATTITUDE")
    )
    vals[3].append((pos_of[LOC], T_all[pos_of[LOC]], lo["vx"], lo["vy"], lo["vz"], "LOCAL_POSITION_NED"))
    i_t = pos_of[TGT]
    first_att = None
    if len(i_t):
        b = tg["b"]
        kinds, last = boot_before
        k = np.searchsorted(kinds, i_t) - 1  # the last state message before each: the clock and boot_last
        blast = np.where(k >= 0, last[np.maximum(k, 0)], -math.inf)
        keep = (b <= 0.0) | ((k >= 0) & ~(b < blast - gap))  # _extra_time: unanchored / pre-reboot: dropped
        Tt = np.where(b > 0.0, b + offset, tg["t"])
        mask = tg["type_mask"].astype(np.int64)
        qs = [tg[f"q{i}"] for i in range(4)]
        has_q = (qs[0] != 0) | (qs[1] != 0) | (qs[2] != 0) | (qs[3] != 0)
        att_ok = keep & ((mask & IGNORE_ATTITUDE) == 0) & has_q
        r, p, y = _quat_euler(*qs)
        vals[0].append((i_t[att_ok], Tt[att_ok], r[att_ok], p[att_ok], y[att_ok], "ATTITUDE_TARGET"))
        rt_ok = keep & ((mask & IGNORE_RATES) == 0)
        vals[2].append(
            (
                i_t[rt_ok],
                Tt[rt_ok],
                tg["body_roll_rate"][rt_ok],
                tg["body_pitch_rate"][rt_ok],
                tg["body_yaw_rate"][rt_ok],
                "ATTITUDE_TARGET_RATES",
            )
        )
        if att_ok.any():
            first_att = int(i_t[att_ok][0])
    i_n = pos_of[NAV]
    if len(i_n):
        keep = i_n < first_att if first_att is not None else np.ones(len(i_n), bool)
        deg = math.pi / 180.0
        yb = (nv["nav_bearing"] * deg + math.pi) % (2.0 * math.pi) - math.pi
        vals[0].insert(
            0,
            (
                i_n[keep],
                nv["t"][keep],
                nv["nav_roll"][keep] * deg,
                nv["nav_pitch"][keep] * deg,
                yb[keep],
                "NAV_CONTROLLER_OUTPUT",
            ),
        )
    E = np.full((len(g), N_EXTRA), np.nan)
    sources: dict[str, str] = {}
    for grp, parts in vals.items():
        parts = [p for p in parts if len(p[0])]
        if not parts:
            continue
        idx = np.concatenate([p[0] for p in parts])
        o = np.argsort(idx, kind="stable")
        idx = idx[o]
        Tg = np.concatenate([p[1] for p in parts])[o]
        v = [np.concatenate([p[k] for p in parts])[o] for k in (2, 3, 4)]
        fin = np.isfinite(v[0] + v[1] + v[2])  # ExtraHold.add drops NaN / inf ...
        idx, Tg, v = idx[fin], Tg[fin], [x[fin] for x in v]
        if len(Tg) > 1 and not (np.diff(Tg) > 0).all():
            return None  # ... and values not newer than the last: sequential, leave it to the assembler
        if not len(Tg):
            continue
        srcs = np.concatenate([np.full(len(p[0]), p[5], dtype=object) for p in parts])[o][fin]
        name = SOURCES[srcs[0]]
        group = name[0]
        sources[group] = (
            SOURCES["ATTITUDE_TARGET"][1]
            if group == "att_target" and (srcs == "ATTITUDE_TARGET").any()
            else name[1]
        )
        jj = np.minimum(_latest(idx, before), np.searchsorted(Tg, g + EPS, side="right") - 1)
        ok = jj >= 0
        jc = np.maximum(jj, 0)
        ok &= g - Tg[jc] <= stale + EPS
        k = 3 * grp
        for col in range(3):
            x = v[col][jc]
            if grp == 0 and col == 2:
                x = yaw + ((x - yaw + math.pi) % (2.0 * math.pi) - math.pi)  # extras.near
            E[:, k + col] = np.where(ok, x, np.nan)
    return E, sources
