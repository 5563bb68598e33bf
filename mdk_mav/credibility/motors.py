"""Which motor (issue 21 item 5): the mixer of the frame and a locator from the direction of a torque.

The mixer is ArduPilot's (``mdk_mav.geometry``): motor i's output moves roll, pitch and yaw by its factors
b_i = (-sin a_i, cos a_i, +-1). A motor that gives less thrust than commanded is answered by the
autopilot with more output on it, so the outputs' differential against their healthy level, projected
through the mixer (``wrench``), points along +b_i - on any frame: with N > 4 motors the autopilot spreads
the correction over all of them, but the wrench of that spread is still b_i. The torque the weak motor
leaves unbalanced (a twin's roll / pitch / yaw residual) points the other way, along -b_i.

``locate(v, noise, geom, source)`` scores each motor i as the hypothesis "v = a b_i + noise, a >= 0"
(source "output"; -b_i for "residual"): its Gaussian log-likelihood with the best a, in units of the
evidence's noise per channel; the confidence is the posterior of the best motor with equal priors. It
says "cannot tell" (motor None) when the evidence is within ``min_strength`` noise units of nothing, or
no motor reaches ``min_confidence`` - e.g. on a quad X a roll bias alone fits front-right and rear-right
equally. ``OutputDifferential`` keeps the recent wrench differential of a flight for the locator;
``credibility.thrust`` puts the detector and the locator together.
"""

from __future__ import annotations

import math
from bisect import bisect_left
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from mdk_mav.credibility.bias import window_means
from mdk_mav.geometry import FrameGeometry

AXES = ("roll", "pitch", "yaw")
# noise units: weaker evidence names no motor. The locator speaks after a detector has alarmed, so it
# only has to tell which motor, not whether: 2 (CUAV 2026-12-23: the damaged hover's differential sits at
# 2.8-3.1 noise units 6-10 s after take-off with motor 1 at 94-96 %; 3 left it unnamed for 4 s)
MIN_STRENGTH = 2.0
MIN_CONFIDENCE = 0.5


def mixer(geom: FrameGeometry) -> np.ndarray:
    """(4, N): rows thrust (1), roll, pitch, yaw factors of motors 1..N (AP_MotorsMatrix, unnormalized)."""
    return np.array([[1.0] * geom.n_motors, [m.roll for m in geom.motors], [m.pitch for m in geom.motors],
                     [m.yaw for m in geom.motors]])


def wrench(u, geom: FrameGeometry) -> np.ndarray:
    """Motor outputs (..., N), any units (the state's 0..1 fractions) -> (..., 3) roll, pitch, yaw demand
    they make through the mixer (the thrust row is left out: it is the collective, not an asymmetry)."""
    return np.asarray(u, dtype=float) @ mixer(geom)[1:].T


def signatures(geom: FrameGeometry, source: str = "output") -> np.ndarray:
    """(N, 3): the direction each motor's thrust loss moves ``source``: "output" (the wrench of the
    autopilot's output differential, +b_i) or "residual" (the unbalanced torque, -b_i)."""
    if source not in ("output", "residual"):
        raise ValueError(f"source must be 'output' or 'residual', got {source!r}")
    b = mixer(geom)[1:].T
    return b if source == "output" else -b


@dataclass(frozen=True)
class Location:
    motor: int | None  # ArduPilot motor number; None = cannot tell
    position: str | None  # "front-right", ...
    confidence: float  # posterior of the named motor (of the best one when None)
    posterior: tuple[float, ...]  # per motor 1..N
    strength: float  # |evidence| in noise units
    amplitude: float  # the fitted a of the named (best) motor, the evidence's units

    def text(self) -> str:
        """"motor 1 (front-right) 80%" or "motor ?" (fits a STATUSTEXT with "thrust low " before it)."""
        if self.motor is None:
            return "motor ?"
        return f"motor {self.motor} ({self.position}) {min(99, int(round(100 * self.confidence)))}%"

    def to_dict(self) -> dict:
        return {"motor": self.motor, "position": self.position, "confidence": round(self.confidence, 4),
                "posterior": [round(p, 4) for p in self.posterior], "strength": round(self.strength, 3),
                "amplitude": self.amplitude}


def locate(v, noise, geom: FrameGeometry, source: str = "output", axes: tuple[str, ...] = AXES,
           min_strength: float = MIN_STRENGTH, min_confidence: float = MIN_CONFIDENCE) -> Location:
    """The motor whose thrust loss best explains ``v`` (len(axes) values along ``axes``, e.g. the mean
    wrench differential against the healthy level), ``noise`` its std per axis (> 0)."""
    sig = _signature_rows(geom, source, tuple(axes))
    nz = [float(x) for x in np.asarray(noise, dtype=float).ravel()]
    w = [float(x) / n for x, n in zip(np.asarray(v, dtype=float).ravel(), nz, strict=True)]
    ww = sum(x * x for x in w)
    loglik, amp = [], []
    for row in sig:  # plain floats: N <= 8 motors x 3 axes, called while an alarm is on
        s_ = [x / n for x, n in zip(row, nz, strict=True)]
        ss = sum(x * x for x in s_)
        ws = sum(x * y for x, y in zip(s_, w, strict=True))
        a = max(ws, 0.0) / ss if ss > 0 else 0.0
        amp.append(a)
        loglik.append(-0.5 * (ww - 2.0 * a * ws + a * a * ss))  # |w - a s|^2 with the best a >= 0
    top = max(loglik)
    e = [math.exp(x - top) for x in loglik]
    p = [x / sum(e) for x in e]
    best = max(range(len(p)), key=p.__getitem__)
    strength = math.sqrt(ww)
    named = strength >= min_strength and p[best] >= min_confidence and amp[best] > 0
    m = geom.motors[best]
    return Location(m.number if named else None, m.position if named else None, p[best], tuple(p), strength,
                    amp[best])


@lru_cache(maxsize=64)
def _signature_rows(geom: FrameGeometry, source: str, axes: tuple[str, ...]) -> tuple[tuple[float, ...], ...]:
    idx = [AXES.index(a) for a in axes]
    return tuple(tuple(float(x) for x in row[idx]) for row in signatures(geom, source))


# ------------------------------------------------------------------------------------- output differential


WINDOWS_S = (1.0, 3.0, 10.0, 30.0)


@dataclass(frozen=True)
class OutputLevel:
    """The healthy level of the outputs' wrench: its mean, and the std of its means over ``windows`` s on
    healthy flights around that mean (which holds the flight-to-flight spread: CG, wind, battery); the
    locator's noise for evidence averaged over T s is that spread at T (``noise``)."""

    mean: tuple[float, float, float]
    windows: tuple[float, ...]
    window_std: tuple[tuple[float, float, float], ...]  # per window

    def noise(self, span_s: float) -> np.ndarray:
        """The spread of span_s-second means: log-log interpolation between the windows, clamped."""
        std = np.asarray(self.window_std, dtype=float)
        if len(self.windows) == 1 or span_s <= self.windows[0]:
            return std[0]
        if span_s >= self.windows[-1]:
            return std[-1]
        x = np.log(np.asarray(self.windows))
        return np.exp([np.interp(np.log(span_s), x, np.log(std[:, c])) for c in range(std.shape[1])])

    def to_meta(self) -> dict:
        return {"mean": list(self.mean), "windows": list(self.windows),
                "window_std": [list(s) for s in self.window_std]}

    @classmethod
    def from_meta(cls, d: dict) -> OutputLevel:
        return cls(tuple(float(x) for x in d["mean"]), tuple(float(x) for x in d["windows"]),
                   tuple(tuple(float(x) for x in s) for s in d["window_std"]))


def output_level(series: list[tuple[np.ndarray, np.ndarray]], geom: FrameGeometry,
                 windows: tuple[float, ...] = WINDOWS_S) -> OutputLevel:
    """From healthy flights [(t, U)] (U (n, N) motor outputs, NaN rows = not airborne); windows with
    fewer than two full means on these flights are left out."""
    Ws = [(t, wrench(U, geom)) for t, U in series]
    pooled = np.concatenate([W[np.all(np.isfinite(W), axis=1)] for _, W in Ws])
    if len(pooled) < 2:
        raise ValueError("output level needs healthy airborne samples")
    mean = pooled.mean(axis=0)
    kept, stds = [], []
    for w in windows:
        wm = np.concatenate([window_means(t, W, w) for t, W in Ws])
        if len(wm) >= 2:
            kept.append(float(w))
            spread = np.maximum(np.sqrt(np.mean((wm - mean) ** 2, axis=0)), 1e-9)
            stds.append(tuple(float(x) for x in spread))
    if not kept:
        kept, stds = [0.0], [tuple(float(x) for x in np.maximum(pooled.std(axis=0), 1e-9))]
    return OutputLevel(tuple(float(x) for x in mean), tuple(kept), tuple(stds))


class OutputDifferential:
    """The flight's wrench differential against the healthy level, for the locator, over the last
    ``span_s`` seconds of scored samples (``update(t, u)``; u None = not scored, the history is kept: a
    damaged propeller stays damaged across a gap). Cumulative sums, so the mean since any time is a
    bisection away (the twin may ask every sample while an alarm is on)."""

    def __init__(self, geom: FrameGeometry, level: OutputLevel, span_s: float = 60.0) -> None:
        self.geom, self.level, self.span_s = geom, level, float(span_s)
        self.B = mixer(geom)[1:].T
        self.mean = np.asarray(level.mean, dtype=float)
        self.reset()

    def reset(self) -> None:
        self.times: list[float] = []
        self.cum: list[np.ndarray] = []  # sum of the differential up to and including each sample
        self.first = 0  # samples before it are older than span_s (dropped in blocks)

    def update(self, t: float, u) -> None:
        if u is None or not np.all(np.isfinite(u)):
            return
        w = np.asarray(u, dtype=float) @ self.B - self.mean
        self.times.append(float(t))
        self.cum.append(w if not self.cum else self.cum[-1] + w)
        while self.first < len(self.times) and self.times[self.first] < float(t) - self.span_s:
            self.first += 1
        if self.first > 1024 and self.first > len(self.times) // 2:
            self.times, self.cum = self.times[self.first - 1:], self.cum[self.first - 1:]
            self.first = 1

    def since(self, t0: float | None = None) -> tuple[np.ndarray, float] | None:
        """(mean differential over the samples at or after ``t0`` (None: the longest window), the span
        it covers in s); None without a sample there."""
        n = len(self.times)
        if n - self.first < 1:
            return None
        now = self.times[-1]
        t0 = now - self.level.windows[-1] if t0 is None else max(float(t0), self.times[self.first])
        i = max(bisect_left(self.times, t0, lo=self.first), self.first)
        if i >= n:
            return None
        before = self.cum[i - 1] if i > 0 else np.zeros(3)
        span = now - self.times[i]
        return (self.cum[-1] - before) / (n - i), span

    def locate(self, t0: float | None = None) -> Location | None:
        """The locator on the mean since ``t0``, its noise the healthy spread of means as long as that."""
        got = self.since(t0)
        if got is None:
            return None
        v, span = got
        return locate(v, self.level.noise(span), self.geom, "output")


def thrust_text(loc: Location | None) -> str:
    """The WARNING line of a located thrust asymmetry: "thrust low motor 1 (front-right) 80%"."""
    if loc is None or loc.motor is None:
        return "thrust asymmetry, motor ?"
    return f"thrust low {loc.text()}"


def bearing_deg(v) -> float:
    """Arm angle (deg clockwise from the nose) a roll / pitch output differential points at: +b_i of a
    motor at angle a is (-sin a, cos a)."""
    return math.degrees(math.atan2(-float(v[0]), float(v[1])))
