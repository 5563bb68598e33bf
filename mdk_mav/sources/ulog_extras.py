"""The extra signals of a PX4 ULog (:data:`mdk_mav.sources.onboard.EXTRA_STREAMS`), instance 0 of each topic.

* ``att_target``: ``vehicle_attitude_setpoint.q_d[0..3]`` (quaternion -> roll/pitch/yaw), or on firmware
  without q_d (or with it all zero) ``roll_body/pitch_body/yaw_body`` (radians);
* ``rates_target``: ``vehicle_rates_setpoint.roll/pitch/yaw`` (rad/s, body);
* ``rates``: ``vehicle_angular_velocity.xyz[0..2]`` (PX4 1.11+), else ``vehicle_attitude.rollspeed/
  pitchspeed/yawspeed`` (older firmware, where vehicle_attitude carried the rates);
* ``velocity``: ``vehicle_local_position.vx/vy/vz`` (m/s, NED).
"""

from __future__ import annotations

import numpy as np

from mdk_mav.sources.onboard import quat_to_euler

TOPICS = ["vehicle_attitude_setpoint", "vehicle_rates_setpoint", "vehicle_angular_velocity"]


def _cols(d, names: list[str]) -> np.ndarray | None:
    if any(n not in d.data for n in names):
        return None
    return np.column_stack([np.asarray(d.data[n], dtype=float) for n in names])


def _t(d) -> np.ndarray:
    return np.asarray(d.data["timestamp"], dtype=float) * 1e-6


def read_extras(lg, topics: dict) -> None:
    def put(stream: str, d, v: np.ndarray | None, source: str) -> bool:
        if v is None or not len(v):
            return False
        lg.streams[stream] = (_t(d), v)
        lg.sources[stream] = source
        return True

    sp = topics.get("vehicle_attitude_setpoint")
    if sp:
        d = sp[0]
        q = _cols(d, [f"q_d[{i}]" for i in range(4)])
        if q is not None and np.any(q != 0.0):
            put("att_target", d, quat_to_euler(q),
                "vehicle_attitude_setpoint.q_d (quaternion -> roll/pitch/yaw)")
        else:
            put("att_target", d, _cols(d, ["roll_body", "pitch_body", "yaw_body"]),
                "vehicle_attitude_setpoint.roll_body/pitch_body/yaw_body")
    rs = topics.get("vehicle_rates_setpoint")
    if rs:
        put("rates_target", rs[0], _cols(rs[0], ["roll", "pitch", "yaw"]),
            "vehicle_rates_setpoint.roll/pitch/yaw")
    av = topics.get("vehicle_angular_velocity")
    att = topics.get("vehicle_attitude")
    if not (av and put("rates", av[0], _cols(av[0], [f"xyz[{i}]" for i in range(3)]),
                       "vehicle_angular_velocity.xyz")) and att:
        put("rates", att[0], _cols(att[0], ["rollspeed", "pitchspeed", "yawspeed"]),
            "vehicle_attitude.rollspeed/pitchspeed/yawspeed")
    lp = topics.get("vehicle_local_position")
    if lp:
        put("velocity", lp[0], _cols(lp[0], ["vx", "vy", "vz"]), "vehicle_local_position.vx/vy/vz")
