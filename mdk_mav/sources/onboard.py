"""What the onboard-log readers (:mod:`.dataflash`, :mod:`.ulog`) hand to the state assembly.

An :class:`OnboardLog` holds the state streams already in the assembler's units, on the autopilot clock
(seconds since boot), plus what ``inspect`` reports about the file. Streams:

* ``attitude``: (n, 3) roll, pitch, yaw in radians, yaw in (-pi, pi] as MAVLink's ATTITUDE has it;
* ``local``: (n, 3) local NED position in metres (the EKF's);
* ``global``: (n, 4) lat, lon (degrees), alt AMSL, alt above home (metres);
* ``motors``: (n, k) PWM microseconds, one column per configured motor; or ``motors_scaled``: (n, k) in
  [0, 1] (PX4 actuator_motors);
* the extra signals where the log has them: ``att_target`` (n, 3) roll, pitch, yaw setpoint in radians (yaw
  in (-pi, pi]); ``rates`` and ``rates_target`` (n, 3) body rates and their setpoint in rad/s (FRD);
  ``velocity`` (n, 3) NED velocity in m/s.

``order`` is the sequence in which the assembler meets the records: the file order for DataFlash (so a
record that goes back in time is seen as such) and the time order for ULog (whose topics are stored in
interleaved blocks).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

STREAMS = ("attitude", "local", "global", "motors", "motors_scaled")
# The extra signals (mdk_mav.layout.EXTRA_GROUPS), (n, 3) each: attitude setpoint (rad), body rates, rate
# setpoint (rad/s, FRD), NED velocity (m/s).
EXTRA_STREAMS = ("att_target", "rates", "rates_target", "velocity")

# ArduCopter FRAME_CLASS -> motors (AP_Motors: quad, hexa, octa, octaquad, Y6, heli, tri, single, coax,
# bicopter, heli dual, dodeca-hexa, heli quad, deca).
AP_FRAME_CLASS_MOTORS = {1: 4, 2: 6, 3: 8, 4: 8, 5: 6, 6: 1, 7: 3, 8: 1, 9: 2, 10: 2, 11: 2, 12: 12, 13: 4,
                         14: 10}
# The "Frame: NAME" MSG that ArduCopter writes at start (3.3 builds have the frame compiled in).
AP_FRAME_NAMES = {"QUAD": 4, "HEXA": 6, "OCTA": 8, "OCTA_QUAD": 8, "OCTAQUAD": 8, "Y6": 6, "TRI": 3,
                  "DODECA_HEXA": 12, "DECA": 10, "HELI": 1, "SINGLE": 1, "COAX": 2, "BICOPTER": 2}
# MAV_TYPE -> rotors (quadrotor, hexarotor, octorotor, tricopter, dodecarotor, decarotor).
MAV_TYPE_MOTORS = {2: 4, 13: 6, 14: 8, 15: 3, 29: 12, 35: 10}


@dataclass
class OnboardLog:
    path: Path
    kind: str  # "dataflash" | "dataflash-text" | "ulog"
    streams: dict[str, tuple[np.ndarray, np.ndarray]]  # name -> (boot seconds (n,), values (n, k))
    sources: dict[str, str]  # stream -> where it came from, e.g. "ATT.Roll/Pitch/Yaw (degrees)"
    by_time: bool  # feed in time order (ULog) or in ``positions`` order (DataFlash file order)
    positions: dict[str, np.ndarray] = field(default_factory=dict)  # stream -> file offsets (DataFlash)
    counts: dict[str, int] = field(default_factory=dict)  # record type / topic -> records
    armed: list[tuple[float, bool]] = field(default_factory=list)  # (boot s, armed) transitions
    frame: dict = field(default_factory=lambda: {"motors": None, "source": None})
    motor_info: dict = field(default_factory=dict)  # the channels read and why (sources/frame.py resolve)
    vehicle: dict = field(default_factory=dict)  # sysid, type, autopilot, firmware, ...
    params: dict = field(default_factory=dict)
    bytes_total: int = 0
    bytes_bad: int = 0
    t_first: float | None = None  # boot seconds of the first / last timed record
    t_last: float | None = None
    warnings: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)  # how streams were chosen (instances, fallbacks)
    health: dict = field(default_factory=dict)  # health records (sources/dataflash_health.py, ulog_health.py)
    missing: list[str] = field(default_factory=list)  # state fields not measured (0 in X), e.g. ["x", "y"]

    def has(self, stream: str) -> bool:
        s = self.streams.get(stream)
        return s is not None and len(s[0]) > 0

    @property
    def motor_stream(self) -> str | None:
        for s in ("motors", "motors_scaled"):
            if self.has(s):
                return s
        return None

    def damage_warning(self) -> str | None:
        if self.bytes_bad <= 0:
            return None
        pct = 100.0 * self.bytes_bad / max(1, self.bytes_total)
        return f"{self.path.name}: {self.bytes_bad} of {self.bytes_total} bytes unreadable ({pct:.1f}%)"


def motor_channels(lg: OnboardLog, cfg) -> list[int]:
    """The servo channels to read as motors: ``cfg``'s list, or for ``auto`` 1..N from ``lg.frame``
    (sources/frame.py); how they were chosen goes to ``lg.motor_info``, its warning or refusal to
    ``lg.warnings`` (the refusal is raised by the assembly, so inspect can still show the log)."""
    from mdk_mav.sources.frame import resolve

    _, info = resolve(cfg, lg.frame.get("motors"), lg.frame.get("source"), lg.path.name)
    lg.motor_info = info
    for w in (info["warning"], info["refusal"]):
        if w:
            lg.warnings.append(w)
    return list(info["channels"])


def wrap_pi(a: np.ndarray) -> np.ndarray:
    """Angles into [-pi, pi) (DataFlash yaw is 0..360 degrees; MAVLink's is -pi..pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def quat_to_euler(q: np.ndarray) -> np.ndarray:
    """(n, 4) Hamilton quaternions w x y z (PX4 vehicle_attitude.q, body to NED) -> (n, 3) roll pitch yaw."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.column_stack([roll, pitch, yaw])


def armed_seconds(events: list[tuple[float, bool]], t_end: float | None) -> float:
    """Time armed from arming transitions ``(t, armed)`` in time order; still armed at the end counts
    up to ``t_end``."""
    total, since = 0.0, None
    for t, a in events:
        if a and since is None:
            since = t
        elif not a and since is not None:
            total += max(0.0, t - since)
            since = None
    if since is not None and t_end is not None:
        total += max(0.0, t_end - since)
    return total
