"""Flight record -> a genuine MAVLink 2 telemetry log (.tlog), as a GCS would have recorded it.

A tlog is a sequence of records: 8-byte big-endian microseconds since the Unix epoch (time of reception)
followed by one raw MAVLink frame. Frames are packed by pymavlink's ardupilotmega v2 dialect
(``pymavlink.dialects.v20``, so the frames are MAVLink 2 whatever ``MAVLINK20`` says; ``mavutil``'s
default v1 parser reads them too).

Timing model: the autopilot emits each stream on its own schedule (nominal period, random phase, up to
1.5 ms scheduling jitter); ``time_boot_ms`` is the autopilot's uptime at the sample,
``boot_offset_s + t_sim``. The GCS stamps each frame on reception, ``epoch0 + t_sim + latency`` with a
latency of 1.5 ms plus an exponential tail (mean 1.2 ms, capped at 12 ms), so
``tlog_time - time_boot_ms / 1000`` is constant to within a few ms. Records are written in reception
order and packed in that order, so sequence numbers increase through the file.

Airframes: HEARTBEAT carries the frame's MAV_TYPE and SERVO_OUTPUT_RAW servo1..N the ArduPilot motors 1..N
(unused channels up to servo8 are 0). Hexa and octa logs also hold the GCS's parameter download just after
the first heartbeat (PARAM_VALUE FRAME_CLASS, FRAME_TYPE and the motor output range), as a real tlog does;
quad logs have none, so they stay the bytes they were before frames existed.

Control-loop streams (off by default, 0 Hz in STREAM_HZ, so the bundled tlogs keep their bytes): what the
SE3 controller commanded, as ArduCopter reports its attitude controller's target (``stream_hz`` turns
them on, e.g. {"ATTITUDE_TARGET": 10.0}):

* ATTITUDE_TARGET (ArduCopter 4.x ``send_attitude_target``: the attitude controller's target quaternion
  [w x y z] in NED/FRD, its body rates, ``thrust`` = the throttle in, 0..1; ArduCopter puts it in no SRx_
  stream group, a GCS asks for it with MAV_CMD_SET_MESSAGE_INTERVAL, message 83): here q = the commanded
  attitude, body rates = the rate command (FRD, rad/s), thrust = commanded collective thrust over the
  rotors' nominal maximum;
* NAV_CONTROLLER_OUTPUT (``send_nav_controller_output``, stream group EXTENDED_STATUS, SRx_EXT_STAT):
  nav_roll / nav_pitch = the target roll / pitch in degrees, nav_bearing = the target yaw in whole
  degrees (-180..180), target_bearing = the bearing to the reference position (0..360), wp_dist = the
  distance to it (m), alt_error = reference altitude minus altitude (m, positive below the target),
  aspd_error and xtrack_error 0 (a copter fills neither outside AUTO).

Both are the controller's output held between control steps (like SERVO_OUTPUT_RAW), noiseless, drawn on
their own random generator: turning them on adds frames (so later frames' sequence numbers move) but
changes no field of any other message.
"""

from __future__ import annotations

import struct
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from mdk_mav.sim import frames
from mdk_mav.sim.airframes import FRAME_TYPE_X, QUAD, Airframe
from mdk_mav.sim.flight import SPIN_ARMED, FlightRecord

STREAM_HZ = {"HEARTBEAT": 1.0, "SYS_STATUS": 1.0, "ATTITUDE": 50.0, "LOCAL_POSITION_NED": 30.0,
             "SERVO_OUTPUT_RAW": 50.0}
# the control-loop streams: configured like the others (stream_hz), 0 Hz = not sent, the default; a stream
# that is not sent is not listed in the rates or counts write_tlog reports (sidecars keep their content)
CONTROL_STREAM_HZ = {"ATTITUDE_TARGET": 0.0, "NAV_CONTROLLER_OUTPUT": 0.0}
CONTROL_STREAMS = tuple(CONTROL_STREAM_HZ)
_ORDER = {"HEARTBEAT": 0, "SYS_STATUS": 1, "ATTITUDE": 2, "LOCAL_POSITION_NED": 3, "SERVO_OUTPUT_RAW": 4,
          "PARAM_VALUE": 5, "ATTITUDE_TARGET": 6, "NAV_CONTROLLER_OUTPUT": 7}
PARAMS_AT_S = 0.3  # the GCS asks for the parameters once it has seen the first heartbeat
PARAM_SPACING_S = 0.004

COPTER_MODE_GUIDED = 4


@dataclass
class SensorNoise:
    """White noise added to what the autopilot reports (1 sigma)."""

    pos_xy_m: float = 0.01
    pos_z_m: float = 0.015
    vel_mps: float = 0.02
    att_rad: float = 0.002
    yaw_rad: float = 0.003
    rate_rad_s: float = 0.01


@dataclass
class Timing:
    epoch0: float  # Unix seconds at sim t = 0
    boot_offset_s: float  # autopilot uptime at sim t = 0
    sched_jitter_s: float = 0.0015
    latency_s: float = 0.0015
    latency_tail_s: float = 0.0012
    latency_max_s: float = 0.012


def sample_times(duration: float, hz: float, rng: np.random.Generator, jitter: float) -> np.ndarray:
    """Emission times of one stream: nominal grid with a random phase plus scheduling jitter."""
    period = 1.0 / hz
    phase = 0.0 if hz <= 1.0 else rng.uniform(0.0, period)
    t = np.arange(phase, duration, period)
    return np.clip(t + rng.uniform(0.0, jitter, size=len(t)), 0.0, duration)


def _interp(t_phys: np.ndarray, values: np.ndarray, ts: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(ts, t_phys, values[:, j]) for j in range(values.shape[1])], axis=1)


def _mav():
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    return mavlink2, mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)


def frame_params(frame: Airframe, m) -> list[tuple[str, float, int]]:
    """(name, value, MAV_PARAM_TYPE) of the parameters a GCS tlog of this frame records."""
    return [("FRAME_CLASS", frame.frame_class, m.MAV_PARAM_TYPE_INT8),
            ("FRAME_TYPE", FRAME_TYPE_X, m.MAV_PARAM_TYPE_INT8),
            ("MOT_PWM_MIN", frames.PWM_MIN, m.MAV_PARAM_TYPE_INT16),
            ("MOT_PWM_MAX", frames.PWM_MAX, m.MAV_PARAM_TYPE_INT16),
            ("MOT_SPIN_ARM", SPIN_ARMED, m.MAV_PARAM_TYPE_REAL32)]


def _param_events(frame: Airframe, m, seed: int, timing: Timing) -> list[tuple[float, int, object]]:
    if frame.name == QUAD.name:
        return []
    rng = np.random.default_rng([seed, 13])  # its own generator: the streams draw what they always drew
    params = frame_params(frame, m)
    out = []
    for i, (name, value, ptype) in enumerate(params):
        lat = min(timing.latency_s + rng.exponential(timing.latency_tail_s), timing.latency_max_s)
        msg = m.MAVLink_param_value_message(name.encode(), float(value), ptype, len(params), i)
        out.append((PARAMS_AT_S + i * PARAM_SPACING_S + lat, _ORDER["PARAM_VALUE"], msg))
    return out


def _control_events(rec: FlightRecord, rates: dict[str, float], m, seed: int, timing: Timing,
                    euler_of) -> list[tuple[float, int, object]]:
    """ATTITUDE_TARGET / NAV_CONTROLLER_OUTPUT frames at their configured rates (module docstring)."""
    on = {name: float(rates.get(name, 0.0)) for name in CONTROL_STREAMS if float(rates.get(name, 0.0)) > 0}
    if not on:
        return []
    if rec.cmd_q is None or rec.cmd_rates is None or rec.cmd_thrust is None:
        raise ValueError("the flight record has no controller commands: cannot write "
                         f"{', '.join(on)} (fly it with sim.flight.fly)")
    rng = np.random.default_rng([seed, 17])  # their own generator (timing and latency only)
    t_phys = rec.t
    duration = float(t_phys[-1])
    des = euler_of(rec.cmd_q)  # (n, 3) desired roll pitch yaw, NED/FRD
    quat = frames.euler_to_quat_wxyz(des)
    rate_frd = frames.flu_to_frd(rec.cmd_rates)
    pos_ned, ref_ned = frames.enu_to_ned(rec.pos), frames.enu_to_ned(rec.ref)
    out = []
    for name, hz in on.items():
        ts = sample_times(duration, hz, rng, timing.sched_jitter_s)
        k = np.clip(np.searchsorted(t_phys, ts, side="right") - 1, 0, len(t_phys) - 1)
        ms = np.rint((timing.boot_offset_s + ts) * 1000.0).astype(np.int64)
        if name == "ATTITUDE_TARGET":
            msgs = [m.MAVLink_attitude_target_message(int(ms[i]), 0, [float(v) for v in quat[j]],
                                                      *map(float, rate_frd[j]), float(rec.cmd_thrust[j]))
                    for i, j in enumerate(k)]
        else:  # NAV_CONTROLLER_OUTPUT
            d = ref_ned[k] - pos_ned[k]
            bearing = np.rint(np.degrees(np.arctan2(d[:, 1], d[:, 0])) % 360.0).astype(int) % 360
            dist = np.minimum(np.rint(np.hypot(d[:, 0], d[:, 1])), 65535).astype(int)
            roll, pitch = np.degrees(des[k, 0]), np.degrees(des[k, 1])
            yaw = np.rint(np.degrees(frames.wrap_pi(des[k, 2]))).astype(int)
            msgs = [m.MAVLink_nav_controller_output_message(float(roll[i]), float(pitch[i]), int(yaw[i]),
                                                            int(bearing[i]), int(dist[i]), float(-d[i, 2]),
                                                            0.0, 0.0) for i in range(len(ts))]
        lat = np.minimum(timing.latency_s + rng.exponential(timing.latency_tail_s, len(ts)),
                         timing.latency_max_s)
        out.extend(zip((ts + lat).tolist(), [_ORDER[name]] * len(ts), msgs, strict=True))
    return out


def stream_rates(overrides: dict[str, float] | None = None) -> dict[str, float]:
    """STREAM_HZ with some streams' rates replaced (a real autopilot's SRx_ rates differ per link); an
    unknown stream or a rate outside 0.2..200 Hz is a ValueError naming it (the control-loop streams also
    take 0: not sent)."""
    out = dict(STREAM_HZ)
    known = {**STREAM_HZ, **CONTROL_STREAM_HZ}
    for name, hz in (overrides or {}).items():
        if name not in known:
            raise ValueError(f"unknown stream {name!r} (streams: {', '.join(known)})")
        if name in CONTROL_STREAMS and float(hz) == 0.0:
            out.pop(name, None)
            continue
        if not 0.2 <= float(hz) <= 200.0:
            raise ValueError(f"stream {name} rate {hz:g} Hz is outside 0.2..200 Hz")
        out[name] = float(hz)
    return out


def scaled_noise(scale: float) -> SensorNoise:
    """The default SensorNoise with every sigma times ``scale`` (0 = noiseless)."""
    return SensorNoise(**{k: v * scale for k, v in asdict(SensorNoise()).items()})


def write_tlog(rec: FlightRecord, path: str | Path, *, seed: int, timing: Timing,
               noise: SensorNoise | None = None, frame: Airframe = QUAD,
               stream_hz: dict[str, float] | None = None) -> dict:
    """Write the tlog; returns message counts and the first/last record timestamps (Unix seconds).
    ``stream_hz`` replaces some streams' rates (``stream_rates``); the defaults write the same bytes."""
    noise = noise or SensorNoise()
    rates = stream_rates(stream_hz)
    rng = np.random.default_rng([seed, 11])
    m, mav = _mav()
    t_phys = rec.t
    duration = float(t_phys[-1])

    euler = frames.rotorpy_quat_to_ned_euler(rec.quat)
    euler[:, 2] = np.unwrap(euler[:, 2])
    pos_ned = frames.enu_to_ned(rec.pos)
    vel_ned = frames.enu_to_ned(rec.vel)
    rates_frd = frames.flu_to_frd(rec.rates)
    pwm = frames.pwm_from_fraction(frame.rotorpy_to_ap(rec.u))
    if pwm.shape[1] > 8:
        raise ValueError(f"SERVO_OUTPUT_RAW here carries at most 8 motors, the frame has {pwm.shape[1]}")
    unused = [0] * (8 - pwm.shape[1])

    def zoh(ts):
        return np.clip(np.searchsorted(t_phys, ts, side="right") - 1, 0, len(t_phys) - 1)

    events: list[tuple[float, int, object]] = []  # (reception time since t=0, stream order, message)
    sensors = (m.MAV_SYS_STATUS_SENSOR_3D_GYRO | m.MAV_SYS_STATUS_SENSOR_3D_ACCEL
               | m.MAV_SYS_STATUS_SENSOR_3D_MAG
               | m.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | m.MAV_SYS_STATUS_SENSOR_GPS
               | m.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | m.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
               | m.MAV_SYS_STATUS_SENSOR_YAW_POSITION | m.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
               | m.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | m.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
               | m.MAV_SYS_STATUS_AHRS | m.MAV_SYS_STATUS_SENSOR_BATTERY)

    def boot_ms(ts):
        return np.rint((timing.boot_offset_s + ts) * 1000.0).astype(np.int64)

    for name, hz in rates.items():
        if name in CONTROL_STREAMS:
            continue  # their own generator, below: the other streams draw what they always drew
        ts = sample_times(duration, hz, rng, timing.sched_jitter_s)
        if name == "HEARTBEAT":
            ts[0] = 0.0  # the log opens on the autopilot's heartbeat
        k = zoh(ts)
        ms = boot_ms(ts)
        n = len(ts)
        if name == "HEARTBEAT":
            msgs = []
            for i in range(n):
                armed = bool(rec.armed[k[i]])
                base = (m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | m.MAV_MODE_FLAG_GUIDED_ENABLED
                        | m.MAV_MODE_FLAG_STABILIZE_ENABLED | m.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
                        | (m.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0))
                state = m.MAV_STATE_ACTIVE if armed else m.MAV_STATE_STANDBY
                msgs.append(m.MAVLink_heartbeat_message(frame.mav_type, m.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                        base, COPTER_MODE_GUIDED, state, 3))
        elif name == "SYS_STATUS":
            volt = rec.voltage[k] + rng.normal(0.0, 0.01, n)
            curr = rec.current[k] + rng.normal(0.0, 0.05, n)
            load = 250 + rng.integers(0, 100, n)
            mv = np.rint(volt * 1000).astype(int)
            ca = np.rint(np.maximum(curr, 0.0) * 100).astype(int)
            pct = np.rint(100 * np.clip(rec.soc[k], 0.0, 1.0)).astype(int)
            msgs = [m.MAVLink_sys_status_message(sensors, sensors, sensors, int(load[i]), int(mv[i]),
                                                 int(ca[i]), int(pct[i]), 0, 0, 0, 0, 0, 0)
                    for i in range(n)]
        elif name == "ATTITUDE":
            e = _interp(t_phys, euler, ts) + rng.normal(0.0, 1.0, (n, 3)) * [noise.att_rad, noise.att_rad,
                                                                              noise.yaw_rad]
            e[:, 2] = frames.wrap_pi(e[:, 2])
            r = _interp(t_phys, rates_frd, ts) + rng.normal(0.0, noise.rate_rad_s, (n, 3))
            msgs = [m.MAVLink_attitude_message(int(ms[i]), *map(float, e[i]), *map(float, r[i]))
                    for i in range(n)]
        elif name == "LOCAL_POSITION_NED":
            p = _interp(t_phys, pos_ned, ts) + rng.normal(0.0, 1.0, (n, 3)) * [noise.pos_xy_m, noise.pos_xy_m,
                                                                                noise.pos_z_m]
            v = _interp(t_phys, vel_ned, ts) + rng.normal(0.0, noise.vel_mps, (n, 3))
            msgs = [m.MAVLink_local_position_ned_message(int(ms[i]), *map(float, p[i]), *map(float, v[i]))
                    for i in range(n)]
        else:  # SERVO_OUTPUT_RAW: the output command, held between control steps
            us = (np.rint((timing.boot_offset_s + ts) * 1e6).astype(np.int64)) % (2**32)
            msgs = [m.MAVLink_servo_output_raw_message(int(us[i]), 0, *map(int, pwm[k[i]]), *unused)
                    for i in range(n)]
        lat = np.minimum(timing.latency_s + rng.exponential(timing.latency_tail_s, n), timing.latency_max_s)
        events.extend(zip((ts + lat).tolist(), [_ORDER[name]] * n, msgs, strict=True))

    events.extend(_param_events(frame, m, seed, timing))
    events.extend(_control_events(rec, rates, m, seed, timing, euler_of=frames.rotorpy_quat_to_ned_euler))
    events.sort(key=lambda e: (e[0], e[1]))
    counts = dict.fromkeys(rates, 0)
    out = bytearray()
    t0_us = int(round(timing.epoch0 * 1e6))
    for t_rx, _, msg in events:
        out += struct.pack(">Q", t0_us + int(round(t_rx * 1e6)))
        out += msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256  # MAVLink.send() would do this; we pack without sending
        counts[msg.get_type()] = counts.get(msg.get_type(), 0) + 1
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part")
    tmp.write_bytes(bytes(out))
    tmp.replace(path)
    return {"counts": counts, "first_tlog": (t0_us + round(events[0][0] * 1e6)) / 1e6,
            "last_tlog": (t0_us + round(events[-1][0] * 1e6)) / 1e6, "bytes": len(out),
            "noise": asdict(noise), "timing": asdict(timing), "stream_hz": rates}
