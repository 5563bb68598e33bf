"""Ground gate: which samples the twin should not be scored on (credibility.ground_gate).

On the ground, at take-off and at touchdown the vehicle is pushed by the ground, which is not in the
twin's dynamics: its errors there say nothing about the vehicle's health, and an evolution fine-tuned on
them teaches the twin ground contact. Decided from the state alone (no HEARTBEAT / EXTENDED_SYS_STATE
needed, so a replayed tlog and the live link agree):

* idle: every motor output (scaled 0..1 by state.pwm_min/pwm_max) <= ``idle`` - disarmed, or spinning
  down after touchdown;
* near ground: less than ``height_m`` above the NED z at which the motors were last idle - the take-off
  point, or the last touchdown. Unknown (no idle sample seen, e.g. the daemon started in flight) = not
  near ground.

It assumes the vehicle lands at about the height it took off from; on a landing site lower than the
take-off point the gate opens late (only once the motors idle), on a higher one early.
"""

from __future__ import annotations

import math

import numpy as np

from mdk_mav.config import CredibilityConfig

# From the end of the state, so every motor of any frame is checked: N motors, then x y z roll pitch yaw.
MOTORS = slice(0, -6)
Z = -4


def is_idle(x: np.ndarray, idle: float) -> bool:
    return bool(np.max(x[MOTORS]) <= idle)


def on_ground(x: np.ndarray, ground_z: float | None, idle: float, height_m: float) -> bool:
    """Pure form of the gate for one state x (N + 6,) and the NED z of the last idle sample (or None)."""
    if is_idle(x, idle):
        return True
    return ground_z is not None and (ground_z - float(x[Z])) < height_m  # NED: height = ground_z - z


class GroundGate:
    """``update(x) -> True`` when sample x is on or near the ground (see the module docstring)."""

    def __init__(self, idle: float, height_m: float, enabled: bool) -> None:
        self.idle = float(idle)
        self.height_m = float(height_m)
        self.enabled = bool(enabled)
        self.ground_z: float | None = None

    @classmethod
    def from_config(cls, ccfg: CredibilityConfig) -> GroundGate:
        return cls(ccfg.ground_idle, ccfg.ground_height_m, ccfg.ground_gate)

    def update(self, x: np.ndarray) -> bool:
        if not self.enabled:
            return False
        if is_idle(x, self.idle) and math.isfinite(float(x[Z])):
            self.ground_z = float(x[Z])
        return on_ground(x, self.ground_z, self.idle, self.height_m)
