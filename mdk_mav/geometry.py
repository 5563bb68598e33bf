"""Multicopter motor geometry in ArduPilot's numbering: motor n -> arm angle, spin, test order.

The one table of the project (the simulator's airframes and the fault locator read it). It is ArduPilot's
``AP_MotorsMatrix::setup_{quad,hexa,octa}_matrix`` (libraries/AP_Motors/AP_MotorsMatrix.cpp, master as read
on 2026-12-23): ``add_motors`` gives entry i to motor i + 1 as (angle, yaw factor, test order). The angle
is in degrees clockwise from the nose seen from above (45 = front-right); ``add_motor`` turns it into the
mixer's factors

    roll  = cos(angle + 90 deg) = -sin(angle)     (a motor on the right rolls the vehicle left: negative)
    pitch = cos(angle)                            (a motor at the front pitches the nose up: positive)
    yaw   = +1 for a CCW propeller, -1 for CW     (AP_MOTORS_MATRIX_YAW_FACTOR_CCW / _CW)

FRAME_CLASS 1 / 2 / 3 = QUAD / HEXA / OCTA; FRAME_TYPE (AP_Motors_Class.h) 0 PLUS, 1 X, 3 H, 12 BF_X,
13 DJI_X, 14 CW_X (the hexa and octa H frames are raw factors in ArduPilot, not angles: not here). The
type matters: the shared ArduPilot SITL "hexa-x" logs run FRAME_TYPE 14 (CW_X), whose motor 2 is on the
right, where HEXA/X has its motor 1.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

CW, CCW = "CW", "CCW"
YAW_FACTOR = {CCW: 1.0, CW: -1.0}
CLASS_NAMES = {1: "QUAD", 2: "HEXA", 3: "OCTA"}
CLASS_OF_MOTORS = {4: 1, 6: 2, 8: 3}
TYPE_NAMES = {0: "PLUS", 1: "X", 3: "H", 12: "BF_X", 13: "DJI_X", 14: "CW_X"}
FRAME_TYPE_PLUS, FRAME_TYPE_X = 0, 1

# (frame class, frame type) -> per motor 1..N: (angle deg clockwise from the nose, spin, test order)
_TABLE: dict[tuple[int, int], tuple[tuple[float, str, int], ...]] = {
    (1, 0): ((90, CCW, 2), (-90, CCW, 4), (0, CW, 1), (180, CW, 3)),
    (1, 1): ((45, CCW, 1), (-135, CCW, 3), (-45, CW, 4), (135, CW, 2)),
    (1, 3): ((45, CW, 1), (-135, CW, 3), (-45, CCW, 4), (135, CCW, 2)),  # H: the X reversed
    (1, 12): ((135, CW, 2), (45, CCW, 1), (-135, CCW, 3), (-45, CW, 4)),
    (1, 13): ((45, CCW, 1), (-45, CW, 4), (-135, CCW, 3), (135, CW, 2)),
    (1, 14): ((45, CCW, 1), (135, CW, 2), (-135, CCW, 3), (-45, CW, 4)),
    (2, 0): ((0, CW, 1), (180, CCW, 4), (-120, CW, 5), (60, CCW, 2), (-60, CCW, 6), (120, CW, 3)),
    (2, 1): ((90, CW, 2), (-90, CCW, 5), (-30, CW, 6), (150, CCW, 3), (30, CCW, 1), (-150, CW, 4)),
    (2, 13): ((30, CCW, 1), (-30, CW, 6), (-90, CCW, 5), (-150, CW, 4), (150, CCW, 3), (90, CW, 2)),
    (2, 14): ((30, CCW, 1), (90, CW, 2), (150, CCW, 3), (-150, CW, 4), (-90, CCW, 5), (-30, CW, 6)),
    (3, 0): ((0, CW, 1), (180, CW, 5), (45, CCW, 2), (135, CCW, 4), (-45, CCW, 8), (-135, CCW, 6),
             (-90, CW, 7), (90, CW, 3)),
    (3, 1): ((22.5, CW, 1), (-157.5, CW, 5), (67.5, CCW, 2), (157.5, CCW, 4), (-22.5, CCW, 8),
             (-112.5, CCW, 6), (-67.5, CW, 7), (112.5, CW, 3)),
    (3, 13): ((22.5, CCW, 1), (-22.5, CW, 8), (-67.5, CCW, 7), (-112.5, CW, 6), (-157.5, CCW, 5),
              (157.5, CW, 4), (112.5, CCW, 3), (67.5, CW, 2)),
    (3, 14): ((22.5, CCW, 1), (67.5, CW, 2), (112.5, CCW, 3), (157.5, CW, 4), (-157.5, CCW, 5),
              (-112.5, CW, 6), (-67.5, CCW, 7), (-22.5, CW, 8)),
}
@dataclass(frozen=True)
class Motor:
    number: int  # ArduPilot motor (= servo output with the default SERVOn_FUNCTION)
    angle_deg: float  # clockwise from the nose, seen from above
    spin: str  # "CW" | "CCW" seen from above
    test_order: int  # the motor-test letter order (1 = A)

    @property
    def roll(self) -> float:
        return -math.sin(math.radians(self.angle_deg))

    @property
    def pitch(self) -> float:
        return math.cos(math.radians(self.angle_deg))

    @property
    def yaw(self) -> float:
        return YAW_FACTOR[self.spin]

    @property
    def position(self) -> str:
        return position_name(self.angle_deg)


@dataclass(frozen=True)
class FrameGeometry:
    frame_class: int
    frame_type: int
    motors: tuple[Motor, ...]
    assumed: bool = False  # the type was not declared: X assumed

    @property
    def n_motors(self) -> int:
        return len(self.motors)

    @property
    def label(self) -> str:
        return f"{CLASS_NAMES[self.frame_class]}/{TYPE_NAMES[self.frame_type]}"

    def motor(self, number: int) -> Motor:
        return self.motors[int(number) - 1]


def position_name(angle_deg: float) -> str:
    """A person's name for an arm: "front", "front-right", "right-front" (octa X at 67.5 deg), ... The axis
    the arm is nearer to comes first; within 10 deg of an axis it is that axis alone."""
    a = (float(angle_deg) + 180.0) % 360.0 - 180.0
    fb = "front" if abs(a) < 90 else "rear"
    lr = "right" if a > 0 else "left"
    off_fb = min(abs(a), 180.0 - abs(a))  # degrees from the fore-aft axis
    if off_fb <= 10.0:
        return fb
    if abs(90.0 - abs(a)) <= 10.0:
        return lr
    return f"{fb}-{lr}" if off_fb <= 45.0 else f"{lr}-{fb}"


def frame_types(frame_class: int) -> tuple[int, ...]:
    return tuple(sorted(t for c, t in _TABLE if c == int(frame_class)))


def geometry(frame_class: int, frame_type: int) -> FrameGeometry:
    """The frame's motors; ValueError for a class / type this table does not hold."""
    key = (int(frame_class), int(frame_type))
    if key not in _TABLE:
        known = ", ".join(f"{CLASS_NAMES[c]}/{TYPE_NAMES[t]} ({c}, {t})" for c, t in sorted(_TABLE))
        raise ValueError(f"no motor geometry for FRAME_CLASS {key[0]} FRAME_TYPE {key[1]} (known: {known})")
    motors = tuple(Motor(i + 1, float(a), s, o) for i, (a, s, o) in enumerate(_TABLE[key]))
    return FrameGeometry(key[0], key[1], motors)


def for_vehicle(n_motors: int, frame_class: int | None = None,
                frame_type: int | None = None) -> FrameGeometry:
    """The geometry a log or link declares, X assumed (``assumed=True``) when the type is unknown or not in
    the table; the class follows from the motor count when it is not declared."""
    cls = int(frame_class) if frame_class in CLASS_NAMES else CLASS_OF_MOTORS.get(int(n_motors))
    if cls is None:
        raise ValueError(f"no motor geometry for {n_motors} motors (quad, hexa and octa are known)")
    if frame_type is not None and (cls, int(frame_type)) in _TABLE:
        return geometry(cls, int(frame_type))
    g = geometry(cls, FRAME_TYPE_X)
    return FrameGeometry(g.frame_class, g.frame_type, g.motors, assumed=True)


def from_declared(n_motors: int, declared: str | None) -> FrameGeometry:
    """The geometry from what a log declared (``StateSeries.motors_from``: "FRAME_CLASS=2, FRAME_TYPE=14",
    "MSG 'Frame: QUAD'", "HEARTBEAT MAV_TYPE_HEXAROTOR", ...): class and type where it names them, else
    :func:`for_vehicle` from the motor count (X assumed)."""
    text = declared or ""
    cls = re.search(r"FRAME_CLASS\s*=\s*(\d+)", text)
    typ = re.search(r"FRAME_TYPE\s*=\s*(\d+)", text)
    return for_vehicle(n_motors, int(cls.group(1)) if cls else None, int(typ.group(1)) if typ else None)
