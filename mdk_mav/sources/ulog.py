"""PX4 ULog (.ulg) -> :class:`~mdk_mav.sources.onboard.OnboardLog`, read with pyulog (as PX4's Flight Review).

Field mapping (docs/FORMATS.md has the details and the instance rules):

* time: each topic's ``timestamp`` (microseconds since boot);
* attitude: ``vehicle_attitude.q[0..3]`` (w x y z, body to NED) -> roll pitch yaw, instance 0;
* position: ``vehicle_local_position.x/y/z`` (NED m) instance 0, as published (PX4 holds x, y
  while ``xy_valid`` is false); without it ``vehicle_global_position.lat/lon/alt`` (flat-earth NED in
  the assembler);
* motors: ``actuator_motors.control[c-1]`` (normalised [0, 1], NaN = motor stopped -> 0) when logged, else
  ``actuator_outputs.output[c-1]`` (PWM) for c in ``state.motor_channels`` (``auto``: 1..N, N from the
  frame below); of several actuator_outputs
  instances the lowest ``multi_id`` whose motor channels move is used (on a multicopter the mixer drives
  instance 0; instance 1 is the auxiliary / IO output);
* arming: ``vehicle_status.arming_state`` (2 = armed); ``vehicle_land_detected.landed`` for inspect;
* frame: ``CA_ROTOR_COUNT`` (control allocation, PX4 1.13+), else ``MAV_TYPE``, else the number of motors
  actuator_motors carries.
"""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

import numpy as np

from mdk_mav import log
from mdk_mav.errors import InputError
from mdk_mav.sources.onboard import MAV_TYPE_MOTORS, OnboardLog, motor_channels, quat_to_euler

logger = log.get(__name__)

TOPICS = ["vehicle_attitude", "vehicle_local_position", "vehicle_global_position", "actuator_motors",
          "actuator_outputs", "vehicle_status", "vehicle_land_detected"]


def _all_topics() -> list[str]:
    """The state's topics, the extra signals' (sources/ulog_extras.py), the health records'."""
    from mdk_mav.sources.ulog_extras import TOPICS as EXTRA_TOPICS
    from mdk_mav.sources.ulog_health import TOPICS as HEALTH_TOPICS

    return TOPICS + EXTRA_TOPICS + HEALTH_TOPICS
ARMING_STATE_ARMED = 2


def _topics(u) -> dict[str, list]:
    out: dict[str, list] = {}
    for d in u.data_list:
        out.setdefault(d.name, []).append(d)
    for v in out.values():
        v.sort(key=lambda d: d.multi_id)
    return out


def _cols(d, names: list[str]) -> np.ndarray | None:
    if any(n not in d.data for n in names):
        return None
    return np.column_stack([np.asarray(d.data[n], dtype=float) for n in names])


def _transitions(t: np.ndarray, state: np.ndarray) -> list[tuple[float, bool]]:
    out: list[tuple[float, bool]] = []
    prev = None
    for ti, s in zip(t.tolist(), state.tolist(), strict=True):
        if s != prev:
            out.append((ti, bool(s)))
            prev = s
    return out


def read_ulog(path: str | Path, cfg) -> OnboardLog:
    """The state streams of a ULog (InputError, one line, when pyulog cannot read it)."""
    from pyulog import ULog

    path = Path(path)
    captured = io.StringIO()  # pyulog prints its corruption notes; they become one warning
    try:
        with contextlib.redirect_stdout(captured), contextlib.redirect_stderr(captured):
            u = ULog(str(path), _all_topics())
    except MemoryError:
        raise InputError(f"{path}: cannot read as a ULog (a damaged length field)") from None
    except Exception as e:  # pyulog raises ULogException, struct.error, IndexError, ... on damage
        raise InputError(f"{path}: cannot read as a ULog ({type(e).__name__}: {e})") from None
    try:
        return _build(path, u, cfg, captured.getvalue())
    except InputError:
        raise
    except Exception as e:  # a damaged file that parsed into inconsistent topics
        raise InputError(f"{path}: cannot read as a ULog ({type(e).__name__}: {e})") from None


def _build(path: Path, u, cfg, printed: str) -> OnboardLog:
    lg = OnboardLog(path, "ulog", {}, {}, by_time=True)
    lg.bytes_total = path.stat().st_size
    topics = _topics(u)
    for name, ds in topics.items():
        for d in ds:
            key = name if len(ds) == 1 and d.multi_id == 0 else f"{name}[{d.multi_id}]"
            lg.counts[key] = len(d.data["timestamp"])
    lg.counts = dict(sorted(lg.counts.items()))
    lg.params = {k: float(v) for k, v in u.initial_parameters.items() if isinstance(v, (int, float))}
    info = u.msg_info_dict
    if getattr(u, "file_corruption", False) or "corrupt" in printed:
        lg.warnings.append(f"{path.name}: pyulog found corruption in the file; damaged records were skipped")
    drop = getattr(u, "dropouts", []) or []
    if drop:
        lg.warnings.append(f"{path.name}: {len(drop)} logging dropout(s), "
                           f"{sum(d.duration for d in drop) / 1000.0:.2f} s lost in total")

    att = topics.get("vehicle_attitude")
    if att:
        d = att[0]
        q = _cols(d, [f"q[{i}]" for i in range(4)])
        if q is not None:
            lg.streams["attitude"] = (np.asarray(d.data["timestamp"], dtype=float) * 1e-6, quat_to_euler(q))
            lg.sources["attitude"] = "vehicle_attitude.q (quaternion -> roll/pitch/yaw)"
            if len(att) > 1:
                lg.notes.append(f"vehicle_attitude has {len(att)} instances; instance {d.multi_id} used")
    lp = topics.get("vehicle_local_position")
    if lp:
        d = lp[0]
        xyz = _cols(d, ["x", "y", "z"])
        if xyz is not None:
            lg.streams["local"] = (np.asarray(d.data["timestamp"], dtype=float) * 1e-6, xyz)
            lg.sources["local"] = "vehicle_local_position.x/y/z"
            valid = d.data.get("xy_valid")
            if valid is not None and len(valid) and not np.any(np.asarray(valid)):
                lg.warnings.append(f"{path.name}: vehicle_local_position.xy_valid is never true (no GPS or "
                                   "flow): x, y are what PX4 published, not a horizontal position")
    gp = topics.get("vehicle_global_position")
    if gp:
        d = gp[0]
        v = _cols(d, ["lat", "lon", "alt"])
        if v is not None:
            lg.streams["global"] = (np.asarray(d.data["timestamp"], dtype=float) * 1e-6,
                                    np.column_stack([v, v[:, 2]]))
            lg.sources["global"] = "vehicle_global_position.lat/lon/alt (flat-earth NED)"
    from mdk_mav.sources.ulog_extras import read_extras

    read_extras(lg, topics)
    from mdk_mav.sources.ulog_health import read_health

    read_health(lg, u, topics)
    lg.frame = _frame(lg.params, lg.params.get("MAV_TYPE"), topics)  # before the motors: auto reads N
    _motors(lg, topics, cfg)

    st = topics.get("vehicle_status")
    if st and "arming_state" in st[0].data:
        d = st[0]
        lg.armed = _transitions(np.asarray(d.data["timestamp"], dtype=float) * 1e-6,
                                np.asarray(d.data["arming_state"]) == ARMING_STATE_ARMED)
        if "system_id" in d.data and len(d.data["system_id"]):
            lg.vehicle["sysid"] = int(d.data["system_id"][0])
    ld = topics.get("vehicle_land_detected")
    if ld and "landed" in ld[0].data:
        d = ld[0]
        lg.vehicle["landed_transitions"] = _transitions(np.asarray(d.data["timestamp"], dtype=float) * 1e-6,
                                                        np.asarray(d.data["landed"]).astype(bool))
    mav_type = lg.params.get("MAV_TYPE")
    lg.vehicle.setdefault("sysid", int(lg.params.get("MAV_SYS_ID", 1) or 1))
    lg.vehicle.update({"compid": 1, "type": _mav_type_name(mav_type), "autopilot": "PX4",
                       "firmware": " ".join(str(x) for x in (info.get("sys_name"), info.get("ver_hw"),
                                                             _release(info.get("ver_sw_release"))) if x)})
    # what identifies the unit (state/identity.py): the board, its unique id, the firmware build
    lg.vehicle.update({"board": info.get("ver_hw"), "uuid": info.get("sys_uuid"), "git": info.get("ver_sw"),
                       "release": _release(info.get("ver_sw_release"))})
    times = [s[0] for s in lg.streams.values() if len(s[0])]
    if times:
        lg.t_first = float(min(t.min() for t in times))
        lg.t_last = float(max(t.max() for t in times))
    return lg


def _motors(lg: OnboardLog, topics: dict, cfg) -> None:
    chans = motor_channels(lg, cfg)
    am = topics.get("actuator_motors")
    if am:
        d = am[0]
        c = _cols(d, [f"control[{ch - 1}]" for ch in chans])
        if c is not None:
            c = np.where(np.isnan(c), 0.0, c)  # NaN: the motor is stopped (disarmed)
            lg.streams["motors_scaled"] = (np.asarray(d.data["timestamp"], dtype=float) * 1e-6, c)
            lg.sources["motors_scaled"] = ("actuator_motors." + "/".join(f"control[{ch - 1}]" for ch in chans)
                                           + " (normalised)")
            return
    ao = topics.get("actuator_outputs")
    if not ao:
        return
    best = None
    for d in ao:
        v = _cols(d, [f"output[{ch - 1}]" for ch in chans])
        if v is None or not len(v):
            continue
        if best is None:
            best = (d, v)
        if np.any(np.nanmax(v, axis=0) > np.nanmin(v, axis=0)):
            best = (d, v)
            break
    if best is None:
        return
    d, v = best
    lg.streams["motors"] = (np.asarray(d.data["timestamp"], dtype=float) * 1e-6, v)
    lg.sources["motors"] = (f"actuator_outputs[{d.multi_id}]." + "/".join(f"output[{ch - 1}]" for ch in chans)
                            + " (PWM)")
    if len(ao) > 1:
        lg.notes.append(f"actuator_outputs has instances {[x.multi_id for x in ao]}; instance {d.multi_id} "
                        "used (the lowest whose motor channels move)")


def _release(v) -> str | None:
    if not v:
        return None
    v = int(v)
    return f"v{(v >> 24) & 0xFF}.{(v >> 16) & 0xFF}.{(v >> 8) & 0xFF}"


def _mav_type_name(v) -> str:
    if v is None:
        return "unknown"
    from pymavlink import mavutil

    e = mavutil.mavlink.enums.get("MAV_TYPE", {}).get(int(v))
    return e.name.removeprefix("MAV_TYPE_") if e is not None else str(int(v))


def _frame(params: dict, mav_type, topics: dict) -> dict:
    rc = params.get("CA_ROTOR_COUNT")
    if rc:
        return {"motors": int(rc), "source": f"CA_ROTOR_COUNT={int(rc)}"}
    if mav_type is not None:
        n = MAV_TYPE_MOTORS.get(int(mav_type))
        why = "" if n else " (not a plain multirotor)"
        return {"motors": n, "source": f"MAV_TYPE={int(mav_type)}{why}"}
    am = topics.get("actuator_motors")
    if am:
        data = am[0].data
        n = sum(1 for i in range(12)
                if f"control[{i}]" in data and not np.all(np.isnan(data[f"control[{i}]"])))
        return {"motors": n or None, "source": "actuator_motors (non-NaN controls)"}
    return {"motors": None, "source": None}
