"""Which vehicle a log or a link is: the facts that identify it, and how two identities differ.

:func:`identity_of` reads what the readers already keep - an onboard log's parameters, ``vehicle`` dict and
firmware messages (:class:`~mdk_mav.sources.onboard.OnboardLog`), a MAVLink stream's HEARTBEAT /
AUTOPILOT_VERSION / PARAM_VALUE / STATUSTEXT (:class:`~mdk_mav.sources.vehicle_facts.VehicleFacts`) - into
one plain dict (JSON-ready: a checkpoint's ``meta["vehicle"]``, ``StateSeries.vehicle``):

| field | ArduPilot | PX4 |
|---|---|---|
| ``autopilot`` | "ArduPilot" | "PX4" |
| ``firmware`` | "ArduCopter V4.1.3 (2fb939a1)" (MSG / STATUSTEXT) | ver_sw_release + ver_sw |
| ``board`` | the board line's name ("CUAVv5Nano"), else BRD_TYPE | ver_hw |
| ``board_id`` | the board line's UID, SITL's 32-hex id, AUTOPILOT_VERSION uid, BRD_SERIAL_NUM | sys_uuid |
| ``frame_class`` | FRAME_CLASS; 3.3: the "Frame: QUAD" line | CA_AIRFRAME |
| ``frame_type`` | FRAME_TYPE; 3.3: FRAME | SYS_AUTOSTART |
| ``frame`` | "QUAD/X" (the "Frame:" line) | "SYS_AUTOSTART 4001" |
| ``motors`` | the frame's motor count (sources/onboard.py's tables) | CA_ROTOR_COUNT, MAV_TYPE |
| ``hover_throttle`` | MOT_THST_HOVER | MPC_THR_HOVER |
| ``pwm_min`` / ``_max`` | MOT_PWM_MIN/MAX, 0 = RC3_MIN/MAX (what ArduCopter then uses) | PWM_MAIN_MIN1/MAX1 |
| ``calibration`` | INS_ACCOFFS_*, INS_ACCSCAL_*, COMPASS_OFS_* | CAL_ACC0_*OFF, CAL_MAG0_*OFF |

A field the log does not have is None. The calibration is what tells apart units of one design that have
no serial in the log (the Erle PXF quads, ArduCopter 3.3: five accelerometer calibrations over twelve
flights); gyro offsets are left out (re-measured at every boot).

:func:`compare` lists the differences as :class:`Difference`: ``"error"`` where the frame differs (motor
count, frame class or type: the model's mixer is not this vehicle's), ``"notice"`` for anything else known
on both sides (another board or unit, firmware, hover throttle, PWM range, calibration).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from mdk_mav.sources.onboard import AP_FRAME_CLASS_MOTORS, AP_FRAME_NAMES, MAV_TYPE_MOTORS

# "Frame: QUAD/X" names -> FRAME_CLASS (AP_Motors), and the FRAME_TYPE names after the slash
AP_CLASS_OF_NAME = {"QUAD": 1, "HEXA": 2, "OCTA": 3, "OCTAQUAD": 4, "OCTA_QUAD": 4, "Y6": 5, "HELI": 6,
                    "TRI": 7, "SINGLE": 8, "COAX": 9, "BICOPTER": 10, "HELI_DUAL": 11, "DODECA_HEXA": 12,
                    "HELI_QUAD": 13, "DECA": 14}
# the board line ArduPilot writes at boot: "<board> <uid word> <uid word> <uid word>" (ChibiOS / NuttX)
_BOARD_LINE = re.compile(r"^(\S+) ([0-9A-Fa-f]{8}) ([0-9A-Fa-f]{8}) ([0-9A-Fa-f]{8})$")
_HEX_ID = re.compile(r"^[0-9a-fA-F]{24,32}$")  # SITL / Linux boards: the UID alone
_FIRMWARE = ("ArduCopter", "ArduPlane", "ArduRover", "APM:", "ArduSub", "Blimp", "ArduHeli")
_CAL_AP = [f"INS_ACCOFFS_{a}" for a in "XYZ"] + [f"INS_ACCSCAL_{a}" for a in "XYZ"] + \
          [f"COMPASS_OFS_{a}" for a in "XYZ"]
_CAL_PX4 = [f"CAL_ACC0_{a}OFF" for a in "XYZ"] + [f"CAL_MAG0_{a}OFF" for a in "XYZ"]
HOVER_TOLERANCE = 0.08  # MOT_HOVER_LEARN moves it 0.35-0.41 over one CUAV quad's six flights (2026-12-23)
PWM_TOLERANCE_US = 5.0
CAL_DECIMALS = 3  # the shared logs' accelerometer offsets differ from unit to unit in the first decimal
FIELDS = ("autopilot", "firmware", "board", "board_id", "frame_class", "frame_type", "frame", "motors",
          "hover_throttle", "pwm_min", "pwm_max", "calibration")
FRAME_FIELDS = ("motors", "frame_class", "frame_type")


@dataclass(frozen=True)
class Difference:
    level: str  # "notice" | "error"
    field: str
    text: str


def _num(params: dict, *names: str) -> float | None:
    for n in names:
        v = params.get(n)
        if v is not None and v == v:
            return float(v)
    return None


def _int(v) -> int | None:
    return None if v is None else int(v)


def _board(msgs: list[str]) -> tuple[str | None, str | None]:
    """(board name, board unique id) from the firmware's boot lines."""
    for m in msgs:
        b = _BOARD_LINE.match(m)
        if b and not b.group(1).endswith(":"):
            return b.group(1), " ".join(b.group(2, 3, 4)).upper()
    for m in msgs:
        if _HEX_ID.match(m):
            return None, m.lower()
    return None, None


def _frame_line(msgs: list[str]) -> tuple[str | None, int | None]:
    """("QUAD/X", FRAME_CLASS) from the "Frame: QUAD/X" line."""
    for m in msgs:
        if m.startswith("Frame:"):
            name = m.split(":", 1)[1].strip().split(" ")[0].upper()
            return name or None, AP_CLASS_OF_NAME.get(name.split("/")[0])
    return None, None


def _calibration(params: dict, names: list[str]) -> dict | None:
    cal = {n: round(float(params[n]), CAL_DECIMALS) for n in names if n in params}
    return cal if cal and any(v for v in cal.values()) else None


def from_facts(params: dict, vehicle: dict, msgs: list[str]) -> dict:
    """The identity of a vehicle from its parameters, its reader's ``vehicle`` dict and its firmware
    messages (module docstring); pure."""
    autopilot = str(vehicle.get("autopilot") or "")
    px4 = autopilot.upper() == "PX4"
    ident: dict = dict.fromkeys(FIELDS)
    ardupilot = autopilot.upper().startswith("ARDU") or any(m.startswith(_FIRMWARE) for m in msgs)
    ident["autopilot"] = "PX4" if px4 else ("ArduPilot" if ardupilot else (autopilot or None))
    if px4:
        ident["firmware"] = " ".join(str(x) for x in (vehicle.get("release"), vehicle.get("git")) if x) or \
            vehicle.get("firmware")
        ident["board"] = vehicle.get("board")
        ident["board_id"] = vehicle.get("uuid") or vehicle.get("uid")
        ident["frame_class"] = _int(_num(params, "CA_AIRFRAME"))
        ident["frame_type"] = _int(_num(params, "SYS_AUTOSTART"))
        ident["frame"] = f"SYS_AUTOSTART {ident['frame_type']}" if ident["frame_type"] is not None else None
        rc = _num(params, "CA_ROTOR_COUNT")
        mt = _num(params, "MAV_TYPE")
        ident["motors"] = int(rc) if rc else (MAV_TYPE_MOTORS.get(int(mt)) if mt is not None else None)
        ident["hover_throttle"] = _num(params, "MPC_THR_HOVER")
        lo, hi = _num(params, "PWM_MAIN_MIN1", "PWM_MAIN_MIN", "PWM_MIN"), \
            _num(params, "PWM_MAIN_MAX1", "PWM_MAIN_MAX", "PWM_MAX")
        ident["pwm_min"] = lo if lo is not None and lo > 0 else None
        ident["pwm_max"] = hi if hi is not None and hi > 0 else None
        ident["calibration"] = _calibration(params, _CAL_PX4)
        return ident
    ident["firmware"] = next((m for m in msgs if m.startswith(_FIRMWARE)), None) or vehicle.get("firmware")
    board, uid = _board(msgs)
    serial = _num(params, "BRD_SERIAL_NUM")
    brd = _num(params, "BRD_TYPE")
    ident["board"] = board or vehicle.get("board") or (f"BRD_TYPE {int(brd)}" if brd else None)
    ident["board_id"] = uid or vehicle.get("uid") or (f"BRD_SERIAL_NUM {int(serial)}" if serial else None)
    name, cls_of_name = _frame_line(msgs)
    fc = _num(params, "FRAME_CLASS")
    ident["frame_class"] = int(fc) if fc is not None else cls_of_name
    ft = _num(params, "FRAME_TYPE", "FRAME")  # 3.3's FRAME is the type (0 plus, 1 X, ...) of a compiled class
    ident["frame_type"] = _int(ft)
    ident["frame"] = name
    if ident["frame_class"] is not None:
        ident["motors"] = AP_FRAME_CLASS_MOTORS.get(ident["frame_class"])
    elif name:
        ident["motors"] = AP_FRAME_NAMES.get(name.split("/")[0])
    if ident["motors"] is None and vehicle.get("mav_type") is not None:
        ident["motors"] = MAV_TYPE_MOTORS.get(int(vehicle["mav_type"]))
    ident["hover_throttle"] = _num(params, "MOT_THST_HOVER")
    lo, hi = _num(params, "MOT_PWM_MIN"), _num(params, "MOT_PWM_MAX")
    if not lo or not hi:  # 0 = ArduCopter takes the throttle channel's range
        lo, hi = _num(params, "RC3_MIN"), _num(params, "RC3_MAX")
    ident["pwm_min"], ident["pwm_max"] = lo, hi
    ident["calibration"] = _calibration(params, _CAL_AP)
    return ident


def identity_of(x) -> dict:
    """The identity of a StateSeries (its ``vehicle``), an OnboardLog, a VehicleFacts or an identity dict."""
    if isinstance(x, dict):
        return {k: x.get(k) for k in FIELDS}
    if hasattr(x, "segments") and hasattr(x, "vehicle"):  # a StateSeries: assembled with it
        return {k: (x.vehicle or {}).get(k) for k in FIELDS}
    msgs = getattr(x, "msgs", None)
    if msgs is None:  # an OnboardLog: the firmware's messages are its health records
        msgs = list((getattr(x, "health", {}) or {}).get("msg", {}).get("text", []))
    return from_facts(dict(x.params), dict(x.vehicle), list(msgs))


def _show(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def _differs(field: str, a, b) -> bool:
    if field == "hover_throttle":
        return abs(a - b) > HOVER_TOLERANCE
    if field in ("pwm_min", "pwm_max"):
        return abs(a - b) > PWM_TOLERANCE_US
    if field == "calibration":
        return any(a[k] != b[k] for k in set(a) & set(b))
    return a != b


def _frame_text(ident: dict) -> str:
    parts = [f"{k.split('_')[-1]} {ident[k]}" for k in ("frame_class", "frame_type") if ident[k] is not None]
    if ident["motors"] is not None:
        parts.append(f"{ident['motors']} motors")
    return f"{ident['frame'] or 'frame'} ({', '.join(parts)})"


def compare(model_identity: dict, log_identity: dict) -> list[Difference]:
    """How the vehicle of a log / link differs from the one a model was trained on (both identity dicts;
    fields unknown on either side are not compared). The frame is one ``"error"`` (whichever of motors,
    frame class and type differ), everything else one ``"notice"`` per field."""
    m, g = identity_of(model_identity or {}), identity_of(log_identity or {})
    same_autopilot = m["autopilot"] is None or g["autopilot"] is None or m["autopilot"] == g["autopilot"]
    out = []
    frame = [f for f in FRAME_FIELDS if m[f] is not None and g[f] is not None and m[f] != g[f]
             and (f == "motors" or same_autopilot)]  # ArduPilot's and PX4's frame numbers are other scales
    if frame:
        out.append(Difference("error", "frame", f"frame {_frame_text(m)} in the model, {_frame_text(g)} in "
                                                "this vehicle: the model's mixer is not this vehicle's"))
    for f in FIELDS:
        a, b = m[f], g[f]
        if f in FRAME_FIELDS or f == "frame" or a is None or b is None or not _differs(f, a, b):
            continue
        if f == "calibration":
            common = set(a) & set(b)
            n = sum(a[k] != b[k] for k in common)
            text = (f"sensor calibration differs ({n} of {len(common)} accelerometer / compass values): "
                    "another unit of this design, or recalibrated")
            out.append(Difference("notice", f, text))
            continue
        label = {"board_id": "board id", "hover_throttle": "hover throttle", "pwm_min": "PWM min",
                 "pwm_max": "PWM max"}.get(f, f)
        out.append(Difference("notice", f, f"{label} {_show(a)} in the model, {_show(b)} in this vehicle"))
    return out


def summary_line(diffs: list[Difference]) -> str | None:
    """One line for a terminal / a GCS NOTICE, None without differences."""
    if not diffs:
        return None
    head = "not the frame the model was trained on" if any(d.level == "error" for d in diffs) else \
        "not the vehicle the model was trained on"
    return f"{head}: " + "; ".join(d.text.split(": the model's mixer")[0] for d in diffs)
