"""ArduPilot DataFlash logs (binary .bin and text .log) -> :class:`~mdk_mav.sources.onboard.OnboardLog`.

Read with pymavlink's own DataFlash reader (``DFReader``). For binary logs its index (the file offset of
every record, by type) is used directly and only the record types the state needs are unpacked, with the
reader's own FMT structs and multipliers: decoding every record of a 400 Hz log as DFMessage objects would
cost most of the time. Text logs go through ``DFReader_text.recv_match`` on the same types.

Field mapping (docs/FORMATS.md has the firmware variants):

* attitude: ``ATT.Roll/Pitch/Yaw`` (degrees -> radians; yaw 0..360 -> -pi..pi);
* position: the EKF's core-0 ``PN/PE/PD`` (m, NED): ``XKF1`` (EKF3), ``NKF1`` (EKF2), ``EKF1`` (the
  original EKF); ``AHRS_EKF_TYPE`` picks between XKF1 and NKF1 when both are logged, and a ``C`` (core)
  column, where present, keeps core 0. Without any, ``POS`` (Lat/Lng/Alt) and then ``GPS`` (3D fixes only,
  instance 0) give a global position that the assembler turns into local NED around the first fix;
* motors: ``RCOU.C<n>`` (current firmware) or ``RCOU.Ch<n>`` (3.3 era) for ``state.motor_channels``
  (``auto``: 1..N, N from the frame below);
* time: ``TimeUS`` (microseconds) or ``TimeMS`` (milliseconds) since boot; 3.3's GPS record carries GPS
  time of week in TimeMS and boot time in ``T``;
* arming: ``EV`` ids 10/11 (ARMED/DISARMED; EV has no time of its own in 3.3 logs: the time of the
  nearest earlier ATT record), ``ARM.ArmState`` where logged;
* frame: ``FRAME_CLASS`` (3.5+), else the ``Frame: QUAD`` message older builds write, else ``FRAME``
  (orientation only).
"""

from __future__ import annotations

import contextlib
import math
import re
from pathlib import Path

import numpy as np

from mdk_mav import log
from mdk_mav.errors import InputError
from mdk_mav.sources import dataflash_compat as compat
from mdk_mav.sources.dataflash_records import EKF_TYPES, _Records, _text, _time_col
from mdk_mav.sources.onboard import AP_FRAME_CLASS_MOTORS, AP_FRAME_NAMES, OnboardLog, motor_channels, wrap_pi

logger = log.get(__name__)

_DEG = math.pi / 180.0
EV_ARMED, EV_DISARMED = 10, 11


def read_dataflash(path: str | Path, cfg, text: bool = False) -> OnboardLog:
    """The state streams of a DataFlash log (InputError, one line, when it cannot be read at all)."""
    path = Path(path)
    try:
        rec = _Records(path, text)
    except Exception as e:  # DFReader reports broken files in many ways (struct.error, IndexError, ...)
        raise InputError(f"{path}: cannot read as a DataFlash log ({type(e).__name__}: {e})") from None
    try:
        return _build(path, rec, cfg, text)
    except InputError:
        raise
    except Exception as e:  # records that decoded into nonsense (a damaged FMT, a wrong column type)
        raise InputError(f"{path}: cannot read as a DataFlash log ({type(e).__name__}: {e})") from None
    finally:
        rec.close()


def _build(path: Path, rec: _Records, cfg, text: bool) -> OnboardLog:
    kind = "dataflash-text" if text else "dataflash"
    lg = OnboardLog(path, kind, {}, {}, by_time=False, counts=dict(sorted(rec.counts.items())))
    lg.bytes_total = path.stat().st_size
    lg.bytes_bad = max(0, lg.bytes_total - rec.bytes_good()) if not text else 0
    printed = rec.captured.getvalue()
    bad = len(re.findall(r"bad header", printed))
    if bad:
        lg.warnings.append(f"{path.name}: the DataFlash index skipped {bad} bytes that start no record")
    if rec.bad_lines:
        lg.warnings.append(f"{path.name}: {rec.bad_lines} damaged text lines skipped")
    if not rec.counts:
        raise InputError(f"{path}: no DataFlash records found (damaged, or not a DataFlash log)")
    # parameters, messages
    _, parm = rec.get("PARM", ["Name", "Value"], numeric=False) if rec.columns("PARM") else (None, [])
    for name, value in parm:
        with contextlib.suppress(TypeError, ValueError):
            lg.params[_text(name)] = float(value)
    msgs = []
    if rec.columns("MSG"):
        _, rows = rec.get("MSG", ["Message"], numeric=False)
        msgs = [_text(r[0]) for r in rows]
    firmware = next((m for m in msgs if m.startswith(("ArduCopter", "ArduPlane", "ArduRover", "APM:",
                                                     "ArduSub", "Blimp"))), None)
    lg.vehicle = {"sysid": int(lg.params.get("SYSID_THISMAV", 1) or 1), "compid": 1,
                  "type": _vehicle_type(firmware), "autopilot": "ARDUPILOTMEGA", "firmware": firmware}
    lg.frame = _frame(lg.params, msgs, compat.mot_count(rec))

    att_cols = rec.columns("ATT")
    # 3.0 / 3.1: ATT, MOT, CTUN carry no time; the GPS records' boot time spreads them (dataflash_compat.py)
    clock = compat.gps_clock(rec) if att_cols and not _time_col(att_cols) else None
    if att_cols and (_time_col(att_cols) or clock) and {"Roll", "Pitch", "Yaw"} <= set(att_cols):
        tc = _time_col(att_cols)
        pos, a = rec.get("ATT", ([tc[0]] if tc else []) + ["Roll", "Pitch", "Yaw"])
        t = a[:, 0] * tc[1] if tc else clock("ATT", pos)
        v = a[:, -3:] * _DEG
        v[:, 2] = wrap_pi(v[:, 2])
        lg.streams["attitude"] = (t, v)
        lg.positions["attitude"] = pos
        lg.sources["attitude"] = "ATT.Roll/Pitch/Yaw (degrees)" + ("" if tc else "; time from GPS.T")

    ekf = _choose_ekf(rec, lg.params)
    if ekf is not None:
        name, cols = ekf
        tc, unit = _time_col(cols)
        want = [tc, "PN", "PE", "PD"] + (["C"] if "C" in cols else [])
        pos, a = rec.get(name, want)
        if "C" in cols:
            keep = a[:, 4] == 0
            pos, a = pos[keep], a[keep]
        lg.streams["local"] = (a[:, 0] * unit, a[:, 1:4])
        lg.positions["local"] = pos
        lg.sources["local"] = f"{name}.PN/PE/PD" + (" (core 0)" if "C" in cols else "")
        if len(a) and np.all(a[:, 1:4] == 0.0):
            # 2 of the 12 Erle flights (ArduCopter 3.3 without GPS): EKF1 all zeros. z 0 throughout would read
            # as a vehicle that never leaves the ground: z comes from the barometer instead (below)
            del lg.streams["local"], lg.positions["local"], lg.sources["local"]
            lg.notes.append(f"{name}.PN/PE/PD stay 0 for the whole log (the EKF has no position)")
        elif len(a) and np.all(a[:, 1:3] == 0.0):
            lg.missing = ["x", "y"]
            lg.warnings.append(f"{path.name}: {name}.PN/PE stay 0 for the whole log (no GPS: the EKF has no "
                               "horizontal position); x, y are not measured (0 in every sample)")
    from mdk_mav.sources.dataflash_extras import read_extras

    read_extras(rec, lg, ekf, clock)
    glob = _global(rec)
    if glob is not None and len(glob[2]):
        name, pos, t, v = glob
        lg.streams["global"] = (t, v)
        lg.positions["global"] = pos
        lg.sources["global"] = name
    if not lg.has("local") and not lg.has("global"):
        baro = compat.baro_z(rec, clock)
        if baro is not None:
            pos, t, z, src = baro
            lg.streams["local"] = (t, np.column_stack([np.zeros(len(z)), np.zeros(len(z)), z]))
            lg.positions["local"] = pos
            lg.sources["local"] = src
            lg.missing = ["x", "y"]
            lg.warnings.append(f"{path.name}: no EKF or GPS position: z from the barometer "
                               f"({src.split(' ')[0]}), x, y not measured (0 in every sample)")

    rc = rec.columns("RCOU")
    if not (rc and rec.counts.get("RCOU")):  # 3.0 / 3.1: MOT
        got = compat.mot_motors(rec, motor_channels(lg, cfg), clock)
        if got is not None:
            lg.streams["motors"] = (got[1], got[2])
            lg.positions["motors"] = got[0]
            lg.sources["motors"] = got[3]
    elif rc and _time_col(rc):
        tc, unit = _time_col(rc)
        names = []
        for ch in motor_channels(lg, cfg):
            c = next((f"{p}{ch}" for p in ("C", "Ch") if f"{p}{ch}" in rc), None)
            if c is None:
                lg.warnings.append(f"{path.name}: RCOU has no column for motor channel {ch}")
                names = []
                break
            names.append(c)
        if names:
            pos, a = rec.get("RCOU", [tc, *names])
            lg.streams["motors"] = (a[:, 0] * unit, a[:, 1:])
            lg.positions["motors"] = pos
            lg.sources["motors"] = "RCOU." + "/".join(names) + " (PWM)"

    lg.armed = _arming(rec, lg)
    starts = [float(t[0]) for t, _ in lg.streams.values() if len(t)]
    if lg.armed and not lg.armed[0][1] and starts:  # a disarm first: logging began at arming (LOG_DISARMED 0)
        lg.armed.insert(0, (min(starts), True))
        lg.notes.append("the log starts armed (its first arming record is a disarm)")
    elif not lg.armed and lg.has("motors"):
        lg.armed = compat.armed_from_motors(*lg.streams["motors"], lg.params, cfg.pwm_min, cfg.pwm_max)
        if lg.armed:
            lg.notes.append("armed from the motor outputs (no ARM or EV arming record in the log)")
    from mdk_mav.sources.dataflash_health import read_health

    read_health(rec, lg, ekf[0] if ekf else None, _untimed(lg))
    if lg.has("attitude") and "time from GPS.T" in lg.sources["attitude"]:
        lg.notes.append("ATT, MOT and CTUN carry no time (ArduCopter 3.0 / 3.1): spread between the GPS "
                        "records' boot times")
    times = [s[0] for s in lg.streams.values() if len(s[0])]
    if times:
        lg.t_first = float(min(t.min() for t in times))
        lg.t_last = float(max(t.max() for t in times))
    return lg


def _untimed(lg: OnboardLog):
    """Boot seconds for the records of a type without a time column (3.3's ERR, EV, MODE, MSG): the time of
    the ATT record before each in the file; None without ATT."""
    ref, refpos = lg.streams.get("attitude"), lg.positions.get("attitude")

    def times(name: str, pos: np.ndarray):
        if ref is None or not len(ref[0]):
            return None
        return ref[0][np.maximum(np.searchsorted(refpos, pos) - 1, 0)]
    return times


def _vehicle_type(firmware: str | None) -> str:
    if not firmware:
        return "unknown"
    for key, name in (("Copter", "COPTER"), ("Plane", "FIXED_WING"), ("Rover", "GROUND_ROVER"),
                      ("Sub", "SUBMARINE"), ("Blimp", "AIRSHIP")):
        if key in firmware:
            return name
    return "unknown"


def _frame(params: dict, msgs: list[str], mot_n: int | None = None) -> dict:
    fc = params.get("FRAME_CLASS")
    if fc is not None and int(fc) in AP_FRAME_CLASS_MOTORS:
        src = f"FRAME_CLASS={int(fc)}"
        if "FRAME_TYPE" in params:
            src += f", FRAME_TYPE={int(params['FRAME_TYPE'])}"
        return {"motors": AP_FRAME_CLASS_MOTORS[int(fc)], "source": src}
    for m in msgs:
        if m.startswith("Frame:"):
            name = m.split(":", 1)[1].strip().split()[0].upper() if m.split(":", 1)[1].strip() else ""
            return {"motors": AP_FRAME_NAMES.get(name), "source": f"MSG '{m}'"}
    if mot_n:  # 3.0 / 3.1 log one MOT column per motor of the compiled frame
        return {"motors": mot_n, "source": f"MOT record with {mot_n} motor columns (the compiled frame)"}
    if "FRAME" in params:
        return {"motors": None, "source": f"FRAME={int(params['FRAME'])} (orientation only; the motor count "
                                          "is compiled into this firmware)"}
    return {"motors": None, "source": None}


def _choose_ekf(rec: _Records, params: dict):
    have = {}
    for name in EKF_TYPES:
        cols = rec.columns(name)
        if cols and _time_col(cols) and {"PN", "PE", "PD"} <= set(cols) and rec.counts.get(name):
            have[name] = cols
    if not have:
        return None
    t = params.get("AHRS_EKF_TYPE")
    prefer = {3: "XKF1", 2: "NKF1"}.get(int(t)) if t is not None else None
    name = prefer if prefer in have else next(n for n in EKF_TYPES if n in have)
    return name, have[name]


def _global(rec: _Records):
    """(source, positions, boot s, (n, 4) lat lon alt relalt) from POS, else GPS 3D fixes; None if neither."""
    cols = rec.columns("POS")
    if cols and _time_col(cols) and {"Lat", "Lng", "Alt"} <= set(cols) and rec.counts.get("POS"):
        tc, unit = _time_col(cols)
        rel = next((c for c in ("RelHomeAlt", "RelAlt") if c in cols), "Alt")
        pos, a = rec.get("POS", [tc, "Lat", "Lng", "Alt", rel])
        return "POS.Lat/Lng/Alt (flat-earth NED)", pos, a[:, 0] * unit, a[:, 1:]
    cols = rec.columns("GPS")
    if cols and {"Lat", "Lng", "Alt", "Status"} <= set(cols) and rec.counts.get("GPS"):
        tcu = ("TimeUS", 1e-6) if "TimeUS" in cols else (("T", 1e-3) if "T" in cols else None)
        if tcu is None:
            return None
        rel = "RelAlt" if "RelAlt" in cols else "Alt"
        want = [tcu[0], "Lat", "Lng", "Alt", rel, "Status"] + (["I"] if "I" in cols else [])
        pos, a = rec.get("GPS", want)
        keep = a[:, 5] >= 3
        if "I" in cols:
            keep &= a[:, 6] == 0
        return "GPS.Lat/Lng/Alt, 3D fixes (flat-earth NED)", pos[keep], a[keep, 0] * tcu[1], a[keep, 1:5]
    return None


def _arming(rec: _Records, lg: OnboardLog) -> list[tuple[float, bool]]:
    out: list[tuple[float, bool]] = []
    cols = rec.columns("ARM")
    if cols and "ArmState" in cols and _time_col(cols):
        tc, unit = _time_col(cols)
        _, a = rec.get("ARM", [tc, "ArmState"])
        return [(float(t * unit), bool(s)) for t, s in a]
    cols = rec.columns("EV")
    if not cols or "Id" not in cols:
        return out
    tcu = _time_col(cols)
    pos, a = rec.get("EV", ([tcu[0]] if tcu else []) + ["Id"])
    ref = lg.streams.get("attitude")
    for k in range(len(a)):
        ev = int(a[k, -1])
        if ev not in (EV_ARMED, EV_DISARMED):
            continue
        if tcu:
            t = float(a[k, 0] * tcu[1])
        elif ref is not None and len(ref[0]):
            j = int(np.searchsorted(lg.positions["attitude"], pos[k])) - 1
            t = float(ref[0][max(j, 0)])
        else:
            continue
        out.append((t, ev == EV_ARMED))
    return out
