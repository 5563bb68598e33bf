"""Calibration of the credibility scales on nominal flights the model never trained on.

The question an operator asks is "how often will the GCS warn me for nothing?". So the scales are chosen
on what the alert policy sends (``sinks.gcs.AlertPolicy``: a WARNING when C stays below
``gcs.alert_threshold`` for ``gcs.alert_after_s``), replayed over held-out nominal flights:

    flights = [Flight(name, t, error, error_h, ratio), ...]   # a frozen twin's raw window terms
    res = choose_scales(flights, base, alpha, gcs_cfg, budget_per_h=1.0, margin=1.2)
    res["scales"]   # {"error_scale", "seq_scale", "horizon_scale"}: base x res["factor"]

The three scales move together by one factor f (their ratios are the design's error_k : seq_k :
horizon_error_k). C rises with f, so the factor is a sensitivity dial: ``choose_scales`` takes the
smallest f on a fixed geometric grid such that the flights' false alarms (``false_alarms``: the
WARNINGs, plus one per minute C is below the threshold) stay within
floor(budget x airborne hours) at that f and at every larger one on the grid (the WARNING count need not
be monotone in f: an episode can split in two), times ``margin``. Everything is deterministic: the same
flights give the same scales.

C is recomputed here from the raw window terms the meter averages (they do not depend on the scales),
with the meter's own formula, so the grid costs one vectorised pass per factor and no model call.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

GRID = tuple(2.0 ** (i / 16.0) for i in range(-64, 129))  # 1/16 .. 256 x the base, 4.4 % steps
RED_MINUTE_S = 60.0  # a nominal minute spent below the alert threshold counts as one more false alarm
CONFIDENCE_EVENTS = 3.0  # zero events in T hours bound the rate to 3 / T per hour at 95 % (rule of three)
LARGE_FACTOR = 4.0  # scales grown past this to keep nominal flights quiet: the twin fits them poorly


@dataclass
class Flight:
    """One nominal flight as a frozen twin scored it (per sample; NaN = no verdict: ground, window start)."""

    name: str
    t: np.ndarray
    error: np.ndarray  # raw window one-step Error (normalized units)
    error_h: np.ndarray | None  # raw window H-step Error (combined mode), NaN before it exists
    ratio: np.ndarray  # raw window consistency ratio R
    z_h: np.ndarray | None = None  # per-sample H-step error / its validation mean (the CUSUM's input)
    new_segment: np.ndarray | None = None  # True where the twin's segments start (a CUSUM restarts there)

    @property
    def scored(self) -> np.ndarray:
        return np.isfinite(self.error) & np.isfinite(self.ratio)

    @property
    def hours(self) -> float:
        """Scored (airborne) time: scored samples x the median sample interval."""
        d = np.diff(self.t)
        d = d[d > 0]
        dt = float(np.median(d)) if len(d) else 0.0
        return float(self.scored.sum()) * dt / 3600.0


def credibility_series(f: Flight, alpha: float, error_scale: float, seq_scale: float,
                       horizon_scale: float | None = None) -> np.ndarray:
    """C per sample from the raw terms, the CredibilityMeter's formula: E = Error / error_scale (combined:
    the max with Error_H / horizon_scale where the H-step term exists), S = clip(1 - R / seq_scale),
    C = clip(alpha (1 - min(1, E)) + (1 - alpha) S). NaN where the flight is not scored."""
    e = np.asarray(f.error, dtype=np.float64) / float(error_scale)
    if horizon_scale is not None and f.error_h is not None:
        eh = np.asarray(f.error_h, dtype=np.float64) / float(horizon_scale)
        e = np.where(np.isfinite(eh), np.fmax(e, eh), e)
    s = np.clip(1.0 - np.asarray(f.ratio, dtype=np.float64) / float(seq_scale), 0.0, 1.0)
    c = np.clip(alpha * (1.0 - np.minimum(1.0, np.maximum(e, 0.0))) + (1.0 - alpha) * s, 0.0, 1.0)
    return np.where(f.scored, c, np.nan)


def warning_times(t: np.ndarray, C: np.ndarray, gcs_cfg) -> list[float]:
    """Times of the WARNINGs the alert policy sends on this C series (no evolution: a frozen twin)."""
    from mdk_mav.sinks.gcs import WARNING, AlertPolicy

    C = np.asarray(C, dtype=np.float64)
    if not np.any(C < float(gcs_cfg.alert_threshold)):  # never below: nothing to send, skip the loop
        return []
    pol = AlertPolicy(gcs_cfg)
    out = []
    for tk, ck in zip(np.asarray(t, dtype=float).tolist(), C.tolist(), strict=True):
        for sev, _text in pol.update(tk, None if not math.isfinite(ck) else ck):
            if sev == WARNING:
                out.append(tk)
    return out


def false_alarms(t: np.ndarray, C: np.ndarray, gcs_cfg) -> int:
    """False alarms on a nominal flight: each WARNING, plus one for every full ``RED_MINUTE_S`` C spends
    below the alert threshold. The policy warns once per episode, so without the second part a C that
    never comes back (the GCS red all flight) would count as one alarm only."""
    t = np.asarray(t, dtype=np.float64)
    C = np.asarray(C, dtype=np.float64)
    below = C < float(gcs_cfg.alert_threshold)  # NaN compares False
    if not below.any():
        return 0
    d = np.diff(t)
    d = d[d > 0]
    dt = float(np.median(d)) if len(d) else 0.0
    return len(warning_times(t, C, gcs_cfg)) + int(float(below.sum()) * dt // RED_MINUTE_S)


def allowed_alarms(budget_per_h: float, hours: float) -> int:
    """False WARNINGs the budget allows on ``hours`` of nominal flight (rounded down: 0.9 allowed is 0)."""
    return int(math.floor(float(budget_per_h) * float(hours) + 1e-9))


def evidence_note(budget_per_h: float, hours: float, flights: int) -> str | None:
    """What the held-out time cannot show, in words; None when it is enough. Zero alarms in T hours only
    bound the rate to 3 / T per hour (95 %): below the budget that needs T >= 3 / budget hours."""
    need = CONFIDENCE_EVENTS / float(budget_per_h)
    notes = []
    if hours < need:
        notes.append(f"{hours:.2f} held-out airborne hours are too few to show a false-alarm rate of "
                     f"{budget_per_h:g} per hour (no alarm in {hours:.2f} h only bounds it to "
                     f"{CONFIDENCE_EVENTS / max(hours, 1e-9):.1f} per hour at 95 %); log about "
                     f"{need - hours:.1f} more hours of nominal flight and run `mdk-mav calibrate`")
    if flights < 2:
        notes.append("one held-out flight: the calibration sees one day's conditions only (weak)")
    return "; ".join(notes) or None


def alarms_at(flights: list[Flight], factor: float, base: dict, alpha: float, gcs_cfg) -> dict[str, int]:
    hs = base.get("horizon_scale")
    return {f.name: false_alarms(f.t, credibility_series(
        f, alpha, base["error_scale"] * factor, base["seq_scale"] * factor,
        None if hs is None else hs * factor), gcs_cfg) for f in flights}


def choose_factor(flights: list[Flight], base: dict, alpha: float, gcs_cfg, allowed: int,
                  grid: tuple[float, ...] = GRID) -> float:
    """The smallest grid factor at which the flights' total WARNINGs are <= ``allowed`` there and at every
    larger grid factor; the largest grid factor when none qualifies (the caller says so)."""
    best = grid[-1]
    for fac in sorted(grid, reverse=True):
        if sum(alarms_at(flights, fac, base, alpha, gcs_cfg).values()) > allowed:
            break
        best = fac
    return best


def choose_scales(flights: list[Flight], base: dict, alpha: float, gcs_cfg, budget_per_h: float,
                  margin: float = 1.2, grid: tuple[float, ...] = GRID) -> dict:
    """The calibration result: factor, scales, and the evidence (flights, hours, alarms at the chosen
    scales and at the base ones, allowed, notes). ``base``: the model's k x validation-level scales
    (``error_scale``, ``seq_scale``, ``horizon_scale`` or None)."""
    if not flights:
        raise ValueError("calibration needs at least one nominal flight")
    hours = sum(f.hours for f in flights)
    allowed = allowed_alarms(budget_per_h, hours)
    fac0 = choose_factor(flights, base, alpha, gcs_cfg, allowed, grid)
    factor = fac0 * float(margin)
    at = alarms_at(flights, factor, base, alpha, gcs_cfg)
    notes = []
    if fac0 >= grid[-1] and sum(alarms_at(flights, grid[-1], base, alpha, gcs_cfg).values()) > allowed:
        notes.append(f"no scale up to {grid[-1]:g} x the base meets the budget on these flights: the twin "
                     "does not fit them (retrain on this vehicle's flights)")
    elif fac0 > LARGE_FACTOR:
        notes.append(f"the scales had to grow {fac0:.1f} x their validation-level values to keep these "
                     "flights quiet: the twin fits them much worse than its validation windows, so C will be "
                     "slow to flag a fault (retrain on more of this vehicle's flights)")
    note = evidence_note(budget_per_h, hours, len(flights))
    if note:
        notes.append(note)
    hs = base.get("horizon_scale")
    return {
        "factor": float(factor),
        "factor_unmargined": float(fac0),
        "margin": float(margin),
        "scales": {"error_scale": float(base["error_scale"] * factor),
                   "seq_scale": float(base["seq_scale"] * factor),
                   "horizon_scale": None if hs is None else float(hs * factor)},
        "base_scales": {k: (None if v is None else float(v)) for k, v in base.items()},
        "flights": [f.name for f in flights],
        "airborne_hours": float(hours),
        "budget_per_h": float(budget_per_h),
        "allowed": int(allowed),
        "alarms": {k: int(v) for k, v in at.items()},
        "alarms_at_base": {k: int(v) for k, v in alarms_at(flights, 1.0, base, alpha, gcs_cfg).items()},
        "notes": notes,
    }


# ------------------------------------------------------------------------------------- the CUSUM detector

CUSUM_K = 2.0  # reference: 2 x the H-step validation mean (bench/operator.py: k 0.08 of a 25 x level scale)
H_GRID = tuple(2.0 ** (i / 8.0) for i in range(-16, 97))  # 0.25 .. 4096 validation means


def cusum_alarms(f: Flight, k: float, h: float) -> int:
    """Alarm episodes of the twin's CUSUM on ``f.z_h`` (detector.alarm_episodes: what live sends)."""
    from mdk_mav.credibility import detector

    on = detector.alarm_episodes(f.z_h, k, h, f.new_segment)[1]
    return int(np.count_nonzero(on[1:] & ~on[:-1]) + (1 if len(on) and on[0] else 0))


def choose_cusum(flights: list[Flight], allowed: int, margin: float, k: float = CUSUM_K,
                 grid: tuple[float, ...] = H_GRID) -> dict | None:
    """The CUSUM's threshold h on the same flights and budget as the scales: the smallest grid h with at
    most ``allowed`` alarm episodes there and at every larger h, times ``margin``; None without H-step
    residuals (horizon 1, replace mode)."""
    fl = [f for f in flights if f.z_h is not None]
    if not fl:
        return None
    best = grid[-1]
    for h in sorted(grid, reverse=True):
        if sum(cusum_alarms(f, k, h) for f in fl) > allowed:
            break
        best = h
    h = best * float(margin)
    return {"channel": "H-step error / its validation mean, per sample", "k": float(k), "h": float(h),
            "alarms": {f.name: cusum_alarms(f, k, h) for f in fl}}
