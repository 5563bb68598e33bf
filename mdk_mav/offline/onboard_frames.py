"""An onboard log (DataFlash, ULog) as MAVLink frames: what annotated.tlog carries beside the twin's frames
and what ``replay --realtime`` streams, so a GCS sees the recorded vehicle next to its twin as for a
tlog."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mdk_mav.settings.state import StateConfig
from mdk_mav.state.onboard import motor_info, plan_onboard, read


def mavlink_records(path: str | Path, kind: str, cfg: StateConfig) -> list:
    """An onboard log's state streams as MAVLink records (``sinks.annotate.Record``, time order): ATTITUDE,
    LOCAL_POSITION_NED or GLOBAL_POSITION_INT, SERVO_OUTPUT_RAW and a 1 Hz HEARTBEAT (armed flag from the
    log's arming events), stamped with the autopilot clock (tlog time = seconds since boot).

    ``replay`` writes them with the twin's frames as annotated.tlog and ``replay --realtime`` streams them,
    so a GCS sees the recorded vehicle next to its twin exactly as for a tlog input."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    from mdk_mav.sinks.annotate import Record

    lg = read(path, kind, cfg)
    plan = plan_onboard(lg, cfg)
    sysid = plan["sysid"]
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
    recs: list = []

    def add(t: float, msg) -> None:
        buf = msg.pack(mav)
        recs.append(Record(int(round(t * 1e6)), bytes(buf), "orig", sysid, 1, msg.get_msgId()))

    def ms(t: float) -> int:
        return int(round(t * 1000.0)) & 0xFFFFFFFF

    if lg.has("attitude"):
        t, v = lg.streams["attitude"]
        for ti, (r, p, y) in zip(t.tolist(), v.tolist(), strict=True):
            add(ti, mavlink2.MAVLink_attitude_message(ms(ti), r, p, y, 0.0, 0.0, 0.0))
    pos = plan["position_source"]
    if pos == "local" and lg.has("local"):
        t, v = lg.streams["local"]
        for ti, (x, y, z) in zip(t.tolist(), v.tolist(), strict=True):
            add(ti, mavlink2.MAVLink_local_position_ned_message(ms(ti), x, y, z, 0.0, 0.0, 0.0))
    elif pos == "global" and lg.has("global"):
        t, v = lg.streams["global"]
        for ti, (la, lo, alt, rel) in zip(t.tolist(), v.tolist(), strict=True):
            add(ti, mavlink2.MAVLink_global_position_int_message(
                ms(ti), int(la * 1e7), int(lo * 1e7), int(alt * 1e3), int(rel * 1e3), 0, 0, 0, 65535))
    mot = lg.motor_stream
    if mot:
        t, v = lg.streams[mot]
        if mot == "motors_scaled":
            v = cfg.pwm_min + np.clip(v, 0.0, 1.0) * (cfg.pwm_max - cfg.pwm_min)
        chans = list(motor_info(lg, cfg)["channels"])
        for ti, row in zip(t.tolist(), v.tolist(), strict=True):
            servo = [0] * 16
            for ch, pwm in zip(chans, row, strict=True):
                servo[ch - 1] = int(min(max(pwm, 0), 65535)) if pwm == pwm else 0
            add(ti, mavlink2.MAVLink_servo_output_raw_message(int(round(ti * 1e6)) & 0xFFFFFFFF, 0, *servo))
    if lg.t_first is not None:
        mtype = MAV_TYPE_MOTORS_REV.get(lg.frame.get("motors"), 2)
        autopilot = 12 if kind == "ulog" else 3  # MAV_AUTOPILOT_PX4 / ARDUPILOTMEGA
        events = sorted(lg.armed)
        k, armed = 0, False
        t = lg.t_first
        while t <= lg.t_last:
            while k < len(events) and events[k][0] <= t:
                armed = events[k][1]
                k += 1
            add(t, mavlink2.MAVLink_heartbeat_message(mtype, autopilot, 128 if armed else 0, 0, 4, 3))
            t += 1.0
    recs.sort(key=lambda r: r.t_us)
    return recs


MAV_TYPE_MOTORS_REV = {4: 2, 6: 13, 8: 14, 3: 15}  # motors -> MAV_TYPE (quad, hexa, octo, tri)
