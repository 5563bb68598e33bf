"""How many motors a log's vehicle has when ``state.motor_channels`` is ``auto`` (the default).

N comes from what the vehicle declares about itself, never from guessing at servo values:

* a tlog or the live link: the locked autopilot's HEARTBEAT ``type`` (MAV_TYPE_QUADROTOR 4, HEXAROTOR 6,
  OCTOROTOR 8);
* a DataFlash log: ``FRAME_CLASS`` (3.5+) or the "Frame: QUAD" message of older builds; a ULog:
  ``CA_ROTOR_COUNT``, else ``MAV_TYPE`` (the readers' ``OnboardLog.frame``).

The motors are then servo channels 1..N (ArduPilot's and PX4's motor order). A frame with a known rotor
count outside 4..8 (tricopter, coaxial or single-rotor helicopter, deca-, dodecarotor) is refused with one
line naming the key; a vehicle that declares no rotor count (MAV_TYPE_GENERIC, a fixed wing or VTOL
type, no heartbeat, an ArduCopter 3.3 log with only ``FRAME``) is read as 4 motors with a warning. Counting
the servo channels that move was measured and rejected (docs/FORMATS.md, "Motor count"): two of the three
real ArduCopter tlogs are never armed, so no channel moves, and a plane's control surfaces move too.
An explicit ``state.motor_channels`` list always wins.
"""

from __future__ import annotations

import dataclasses

from mdk_mav.errors import InputError
from mdk_mav.layout import MAX_MOTORS, MIN_MOTORS

AUTO = "auto"
# MAV_TYPE -> rotors, for the types that declare them (sources.onboard.MAV_TYPE_MOTORS plus the
# helicopters, so that they are refused rather than read as quads).
ROTORS_BY_MAV_TYPE = {2: 4, 13: 6, 14: 8, 15: 3, 29: 12, 35: 10, 3: 2, 4: 1}
DEFAULT_MOTORS = 4


def is_auto(cfg) -> bool:
    """``cfg``: a StateConfig."""
    return isinstance(cfg.motor_channels, str)


def mav_type_name(mav_type: int | None) -> str:
    if mav_type is None:
        return "none"
    from pymavlink import mavutil

    e = mavutil.mavlink.enums.get("MAV_TYPE", {}).get(int(mav_type))
    return e.name if e is not None else f"MAV_TYPE {int(mav_type)}"


def decide(n: int | None, declared: str | None, where: str) -> dict:
    """How N was decided from a declared rotor count ``n`` (None: not declared) and what declared it
    (``declared``, e.g. "HEARTBEAT MAV_TYPE_HEXAROTOR"): {"motors", "channels", "from", "warning",
    "refusal"}. ``refusal`` is the one line (naming the key) for a rotor count the twin does not model;
    readers and inspect report it, assembly raises it (:func:`require`). ``where`` names the log or link."""
    if n is not None and MIN_MOTORS <= n <= MAX_MOTORS:
        return _info(int(n), str(declared), None, None)
    if n is not None:
        return _info(DEFAULT_MOTORS, str(declared), None,
                     f"{where}: the vehicle has {n} rotor(s) ({declared}); mdk-mav models {MIN_MOTORS} to "
                     f"{MAX_MOTORS} motors: set state.motor_channels to {MIN_MOTORS}..{MAX_MOTORS} servo "
                     "channels to use it anyway")
    why = declared or "no frame declared"
    return _info(DEFAULT_MOTORS, f"default ({why})",
                 f"{where}: the motor count is not declared ({why}): {DEFAULT_MOTORS} motors assumed "
                 f"(channels 1..{DEFAULT_MOTORS}); set state.motor_channels if that is wrong", None)


def _info(n: int, src: str, warning: str | None, refusal: str | None) -> dict:
    return {"motors": n, "channels": channels(n), "from": src, "warning": warning, "refusal": refusal}


def declared_by_mav_type(mav_type: int | None) -> tuple[int | None, str]:
    """(rotors or None, what declared it) for a HEARTBEAT type (None: no autopilot heartbeat seen)."""
    if mav_type is None:
        return None, "no autopilot HEARTBEAT"
    return ROTORS_BY_MAV_TYPE.get(int(mav_type)), f"HEARTBEAT {mav_type_name(mav_type)}"


def channels(n: int) -> list[int]:
    return list(range(1, int(n) + 1))


def with_channels(cfg, chans: list[int]):
    """A copy of the StateConfig ``cfg`` with explicit motor channels (the assembler needs a list)."""
    return dataclasses.replace(cfg, motor_channels=list(chans))


def resolve(cfg, n: int | None, declared: str | None, where: str) -> tuple[object, dict]:
    """(the StateConfig with explicit channels, how they were chosen - :func:`decide`'s dict): an explicit
    list as it is, ``auto`` by :func:`decide`."""
    if not is_auto(cfg):
        ch = list(cfg.motor_channels)
        return cfg, {"motors": len(ch), "channels": ch, "from": "state.motor_channels", "warning": None,
                     "refusal": None}
    info = decide(n, declared, where)
    return with_channels(cfg, info["channels"]), info


def require(info: dict) -> None:
    """InputError with the refusal line of a frame the twin does not model."""
    if info.get("refusal"):
        raise InputError(info["refusal"])
