"""The tlog fast path's frames as :meth:`StateAssembler.push_decoded` takes them (no message objects).

:func:`decoded` takes the locked vehicle's telemetry frames of a fast walk (:mod:`mdk_mav.sources.tlog_scan`,
``TlogStream.telemetry_rows``) plus its setpoint messages (ATTITUDE_TARGET, NAV_CONTROLLER_OUTPUT, found by
:func:`locked_rows`) and decodes them with numpy: the same arithmetic as the message handlers, on numpy
columns (float64, IEEE, elementwise), so the series is bit for bit the one the decoding path builds.
"""

from __future__ import annotations

import numpy as np

from mdk_mav.config import StateConfig

ATTITUDE_TARGET_ID, NAV_CONTROLLER_OUTPUT_ID = 83, 62
EXTRA_IDS = (ATTITUDE_TARGET_ID, NAV_CONTROLLER_OUTPUT_ID)


def locked_rows(w, rows, ids) -> np.ndarray:
    """The frames of message ``ids`` that iterating the stream would yield: those from the vehicle locked
    at that point, which is the source of the last accepted telemetry frame before it (``rows``; before
    the first one, the first one's: the lock the buffered start of the log is released to). The lock only
    moves at a telemetry frame of the new vehicle, which is itself accepted, so this is the lock rule."""
    r = np.asarray(rows, dtype=np.int64)
    cand = np.flatnonzero(np.isin(w.mid, np.asarray(ids, dtype=np.int64)))
    if not len(r) or not len(cand):
        return np.zeros(0, dtype=np.int64)
    j = np.maximum(np.searchsorted(r, cand) - 1, 0)
    return cand[w.src[cand] == w.src[r[j]]]


def decoded(w, rows: list[int], cfg: StateConfig) -> tuple[list[str], dict]:
    """(kinds in arrival order, {kind: values}) for :meth:`StateAssembler.push_decoded`."""
    from mdk_mav.sources import tlog, tlog_scan

    r = np.sort(np.concatenate([np.asarray(rows, dtype=np.int64), locked_rows(w, rows, EXTRA_IDS)]))
    mid = w.mid[r]
    streams: dict[str, object] = {}
    keep = np.ones(len(r), dtype=bool)

    def take(m: int, names: list[str]):
        sel = r[mid == m]
        return w.t[sel].tolist(), tlog_scan.fields(w, m, names, sel)

    def cols(f, names):
        return (f[k].tolist() for k in names)

    t, f = take(tlog.ATTITUDE_ID, ["time_boot_ms", "roll", "pitch", "yaw", "rollspeed", "pitchspeed",
                                   "yawspeed"])
    streams["ATTITUDE"] = zip(t, _ms(f["time_boot_ms"]), *cols(f, ("roll", "pitch", "yaw", "rollspeed",
                                                                     "pitchspeed", "yawspeed")), strict=True)
    t, f = take(tlog.LOCAL_POSITION_NED_ID, ["time_boot_ms", "x", "y", "z", "vx", "vy", "vz"])
    streams["LOCAL_POSITION_NED"] = zip(t, _ms(f["time_boot_ms"]),
                                        *cols(f, ("x", "y", "z", "vx", "vy", "vz")), strict=True)
    t, f = take(tlog.GLOBAL_POSITION_INT_ID, ["time_boot_ms", "lat", "lon", "alt", "relative_alt", "vx", "vy",
                                              "vz"])
    streams["GLOBAL_POSITION_INT"] = zip(t, _ms(f["time_boot_ms"]),
                                         *(_scaled(f[k], 1e-7) for k in ("lat", "lon")),
                                         *(_scaled(f[k], 1e-3) for k in ("alt", "relative_alt")),
                                         *cols(f, ("vx", "vy", "vz")), strict=True)
    chans = [f"servo{c}_raw" for c in cfg.motor_channels]
    sel = r[mid == tlog.SERVO_OUTPUT_RAW_ID]
    f = tlog_scan.fields(w, tlog.SERVO_OUTPUT_RAW_ID, ["time_usec", "port", *chans], sel)
    port0 = f["port"] == 0  # the handler ignores other ports before anything else
    keep[np.flatnonzero(mid == tlog.SERVO_OUTPUT_RAW_ID)[~port0]] = False
    pwm = np.stack([f[c][port0].astype(np.float64) for c in chans], axis=1)
    v = (pwm - float(cfg.pwm_min)) / (float(cfg.pwm_max) - float(cfg.pwm_min))  # scale_pwm, elementwise
    v = np.where(v < 0.0, 0.0, np.where(v > 1.0, 1.0, v))
    t = w.t[sel[port0]].tolist()
    streams["SERVO_OUTPUT_RAW"] = zip(t, _scaled(f["time_usec"][port0], 1e-6), v.tolist(), strict=True)
    t, f = take(ATTITUDE_TARGET_ID, ["time_boot_ms", "type_mask", "q", "body_roll_rate", "body_pitch_rate",
                                     "body_yaw_rate"])
    q = f["q"].reshape(-1, 4)
    streams["ATTITUDE_TARGET"] = zip(t, _ms(f["time_boot_ms"]), f["type_mask"].tolist(),
                                     *(q[:, i].tolist() for i in range(4)),
                                     *cols(f, ("body_roll_rate", "body_pitch_rate", "body_yaw_rate")),
                                     strict=True)
    t, f = take(NAV_CONTROLLER_OUTPUT_ID, ["nav_roll", "nav_pitch", "nav_bearing"])
    streams["NAV_CONTROLLER_OUTPUT"] = zip(t, *cols(f, ("nav_roll", "nav_pitch", "nav_bearing")), strict=True)
    names = {tlog.ATTITUDE_ID: "ATTITUDE", tlog.LOCAL_POSITION_NED_ID: "LOCAL_POSITION_NED",
             tlog.GLOBAL_POSITION_INT_ID: "GLOBAL_POSITION_INT", tlog.SERVO_OUTPUT_RAW_ID: "SERVO_OUTPUT_RAW",
             ATTITUDE_TARGET_ID: "ATTITUDE_TARGET", NAV_CONTROLLER_OUTPUT_ID: "NAV_CONTROLLER_OUTPUT"}
    return [names[m] for m in mid[keep].tolist()], streams


def _ms(a: np.ndarray) -> list[float]:
    return _scaled(a, 1e-3)


def _scaled(a: np.ndarray, k: float) -> list[float]:
    """``int_field * k`` as Python computes it for one message: the integer is exact in float64."""
    return (a.astype(np.float64) * k).tolist()


# the health monitor's messages (state/health_mavlink.py) and the fields its neutral methods take, in order
HEALTH = {253: ("statustext", ["severity", "text"]),
          0: ("heartbeat", ["type", "autopilot", "base_mode", "custom_mode", "system_status"]),
          1: ("sys_status", ["onboard_control_sensors_present", "onboard_control_sensors_enabled",
                             "onboard_control_sensors_health"]),
          24: ("gps_raw", ["fix_type", "eph", "satellites_visible"]),
          193: ("ekf_status", ["flags", "velocity_variance", "pos_horiz_variance", "pos_vert_variance",
                               "compass_variance"]),
          241: ("vibration", ["vibration_x", "vibration_y", "vibration_z", "clipping_0", "clipping_1",
                              "clipping_2"]),
          147: ("battery_status", ["id", "charge_state", "battery_remaining"])}


def health(w, rows, monitor) -> None:
    """The locked vehicle's health messages of a fast walk into ``monitor``'s neutral methods, in file
    order, with the values pymavlink would give (tlog_scan.fields)."""
    from mdk_mav.sources import tlog_scan

    r = locked_rows(w, rows, list(HEALTH))
    if not len(r):
        return
    mid = w.mid[r]
    per = {}
    for m, (name, fields) in HEALTH.items():
        sel = r[mid == m]
        if len(sel):
            f = tlog_scan.fields(w, m, fields, sel)
            per[m] = (getattr(monitor, name), zip(w.t[sel].tolist(), *(f[k].tolist() for k in fields),
                                                  strict=True).__next__)
    for m in mid.tolist():
        fn, nxt = per[m]
        fn(*nxt())
