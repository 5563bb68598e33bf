"""Airborne segmentation: which samples are nominal airborne flight, and why the others are not.

A real log holds much that is not the twin's dynamics: disarmed time and ground idle, take-off and
landing (the ground pushes the vehicle), a tip-over at touchdown (the vehicle lying on its back, motors
still spinning), EKF resets and GPS glitches (the position jumping by hundreds of metres in one sample).
Each grid sample gets one label:

* ``airborne`` - scored by the twin and used for training;
* ``idle`` - every motor output (scaled 0..1) <= ``idle``: disarmed, or spinning down after touchdown;
* ``near_ground`` - less than ``height_m`` above the NED z at which the motors were last idle (take-off,
  landing). Unknown before the first idle sample (the daemon started in flight): not near ground. The
  first idle sample sets that ground height; a later one moves it only once the motors have idled for
  ``GROUND_IDLE_S`` (a landing): a throttle cut in flight is not the ground (2026-12-23: on the Erle flight
  6-11-2014_GPS_issues1 half a second of idle motors at 5.5 m made 54 s of the flight "near ground");
* ``tipped`` - tilt (the angle between body z and vertical) above ``max_tilt_deg`` with the motors running;
  it stays ``tipped`` until the motors idle or the log has a gap (a vehicle on its back does not right
  itself while the motors run);
* ``position_jump`` - the position moved faster than ``max_speed_m_s`` since the previous sample (an EKF
  reset or a GPS glitch; no multirotor here does 30 m/s), and ``jump_hold_s`` after the last such jump so
  the twin's history window does not straddle it.

Labels are decided from the state alone, sample by sample (:class:`AirborneGate`), so a replayed log and
the live link agree; the twin's ground gate is this gate. Training adds a look-back that a live gate cannot
have: ``margin_s`` before a tip-over or a jump is also excluded (:func:`training_mask`), so the seconds of a
vehicle already falling over do not teach the twin that falling over is nominal.

Samples the assembler rejected (gaps, implausible values) never reach the grid; they are counted by the
assembler by reason, these labels count the grid samples.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np

AIRBORNE = "airborne"
IDLE = "idle"
NEAR_GROUND = "near_ground"
TIPPED = "tipped"
JUMP = "position_jump"
REASONS = (IDLE, NEAR_GROUND, TIPPED, JUMP)  # the exclusion reasons, in the order they are checked
GROUND_IDLE_S = 1.0  # idle this long moves the ground height (a landing), a shorter idle does not


def tilt(roll: float, pitch: float) -> float:
    """Angle (rad) between the body z axis and the vertical: acos(cos roll * cos pitch)."""
    c = math.cos(roll) * math.cos(pitch)
    return math.acos(max(-1.0, min(1.0, c)))


class AirborneGate:
    """``update(x, dt) -> label`` for one state sample ``x`` (N motors, x y z, roll pitch yaw) ``dt`` s after
    the previous one (None = after a gap: no speed check). ``enabled=False`` labels everything airborne."""

    def __init__(self, idle: float = 0.12, height_m: float = 0.5, max_tilt_deg: float = 60.0,
                 max_speed_m_s: float = 30.0, jump_hold_s: float = 1.0, enabled: bool = True) -> None:
        self.idle = float(idle)
        self.height_m = float(height_m)
        self.max_tilt = math.radians(float(max_tilt_deg))
        self.max_speed = float(max_speed_m_s)
        self.jump_hold_s = float(jump_hold_s)
        self.enabled = bool(enabled)
        self.ground_z: float | None = None  # NED z of the last idle sample: the take-off / landing point
        self._tipped = False
        self._prev: tuple[float, float, float] | None = None
        self._since_jump: float | None = None  # s since the last position jump, None = none recent
        self._idle_s = 0.0  # how long the motors have idled, for moving ground_z

    @classmethod
    def from_config(cls, ccfg) -> AirborneGate:
        """From the credibility section (ground_gate, ground_idle, ground_height_m, max_tilt_deg, ...)."""
        return cls(ccfg.ground_idle, ccfg.ground_height_m, ccfg.max_tilt_deg, ccfg.max_speed_m_s,
                   ccfg.jump_hold_s, ccfg.ground_gate)

    def forget_motion(self) -> None:
        """After a gap: the next sample's speed is unknown, and a tip-over is decided afresh (onboard logs
        stop while disarmed: the vehicle was set upright in the gap). The take-off point is kept."""
        self._prev = None
        self._tipped = False

    def update(self, x: np.ndarray, dt: float | None = None) -> str:
        if not self.enabled:
            return AIRBORNE
        v = x.tolist() if isinstance(x, np.ndarray) else list(x)
        px, py, pz, roll, pitch = v[-6], v[-5], v[-4], v[-3], v[-2]
        jumped = False
        if self._prev is not None and dt is not None and dt > 0:
            d = math.dist(self._prev, (px, py, pz))
            jumped = d / dt > self.max_speed
        self._prev = (px, py, pz)
        if jumped:
            self._since_jump = 0.0
        elif self._since_jump is not None and dt is not None:
            self._since_jump += dt
            if self._since_jump > self.jump_hold_s:
                self._since_jump = None
        if max(v[:-6]) <= self.idle:
            self._idle_s += dt if dt is not None and self._idle_s > 0 else 1e-9
            if math.isfinite(pz) and (self.ground_z is None or self._idle_s >= GROUND_IDLE_S - 1e-6):
                self.ground_z = pz
            self._tipped = False
            return IDLE
        self._idle_s = 0.0
        if self._tipped or tilt(roll, pitch) > self.max_tilt:
            self._tipped = True
            return TIPPED
        if self._since_jump is not None:
            return JUMP
        if self.ground_z is not None and (self.ground_z - pz) < self.height_m:  # NED: height = ground_z - z
            return NEAR_GROUND
        return AIRBORNE


def label_segment(t: np.ndarray, X: np.ndarray, gate: AirborneGate) -> np.ndarray:
    """Labels (object array of str) of one segment's samples, the gate carried over from earlier ones."""
    gate.forget_motion()
    out = np.empty(len(X), dtype=object)
    prev = None
    for k in range(len(X)):
        out[k] = gate.update(X[k], None if prev is None else float(t[k] - prev))
        prev = t[k]
    return out


def label_series(segments, gate: AirborneGate) -> list[np.ndarray]:
    """Labels per segment of a whole flight (segments in time order share one gate)."""
    return [label_segment(s.t, s.X, gate) for s in segments]


def training_mask(labels: np.ndarray, rate_hz: float, margin_s: float) -> np.ndarray:
    """True where a sample is nominal airborne flight to train on: airborne, and not within ``margin_s``
    before a tip-over or a position jump (the look-back a live gate cannot have)."""
    keep = labels == AIRBORNE
    m = int(round(margin_s * rate_hz))
    if m > 0:
        bad = np.flatnonzero(np.isin(labels, (TIPPED, JUMP)))
        for k in bad:  # few: tip-overs and jumps are rare events, loop is fine
            keep[max(0, k - m):k] = False
    return keep


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) index ranges where ``mask`` is True."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    d = np.flatnonzero(np.diff(m.astype(np.int8)))
    return list(zip(d[0::2].tolist(), d[1::2].tolist(), strict=True))


def count(labels_list) -> dict[str, int]:
    """Samples per label over several label arrays: airborne first, then each reason (zeros included)."""
    c = Counter()
    for lab in labels_list:
        c.update(np.asarray(lab, dtype=object).tolist())
    return {k: int(c.get(k, 0)) for k in (AIRBORNE, *REASONS)}


def describe(counts: dict[str, int], rate_hz: float) -> str:
    """One line for a person: airborne time and what was excluded, by reason."""
    def sec(n):
        return n / rate_hz if rate_hz else 0.0

    total = sum(counts.values())
    parts = [f"{k.replace('_', ' ')} {sec(v):.1f} s" for k, v in counts.items() if k != AIRBORNE and v]
    air = counts.get(AIRBORNE, 0)
    return (f"airborne {sec(air):.1f} s of {sec(total):.1f} s"
            + (f"; excluded: {', '.join(parts)}" if parts else ""))
