"""The inputs of the :class:`~mdk_mav.state.assembly.StateAssembler`: neutral updates for every source
(DataFlash, ULog, MAVLink) and the MAVLink messages (``push`` / ``push_decoded``).

The state: ATTITUDE, LOCAL_POSITION_NED, GLOBAL_POSITION_INT, SERVO_OUTPUT_RAW (port 0). The extra signals
(:mod:`mdk_mav.state.extras`): ATTITUDE rollspeed/pitchspeed/yawspeed (body rates), LOCAL_POSITION_NED
vx/vy/vz or - when the position is global - GLOBAL_POSITION_INT vx/vy/vz (cm/s), ATTITUDE_TARGET q (->
roll/pitch/yaw setpoint) and body_*_rate (rate setpoint), and NAV_CONTROLLER_OUTPUT nav_roll / nav_pitch /
nav_bearing (degrees) for the attitude setpoint where no ATTITUDE_TARGET comes: ArduCopter sends
NAV_CONTROLLER_OUTPUT in its EXTENDED_STATUS stream group (SRn_EXT_STAT) with the attitude controller's
target angles, and ATTITUDE_TARGET (4.1+) only when asked for with SET_MESSAGE_INTERVAL; PX4 streams
ATTITUDE_TARGET by default. NAV_CONTROLLER_OUTPUT has no timestamp: it is placed at its receive time.
"""

from __future__ import annotations

import math

from mdk_mav.state.extras import ATT_TARGET, GROUPS, RATES, RATES_TARGET, VELOCITY, quat_euler
from mdk_mav.state.series import Sample

_DEG = math.pi / 180.0
IGNORE_RATES, IGNORE_ATTITUDE = 0x07, 0x80  # ATTITUDE_TARGET.type_mask bits (ATTITUDE_TARGET_TYPEMASK)

def scale_pwm(pwm: float, pwm_min: float, pwm_max: float) -> float:
    """PWM microseconds -> [0, 1]; 0 (channel not driven) and out-of-range values clip."""
    v = (pwm - pwm_min) / (pwm_max - pwm_min)
    return 0.0 if v < 0.0 else (1.0 if v > 1.0 else v)



SOURCES = {
    "ATTITUDE": ("rates", "ATTITUDE.rollspeed/pitchspeed/yawspeed"),
    "LOCAL_POSITION_NED": ("velocity", "LOCAL_POSITION_NED.vx/vy/vz"),
    "GLOBAL_POSITION_INT": ("velocity", "GLOBAL_POSITION_INT.vx/vy/vz (cm/s)"),
    "ATTITUDE_TARGET": ("att_target", "ATTITUDE_TARGET.q (quaternion -> roll/pitch/yaw)"),
    "ATTITUDE_TARGET_RATES": ("rates_target", "ATTITUDE_TARGET.body_roll_rate/body_pitch_rate/body_yaw_rate"),
    "NAV_CONTROLLER_OUTPUT": ("att_target", "NAV_CONTROLLER_OUTPUT.nav_roll/nav_pitch/nav_bearing (degrees)"),
}


class AssemblerInputs:
    """The input side of the assembler (mixed into StateAssembler, which owns the state these update)."""

    # -- neutral updates (every source: MAVLink via push, DataFlash, ULog) -------------------------------
    # ``t`` is the receive clock (tlog timestamp, wall clock; offline logs: the autopilot clock itself),
    # ``boot_s`` the autopilot clock in seconds (0 = unknown: ``t`` is used). Each returns the grid samples
    # the update completes.

    def attitude(self, t: float, boot_s: float, roll: float, pitch: float, yaw: float) -> list[Sample]:
        """Roll, pitch, yaw in radians (yaw is unwrapped here)."""
        out: list[Sample] = []
        self._attitude(t, boot_s, roll, pitch, yaw, out)
        return out

    def local(self, t: float, boot_s: float, x: float, y: float, z: float) -> list[Sample]:
        """Local NED position in metres (the autopilot's own estimate)."""
        out: list[Sample] = []
        self._local(t, boot_s, x, y, z, out)
        return out

    def global_fix(self, t: float, boot_s: float, lat: float, lon: float, alt: float,
                   relative_alt: float | None = None) -> list[Sample]:
        """A global fix in degrees and metres AMSL; ``relative_alt`` (m above home) is used without a fix."""
        out: list[Sample] = []
        self._global(t, boot_s, lat, lon, alt, alt if relative_alt is None else relative_alt, out)
        return out

    def motors(self, t: float, boot_s: float, pwm) -> list[Sample]:
        """Motor outputs in PWM microseconds, one per motor in state order (scaled by pwm_min/pwm_max)."""
        pmin, pmax = self._pmin, self._pmax
        out: list[Sample] = []
        self._motors_in(t, boot_s, [scale_pwm(v, pmin, pmax) for v in pwm], out)
        return out

    def motors_scaled(self, t: float, boot_s: float, values) -> list[Sample]:
        """Motor outputs already in [0, 1] (PX4 actuator_motors); clipped like scaled PWM."""
        out: list[Sample] = []
        self._motors_in(t, boot_s, [0.0 if v < 0.0 else (1.0 if v > 1.0 else float(v)) for v in values], out)
        return out

    def extra(self, group: str, t: float, boot_s: float, a: float, b: float, c: float) -> None:
        """One value of an extra group (:data:`mdk_mav.layout.EXTRA_GROUPS`: ``att_target`` rad, ``rates``,
        ``rates_target`` rad/s FRD, ``velocity`` NED m/s): sampled at the grid points, never emits one."""
        T = self._extra_time(t, boot_s)
        if T is not None:
            self._xh.add(GROUPS.index(group), T, a, b, c)

    def _extra_time(self, t: float, boot_s: float) -> float | None:
        """An extra's autopilot time on the receive clock, without the side effects of :meth:`_time` (an
        extra never anchors the clock nor declares a reboot); None before the clock is anchored or when the
        time is from before a reboot the state streams have not shown yet."""
        if boot_s <= 0.0:
            return t
        if self._offset is None or (self._boot_last is not None and boot_s < self._boot_last - self._gap):
            return None
        return boot_s + self._offset

    @property
    def extras(self) -> tuple[str, ...]:
        """The extra groups that had a value so far (EXTRA_GROUPS order)."""
        return self._xh.groups

    # -- MAVLink ---------------------------------------------------------------------------------------

    def _mavlink_handlers(self) -> dict:
        return {"ATTITUDE": self._on_attitude, "LOCAL_POSITION_NED": self._on_local,
                "GLOBAL_POSITION_INT": self._on_global, "SERVO_OUTPUT_RAW": self._on_servo,
                "ATTITUDE_TARGET": self._on_attitude_target, "NAV_CONTROLLER_OUTPUT": self._on_nav_controller}

    def push(self, t: float, msg) -> list[Sample]:
        """Feed one message (receive time ``t`` in seconds); returns the grid samples it completes."""
        h = self._handlers.get(msg.get_type())
        if h is None:
            return []
        out: list[Sample] = []
        h(t, msg, out)
        return out

    def push_decoded(self, kinds, streams: dict) -> list[Sample]:
        """Feed MAVLink telemetry decoded elsewhere (the tlog fast path), without message objects: ``kinds``
        names each message in arrival order, ``streams[kind]`` yields that kind's values in order as the
        message would give them to :meth:`push`: ATTITUDE ``(t, time_boot_ms * 1e-3, roll, pitch, yaw,
        rollspeed, pitchspeed, yawspeed)``, LOCAL_POSITION_NED ``(t, time_boot_ms * 1e-3, x, y, z, vx, vy,
        vz)``, GLOBAL_POSITION_INT ``(t, time_boot_ms * 1e-3, lat * 1e-7, lon * 1e-7, alt * 1e-3,
        relative_alt * 1e-3, vx, vy, vz)`` (cm/s), SERVO_OUTPUT_RAW (port 0 only) ``(t, time_usec * 1e-6,
        [scale_pwm(servoN_raw) for the motor channels])``, ATTITUDE_TARGET ``(t, time_boot_ms * 1e-3,
        type_mask, q0, q1, q2, q3, body_roll_rate, body_pitch_rate, body_yaw_rate)``, NAV_CONTROLLER_OUTPUT
        ``(t, nav_roll, nav_pitch, nav_bearing)``. Returns every sample."""
        h = {"ATTITUDE": self._attitude_rates, "LOCAL_POSITION_NED": self._local_vel,
             "GLOBAL_POSITION_INT": self._global_vel, "SERVO_OUTPUT_RAW": self._servo,
             "ATTITUDE_TARGET": self._att_target, "NAV_CONTROLLER_OUTPUT": self._nav_target}
        nxt = {k: iter(v).__next__ for k, v in streams.items()}
        out: list[Sample] = []
        for k in kinds:
            h[k](*nxt[k](), out)
        return out

    # -- state messages (with the extras they carry) ----------------------------------------------------

    def _on_attitude(self, t: float, msg, out: list[Sample]) -> None:
        self._attitude_rates(t, msg.time_boot_ms * 1e-3, msg.roll, msg.pitch, msg.yaw, msg.rollspeed,
                             msg.pitchspeed, msg.yawspeed, out)

    def _attitude_rates(self, t, b, r, p, y, rs, ps, ys, out) -> None:
        T = self._attitude(t, b, r, p, y, out)
        if T is not None:
            self._extra_at(RATES, T, rs, ps, ys, "ATTITUDE")

    def _on_local(self, t: float, msg, out: list[Sample]) -> None:
        self._local_vel(t, msg.time_boot_ms * 1e-3, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, out)

    def _local_vel(self, t, b, x, y, z, vx, vy, vz, out) -> None:
        T = self._local(t, b, x, y, z, out)
        if T is not None:
            self._extra_at(VELOCITY, T, vx, vy, vz, "LOCAL_POSITION_NED")

    def _on_global(self, t: float, msg, out: list[Sample]) -> None:
        self._global_vel(t, msg.time_boot_ms * 1e-3, msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3,
                         msg.relative_alt * 1e-3, msg.vx, msg.vy, msg.vz, out)

    def _global_vel(self, t, b, lat, lon, alt, rel, vx, vy, vz, out) -> None:
        T = self._global(t, b, lat, lon, alt, rel, out)
        if T is not None:
            self._extra_at(VELOCITY, T, vx * 0.01, vy * 0.01, vz * 0.01, "GLOBAL_POSITION_INT")

    # -- setpoints (extras only) ----------------------------------------------------------------------------

    def _on_attitude_target(self, t: float, msg, out: list[Sample]) -> None:
        q = msg.q
        self._att_target(t, msg.time_boot_ms * 1e-3, msg.type_mask, q[0], q[1], q[2], q[3],
                         msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate, out)

    def _att_target(self, t, b, mask, q0, q1, q2, q3, pr, qr, rr, out) -> None:
        T = self._extra_time(t, b)
        if T is None:
            return
        if not mask & IGNORE_ATTITUDE and (q0 or q1 or q2 or q3):  # an all-zero q is "no attitude"
            self._target_src = "ATTITUDE_TARGET"
            self._extra_at(ATT_TARGET, T, *quat_euler(q0, q1, q2, q3), "ATTITUDE_TARGET")
        if not mask & IGNORE_RATES:
            self._extra_at(RATES_TARGET, T, pr, qr, rr, "ATTITUDE_TARGET_RATES")

    def _on_nav_controller(self, t: float, msg, out: list[Sample]) -> None:
        self._nav_target(t, msg.nav_roll, msg.nav_pitch, msg.nav_bearing, out)

    def _nav_target(self, t, roll_deg, pitch_deg, bearing_deg, out) -> None:
        if self._target_src == "ATTITUDE_TARGET":  # the full-rate quaternion wins once it streams
            return
        self._extra_at(ATT_TARGET, t, roll_deg * _DEG, pitch_deg * _DEG,
                       (bearing_deg * _DEG + math.pi) % (2.0 * math.pi) - math.pi, "NAV_CONTROLLER_OUTPUT")

    def _extra_at(self, g: int, T: float, a: float, b: float, c: float, src: str) -> None:
        self._xh.add(g, T, a, b, c)
        group, name = SOURCES[src]
        if self._xh.seen[g] and (group not in self.extras_from or src == "ATTITUDE_TARGET"):
            self.extras_from[group] = name  # ATTITUDE_TARGET takes over from NAV_CONTROLLER_OUTPUT
