"""Build real telemetry logs from hand-built MAVLink messages (for tests of every module).

Messages are encoded with pymavlink's own MAVLink encoder (real CRCs, real sequence numbers) and written
as a real .tlog: an 8-byte big-endian microsecond timestamp before each frame.

    import mavgen                       # in any test module: tests/conftest.py puts tests/ on sys.path
    recs = [(t, mavgen.attitude(int(t * 1000), roll=0.1)) for t in ...]
    mavgen.write_tlog(path, recs)
    mavgen.sample_flight(path, duration_s=20)   # a little flight: vehicle + GCS heartbeats, 3 streams

Every helper takes ``sysid`` / ``compid`` (default 1/1, an autopilot); the source ids travel with the
message object until ``write_tlog`` / ``frame_bytes`` packs it. ``mavlink1=True`` packs a MAVLink 1 frame.
"""

from __future__ import annotations

import math
import socket
import struct
from collections.abc import Iterable
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

mav = mavlink2  # enums, e.g. mavgen.mav.MAV_TYPE_QUADROTOR

_ENCODERS: dict[tuple[int, int], mavlink2.MAVLink] = {}


class _Sink:
    def write(self, _b):  # the encoder wants a file; we only use pack()
        pass


def encoder(sysid: int = 1, compid: int = 1) -> mavlink2.MAVLink:
    """One MAVLink encoder per source, so each source has its own sequence numbers."""
    key = (sysid, compid)
    if key not in _ENCODERS:
        _ENCODERS[key] = mavlink2.MAVLink(_Sink(), srcSystem=sysid, srcComponent=compid)
    return _ENCODERS[key]


def _src(msg, sysid: int, compid: int, mavlink1: bool):
    msg._mavgen_src = (sysid, compid, mavlink1)
    return msg


def frame_bytes(msg, sysid: int | None = None, compid: int | None = None,
                mavlink1: bool | None = None) -> bytes:
    """The encoded MAVLink frame of ``msg`` (source ids from the helper that built it unless given)."""
    s, c, v1 = getattr(msg, "_mavgen_src", (1, 1, False))
    s = s if sysid is None else sysid
    c = c if compid is None else compid
    v1 = v1 if mavlink1 is None else mavlink1
    return bytes(msg.pack(encoder(s, c), force_mavlink1=v1))


def tlog_bytes(records: Iterable[tuple[float, object]]) -> bytes:
    out = bytearray()
    for t, msg in records:
        out += struct.pack(">Q", int(round(t * 1e6)))
        out += frame_bytes(msg)
    return bytes(out)


def write_tlog(path: str | Path, records: Iterable[tuple[float, object]]) -> Path:
    """Write ``[(t_seconds, msg), ...]`` as a .tlog (8-byte big-endian usec timestamp + frame each)."""
    path = Path(path)
    path.write_bytes(tlog_bytes(records))
    return path


# ---- message helpers -------------------------------------------------------------------------------


def heartbeat(type: int = mavlink2.MAV_TYPE_QUADROTOR, autopilot: int = mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA,
              armed: bool = False, custom_mode: int = 0, sysid: int = 1, compid: int = 1,
              mavlink1: bool = False):
    base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink2.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    status = mavlink2.MAV_STATE_ACTIVE if armed else mavlink2.MAV_STATE_STANDBY
    msg = mavlink2.MAVLink_heartbeat_message(type, autopilot, base, custom_mode, status, 3)
    return _src(msg, sysid, compid, mavlink1)


def gcs_heartbeat(sysid: int = 255, compid: int = 190):
    return heartbeat(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, sysid=sysid, compid=compid)


def attitude(time_boot_ms: int, roll: float = 0.0, pitch: float = 0.0, yaw: float = 0.0,
             rollspeed: float = 0.0, pitchspeed: float = 0.0, yawspeed: float = 0.0,
             sysid: int = 1, compid: int = 1, mavlink1: bool = False):
    msg = mavlink2.MAVLink_attitude_message(int(time_boot_ms), roll, pitch, yaw,
                                            rollspeed, pitchspeed, yawspeed)
    return _src(msg, sysid, compid, mavlink1)


def local_position_ned(time_boot_ms: int, x: float = 0.0, y: float = 0.0, z: float = 0.0,
                       vx: float = 0.0, vy: float = 0.0, vz: float = 0.0,
                       sysid: int = 1, compid: int = 1, mavlink1: bool = False):
    msg = mavlink2.MAVLink_local_position_ned_message(int(time_boot_ms), x, y, z, vx, vy, vz)
    return _src(msg, sysid, compid, mavlink1)


def servo_output_raw(time_usec: int, pwm: Iterable[int] = (1000, 1000, 1000, 1000), port: int = 0,
                     sysid: int = 1, compid: int = 1, mavlink1: bool = False):
    ch = [int(p) for p in pwm] + [0] * 16
    msg = mavlink2.MAVLink_servo_output_raw_message(int(time_usec) & 0xFFFFFFFF, port, *ch[:16])
    return _src(msg, sysid, compid, mavlink1)


def global_position_int(time_boot_ms: int, lat_deg: float, lon_deg: float, alt_m: float,
                        relative_alt_m: float = 0.0, hdg_cdeg: int = 65535,
                        sysid: int = 1, compid: int = 1, mavlink1: bool = False):
    msg = mavlink2.MAVLink_global_position_int_message(
        int(time_boot_ms), int(round(lat_deg * 1e7)), int(round(lon_deg * 1e7)), int(round(alt_m * 1000)),
        int(round(relative_alt_m * 1000)), 0, 0, 0, hdg_cdeg)
    return _src(msg, sysid, compid, mavlink1)


def statustext(text: str, severity: int = mavlink2.MAV_SEVERITY_INFO, sysid: int = 1, compid: int = 1):
    return _src(mavlink2.MAVLink_statustext_message(severity, text.encode()[:50]), sysid, compid, False)


def attitude_target(time_boot_ms: int, q=(1.0, 0.0, 0.0, 0.0), rates=(0.0, 0.0, 0.0), type_mask: int = 0,
                    thrust: float = 0.5, sysid: int = 1, compid: int = 1):
    msg = mavlink2.MAVLink_attitude_target_message(int(time_boot_ms), type_mask, list(q), *rates, thrust)
    return _src(msg, sysid, compid, False)


def nav_controller_output(nav_roll_deg: float = 0.0, nav_pitch_deg: float = 0.0, nav_bearing_deg: int = 0,
                          sysid: int = 1, compid: int = 1):
    msg = mavlink2.MAVLink_nav_controller_output_message(nav_roll_deg, nav_pitch_deg, int(nav_bearing_deg), 0,
                                                         0, 0.0, 0.0, 0.0)
    return _src(msg, sysid, compid, False)


# ---- whole flights ---------------------------------------------------------------------------------


def flight_records(duration_s: float = 20.0, rate_hz: float = 50.0, t0: float = 1_700_000_000.0,
                   boot_s: float = 100.0, seed: int = 0, local: bool = True, global_pos: bool = True,
                   sysid: int = 1, armed: bool = True, vehicle_type: int = mavlink2.MAV_TYPE_QUADROTOR,
                   gcs: bool = True) -> list[tuple[float, object]]:
    """A smooth synthetic flight: ATTITUDE, LOCAL_POSITION_NED, SERVO_OUTPUT_RAW (and GLOBAL_POSITION_INT)
    at ``rate_hz``, 1 Hz vehicle + GCS heartbeats. Tlog time = t0 + 2 ms link latency + boot-relative time."""
    rng = np.random.default_rng(seed)
    n = int(round(duration_s * rate_hz))
    recs: list[tuple[float, object]] = []
    ph = rng.uniform(0, 2 * math.pi, 8)
    for k in range(n):
        tb = boot_s + k / rate_hz
        tl = t0 + (k / rate_hz) + 0.002
        ms = int(round(tb * 1000))
        s = k / rate_hz
        if k % int(max(1, round(rate_hz))) == 0:
            recs.append((tl, heartbeat(vehicle_type, armed=armed, sysid=sysid)))
            if gcs:
                recs.append((tl + 0.0001, gcs_heartbeat()))
        roll = 0.1 * math.sin(0.7 * s + ph[0])
        pitch = 0.1 * math.sin(0.5 * s + ph[1])
        yaw = 0.3 * s  # keeps turning: crosses +-pi, exercising the unwrap
        yaw_wrapped = (yaw + math.pi) % (2 * math.pi) - math.pi
        recs.append((tl, attitude(ms, roll, pitch, yaw_wrapped, sysid=sysid)))
        x, y, z = 5 * math.sin(0.2 * s + ph[2]), 5 * math.cos(0.15 * s + ph[3]), -10 - math.sin(0.3 * s)
        if local:
            recs.append((tl + 0.0002, local_position_ned(ms, x, y, z, sysid=sysid)))
        if global_pos and k % max(1, int(rate_hz // 10)) == 0:
            lat = 47.0 + x / 111_195.0
            lon = 8.0 + y / (111_195.0 * math.cos(math.radians(47.0)))
            recs.append((tl + 0.0003, global_position_int(ms, lat, lon, 500.0 - z, -z, sysid=sysid)))
        pwm = [int(1500 + 100 * math.sin(1.3 * s + ph[4 + i])) for i in range(4)]
        recs.append((tl + 0.0004, servo_output_raw(int(round(tb * 1e6)), pwm, sysid=sysid)))
    return recs


def sample_flight(path: str | Path, duration_s: float = 20.0, rate_hz: float = 50.0, **kw) -> Path:
    """Write ``flight_records(...)`` to ``path``."""
    return write_tlog(path, flight_records(duration_s, rate_hz, **kw))


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that nothing is bound to right now (for live-link tests)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def read_tlog(path) -> list:
    """Every message of a tlog through pymavlink's own reader (independent of mdk_mav's parser);
    each carries its tlog timestamp in ``._timestamp``."""
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(path), robust_parsing=True)
    msgs = []
    while (m := conn.recv_msg()) is not None:
        msgs.append(m)
    conn.close()
    return msgs
