"""The tlog fast path's frames as :meth:`StateAssembler.push_decoded` takes them (no message objects).

:func:`decoded` takes the locked vehicle's telemetry frames of a fast walk (:mod:`mdk_mav.sources.tlog_scan`,
``TlogStream.telemetry_rows``) plus its setpoint messages (ATTITUDE_TARGET, NAV_CONTROLLER_OUTPUT, found by
:func:`locked_rows`) and decodes them with numpy: the same arithmetic as the message handlers, on numpy
columns (float64, IEEE, elementwise), so the series is bit for bit the one the decoding path builds.
"""

from __future__ import annotations

import numpy as np

from mdk_mav.settings.state import StateConfig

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


KINDS = ("ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "SERVO_OUTPUT_RAW", "ATTITUDE_TARGET",
         "NAV_CONTROLLER_OUTPUT")
FIELDS = {  # per kind, the values in push_decoded's order after (t, boot seconds); NAV has no boot time
    "ATTITUDE": ("roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed"),
    "LOCAL_POSITION_NED": ("x", "y", "z", "vx", "vy", "vz"),
    "GLOBAL_POSITION_INT": ("lat", "lon", "alt", "relative_alt", "vx", "vy", "vz"),
    "ATTITUDE_TARGET": ("type_mask", "q0", "q1", "q2", "q3", "body_roll_rate", "body_pitch_rate",
                        "body_yaw_rate"),
    "NAV_CONTROLLER_OUTPUT": ("nav_roll", "nav_pitch", "nav_bearing"),
}


def arrays(w, rows: list[int], cfg: StateConfig) -> dict:
    """The locked vehicle's state and setpoint messages as numpy columns: ``order`` (kind codes, KINDS
    index, in arrival order) and per kind ``t``, ``b`` (boot seconds) and the FIELDS (float64, the values
    the message handlers compute with); SERVO_OUTPUT_RAW as ``m`` (n, motors), scaled, port 0 only."""
    from mdk_mav.sources import tlog, tlog_scan

    r = np.sort(np.concatenate([np.asarray(rows, dtype=np.int64), locked_rows(w, rows, EXTRA_IDS)]))
    mid = w.mid[r]
    keep = np.ones(len(r), dtype=bool)
    out: dict = {}

    def take(m: int, names: list[str]):
        sel = r[mid == m]
        return w.t[sel], tlog_scan.fields(w, m, names, sel)

    def f64(a):
        return np.asarray(a).astype(np.float64)

    t, f = take(tlog.ATTITUDE_ID, ["time_boot_ms", *FIELDS["ATTITUDE"]])
    out["ATTITUDE"] = {"t": t, "b": f64(f["time_boot_ms"]) * 1e-3,
                       **{k: f64(f[k]) for k in FIELDS["ATTITUDE"]}}
    t, f = take(tlog.LOCAL_POSITION_NED_ID, ["time_boot_ms", *FIELDS["LOCAL_POSITION_NED"]])
    out["LOCAL_POSITION_NED"] = {"t": t, "b": f64(f["time_boot_ms"]) * 1e-3,
                                 **{k: f64(f[k]) for k in FIELDS["LOCAL_POSITION_NED"]}}
    t, f = take(tlog.GLOBAL_POSITION_INT_ID, ["time_boot_ms", *FIELDS["GLOBAL_POSITION_INT"]])
    g = {"t": t, "b": f64(f["time_boot_ms"]) * 1e-3, "lat": f64(f["lat"]) * 1e-7, "lon": f64(f["lon"]) * 1e-7,
         "alt": f64(f["alt"]) * 1e-3, "relative_alt": f64(f["relative_alt"]) * 1e-3}
    out["GLOBAL_POSITION_INT"] = {**g, **{k: f64(f[k]) for k in ("vx", "vy", "vz")}}
    chans = [f"servo{c}_raw" for c in cfg.motor_channels]
    sel = r[mid == tlog.SERVO_OUTPUT_RAW_ID]
    f = tlog_scan.fields(w, tlog.SERVO_OUTPUT_RAW_ID, ["time_usec", "port", *chans], sel)
    port0 = f["port"] == 0  # the handler ignores other ports before anything else
    keep[np.flatnonzero(mid == tlog.SERVO_OUTPUT_RAW_ID)[~port0]] = False
    pwm = np.stack([f[c][port0].astype(np.float64) for c in chans], axis=1)
    v = (pwm - float(cfg.pwm_min)) / (float(cfg.pwm_max) - float(cfg.pwm_min))  # scale_pwm, elementwise
    out["SERVO_OUTPUT_RAW"] = {"t": w.t[sel[port0]], "b": f64(f["time_usec"][port0]) * 1e-6,
                               "m": np.where(v < 0.0, 0.0, np.where(v > 1.0, 1.0, v))}
    t, f = take(ATTITUDE_TARGET_ID, ["time_boot_ms", "type_mask", "q", "body_roll_rate", "body_pitch_rate",
                                     "body_yaw_rate"])
    q = f64(f["q"]).reshape(-1, 4)
    out["ATTITUDE_TARGET"] = {"t": t, "b": f64(f["time_boot_ms"]) * 1e-3, "type_mask": f["type_mask"],
                              **{f"q{i}": q[:, i] for i in range(4)},
                              **{k: f64(f[k]) for k in FIELDS["ATTITUDE_TARGET"][5:]}}
    t, f = take(NAV_CONTROLLER_OUTPUT_ID, list(FIELDS["NAV_CONTROLLER_OUTPUT"]))
    out["NAV_CONTROLLER_OUTPUT"] = {"t": t, **{k: f64(f[k]) for k in FIELDS["NAV_CONTROLLER_OUTPUT"]}}
    code = {tlog.ATTITUDE_ID: 0, tlog.LOCAL_POSITION_NED_ID: 1, tlog.GLOBAL_POSITION_INT_ID: 2,
            tlog.SERVO_OUTPUT_RAW_ID: 3, ATTITUDE_TARGET_ID: 4, NAV_CONTROLLER_OUTPUT_ID: 5}
    lut = np.zeros(max(code) + 1, dtype=np.int8)
    for m, c in code.items():
        lut[m] = c
    out["order"] = lut[mid[keep]]
    return out


def decoded(w, rows: list[int], cfg: StateConfig, cols: dict | None = None) -> tuple[list[str], dict]:
    """(kinds in arrival order, {kind: values}) for :meth:`StateAssembler.push_decoded`."""
    a = cols if cols is not None else arrays(w, rows, cfg)
    streams: dict[str, object] = {}
    for kind, d in a.items():
        if kind == "order":
            continue
        if kind == "SERVO_OUTPUT_RAW":
            streams[kind] = zip(d["t"].tolist(), d["b"].tolist(), d["m"].tolist(), strict=True)
        elif kind == "ATTITUDE_TARGET":
            streams[kind] = zip(d["t"].tolist(), d["b"].tolist(), d["type_mask"].tolist(),
                                *(d[k].tolist() for k in FIELDS[kind][1:]), strict=True)
        else:
            head = [d["t"].tolist()] + ([d["b"].tolist()] if "b" in d else [])
            streams[kind] = zip(*head, *(d[k].tolist() for k in FIELDS[kind]), strict=True)
    return [KINDS[c] for c in a["order"].tolist()], streams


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
