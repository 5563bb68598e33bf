"""Health events from an onboard log's records (``OnboardLog.health``: sources/dataflash_health.py,
sources/ulog_health.py), with the detectors and thresholds of :mod:`mdk_mav.state.health`."""

from __future__ import annotations

import numpy as np

from mdk_mav.state.health import (
    ALERT,
    CRITICAL,
    EKF_FAILSAFE_S,
    EMERGENCY,
    ERROR,
    FS_EKF_THRESH,
    GPS_HDOP_GOOD,
    HYSTERESIS,
    INFO,
    NOTICE,
    VIBE_BAD,
    VIBE_WARN,
    WARNING,
    Counter,
    EkfCheck,
    GpsCheck,
    HealthEvent,
    Level,
)
from mdk_mav.state.health_codes import (  # the autopilots' numbers
    ERR_SUBSYSTEM,
    EVENT_SEVERITY,
    EVENTS,
    MODE_REASON_FAILSAFE,
    PX4_NAV,
)

PX4_TEST_RATIO = 1.0  # EKF2: a test ratio above 1 means the measurement failed its innovation gate
BATT_LOW_TIMER = 10.0  # ArduPilot's default: a voltage below the limit for this long is the failsafe


def err_event(t: float, sub: int, code: int) -> HealthEvent:
    """One ERR record as the autopilot meant it (LogErrorSubsystem / LogErrorCode)."""
    name = ERR_SUBSYSTEM.get(sub, f"subsystem {sub}")
    if name.startswith("FAILSAFE_"):
        what = name.removeprefix("FAILSAFE_").lower().replace("ekfinav", "EKF / inertial nav")
        return HealthEvent(
            t,
            "failsafe",
            CRITICAL if code else INFO,
            f"{what} failsafe {'triggered' if code else 'cleared'}",
            "ERR",
            float(code),
        )
    special = {
        (11, 2): ("gps", WARNING, "GPS glitch"),
        (11, 0): ("gps", INFO, "GPS glitch cleared"),
        (16, 2): ("ekf", CRITICAL, "EKF variance (the autopilot's EKF check)"),
        (16, 0): ("ekf", INFO, "EKF variance cleared"),
        (12, 1): ("error", EMERGENCY, "crash detected"),
        (12, 2): ("error", CRITICAL, "loss of control"),
        (25, 0): ("error", INFO, "thrust loss cleared"),
        (2, 0): ("radio", INFO, "radio error resolved"),
    }
    if (sub, code) in special:
        kind, sev, text = special[(sub, code)]
        return HealthEvent(t, kind, sev, text, "ERR", float(code))
    if sub == 25:
        return HealthEvent(t, "error", CRITICAL, "potential thrust loss", "ERR", float(code))
    if sub == 10:  # FLIGHT_MODE: the code is the mode that could not be entered
        from pymavlink import mavutil

        mode = mavutil.mode_mapping_acm.get(code, f"mode {code}")
        return HealthEvent(t, "mode", WARNING, f"mode change to {mode} refused", "ERR", float(code))
    if sub == 24:
        return HealthEvent(t, "ekf", NOTICE, f"EKF primary core changed to {code}", "ERR", float(code))
    kind = "radio" if sub == 2 else "error"
    if code == 0:
        return HealthEvent(t, kind, INFO, f"{name} error resolved", "ERR", 0.0)
    return HealthEvent(t, kind, ERROR, f"{name} error code {code}", "ERR", float(code))


def events(lg) -> list:
    """Every health event of the log, in time order."""
    h, p = lg.health, lg.params
    out: list[HealthEvent] = []
    if "err" in h:
        out += [
            err_event(float(t), int(s), int(c))
            for t, (s, c) in zip(h["err"]["t"], h["err"]["v"], strict=True)
        ]
    if "ev" in h:
        for t, (i,) in zip(h["ev"]["t"], h["ev"]["v"], strict=True):
            i = int(i)
            out.append(
                HealthEvent(
                    float(t),
                    "event",
                    EVENT_SEVERITY.get(i, INFO),
                    EVENTS.get(i, f"event {i}"),
                    "EV",
                    float(i),
                )
            )
    if "msg" in h:
        sev = h["msg"].get("severity") or [INFO] * len(h["msg"]["text"])
        out += [
            HealthEvent(float(t), "message", int(s), x, h["msg"]["source"])
            for t, x, s in zip(h["msg"]["t"], h["msg"]["text"], sev, strict=True)
        ]
    if "mode" in h:
        out += _modes(h["mode"])
    if "ekf" in h:
        chk = EkfCheck(h["ekf"]["source"], float(p.get("FS_EKF_THRESH", FS_EKF_THRESH) or FS_EKF_THRESH))
        _run(_busy(h["ekf"], chk.thresh * HYSTERESIS, EKF_FAILSAFE_S), lambda t, v: chk.update(t, *v, out))
    if "vibe" in h:
        _vibe(h["vibe"], out)
    if "battery" in h:
        _battery(h["battery"], p, out)
    if "gps" in h:
        hdop = p.get("GPS_HDOP_GOOD")
        chk_g = GpsCheck(h["gps"]["source"], hdop / 100.0 if hdop else GPS_HDOP_GOOD)
        _run(h["gps"], lambda t, v: chk_g.update(t, *v, out))
    if "px4_ekf" in h:
        chk_p = EkfCheck("estimator_status", PX4_TEST_RATIO, rule=False, what="test ratio")
        _run(h["px4_ekf"], lambda t, v: chk_p.update(t, *v, out))
    if "px4_battery" in h:
        _px4_battery(h["px4_battery"], out)
    if "px4_clip" in h:
        clips = [
            Counter(
                "clipping", f"vehicle_imu_status.accel_clipping[{i}]", f"accelerometer clipping ({'xyz'[i]})"
            )
            for i in range(3)
        ]
        _run(h["px4_clip"], lambda t, v: [c.update(t, x, out) for c, x in zip(clips, v, strict=True)])
    if "px4_status" in h:
        _px4_status(h["px4_status"], out)
    out.sort(key=lambda e: e.t)
    return out


def _busy(table: dict, level: float, hold_s: float) -> dict:
    """The rows a level check can act on: where a value is at or above ``level`` (below it, with nothing
    reached, the checks do nothing) and ``hold_s`` after them (falling back, a rule clearing); the rest of a
    50 Hz EKF record is skipped, the events are the same."""
    t, v = table["t"], np.asarray(table["v"], dtype=float)
    hot = np.flatnonzero((v >= level).any(axis=1))
    if not len(hot):
        return {"t": t[:0], "v": v[:0]}
    keep = np.zeros(len(t), dtype=bool)
    keep[hot] = True
    stop = np.searchsorted(t, t[hot] + hold_s, side="right") + 1  # a row past the hold, to see it clear
    mark = np.zeros(len(t) + 2, dtype=np.int64)
    np.add.at(mark, hot, 1)
    np.add.at(mark, np.minimum(stop, len(t) + 1), -1)
    keep |= np.cumsum(mark)[: len(t)] > 0
    return {"t": t[keep], "v": v[keep]}


def _run(table: dict, fn) -> None:
    for t, v in zip(table["t"].tolist(), np.asarray(table["v"], dtype=float).tolist(), strict=True):
        fn(t, v)


def _modes(m: dict) -> list[HealthEvent]:
    from pymavlink import mavutil

    out, prev = [], None
    for t, num, name, rsn in zip(m["t"], m["num"], m["name"], m["reason"], strict=True):
        label = name or mavutil.mode_mapping_acm.get(num, f"mode {num}")
        if label == prev:
            continue
        prev = label
        out.append(
            HealthEvent(float(t), "mode", INFO, f"mode {label}", "MODE", None if num is None else float(num))
        )
        if rsn in MODE_REASON_FAILSAFE:
            out.append(
                HealthEvent(
                    float(t),
                    "failsafe",
                    CRITICAL,
                    f"mode {label} for {MODE_REASON_FAILSAFE[rsn]}",
                    "MODE.Rsn",
                    float(rsn),
                )
            )
    return out


def _vibe(table: dict, out: list) -> None:
    lv = Level(
        "vibration",
        table["source"],
        [(VIBE_WARN, WARNING, "vibration"), (VIBE_BAD, CRITICAL, "vibration")],
        " m/s/s",
    )
    clips = [
        Counter("clipping", f"{table['source']}.Clip{i}", f"accelerometer clipping (IMU {i})")
        for i in range(3)
    ]
    for t, v in zip(table["t"].tolist(), table["v"].tolist(), strict=True):
        lv.update(t, max(v[:3]), out)
        for c, x in zip(clips, v[3:], strict=True):
            c.update(t, x, out)


def _battery(table: dict, params: dict, out: list) -> None:
    low = float(params.get("BATT_LOW_VOLT", params.get("FS_BATT_VOLTAGE", 0.0)) or 0.0)
    crit = float(params.get("BATT_CRT_VOLT", 0.0) or 0.0)
    hold = float(params.get("BATT_LOW_TIMER", BATT_LOW_TIMER) or BATT_LOW_TIMER)
    name = "BATT_LOW_VOLT" if "BATT_LOW_VOLT" in params else "FS_BATT_VOLTAGE"
    state, since = 0, None  # 0 ok, 1 low, 2 critical; since: when the voltage first fell below the next level
    for t, (volt, _) in zip(table["t"].tolist(), table["v"].tolist(), strict=True):
        if volt <= 0.1:  # no battery monitor reading
            continue
        level = 2 if crit > 0 and volt < crit else (1 if low > 0 and volt < low else 0)
        if level <= state:
            since = None
            continue
        since = t if since is None else since
        if t - since >= hold:
            state, since = level, None
            limit, what = (crit, "BATT_CRT_VOLT") if level == 2 else (low, name)
            out.append(
                HealthEvent(
                    t,
                    "battery",
                    CRITICAL if level == 2 else WARNING,
                    f"battery {volt:.2f} V below {what} {limit:g} V for {hold:g} s",
                    table["source"],
                    float(volt),
                )
            )


def _px4_battery(table: dict, out: list) -> None:
    names = {1: (WARNING, "LOW"), 2: (CRITICAL, "CRITICAL"), 3: (ALERT, "EMERGENCY"), 4: (CRITICAL, "FAILED")}
    prev = 0
    for t, (w, rem) in zip(table["t"].tolist(), table["v"].tolist(), strict=True):
        w = int(w)
        if w != prev:
            sev, name = names.get(w, (INFO, "OK"))
            out.append(
                HealthEvent(
                    t,
                    "battery",
                    sev,
                    f"battery {name} ({rem * 100:.0f} % left)",
                    "battery_status.warning",
                    float(w),
                )
            )
            prev = w


def _px4_status(table: dict, out: list) -> None:
    cols = table["cols"]
    prev: list | None = None
    for t, v in zip(table["t"].tolist(), table["v"].tolist(), strict=True):
        for i, name in enumerate(cols):
            x = int(v[i])
            if prev is not None and x == prev[i]:
                continue
            if name == "nav_state":
                out.append(
                    HealthEvent(
                        t,
                        "mode",
                        INFO,
                        f"mode {PX4_NAV.get(x, f'nav_state {x}')}",
                        "vehicle_status.nav_state",
                        float(x),
                    )
                )
            elif prev is not None or x:
                kind = "failsafe" if name == "failsafe" else "radio"
                what = {"failsafe": "failsafe", "rc_signal_lost": "RC signal lost"}.get(name, "GCS link lost")
                out.append(
                    HealthEvent(
                        t,
                        kind,
                        (CRITICAL if kind == "failsafe" else WARNING) if x else INFO,
                        what + ("" if x else " cleared"),
                        f"vehicle_status.{name}",
                        float(x),
                    )
                )
        prev = [int(x) for x in v]
