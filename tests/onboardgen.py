"""Small, exact DataFlash (.bin and text .log) and ULog (.ulg) files for tests, written byte by byte.

The same flight as ``mavgen.flight_records`` would give a tlog: a hover with a slow roll/pitch wobble and a
yaw turn, motors around 1500 us. Times and values are exact so tests can compare the assembled state.
"""

from __future__ import annotations

import math
import struct

import numpy as np

DF_HEAD = b"\xa3\x95"

# name -> (type id, struct of the body, DataFlash format string, columns)
DF_TYPES_MODERN = {
    "FMT": (0x80, "<BB4s16s64s", "BBnNZ", "Type,Length,Name,Format,Columns"),
    "PARM": (0x81, "<Q16sf", "QNf", "TimeUS,Name,Value"),
    "MSG": (0x82, "<Q64s", "QZ", "TimeUS,Message"),
    "ATT": (0x83, "<QhhhhHHHH", "QccccCCCC", "TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw,ErrRP,ErrYaw"),
    "XKF1": (0x84, "<QBffffffff", "QBffffffff", "TimeUS,C,Roll,Pitch,Yaw,VN,VE,PN,PE,PD"),
    "RCOU": (0x85, "<QHHHHHHHH", "QHHHHHHHH", "TimeUS,C1,C2,C3,C4,C5,C6,C7,C8"),
    "EV": (0x86, "<QB", "QB", "TimeUS,Id"),
}
# ArduCopter 3.3 layout: TimeMS, EKF1, RCOU Ch1.., EV without a time
DF_TYPES_33 = {
    "FMT": DF_TYPES_MODERN["FMT"],
    "PARM": (0x81, "<16sf", "Nf", "Name,Value"),
    "MSG": (0x82, "<64s", "Z", "Message"),
    "ATT": (0x83, "<IhhhhHHHH", "IccccCCCC", "TimeMS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw,ErrRP,ErrYaw"),
    "EKF1": (0x84, "<Iffffffff", "Iffffffff", "TimeMS,Roll,Pitch,Yaw,VN,VE,PN,PE,PD"),
    "RCOU": (0x85, "<Ihhhhhhhh", "Ihhhhhhhh", "TimeMS,Ch1,Ch2,Ch3,Ch4,Ch5,Ch6,Ch7,Ch8"),
    "EV": (0x86, "<B", "B", "Id"),
}


def truth(t: np.ndarray) -> dict[str, np.ndarray]:
    """The flight's true values at times ``t`` (s since boot): roll/pitch/yaw in degrees, NED m, PWM."""
    roll = 5.0 * np.sin(0.5 * t)
    pitch = 3.0 * np.cos(0.3 * t)
    yaw = (20.0 * t) % 360.0  # DataFlash yaw is 0..360
    pn, pe, pd = 0.5 * np.sin(0.2 * t), 0.3 * t * 0.1, -2.0 - 0.05 * t
    pwm = np.column_stack([1500 + 40 * np.sin(0.7 * t + k) for k in range(4)]).round()
    return {"roll": roll, "pitch": pitch, "yaw": yaw, "pn": pn, "pe": pe, "pd": pd, "pwm": pwm}


def _fmt_record(tid: int, name: str, body: str, fmtstr: str, cols: str) -> bytes:
    length = 3 + struct.calcsize(body)
    payload = struct.pack("<BB4s16s64s", tid, length, name.encode(), fmtstr.encode(), cols.encode())
    return DF_HEAD + bytes([0x80]) + payload


def dataflash_bytes(duration_s: float = 20.0, att_hz: float = 50.0, rcou_hz: float = 10.0,
                    legacy: bool = False,
                    with_att: bool = True, frame_class: int | None = 1) -> bytes:
    """A DataFlash binary log: FMT first, PARM, MSG, then ATT and the EKF at ``att_hz``, RCOU at ``rcou_hz``,
    an ARMED event at 1 s. ``legacy``: the ArduCopter 3.3 layout (TimeMS, EKF1, Ch1..)."""
    types = DF_TYPES_33 if legacy else DF_TYPES_MODERN
    ekf = "EKF1" if legacy else "XKF1"
    out = bytearray()
    for name, (tid, body, f, cols) in types.items():
        out += _fmt_record(tid, name, body, f, cols)

    def rec(name: str, *vals) -> None:
        tid, body, _, _ = types[name]
        out.extend(DF_HEAD + bytes([tid]) + struct.pack(body, *vals))

    tstamp = (lambda s: int(round(s * 1000))) if legacy else (lambda s: int(round(s * 1e6)))
    params = ({"FRAME_CLASS": frame_class, "FRAME_TYPE": 1, "SYSID_THISMAV": 1} if frame_class
              else {"FRAME": 1})
    for k, v in params.items():
        rec("PARM", *(() if legacy else (0,)), k.encode(), float(v))
    msg = b"ArduCopter V3.3-dev (test)" if legacy else b"ArduCopter V4.5.0 (test)"
    rec("MSG", *(() if legacy else (0,)), msg)
    if legacy:
        rec("MSG", b"Frame: QUAD")
    n_att = int(duration_s * att_hz)
    t_att = 0.5 + np.arange(n_att) / att_hz
    every = int(round(att_hz / rcou_hz))
    tr = truth(t_att)
    armed = False
    for i, t in enumerate(t_att.tolist()):
        if not armed and t >= 1.0:
            rec("EV", *(() if legacy else (tstamp(t),)), 10)
            armed = True
        if with_att:
            rec("ATT", tstamp(t), 0, int(round(tr["roll"][i] * 100)), 0, int(round(tr["pitch"][i] * 100)), 0,
                int(round(tr["yaw"][i] * 100)), 0, 0)
        pos = (tr["pn"][i], tr["pe"][i], tr["pd"][i])
        if legacy:
            rec(ekf, tstamp(t), 0.0, 0.0, 0.0, 0.0, 0.0, *pos)
        else:
            rec(ekf, tstamp(t), 0, 0.0, 0.0, 0.0, 0.0, 0.0, *pos)
            rec(ekf, tstamp(t), 1, 0.0, 0.0, 0.0, 0.0, 0.0, pos[0] + 100.0, pos[1], pos[2])  # core 1: ignored
        if i % every == 0:
            rec("RCOU", tstamp(t), *[int(v) for v in tr["pwm"][i]], 1500, 1500, 1500, 1500)
    return bytes(out)


def dataflash_text(duration_s: float = 10.0, att_hz: float = 25.0, rcou_hz: float = 5.0) -> str:
    """The text form (as ``mavlogdump.py --format=...`` / Mission Planner .log write it) of a modern log."""
    lines = []
    for name, (tid, body, f, cols) in DF_TYPES_MODERN.items():
        lines.append(f"FMT, {tid}, {3 + struct.calcsize(body)}, {name}, {f}, {cols}")
    lines.append("PARM, 0, FRAME_CLASS, 1")
    n = int(duration_s * att_hz)
    t_att = 0.4 + np.arange(n) / att_hz  # RCOU record times are then grid points (multiples of 0.2 s)
    tr = truth(t_att)
    every = int(round(att_hz / rcou_hz))
    for i, t in enumerate(t_att.tolist()):
        us = int(round(t * 1e6))
        lines.append(f"ATT, {us}, 0, {tr['roll'][i]:.2f}, 0, {tr['pitch'][i]:.2f}, 0, "
                     f"{tr['yaw'][i]:.2f}, 0, 0")
        lines.append(f"XKF1, {us}, 0, 0, 0, 0, 0, 0, {tr['pn'][i]:.6f}, {tr['pe'][i]:.6f}, {tr['pd'][i]:.6f}")
        if i % every == 0:
            pw = ", ".join(str(int(v)) for v in tr["pwm"][i])
            lines.append(f"RCOU, {us}, {pw}, 1500, 1500, 1500, 1500")
    return "\n".join(lines) + "\n"


# The FMT lines of ArduCopter 3.1, as its text logs (ArduPilot's Tools/LogAnalyzer/examples) carry them: ATT,
# MOT, CTUN and CURR have no time column; GPS carries the GPS time of week (TimeMS) and the boot time (T, ms).
AC31_FMT = """FMT, 128, 89, FMT, BBnNZ, Type,Length,Name,Format
FMT, 129, 23, PARM, Nf, Name,Value
FMT, 130, 45, GPS, BIHBcLLeeEefI, Status,TimeMS,Week,NSats,HDop,Lat,Lng,RelAlt,Alt,Spd,GCrs,VZ,T
FMT, 131, 31, IMU, Iffffff, TimeMS,GyrX,GyrY,GyrZ,AccX,AccY,AccZ
FMT, 132, 67, MSG, Z, Message
FMT, 9, 19, CURR, hIhhhf, ThrOut,ThrInt,Volt,Curr,Vcc,CurrTot
FMT, 11, 11, MOT, hhhh, Mot1,Mot2,Mot3,Mot4
FMT, 4, 25, CTUN, hcefchhhh, ThrIn,SonAlt,BarAlt,WPAlt,DesSonAlt,AngBst,CRate,ThrOut,DCRate
FMT, 1, 17, ATT, cccccCC, RollIn,Roll,PitchIn,Pitch,YawIn,Yaw,NavYaw
FMT, 3, 6, MODE, Mh, Mode,ThrCrs
FMT, 13, 4, EV, B, Id
FMT, 19, 5, ERR, BB, Subsys,ECode"""


def dataflash_text_31(duration_s: float = 20.0, gps_hz: float = 5.0, att_hz: float = 10.0,
                      gps: bool = True) -> str:
    """An ArduCopter 3.1-era text log: the header lines before the first FMT, the 3.1 FMT lines, PARM, MSG,
    MODE by name, EV, then GPS at ``gps_hz`` (boot time in T) and ATT / CTUN / MOT at ``att_hz`` between them
    (no time of their own), the barometric altitude in CTUN.BarAlt; ERR 11/2 (GPS glitch) near the end.
    ``gps=False``: status 1 (no fix) throughout - still the time base."""
    lines = ["9", "", "ArduCopter V3.1 (5c6503e2)", "Free RAM: 1044", "ArduPilot 2", AC31_FMT,
             "PARM, SYSID_THISMAV, 1.000000", "PARM, FRAME, 1.000000", "PARM, GPS_HDOP_GOOD, 200.0000",
             "MSG, ArduCopter V3.1 (5c6503e2)", "MODE, STABILIZE, 352", "EV, 10"]
    n_gps = int(duration_s * gps_hz)
    per = int(round(att_hz / gps_hz))
    t0 = 66.937
    for k in range(n_gps):
        tb = t0 + k / gps_hz
        st = 3 if gps else 1
        lines.append(f"GPS, {st}, {109206800 + int(round(k * 1000 / gps_hz))}, 1774, 9, 2.42, "
                     f"{-39.49503 + 1e-6 * k:.7f}, 176.7483511, 0.05, 46.82, 0.03, 202.77, 0.080000, "
                     f"{int(round(tb * 1000))}")
        for j in range(per):
            s = (k * per + j) / att_hz
            tr = truth(np.array([s]))
            alt = 2.0 * min(1.0, s / 5.0)  # climbs to 2 m in 5 s and stays
            lines.append(f"CTUN, 300, 0.00, {alt:.2f}, 0.000000, 0.00, 0, 10, 400, 0")
            lines.append(f"ATT, {tr['roll'][0] + 1.0:.2f}, {tr['roll'][0]:.2f}, {tr['pitch'][0]:.2f}, "
                         f"{tr['pitch'][0]:.2f}, 0.00, {tr['yaw'][0] % 360:.2f}, {tr['yaw'][0] % 360:.2f}")
            pw = ", ".join(str(int(v)) for v in tr["pwm"][0])
            lines.append(f"MOT, {pw}")
        if k == n_gps - 10:
            lines.append("ERR, 11, 2")
    lines.append("EV, 11")
    return "\n".join(lines) + "\n"


# ---- ULog -------------------------------------------------------------------------------------------

ULOG_MAGIC = b"ULog\x01\x12\x35"


def _umsg(kind: str, payload: bytes) -> bytes:
    return struct.pack("<HB", len(payload), ord(kind)) + payload


def _kv(kind: str, ctype: str, key: str, value: bytes) -> bytes:
    k = f"{ctype} {key}".encode()
    return _umsg(kind, bytes([len(k)]) + k + value)


ULOG_FORMATS = {
    "vehicle_attitude": ("uint64_t timestamp;float[4] q;", "<Q4f"),
    "vehicle_local_position": ("uint64_t timestamp;float x;float y;float z;bool xy_valid;bool z_valid;",
                               "<Qfff??"),
    "actuator_outputs": ("uint64_t timestamp;uint32_t noutputs;float[16] output;", "<QI16f"),
    "actuator_motors": ("uint64_t timestamp;float[12] control;", "<Q12f"),
    "vehicle_status": ("uint64_t timestamp;uint8_t arming_state;uint8_t system_id;", "<QBB"),
}


def euler_to_quat(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


def ulog_bytes(duration_s: float = 20.0, att_hz: float = 50.0, pos_hz: float = 10.0, mot_hz: float = 10.0,
               motors: str = "outputs", topics: tuple[str, ...] | None = None,
               second_outputs: bool = True) -> bytes:
    """A ULog with vehicle_attitude, vehicle_local_position, vehicle_status and ``motors``: "outputs"
    (actuator_outputs PWM, plus an idle instance 1 when ``second_outputs``) or "motors" (actuator_motors
    normalised). ``topics`` restricts which topics are written (a ULog without the state topics)."""
    out = bytearray(ULOG_MAGIC + b"\x01" + struct.pack("<Q", 0))
    out += _umsg("B", bytes(8) + bytes(8) + bytes(24))
    for name, (fields, _) in ULOG_FORMATS.items():
        out += _umsg("F", f"{name}:{fields}".encode())
    out += _kv("I", "char[5]", "sys_name", b"PX4\x00\x00"[:5])
    out += _kv("P", "int32_t", "MAV_TYPE", struct.pack("<i", 2))
    if motors == "motors":
        out += _kv("P", "int32_t", "CA_ROTOR_COUNT", struct.pack("<i", 4))
    want = topics or ("vehicle_attitude", "vehicle_local_position", "vehicle_status",
                      "actuator_outputs" if motors == "outputs" else "actuator_motors")
    ids = {}
    for i, name in enumerate(want):
        ids[(name, 0)] = i
        out += _umsg("A", struct.pack("<BH", 0, i) + name.encode())
    if "actuator_outputs" in want and second_outputs:
        ids[("actuator_outputs", 1)] = len(ids)
        out += _umsg("A", struct.pack("<BH", 1, ids[("actuator_outputs", 1)]) + b"actuator_outputs")
    events = []
    for name, hz in (("vehicle_attitude", att_hz), ("vehicle_local_position", pos_hz),
                     ("actuator_outputs", mot_hz), ("actuator_motors", mot_hz), ("vehicle_status", 1.0)):
        if name not in want:
            continue
        for k in range(int(duration_s * hz)):
            events.append((int(round((0.5 + k / hz) * 1e6)), name))
    events.sort()
    for t_us, name in events:
        t = t_us * 1e-6
        tr = truth(np.array([t]))
        s = ULOG_FORMATS[name][1]
        if name == "vehicle_attitude":
            q = euler_to_quat(*(math.radians(tr[k][0]) for k in ("roll", "pitch", "yaw")))
            body = struct.pack(s, t_us, *q)
        elif name == "vehicle_local_position":
            body = struct.pack(s, t_us, tr["pn"][0], tr["pe"][0], tr["pd"][0], True, True)
        elif name == "actuator_outputs":
            body = struct.pack(s, t_us, 4, *tr["pwm"][0], *([900.0] * 12))
        elif name == "actuator_motors":
            body = struct.pack(s, t_us, *((tr["pwm"][0] - 1000.0) / 1000.0), *([float("nan")] * 8))
        else:
            body = struct.pack(s, t_us, 2 if t >= 1.0 else 1, 1)
        out += _umsg("D", struct.pack("<H", ids[(name, 0)]) + body)
        if name == "actuator_outputs" and second_outputs:
            body = struct.pack(s, t_us, 4, 1000.0, 1500.0, 1500.0, 1500.0, *([0.0] * 12))
            out += _umsg("D", struct.pack("<H", ids[("actuator_outputs", 1)]) + body)
    return bytes(out)
