"""The health records of a PX4 ULog into ``OnboardLog.health`` (events: :mod:`mdk_mav.state.health_log`).

| key | topic (instance 0) | columns |
|---|---|---|
| ``msg`` | the logged messages (PX4's own text log, with its level) | text, severity (0..7) |
| ``px4_ekf`` | ``estimator_status`` | vel_test_ratio, pos_test_ratio, hgt_test_ratio, mag_test_ratio |
| ``px4_battery`` | battery_status | warning (0 none, 1 low, 2 critical, 3 emergency, 4 failed), remaining |
| ``gps`` | ``vehicle_gps_position`` | fix_type, hdop, satellites_used |
| ``px4_status`` | ``vehicle_status`` | nav_state, failsafe, rc_signal_lost, data link lost |
| ``px4_clip`` | ``vehicle_imu_status`` | accel_clipping[0..2] (counts) |
"""

from __future__ import annotations

import numpy as np

TOPICS = ["estimator_status", "battery_status", "vehicle_gps_position", "vehicle_imu_status"]


def _cols(d, names: list[str]) -> np.ndarray | None:
    have = [n for n in names if n in d.data]
    if len(have) != len(names):
        return None
    return np.column_stack([np.asarray(d.data[n], dtype=float) for n in names])


def _t(d) -> np.ndarray:
    return np.asarray(d.data["timestamp"], dtype=float) * 1e-6


def read_health(lg, u, topics: dict) -> None:
    h = lg.health
    msgs = getattr(u, "logged_messages", []) or []
    if msgs:  # log_level is the ASCII digit of the syslog level ('0' emergency .. '7' debug)
        h["msg"] = {"t": np.asarray([m.timestamp for m in msgs], dtype=float) * 1e-6,
                    "text": [m.message for m in msgs],
                    "severity": [min(7, max(0, int(m.log_level) - 48)) for m in msgs],
                    "source": "logged message"}

    def put(key: str, topic: str, names: list[str]) -> None:
        ds = topics.get(topic)
        if ds:
            v = _cols(ds[0], names)
            if v is not None and len(v):
                h[key] = {"t": _t(ds[0]), "v": v, "source": topic}

    put("px4_ekf", "estimator_status", ["vel_test_ratio", "pos_test_ratio", "hgt_test_ratio",
                                        "mag_test_ratio"])
    put("px4_battery", "battery_status", ["warning", "remaining"])
    gps = topics.get("vehicle_gps_position")
    if gps:
        sats = "satellites_used" if "satellites_used" in gps[0].data else "satellites_visible"
        put("gps", "vehicle_gps_position", ["fix_type", "hdop", sats])
    put("px4_clip", "vehicle_imu_status", [f"accel_clipping[{i}]" for i in range(3)])
    st = topics.get("vehicle_status")
    if st:
        d = st[0].data
        link = next((k for k in ("gcs_connection_lost", "data_link_lost") if k in d), None)
        names = ["nav_state", "failsafe", *(k for k in ("rc_signal_lost",) if k in d)]
        names += [link] if link else []
        v = _cols(st[0], names)
        if v is not None:
            h["px4_status"] = {"t": _t(st[0]), "v": v, "cols": names, "source": "vehicle_status"}
