"""Sequential change detectors on the twin's scaled residuals: small pure functions over numpy series.

C is a windowed mean, so a step change in the residual shows in C only once it fills a good part of
the window, and the alert policy then waits ``gcs.alert_after_s`` more. A CUSUM accumulates the excess
of every sample over a reference level ``k`` and alarms when the sum reaches ``h``: for a jump of size
d > k it alarms after about h / (d - k) samples, and it forgets nominal spikes at the rate k - z.

    S = cusum(z, k)                 # z: per-sample scaled residual (NaN = not scored: ground, gap)
    on = alarm(S, h)                # True from S >= h until S falls back to 0 (hysteresis, no flapping)
    h = zero_alarm_threshold([S_nominal_1, ...])   # the smallest h that never fires on those flights

These only compute. The twin runs its detectors one sample at a time through one small interface,
:class:`Detector` (the twin's CUSUM below, ``credibility.thrust.ThrustDetector``,
``credibility.events.EventRules``); ``twin/detectors.py`` feeds them and ``twin/alerts.py`` turns their
findings into what the operator is told.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Protocol, runtime_checkable

import numpy as np

from mdk_mav.credibility.finding import make_finding


@runtime_checkable
class Detector(Protocol):
    """A change detector, River-style, one sample at a time (times in seconds, so a hold or an onset means
    the same at 10 Hz as at 50 Hz):

        on = det.update(t, ...)   # True while the alarm is on; what follows t is the detector's input
        det.evidence              # float, 1.0 = at the threshold
        det.reset()               # forget everything (a new flight, a take-off)
        det.finding()             # None, or the finding dict of credibility.finding while / after an alarm
    """

    @property
    def evidence(self) -> float: ...

    def update(self, t: float, *args, **kwargs) -> bool: ...

    def reset(self) -> None: ...

    def finding(self) -> dict | None: ...


def scaled_residual(e1: np.ndarray, error_scale: float, e_h: np.ndarray | None = None,
                    horizon_scale: float | None = None) -> np.ndarray:
    """Per-sample version of C's Error term: max(||e|| / error_scale, ||e_H|| / horizon_scale), so the
    detector and C read the residuals in the same units (C < gamma = 0.9 near a window mean of 0.2 when
    S = 1). A missing H-step error (NaN, or no H-step term) leaves the one-step part alone."""
    z = np.asarray(e1, dtype=np.float64) / float(error_scale)
    if e_h is None or horizon_scale is None:
        return z
    zh = np.asarray(e_h, dtype=np.float64) / float(horizon_scale)
    out = np.where(np.isfinite(zh), np.fmax(z, zh), z)
    return out


def cusum(z: np.ndarray, k: float, reset: np.ndarray | None = None) -> np.ndarray:
    """One-sided CUSUM S_t = max(0, S_{t-1} + z_t - k) with S_{-1} = 0.

    A non-finite z_t (a sample the twin does not score) gives S_t = NaN and restarts the sum from 0, so
    evidence never joins across the ground gate or a gap; ``reset`` (bool, same length) restarts it at
    the marked samples too (before adding z_t)."""
    z = np.asarray(z, dtype=np.float64)
    out = np.empty(len(z))
    s = 0.0
    rs = np.zeros(len(z), dtype=bool) if reset is None else np.asarray(reset, dtype=bool)
    for i, v in enumerate(z.tolist()):
        if rs[i]:
            s = 0.0
        if not np.isfinite(v):
            s = 0.0
            out[i] = np.nan
            continue
        s = max(0.0, s + v - k)
        out[i] = s
    return out


def alarm(S: np.ndarray, h: float, release: float = 0.0) -> np.ndarray:
    """Alarm state: on when S >= h, off again once S <= ``release`` (0: the CUSUM has forgotten the
    episode); NaN (not scored) is off and ends the episode."""
    S = np.asarray(S, dtype=np.float64)
    out = np.zeros(len(S), dtype=bool)
    on = False
    for i, v in enumerate(S.tolist()):
        if not np.isfinite(v):
            on = False
        elif on:
            on = v > release
        else:
            on = v >= h
        out[i] = on
    return out


def zero_alarm_threshold(stats: Iterable[np.ndarray], margin: float = 1.05, floor: float = 1e-9) -> float:
    """The threshold h that gives no alarm on any of ``stats`` (CUSUM series of nominal flights): their
    largest value times ``margin`` (> 1: a strict inequality with some room), at least ``floor``."""
    peak = 0.0
    for s in stats:
        s = np.asarray(s, dtype=np.float64)
        s = s[np.isfinite(s)]
        if len(s):
            peak = max(peak, float(s.max()))
    return max(peak * float(margin), float(floor))


def first_alarm(t: np.ndarray, on: np.ndarray, after: float = -np.inf) -> float | None:
    """Time of the first sample at or after ``after`` where the alarm turns on (or is on), else None."""
    t = np.asarray(t, dtype=np.float64)
    hit = np.flatnonzero(np.asarray(on, dtype=bool) & (t >= after))
    return float(t[hit[0]]) if len(hit) else None


def cusum_alarm(channels: Iterable[tuple[np.ndarray, float, float]], reset: np.ndarray | None = None
                ) -> np.ndarray:
    """Alarm of several CUSUMs at once: ``channels`` = (z, k, h) each (e.g. the one-step and the H-step
    residual, whose nominal levels differ); on while any of them is on. No channel: never on."""
    out = None
    for z, k, h in channels:
        on = alarm(cusum(z, k, reset), h)
        out = on if out is None else (out | on)
    return np.zeros(0, dtype=bool) if out is None else out


class Cusum:
    """The twin's detector on the size of its H-step error, one sample at a time: ``alarm(cusum(z, k), h)``
    with one change - while the alarm is on, S is capped at h, so an episode ends within h / k samples of
    a twin that agrees again instead of working off however far a long mismatch had driven S (on a real
    flight the twin could not fit, S reached 7 x h and would have held the alarm, and the failed
    evolutions counted towards CRITICAL, for minutes). The onset of an alarm is the uncapped CUSUM's.

        det = Cusum(k, h)
        on = det.update(t, z)   # z: the H-step error / its validation mean; None / NaN: not scored ->
                                # the sum restarts, the alarm is off (the last finding is kept)
        det.finding()           # "dynamics changed: H-step error 3.1x": the error's mean since the run
                                # that crossed h left 0, in validation means

    A :class:`Detector`. ``alarm_episodes`` is the same over a series (calibration)."""

    kind = "dynamics_changed"

    def __init__(self, k: float, h: float, release: float = 0.0) -> None:
        if not (np.isfinite(k) and np.isfinite(h) and h > 0):
            raise ValueError(f"CUSUM needs a finite k and h > 0, got k={k}, h={h}")
        self.k, self.h, self.release = float(k), float(h), float(release)
        self.reset()

    def reset(self) -> None:
        self._restart()
        self._finding: dict | None = None

    def _restart(self) -> None:
        self.s = 0.0
        self.s_free = 0.0  # S without the cap: how far past h the evidence went (``evidence_uncapped``)
        self.on = False
        self._run_t: float | None = None  # when the current run of S > 0 began
        self._run_sum, self._run_n = 0.0, 0

    @property
    def evidence(self) -> float:
        return self.s / self.h

    @property
    def evidence_uncapped(self) -> float:
        return self.s_free / self.h

    def finding(self) -> dict | None:
        return self._finding

    def update(self, t: float, z: float | None) -> bool:
        if z is None or not math.isfinite(z):
            self._restart()
            return False
        z = float(z)
        if self.s == 0.0:
            self._run_t, self._run_sum, self._run_n = float(t), 0.0, 0
        self.s = max(0.0, self.s + z - self.k)
        self.s_free = max(0.0, self.s_free + z - self.k)
        self._run_sum += z
        self._run_n += 1
        was = self.on
        self.on = self.s > self.release if self.on else self.s >= self.h
        if self.on:
            self.s = min(self.s, self.h)
            if not was:
                mean = self._run_sum / self._run_n
                self._finding = make_finding(self.kind, f"dynamics changed: H-step error {mean:.1f}x",
                                             self._run_t, {"mean_z": mean, "k": self.k, "h": self.h,
                                                           "samples": self._run_n})
        return self.on


def alarm_episodes(z: np.ndarray, k: float, h: float, reset: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(S, on) of ``Cusum(k, h)`` over a series, restarted where ``reset`` is True; S is NaN where z is."""
    z = np.asarray(z, dtype=np.float64)
    rs = np.zeros(len(z), dtype=bool) if reset is None else np.asarray(reset, dtype=bool)
    c = Cusum(k, h)
    S = np.full(len(z), np.nan)
    on = np.zeros(len(z), dtype=bool)
    for i, v in enumerate(z.tolist()):
        if rs[i]:
            c.reset()
        on[i] = c.update(float(i), v)
        if np.isfinite(v):
            S[i] = c.s
    return S, on
