"""The extra signals of a DataFlash log (:data:`mdk_mav.sources.onboard.EXTRA_STREAMS`), per firmware.

* ``att_target``: ``ATT.DesRoll/DesPitch/DesYaw`` (degrees; 3.3 and later), ``ATT.RollIn/PitchIn/NavYaw``
  on 3.0 / 3.1 (RollIn and PitchIn are the attitude controller's roll / pitch targets, NavYaw its yaw target;
  YawIn is the pilot's yaw stick, not an angle);
* ``rates``: ``RATE.R/P/Y`` (deg/s; 3.4 and later), else ``IMU.GyrX/GyrY/GyrZ`` of the first IMU (rad/s, the
  filtered gyro; 3.3 logs have no RATE record);
* ``rates_target``: ``RATE.RDes/PDes/YDes`` (deg/s);
* ``velocity``: the EKF's ``VN/VE/VD`` (m/s, NED) from the same record and core as the position (XKF1,
  NKF1, EKF1), else the GPS velocity (``Spd`` along ``GCrs``, ``VZ`` down) of 3D fixes.

Angles in radians on the way out (yaw into (-pi, pi]); every stream keeps its records' file positions so the
assembler meets them in file order.
"""

from __future__ import annotations

import math

import numpy as np

from mdk_mav.sources.dataflash_records import _time_col
from mdk_mav.sources.onboard import wrap_pi

_DEG = math.pi / 180.0


def read_extras(rec, lg, ekf: tuple[str, list[str]] | None, times=None) -> None:
    """Fill ``lg``'s extra streams from the records ``rec`` (``ekf``: the EKF record and its columns chosen
    for the position). ``times(name, positions, rows)`` gives boot seconds for a record type without a time
    column (ArduCopter 3.1 text logs), None to skip such types."""
    def timed(name: str, want: list[str]):
        have = rec.columns(name)
        if not have or not rec.counts.get(name) or not set(want) <= set(have):
            return None
        tc = _time_col(have)
        if tc is None:
            if times is None:
                return None
            pos, a = rec.get(name, want)
            t = times(name, pos)
            if t is None:
                return None
            return pos, t, a
        pos, a = rec.get(name, [tc[0], *want])
        return pos, a[:, 0] * tc[1], a[:, 1:]

    def put(stream: str, got, v: np.ndarray, source: str) -> None:
        pos, t, _ = got
        lg.streams[stream] = (t, v)
        lg.positions[stream] = pos
        lg.sources[stream] = source

    for cols, src in ((["DesRoll", "DesPitch", "DesYaw"], "ATT.DesRoll/DesPitch/DesYaw (degrees)"),
                      (["RollIn", "PitchIn", "NavYaw"], "ATT.RollIn/PitchIn/NavYaw (degrees)")):
        got = timed("ATT", cols)
        if got is not None:
            v = got[2] * _DEG
            v[:, 2] = wrap_pi(v[:, 2])
            put("att_target", got, v, src)
            break
    got = timed("RATE", ["R", "P", "Y", "RDes", "PDes", "YDes"])
    if got is not None:
        put("rates", got, got[2][:, :3] * _DEG, "RATE.R/P/Y (deg/s)")
        put("rates_target", got, got[2][:, 3:] * _DEG, "RATE.RDes/PDes/YDes (deg/s)")
    else:
        inst = ["I"] if "I" in (rec.columns("IMU") or []) else []
        got = _first_instance(timed("IMU", ["GyrX", "GyrY", "GyrZ", *inst]))
        if got is not None:
            put("rates", got, got[2][:, :3], "IMU.GyrX/GyrY/GyrZ (rad/s, first IMU; no RATE record)")
    if ekf is not None and {"VN", "VE", "VD"} <= set(ekf[1]):
        name, cols = ekf
        got = _first_instance(timed(name, ["VN", "VE", "VD"] + (["C"] if "C" in cols else [])))
        if got is not None and np.any(got[2][:, :3] != 0.0):  # all zero: the EKF had no velocity (no GPS)
            put("velocity", got, got[2][:, :3], f"{name}.VN/VE/VD" + (" (core 0)" if "C" in cols else ""))
            return
    _gps_velocity(rec, lg, timed, put)


def _first_instance(got):
    """Rows of instance / core 0 when the last column is the instance (``I``, ``C``); the others as given."""
    if got is None or got[2].shape[1] <= 3:
        return got
    pos, t, a = got
    keep = a[:, 3] == 0
    return pos[keep], t[keep], a[keep, :3]


def _gps_velocity(rec, lg, timed, put) -> None:
    cols = rec.columns("GPS") or []
    if not {"Spd", "GCrs", "VZ", "Status"} <= set(cols):
        return
    if "TimeUS" not in cols and "T" in cols:  # 3.3: TimeMS is the GPS time of week, T the boot time
        pos, a = rec.get("GPS", ["T", "Spd", "GCrs", "VZ", "Status"])
        got = (pos, a[:, 0] * 1e-3, a[:, 1:])
    else:
        got = timed("GPS", ["Spd", "GCrs", "VZ", "Status"] + (["I"] if "I" in cols else []))
        if got is None:
            return
    pos, t, a = got
    keep = a[:, 3] >= 3
    if a.shape[1] > 4:
        keep &= a[:, 4] == 0
    if not keep.any():
        return
    spd, crs = a[keep, 0], a[keep, 1] * _DEG
    v = np.column_stack([spd * np.cos(crs), spd * np.sin(crs), a[keep, 2]])
    put("velocity", (pos[keep], t[keep], None), v, "GPS.Spd/GCrs/VZ (3D fixes; no EKF velocity)")
