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

A bad position is not a reason to go blind (issue 22: on the Erle GPS-glitch crashes the gate held out
most of the last seconds, exactly when the autopilot was in trouble): through a position jump the twin
scores the attitude (``partial`` "position_jump", x y z held out), and so it does on a log without a
horizontal position (``no_xy``: ``StateSeries.missing`` has x, y; ``partial`` "no_position", x y held
out). :meth:`GroundGate.masked` holds the positions it leaves out at their last scored value in the
truth and the predictions alike, so the meter, the CUSUM and S see no position error and no position
step there, and the attitude channels as they are.
"""

from __future__ import annotations

import numpy as np

from mdk_mav.state.segments import AIRBORNE, JUMP, AirborneGate

# From the end of the state, so every motor of any frame is checked: N motors, then x y z roll pitch yaw.
MOTORS = slice(0, -6)
Z = -4
XYZ, XY = slice(-6, -3), slice(-6, -4)
NO_POSITION = "no_position"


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
    partial: str | None = None  # scored on attitude only here: "position_jump" | "no_position", None = all
    no_xy: bool = False  # the stream has no horizontal position (StateSeries.missing x, y)

    def update(self, x: np.ndarray, dt: float | None = None) -> bool:  # type: ignore[override]
        label = super().update(x, dt)
        self.partial = None
        if label == JUMP:
            label, self.partial = AIRBORNE, JUMP
        elif label == AIRBORNE and self.no_xy:
            self.partial = NO_POSITION
        self.reason = None if label == AIRBORNE else label
        if self.reason is None and self.partial is None:
            self._hold = np.asarray(x, dtype=float)[XYZ].copy()
        return self.reason is not None

    def masked(self, x: np.ndarray, *preds):
        """(x, *preds) with the positions this sample leaves out (``partial``) set to their last scored
        value (x's own before any); predictions that are None stay None. Rows of any width: the state is
        the first N + 6 values, ``n`` of which are motors."""
        if self.partial is None:
            return (x, *preds)
        hold = getattr(self, "_hold", None)
        out = []
        for v in (x, *preds):
            if v is None:
                out.append(None)
                continue
            v = np.array(v, dtype=float)
            d = len(v) if self._dim is None else self._dim
            pos = np.arange(d - 6, d - 3) if self.partial == JUMP else np.arange(d - 6, d - 4)
            src = hold if hold is not None else np.asarray(x, dtype=float)[d - 6 : d - 3]
            v[pos] = src[: len(pos)]
            out.append(v)
        return tuple(out)

    _dim: int | None = None  # the state's length when rows carry extras after it (the twin sets it)
