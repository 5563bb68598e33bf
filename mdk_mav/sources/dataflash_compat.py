"""Older and position-less DataFlash logs (issue 22 item 5): what :mod:`mdk_mav.sources.dataflash` needs to
read an ArduCopter 3.0 / 3.1 text log, a log whose EKF has no position, and a 4.x log without arming records.

* **Time of untimed records** (3.0 / 3.1: ATT, MOT, CTUN, CURR carry no time): GPS records carry the boot
  time (``T``, ms); the records of one type between two GPS records are spread evenly over that interval, as
  pymavlink's own ``DFReaderClock_gps_interpolated`` does (by their count since the last GPS record); before
  the first and after the last GPS record they continue at the type's median interval.
* **Motors** from ``MOT.Mot1..MotN`` (PWM) where there is no RCOU (3.1); the count of Mot columns is the
  compiled frame's motor count (a 3.1 octa logs Mot1..Mot8).
* **z from the barometer** where the EKF has no position (3.3 flights without GPS log EKF1 PN/PE/PD as 0
  throughout): ``BARO.Alt``, else ``CTUN.BarAlt`` / ``CTUN.BAlt``; z = -(alt - alt0), alt0 the first value.
  x and y are then not measured: ``OnboardLog.missing`` (0 in the state, ``StateSeries.missing``).
* **Arming from the motors** where neither ARM nor EV 10/11 is logged (an ArduCopter 4.2 SITL log that
  starts logging at arming, ``LOG_DISARMED`` 0): armed while a motor output is above ``MOT_SPIN_ARM``'s half
  (disarmed outputs sit at ``MOT_PWM_MIN``; spinning armed starts at MOT_SPIN_ARM, default 0.10 of the range).
"""

from __future__ import annotations

import re

import numpy as np

from mdk_mav.sources.dataflash_records import _time_col


def gps_clock(rec):
    """``times(name, positions) -> boot seconds`` for untimed records from the GPS records' boot time, or
    None when GPS carries no boot time (``T``)."""
    cols = rec.columns("GPS")
    if not cols or "T" not in cols or "TimeUS" in cols or not rec.counts.get("GPS"):
        return None
    gpos, g = rec.get("GPS", ["T"])
    keep = np.concatenate([[True], np.diff(g[:, 0]) > 0]) & (g[:, 0] > 0)  # boot time moves forward
    gpos, gt = gpos[keep], g[keep, 0] * 1e-3
    if len(gt) < 2:
        return None

    def times(name: str, pos: np.ndarray) -> np.ndarray:
        pos = np.asarray(pos, dtype=float)  # ascending: one record type in file order
        k = np.searchsorted(gpos, pos, side="right") - 1  # the GPS record before each (-1: none yet)
        uniq, start, count = np.unique(k, return_index=True, return_counts=True)
        at = np.searchsorted(uniq, k)
        j, n = np.arange(len(pos)) - start[at], count[at]  # index within its GPS interval, and how many
        last = len(gt) - 1
        inner = (k >= 0) & (k < last)
        kk = np.clip(k, 0, last)
        dt = np.where(inner, gt[np.minimum(kk + 1, last)] - gt[kk], 0.0)
        step = float(np.median(dt[inner] / n[inner])) if inner.any() else 0.1
        out = gt[kk] + j * np.where(inner, dt / n, step)  # inside: spread evenly; after the last: at step
        before = k < 0
        out[before] = gt[0] - (n[before] - j[before]) * step
        return out

    return times


def baro_z(rec, times) -> tuple[np.ndarray, np.ndarray, np.ndarray, str] | None:
    """(positions, boot s, z = -(alt - alt0), source) from BARO.Alt, else CTUN.BarAlt / BAlt; None if none."""
    for name, col in (("BARO", "Alt"), ("CTUN", "BarAlt"), ("CTUN", "BAlt")):
        cols = rec.columns(name)
        if not cols or col not in cols or not rec.counts.get(name):
            continue
        inst = ["I"] if name == "BARO" and "I" in cols else []
        tc = _time_col(cols)
        pos, a = rec.get(name, ([tc[0]] if tc else []) + [col] + inst)
        if inst:
            keep = a[:, -1] == 0
            pos, a = pos[keep], a[keep, :-1]
        if tc:
            t, alt = a[:, 0] * tc[1], a[:, 1]
        elif times is not None:
            t, alt = times(name, pos), a[:, 0]
        else:
            continue
        if not len(alt):
            continue
        return pos, t, -(alt - alt[0]), f"{name}.{col} (z = -(alt - alt0); x, y not measured)"
    return None


def mot_count(rec) -> int | None:
    """The number of MOT.MotN columns (3.0 / 3.1: one per motor of the compiled frame)."""
    cols = rec.columns("MOT") or []
    n = sum(1 for c in cols if re.fullmatch(r"Mot\d+", c))
    return n or None


def mot_motors(rec, chans: list[int], times):
    """(positions, boot s, (n, k) PWM, source) from MOT.Mot<c>, or None."""
    cols = rec.columns("MOT") or []
    names = [f"Mot{c}" for c in chans]
    if not rec.counts.get("MOT") or not set(names) <= set(cols):
        return None
    tc = _time_col(cols)
    pos, a = rec.get("MOT", ([tc[0]] if tc else []) + names)
    if tc:
        t, v = a[:, 0] * tc[1], a[:, 1:]
    elif times is not None:
        t, v = times("MOT", pos), a
    else:
        return None
    return pos, t, v, "MOT." + "/".join(names) + " (PWM)"


def armed_from_motors(t: np.ndarray, pwm: np.ndarray, params: dict, pwm_min: float,
                      pwm_max: float) -> list[tuple[float, bool]]:
    """Arming transitions from motor outputs: armed while any output is above half of MOT_SPIN_ARM."""
    spin = float(params.get("MOT_SPIN_ARM", 0.10) or 0.10)
    lo = float(params.get("MOT_PWM_MIN", 0.0) or 0.0) or pwm_min
    hi = float(params.get("MOT_PWM_MAX", 0.0) or 0.0) or pwm_max
    on = np.nanmax(pwm, axis=1) > lo + 0.5 * spin * (hi - lo) if len(pwm) else np.zeros(0, bool)
    out: list[tuple[float, bool]] = []
    prev = False
    for ti, a in zip(t.tolist(), on.tolist(), strict=True):
        if a != prev:
            out.append((ti, bool(a)))
            prev = a
    return out
