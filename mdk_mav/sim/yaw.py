"""Yaw profiles of a trajectory piece, and the smooth ramps the pieces share (ENU yaw, counter-clockwise
from east, unwrapped)."""

from __future__ import annotations

import math

import numpy as np


def smoothstep(s: float) -> tuple[float, float, float]:
    """Quintic 0 -> 1 on s in [0, 1] with zero 1st/2nd derivative at both ends: (value, d/ds, d2/ds2)."""
    if s <= 0.0:
        return 0.0, 0.0, 0.0
    if s >= 1.0:
        return 1.0, 0.0, 0.0
    return (
        s**3 * (10 - 15 * s + 6 * s * s),
        30 * s * s * (1 - s) ** 2,
        60 * s * (1 - s) * (1 - 2 * s),
    )


def envelope(tau: float, T: float, ramp: float) -> tuple[float, float, float]:
    """Ramps 0 -> 1 over ``ramp`` seconds, holds, ramps back to 0 at T: (value, d/dt, d2/dt2)."""
    if tau < T / 2:
        v, d1, d2 = smoothstep(tau / ramp)
        return v, d1 / ramp, d2 / ramp**2
    v, d1, d2 = smoothstep((T - tau) / ramp)
    return v, -d1 / ramp, d2 / ramp**2


def trapezoid_angle(tau: float, T: float, rate: float, ramp: float) -> tuple[float, float]:
    """Angle and rate of a spin at ``rate`` with linear rate ramps of ``ramp`` s at both ends."""
    ramp = min(ramp, T / 2)
    if tau <= 0:
        return 0.0, 0.0
    if tau >= T:
        return rate * (T - ramp), 0.0
    if tau < ramp:
        return rate * tau * tau / (2 * ramp), rate * tau / ramp
    if tau <= T - ramp:
        return rate * (ramp / 2 + tau - ramp), rate
    rem = T - tau
    return rate * (T - ramp) - rate * rem * rem / (2 * ramp), rate * rem / ramp


class YawProfile:
    """Yaw offset from the piece's start yaw: update(tau, v_enu) -> (delta_yaw, yaw_rate)."""

    kind = "hold"

    def __init__(self, T: float):
        self.T = T

    def update(self, tau: float, vel: np.ndarray) -> tuple[float, float]:
        return 0.0, 0.0

    def params(self) -> dict:
        return {"mode": self.kind}


class SpinYaw(YawProfile):
    kind = "spin"

    def __init__(self, T: float, rate: float, ramp: float = 2.0):
        super().__init__(T)
        self.rate, self.ramp = rate, ramp

    def update(self, tau, vel):
        return trapezoid_angle(tau, self.T, self.rate, self.ramp)

    def params(self):
        return {"mode": self.kind, "rate_rad_s": round(self.rate, 4)}


class SineYaw(YawProfile):
    kind = "sine"

    def __init__(self, T: float, amp: float, freq_hz: float, ramp: float = 3.0):
        super().__init__(T)
        self.amp, self.w, self.ramp = amp, 2 * math.pi * freq_hz, min(ramp, T / 3)

    def update(self, tau, vel):
        e, de, _ = envelope(tau, self.T, self.ramp)
        s, c = math.sin(self.w * tau), math.cos(self.w * tau)
        return self.amp * e * s, self.amp * (de * s + e * self.w * c)

    def params(self):
        return {"mode": self.kind, "amp_rad": round(self.amp, 4), "freq_hz": round(self.w / (2 * math.pi), 4)}


class ForwardYaw(YawProfile):
    """Turns the nose towards the direction of travel, rate limited (ArduPilot's 'face next waypoint').

    Stateful: relies on tau increasing, which the physics loop guarantees.
    """

    kind = "forward"

    def __init__(self, T: float, start_yaw: float, rate_max: float = 1.2, gain: float = 1.5):
        super().__init__(T)
        self.start_yaw, self.rate_max, self.gain = start_yaw, rate_max, gain
        self._tau = 0.0
        self._delta = 0.0

    def update(self, tau, vel):
        dt = tau - self._tau
        if dt < 0:  # re-evaluated from the start: restart the integrator
            self._tau, self._delta, dt = 0.0, 0.0, tau
        rate = 0.0
        if math.hypot(vel[0], vel[1]) > 0.3:
            heading = math.atan2(vel[1], vel[0])
            err = (heading - (self.start_yaw + self._delta) + math.pi) % (2 * math.pi) - math.pi
            rate = max(-self.rate_max, min(self.rate_max, self.gain * err))
        self._delta += rate * dt
        self._tau = tau
        return self._delta, rate

    def params(self):
        return {"mode": self.kind, "rate_max_rad_s": self.rate_max}
