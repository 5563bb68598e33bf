"""Fault and battery models: small pure functions of time the physics loop evaluates every step.

- motor-degradation: one rotor's thrust is scaled by ``1 - magnitude`` from the onset (abrupt) or ramped
  in over ``ramp_s`` (gradual). Thrust goes with speed squared, so the rotor's speed command is scaled by
  the square root: the controller still sends the full command (PWM) and sees the rotor underperform.
- battery-sag: the reachable rotor speed (rotorpy's ``rotor_speed_max``) and the pack voltage fall by a
  fraction ramping from 0 at the onset to ``magnitude`` at the end of the flight.
- wind: a mean wind faded in over ``ramp_s`` from the onset plus rotorpy's Dryden turbulence.
- payload-change: the vehicle's mass grows by ``magnitude`` (a fraction) at the onset (a payload picked up
  or a shifted load); the controller keeps flying on the mass it believes, like an autopilot's hover
  throttle learnt before the change.
- stuck-motor: one rotor's speed command freezes at the onset at the value it had then (a seized ESC
  input); the autopilot keeps sending its outputs and sees the rotor not follow.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

SCENARIOS = ("nominal", "motor-degradation", "battery-sag", "wind", "payload-change", "stuck-motor")


def ramp01(t: float, onset: float, ramp_s: float) -> float:
    """0 before onset, then linear to 1 over ramp_s (a step when ramp_s == 0)."""
    if t < onset:
        return 0.0
    if ramp_s <= 0.0:
        return 1.0
    return min(1.0, (t - onset) / ramp_s)


@dataclass
class MotorFault:
    rotor: int  # rotorpy rotor index 0..n_rotors-1
    magnitude: float  # thrust lost at full severity, 0..1
    onset: float  # sim seconds
    ramp_s: float  # 0 = abrupt
    n_rotors: int = 4

    def thrust_scale(self, t: float) -> np.ndarray:
        s = np.ones(self.n_rotors)
        s[self.rotor] = 1.0 - self.magnitude * ramp01(t, self.onset, self.ramp_s)
        return s

    def speed_scale(self, t: float) -> np.ndarray:
        return np.sqrt(self.thrust_scale(t))


@dataclass
class BatterySag:
    magnitude: float  # fraction of reachable rotor speed (and voltage) lost by the end
    onset: float
    ramp_s: float

    def fraction(self, t: float) -> float:
        return self.magnitude * ramp01(t, self.onset, self.ramp_s)


@dataclass
class WindGust:
    mean_enu: tuple[float, float, float]  # m/s, world ENU
    sigma: tuple[float, float, float]  # Dryden turbulence intensity per axis, m/s
    onset: float
    ramp_s: float

    def weight(self, t: float) -> float:
        r = ramp01(t, self.onset, self.ramp_s)
        return 0.5 - 0.5 * math.cos(math.pi * r)  # smooth fade-in


@dataclass
class PayloadChange:
    magnitude: float  # fraction of the take-off mass added
    onset: float
    ramp_s: float = 0.0

    def mass_scale(self, t: float) -> float:
        return 1.0 + self.magnitude * ramp01(t, self.onset, self.ramp_s)


@dataclass
class StuckMotor:
    rotor: int  # rotorpy rotor index
    onset: float
    held: float | None = None  # the rotor's speed command at the onset (set by the physics loop)

    def apply(self, t: float, motor_cmd: np.ndarray) -> np.ndarray:
        """The commands the rotors receive: the stuck rotor's frozen at its first value at or after the
        onset."""
        if t < self.onset:
            return motor_cmd
        if self.held is None:
            self.held = float(motor_cmd[self.rotor])
        out = np.array(motor_cmd, dtype=float)
        out[self.rotor] = self.held
        return out


def level_time(onset: float, ramp_s: float, magnitude: float | None, level: float = 0.1) -> float | None:
    """When a fault ramped linearly over ``ramp_s`` to ``magnitude`` reaches ``level`` (abrupt: the onset);
    None when it never does (magnitude below the level)."""
    if ramp_s <= 0:
        return onset
    if magnitude is None or magnitude < level:
        return None
    return onset + ramp_s * level / magnitude


@dataclass
class Battery:
    """A 3S LiPo: open-circuit voltage linear in state of charge, internal resistance, coulomb counting."""

    cells: int = 3
    capacity_mah: float = 3000.0
    soc0: float = 0.95
    r_int_ohm: float = 0.045
    i_idle_a: float = 0.6
    k_power_a: float = 20.0  # current per sum over rotors of (omega / omega_max_nominal)^3

    def ocv(self, soc: float) -> float:
        return self.cells * (3.6 + 0.6 * min(max(soc, 0.0), 1.0))

    def current(self, speed_fraction: np.ndarray, armed: bool) -> float:
        if not armed:
            return 0.3
        return self.i_idle_a + self.k_power_a * float(np.sum(np.clip(speed_fraction, 0, None) ** 3))


def terminal_voltage(bat: Battery, soc: float, current_a: float, sag_fraction: float) -> float:
    return (bat.ocv(soc) - bat.r_int_ohm * current_a) * (1.0 - sag_fraction)


def to_dict(obj) -> dict | None:
    return None if obj is None else asdict(obj)
