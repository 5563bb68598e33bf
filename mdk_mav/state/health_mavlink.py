"""The streaming :class:`HealthMonitor`: the autopilot's MAVLink health messages as HealthEvents, message by
message, for tlogs and the live link (thresholds and their sources: :mod:`mdk_mav.state.health`).

``push(t, msg)`` dispatches on the message type to neutral methods (``statustext``, ``heartbeat``,
``sys_status``, ``gps_raw``, ``ekf_status``, ``vibration``, ``battery_status``) which the tlog fast path
calls with the same values decoded by numpy (state/tlog_decoded.py), so both paths give the same events.
"""

from __future__ import annotations

from mdk_mav.state.health import (
    CRITICAL,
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

ARMED_FLAG = 128  # MAV_MODE_FLAG_SAFETY_ARMED
MAV_STATE_CRITICAL, MAV_STATE_EMERGENCY = 5, 6
MAV_AUTOPILOT_ARDUPILOTMEGA, MAV_AUTOPILOT_PX4 = 3, 12
EKF_GPS_GLITCHING = 32768  # EKF_STATUS_REPORT.flags
# SYS_STATUS sensor bits -> the kind of event when the autopilot reports one unhealthy
SENSOR_KIND = {32: "gps", 2097152: "ekf", 65536: "radio", 33554432: "battery", 1048576: "failsafe"}
BATTERY_STATES = {2: (WARNING, "LOW"), 3: (CRITICAL, "CRITICAL"), 4: (CRITICAL, "EMERGENCY"),
                  5: (CRITICAL, "FAILED"), 6: (WARNING, "UNHEALTHY")}
HANDLED = ("STATUSTEXT", "HEARTBEAT", "SYS_STATUS", "GPS_RAW_INT", "EKF_STATUS_REPORT", "VIBRATION",
           "BATTERY_STATUS")


def mode_name(autopilot: int, mav_type: int, base_mode: int, custom_mode: int) -> str:
    """ArduCopter's mode names (pymavlink's table), PX4's, else the number."""
    from pymavlink import mavutil

    if autopilot == MAV_AUTOPILOT_PX4:
        return mavutil.interpret_px4_mode(base_mode, custom_mode)
    if autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA and mav_type in (2, 3, 4, 13, 14, 15, 29, 35):  # multirotors
        return mavutil.mode_mapping_acm.get(custom_mode, f"mode {custom_mode}")
    return f"mode {custom_mode}"


def sensor_name(bit: int) -> str:
    from pymavlink import mavutil

    e = mavutil.mavlink.enums.get("MAV_SYS_STATUS_SENSOR", {}).get(bit)
    if e is None:
        return f"sensor {bit}"
    return e.name.removeprefix("MAV_SYS_STATUS_").removeprefix("SENSOR_")


class HealthMonitor:
    """``push(t, msg) -> [HealthEvent]`` for one vehicle's messages; ``events`` keeps every one."""

    def __init__(self, hdop_good: float | None = None):
        self.events: list[HealthEvent] = []
        self._mode: int | None = None
        self._armed: bool | None = None
        self._state: int | None = None
        self._unhealthy = 0  # SYS_STATUS bits present, enabled and not healthy
        self._ekf = EkfCheck("EKF_STATUS_REPORT")
        self._gps = GpsCheck("GPS_RAW_INT", **({"hdop_good": hdop_good} if hdop_good else {}))
        self._vibe = Level("vibration", "VIBRATION", [(VIBE_WARN, WARNING, "vibration"),
                                                      (VIBE_BAD, CRITICAL, "vibration")], " m/s/s")
        self._clip = [Counter("clipping", f"VIBRATION.clipping_{i}", f"accelerometer {i} clipping")
                      for i in range(3)]
        self._battery: dict[int, int] = {}
        self._glitch = False
        self._handlers = {"STATUSTEXT": self._on_statustext, "HEARTBEAT": self._on_heartbeat,
                          "SYS_STATUS": self._on_sys_status, "GPS_RAW_INT": self._on_gps_raw,
                          "EKF_STATUS_REPORT": self._on_ekf, "VIBRATION": self._on_vibration,
                          "BATTERY_STATUS": self._on_battery}

    def push(self, t: float, msg) -> list[HealthEvent]:
        h = self._handlers.get(msg.get_type())
        if h is None:
            return []
        try:
            return h(t, msg)
        except AttributeError:  # a dialect without a field the handler reads: that message says nothing
            return []

    def _keep(self, out: list[HealthEvent]) -> list[HealthEvent]:
        self.events.extend(out)
        return out

    # -- messages -----------------------------------------------------------------------------------------

    def _on_statustext(self, t, m):
        return self.statustext(t, m.severity, m.text)

    def _on_heartbeat(self, t, m):
        return self.heartbeat(t, m.type, m.autopilot, m.base_mode, m.custom_mode, m.system_status)

    def _on_sys_status(self, t, m):
        return self.sys_status(t, m.onboard_control_sensors_present, m.onboard_control_sensors_enabled,
                               m.onboard_control_sensors_health)

    def _on_gps_raw(self, t, m):
        return self.gps_raw(t, m.fix_type, m.eph, m.satellites_visible)

    def _on_ekf(self, t, m):
        return self.ekf_status(t, m.flags, m.velocity_variance, m.pos_horiz_variance, m.pos_vert_variance,
                               m.compass_variance)

    def _on_vibration(self, t, m):
        return self.vibration(t, m.vibration_x, m.vibration_y, m.vibration_z, m.clipping_0, m.clipping_1,
                              m.clipping_2)

    def _on_battery(self, t, m):
        # charge_state is a MAVLink 2 extension: the MAVLink 1 dialect (and a v1 frame) has none; 0 is
        # MAV_BATTERY_CHARGE_STATE_UNDEFINED, which says nothing (../shared/tlogs/real/arducopter_sitl_esc)
        return self.battery_status(t, m.id, getattr(m, "charge_state", 0), m.battery_remaining)

    # -- neutral updates (the values as the message carries them) ------------------------------------------

    def statustext(self, t: float, severity: int, text: str) -> list[HealthEvent]:
        return self._keep([HealthEvent(t, "message", int(severity), text, "STATUSTEXT")])

    def heartbeat(self, t: float, mav_type: int, autopilot: int, base_mode: int, custom_mode: int,
                  system_status: int) -> list[HealthEvent]:
        out: list[HealthEvent] = []
        if custom_mode != self._mode:
            name = mode_name(autopilot, mav_type, base_mode, custom_mode)
            out.append(HealthEvent(t, "mode", INFO, f"mode {name}", "HEARTBEAT.custom_mode",
                                   float(custom_mode)))
            self._mode = custom_mode
        armed = bool(base_mode & ARMED_FLAG)
        if armed != self._armed:
            if self._armed is not None or armed:
                out.append(HealthEvent(t, "event", INFO, "armed" if armed else "disarmed",
                                       "HEARTBEAT.base_mode"))
            self._armed = armed
        bad = system_status in (MAV_STATE_CRITICAL, MAV_STATE_EMERGENCY)
        was = self._state in (MAV_STATE_CRITICAL, MAV_STATE_EMERGENCY)
        if bad and not was:
            name = "EMERGENCY" if system_status == MAV_STATE_EMERGENCY else "CRITICAL"
            out.append(HealthEvent(t, "failsafe", CRITICAL, f"autopilot state {name} (a failsafe is active)",
                                   "HEARTBEAT.system_status", float(system_status)))
        elif was and not bad:
            out.append(HealthEvent(t, "failsafe", INFO, "autopilot state back to normal",
                                   "HEARTBEAT.system_status", float(system_status)))
        self._state = system_status
        return self._keep(out)

    def sys_status(self, t: float, present: int, enabled: int, health: int) -> list[HealthEvent]:
        unhealthy = present & enabled & ~health & 0x7FFFFFFF
        changed = unhealthy ^ self._unhealthy
        out: list[HealthEvent] = []
        bit = 1
        while changed >= bit:
            if changed & bit:
                kind = SENSOR_KIND.get(bit, "error")
                if unhealthy & bit:
                    out.append(HealthEvent(t, kind, WARNING, f"{sensor_name(bit)} unhealthy", "SYS_STATUS"))
                else:
                    out.append(HealthEvent(t, kind, INFO, f"{sensor_name(bit)} healthy again", "SYS_STATUS"))
            bit <<= 1
        self._unhealthy = unhealthy
        return self._keep(out)

    def gps_raw(self, t: float, fix_type: int, eph: int, sats: int) -> list[HealthEvent]:
        out: list[HealthEvent] = []
        hdop = eph / 100.0 if eph != 65535 else float("nan")  # eph is HDOP x 100, UINT16_MAX unknown
        self._gps.update(t, fix_type, hdop, sats if sats != 255 else float("nan"), out)
        return self._keep(out)

    def ekf_status(self, t: float, flags: int, vel: float, pos_h: float, pos_v: float,
                   compass: float) -> list[HealthEvent]:
        out: list[HealthEvent] = []
        self._ekf.update(t, vel, pos_h, pos_v, compass, out)
        glitch = bool(flags & EKF_GPS_GLITCHING)
        if glitch != self._glitch:
            out.append(HealthEvent(t, "gps", WARNING if glitch else INFO,
                                   "EKF: GPS glitching" if glitch else "EKF: GPS glitch cleared",
                                   "EKF_STATUS_REPORT.flags"))
            self._glitch = glitch
        return self._keep(out)

    def vibration(self, t: float, vx: float, vy: float, vz: float, c0: int, c1: int,
                  c2: int) -> list[HealthEvent]:
        out: list[HealthEvent] = []
        self._vibe.update(t, max(vx, vy, vz), out)
        for c, v in zip(self._clip, (c0, c1, c2), strict=True):
            c.update(t, v, out)
        return self._keep(out)

    def battery_status(self, t: float, battery_id: int, charge_state: int,
                       remaining: int) -> list[HealthEvent]:
        prev = self._battery.get(battery_id, 1)
        self._battery[battery_id] = charge_state
        if charge_state == prev or charge_state in (0, 7):  # unchanged, undefined, charging
            return []
        if charge_state in BATTERY_STATES:
            sev, name = BATTERY_STATES[charge_state]
            text = f"battery {battery_id} {name}" + (f" ({remaining} % left)" if remaining >= 0 else "")
            return self._keep([HealthEvent(t, "battery", sev, text, "BATTERY_STATUS.charge_state",
                                           float(charge_state))])
        return self._keep([HealthEvent(t, "battery", NOTICE if prev in BATTERY_STATES else INFO,
                                       f"battery {battery_id} OK", "BATTERY_STATUS.charge_state",
                                       float(charge_state))])
