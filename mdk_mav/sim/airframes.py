"""Airframes: the quad (rotorpy's Hummingbird), a hexa-X and an octa-X, each in ArduPilot's motor numbering.

ArduPilot lays a matrix frame out as ``add_motor(n, angle, yaw_factor)`` per motor n (AP_MotorsMatrix.cpp,
MOTOR_FRAME_TYPE_X); the table is :mod:`mdk_mav.geometry` (the fault locator reads the same one). The angle
is measured clockwise from the nose seen from above, so motor n sits at FLU ``arm * (cos a, -sin a, 0)``.
A CW motor (yaw factor -1) turns clockwise from above and pushes the body counter-clockwise, which is
rotorpy's ``rotor_directions = +1`` (yaw moment along body +z up).

The quad keeps rotorpy's Hummingbird rotor order (r1 front-left, r2 front-right, r3 rear-right, r4 rear-left;
servo n = rotorpy rotor ``ap_to_rotorpy[n-1]``), so its flights are the same bytes as before frames existed.
The hexa and octa are built here with rotorpy rotor i = ArduPilot motor i + 1.

Hexa and octa use the Hummingbird's rotors and motors unchanged (k_eta, k_m, drag, tau_m, top speed), so a
motor's hover output stays near 47 % when the mass grows with the rotor count (0.125 kg per rotor). The arm
is as long as needed to keep 0.10 m propellers from overlapping with a few cm spare (adjacent hub spacing
= 2 arm sin(180 deg / N)), and the inertia keeps the Hummingbird's shape: I = c m arm^2 with c from it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mdk_mav import geometry
from mdk_mav.errors import MdkError
from mdk_mav.sim import frames

# MAVLink MAV_TYPE and ArduPilot FRAME_CLASS / FRAME_TYPE (X = 1)
MAV_TYPE_QUADROTOR, MAV_TYPE_HEXAROTOR, MAV_TYPE_OCTOROTOR = 2, 13, 14
FRAME_TYPE_X = 1

CW, CCW = +1, -1  # rotorpy rotor_directions of an ArduPilot CW / CCW motor


@dataclass(frozen=True)
class Airframe:
    name: str
    label: str  # ArduPilot's name, e.g. "HEXA/X"
    mav_type: int
    frame_class: int
    layout: tuple[tuple[float, int], ...]  # per ArduPilot motor 1..N: (angle deg clockwise from nose, spin)
    ap_to_rotorpy: tuple[int, ...]  # ArduPilot motor n -> rotorpy rotor index ap_to_rotorpy[n-1]
    mass: float | None = None  # kg; None = rotorpy's Hummingbird as it is
    arm: float | None = None  # m

    @property
    def n_rotors(self) -> int:
        return len(self.layout)

    def rotorpy_to_ap(self, m: np.ndarray) -> np.ndarray:
        """Per-rotor values (..., N) in rotorpy order -> ArduPilot motor order 1..N."""
        return np.asarray(m)[..., list(self.ap_to_rotorpy)]

    def position(self, ap_motor: int) -> str:
        angle, spin = self.layout[ap_motor - 1]
        return f"{_side(angle)} ({angle:g} deg clockwise from the nose, {'CW' if spin == CW else 'CCW'})"

    def describe(self) -> dict:
        layout = [{"motor": i + 1, "angle_deg": a, "spin": "CW" if s == CW else "CCW",
                   "rotorpy_index": self.ap_to_rotorpy[i]} for i, (a, s) in enumerate(self.layout)]
        return {"name": self.name, "ardupilot": self.label, "motors": self.n_rotors,
                "frame_class": self.frame_class, "frame_type": FRAME_TYPE_X, "mav_type": self.mav_type,
                "motor_layout": layout}


def _side(angle: float) -> str:
    a = (angle + 180.0) % 360.0 - 180.0
    fb = "front" if abs(a) < 90 else ("rear" if abs(a) > 90 else "")
    lr = "right" if 0 < a < 180 else ("left" if -180 < a < 0 else "")
    return "-".join(s for s in (fb, lr) if s) or "front"


def _layout(frame_class: int) -> tuple[tuple[float, int], ...]:
    """ArduPilot's X layout of the class (mdk_mav.geometry) as (angle, rotorpy spin) per motor 1..N."""
    g = geometry.geometry(frame_class, geometry.FRAME_TYPE_X)
    return tuple((m.angle_deg, CW if m.spin == geometry.CW else CCW) for m in g.motors)


QUAD = Airframe("quad", "QUAD/X", MAV_TYPE_QUADROTOR, 1, _layout(1), frames.ROTORPY_INDEX_FOR_AP_MOTOR)
HEXA = Airframe("hexa", "HEXA/X", MAV_TYPE_HEXAROTOR, 2, _layout(2), tuple(range(6)), mass=0.75, arm=0.25)
OCTA = Airframe("octa", "OCTA/X", MAV_TYPE_OCTOROTOR, 3, _layout(3), tuple(range(8)), mass=1.0, arm=0.30)
AIRFRAMES = {f.name: f for f in (QUAD, HEXA, OCTA)}


def get(name: str) -> Airframe:
    try:
        return AIRFRAMES[name]
    except KeyError:
        raise MdkError(f"simulate: unknown frame {name!r} (choose from {', '.join(AIRFRAMES)})") from None


def rotorpy_params(frame: Airframe, omega_max: float, motor_noise_std: float) -> dict:
    """rotorpy's parameter dict for the frame (the Hummingbird's, rescaled for hexa and octa)."""
    from rotorpy.vehicles.hummingbird_params import quad_params

    p = dict(quad_params)
    p["rotor_speed_max"] = omega_max
    p["motor_noise_std"] = motor_noise_std
    if frame.mass is None:
        return p
    base_m, base_arm = quad_params["mass"], float(np.linalg.norm(quad_params["rotor_pos"]["r1"]))
    shape = {k: quad_params[k] / (base_m * base_arm**2) for k in ("Ixx", "Iyy", "Izz")}
    area = (frame.mass / base_m) ** (2.0 / 3.0)  # parasitic drag grows with the frontal area
    p.update({k: c * frame.mass * frame.arm**2 for k, c in shape.items()})
    p.update({k: quad_params[k] * area for k in ("c_Dx", "c_Dy", "c_Dz")})
    p["mass"] = frame.mass
    p["num_rotors"] = frame.n_rotors
    order = sorted(range(frame.n_rotors), key=lambda n: frame.ap_to_rotorpy[n])  # rotorpy index -> AP motor
    pos, dirs = {}, []
    for i, n in enumerate(order):
        angle, spin = frame.layout[n]
        a = math.radians(angle)
        pos[f"r{i + 1}"] = frame.arm * np.array([math.cos(a), -math.sin(a), 0.0])
        dirs.append(spin)
    p["rotor_pos"] = pos
    p["rotor_directions"] = np.array(dirs)
    return p
