"""The twin's ground gate (credibility.ground_gate): samples that are not nominal airborne flight are not
scored and cannot trigger an evolution.

On the ground, at take-off and touchdown the vehicle is pushed by the ground, lying on its back after a
tip-over it is not flying, and across an EKF position jump the "motion" is the estimator's, not the
vehicle's: none of that is in the twin's dynamics, its errors there say nothing about the vehicle's health,
and an evolution fine-tuned on them teaches the twin ground contact. The decision itself is the state
level's :class:`mdk_mav.state.segments.AirborneGate` (one place: training excludes the same samples);
this module keeps the twin's view of it, a bool plus the reason.

It assumes the vehicle lands at about the height it took off from; on a landing site lower than the
take-off point the gate opens late (only once the motors idle), on a higher one early.
"""

from __future__ import annotations

import numpy as np

from mdk_mav.state.segments import AIRBORNE, AirborneGate

# From the end of the state, so every motor of any frame is checked: N motors, then x y z roll pitch yaw.
MOTORS = slice(0, -6)
Z = -4


def is_idle(x: np.ndarray, idle: float) -> bool:
    return bool(np.max(x[MOTORS]) <= idle)


def on_ground(x: np.ndarray, ground_z: float | None, idle: float, height_m: float) -> bool:
    """Pure form of the idle / near-ground part of the gate for one state x (N + 6,) and the NED z of the
    last idle sample (or None)."""
    if is_idle(x, idle):
        return True
    return ground_z is not None and (ground_z - float(x[Z])) < height_m  # NED: height = ground_z - z


class GroundGate(AirborneGate):
    """``update(x, dt) -> True`` when sample x is not nominal airborne flight; ``reason`` says why
    (mdk_mav.state.segments labels), None when it is airborne."""

    reason: str | None = None

    def update(self, x: np.ndarray, dt: float | None = None) -> bool:  # type: ignore[override]
        label = super().update(x, dt)
        self.reason = None if label == AIRBORNE else label
        return self.reason is not None
