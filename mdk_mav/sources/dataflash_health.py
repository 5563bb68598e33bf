"""The health records of a DataFlash log into ``OnboardLog.health`` (turned into events by
:mod:`mdk_mav.state.health_log`): plain tables on the log's clock, per firmware.

| key | records | columns |
|---|---|---|
| ``err`` | ERR | Subsys, ECode |
| ``ev`` | EV | Id |
| ``msg`` | MSG | Message (text) |
| ``mode`` | MODE | Mode (number, or the name in 3.1 text logs), ModeNum, Rsn (reason, 4.x) |
| ``ekf`` | XKF4 / NKF4 / EKF4 of the position's EKF, core 0 | SV, SP, SH, SM (3.3: norm of SMX/SMY/SMZ) |
| ``vibe`` | VIBE, IMU 0 (3.3+) | VibeX, VibeY, VibeZ, Clip0 (or Clip on 4.x), Clip1, Clip2 |
| ``battery`` | BAT instance 0 (4.x), else CURR (3.x, Volt in cV) | Volt, RemPct |
| ``gps`` | GPS instance 0 | Status, HDop, NSats |

3.3-era ERR, EV, MODE and MSG records have no time column: each gets the time of the record before it in the
file that has one (``times(positions)``), as the arming events do.
"""

from __future__ import annotations

import numpy as np

from mdk_mav.sources.dataflash_records import _text, _time_col

EKF4_OF = {"XKF1": "XKF4", "NKF1": "NKF4", "EKF1": "EKF4"}


def read_health(rec, lg, ekf_name: str | None, times) -> None:
    """Fill ``lg.health``; ``times(name, positions)`` -> boot seconds for a record type without a time
    column (None when the log has nothing to take them from)."""
    def table(name: str, cols: list[str], numeric: bool = True):
        have = rec.columns(name)
        if not have or not rec.counts.get(name) or not set(cols) <= set(have):
            return None
        tc = _time_col(have) if name != "GPS" or "TimeUS" in have else ("T", 1e-3)  # 3.3 GPS: T is boot ms
        pos, rows = rec.get(name, ([tc[0]] if tc else []) + cols, numeric=numeric)
        if tc:
            t = (np.asarray([r[0] for r in rows], dtype=float) if not numeric else rows[:, 0]) * tc[1]
            rows = [r[1:] for r in rows] if not numeric else rows[:, 1:]
        else:
            t = times(name, pos)
            if t is None:
                return None
        return t, rows

    h = lg.health
    got = table("ERR", ["Subsys", "ECode"])
    if got:
        h["err"] = {"t": got[0], "v": got[1], "source": "ERR"}
    got = table("EV", ["Id"])
    if got:
        h["ev"] = {"t": got[0], "v": got[1], "source": "EV"}
    got = table("MSG", ["Message"], numeric=False)
    if got:
        h["msg"] = {"t": got[0], "text": [_text(r[0]) for r in got[1]], "source": "MSG"}
    _mode(table, h)
    if ekf_name in EKF4_OF:
        _ekf(table, h, EKF4_OF[ekf_name], rec.columns(EKF4_OF[ekf_name]) or [])
    _vibe(table, h, rec.columns("VIBE") or [])
    _battery(table, h, rec.columns("BAT") or [])
    cols = rec.columns("GPS") or []
    got = table("GPS", ["Status", "HDop", "NSats"] + (["I"] if "I" in cols else []))
    if got:
        t, v = got
        keep = v[:, 3] == 0 if v.shape[1] > 3 else np.ones(len(v), bool)
        h["gps"] = {"t": t[keep], "v": v[keep, :3], "source": "GPS"}


def _mode(table, h) -> None:
    got = table("MODE", ["Mode"], numeric=False)
    if not got:
        return
    t, rows = got
    names = [_text(r[0]) if isinstance(r[0], (str, bytes)) and not _text(r[0]).lstrip("-").isdigit() else None
             for r in rows]
    nums = [None if n is not None else int(float(r[0])) for n, r in zip(names, rows, strict=True)]
    rsn = table("MODE", ["Rsn"])
    h["mode"] = {"t": t, "num": nums, "name": names,
                 "reason": [int(x) for x in rsn[1][:, 0]] if rsn else [None] * len(nums), "source": "MODE"}


def _ekf(table, h, name: str, cols: list[str]) -> None:
    inst = ["C"] if "C" in cols else []
    if "SM" in cols:
        got = table(name, ["SV", "SP", "SH", "SM", *inst])
        mag = None
    else:
        got = table(name, ["SV", "SP", "SH", "SMX", "SMY", "SMZ", *inst])
        mag = True
    if not got:
        return
    t, v = got
    if inst:
        keep = v[:, -1] == 0
        t, v = t[keep], v[keep, :-1]
    if mag:  # 3.3: the compass variance as ArduCopter's ekf_check takes it (the vector's length)
        v = np.column_stack([v[:, :3], np.linalg.norm(v[:, 3:6], axis=1)])
    h["ekf"] = {"t": t, "v": v, "source": name}


def _vibe(table, h, cols: list[str]) -> None:
    clips = [c for c in ("Clip0", "Clip1", "Clip2") if c in cols] or (["Clip"] if "Clip" in cols else [])
    inst = ["IMU"] if "IMU" in cols else []
    got = table("VIBE", ["VibeX", "VibeY", "VibeZ", *clips, *inst])
    if not got:
        return
    t, v = got
    if inst:
        keep = v[:, -1] == 0
        t, v = t[keep], v[keep, :-1]
    pad = np.full((len(v), 6 - v.shape[1]), np.nan)
    h["vibe"] = {"t": t, "v": np.column_stack([v, pad]), "source": "VIBE"}


def _battery(table, h, cols: list[str]) -> None:
    if "Volt" in cols:
        inst = ["Instance"] if "Instance" in cols else []
        got = table("BAT", ["Volt", *(["RemPct"] if "RemPct" in cols else []), *inst])
        if got:
            t, v = got
            if inst:
                keep = v[:, -1] == 0
                t, v = t[keep], v[keep, :-1]
            rem = v[:, 1] if v.shape[1] > 1 else np.full(len(v), np.nan)
            h["battery"] = {"t": t, "v": np.column_stack([v[:, 0], rem]), "source": "BAT"}
            return
    got = table("CURR", ["Volt"])
    if got and np.any(got[1][:, 0] > 0):  # 3.x: centivolts; all zero = no battery monitor
        v = np.column_stack([got[1][:, 0] / 100.0, np.full(len(got[0]), np.nan)])
        h["battery"] = {"t": got[0], "v": v, "source": "CURR"}
