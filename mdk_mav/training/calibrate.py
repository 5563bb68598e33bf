"""Calibration of the credibility scales on nominal flights the model never trained on.

The question an operator asks is "how often will the GCS warn me for nothing?". So the scales are chosen
on what the alert policy sends (``twin.alerts.AlertPolicy``: a WARNING when C stays below gamma -
``evolution.gamma``, the one threshold - for ``gcs.alert_after_s``), replayed over held-out nominal flights:

    flights = [Flight(name, t, error, error_h, ratio), ...]   # a frozen twin's raw window terms
    res = choose_scales(flights, base, alpha, cfg, budget_per_h=1.0, margin=1.2)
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

The flights come from the twin itself (the last part of this file): ``nominal_flight`` runs a frozen twin
(``credibility.calibration: off``, the k x validation-level scales, and a huge fixed ``seq_scale`` so that
S = 1 - R / seq_scale never clips and R comes back exactly from the twin's own loop: nothing of the meter
is re-implemented here); ``calibrate_model`` chooses and stores; ``after_training`` is `mdk-mav train`'s
stage, `mdk-mav calibrate` calls ``calibrate_model`` on more flights.

    flight = nominal_flight(model, cfg, segments, name)
    cal = calibrate_model(model, cfg, [flight, ...], method="held-out flights")
    model.meta["calibration"] == cal                          # what the meter reads (credibility/scales.py)

On the same flights and budget (training/detectors.py): the CUSUM's h (``choose_cusum``) and the
thrust-asymmetry test (``calibrate_thrust``: credibility.thrust.calibrate on the twin's one-step roll /
pitch / yaw residual and the motors, stored as cal["detector"]["thrust"]); then, with everything stored,
one more frozen pass of the calibrated twin over each flight gives the flight's scores (twin/scores.py),
kept as cal["verdict"]: what a replayed flight is ranked against ("looks like your healthy ones",
offline/verdict.py).
"""

from __future__ import annotations

import datetime as _dt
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
    U: np.ndarray | None = None  # (n, N) motor outputs, NaN rows where the twin's gate held it out
    R: np.ndarray | None = None  # (n, 3) the twin's one-step roll / pitch / yaw residual x - y_hat (rad)
    segments: list | None = None  # what the twin ran on (the scores' pass replays it)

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


def warning_times(t: np.ndarray, C: np.ndarray, cfg) -> list[float]:
    """Times of the WARNINGs the twin's alert policy sends on this C series (no evolution: a frozen twin)."""
    from mdk_mav.record import WARNING
    from mdk_mav.twin.alerts import replay_policy

    C = np.asarray(C, dtype=np.float64)
    if not np.any(C < float(cfg.evolution.gamma)):  # never below: nothing to send, skip the loop
        return []
    return [tk for tk, sev, _text in replay_policy(t, C, cfg) if sev == WARNING]


def false_alarms(t: np.ndarray, C: np.ndarray, cfg) -> int:
    """False alarms on a nominal flight: each WARNING, plus one for every full ``RED_MINUTE_S`` C spends
    below the alert threshold. The policy warns once per episode, so without the second part a C that
    never comes back (the GCS red all flight) would count as one alarm only."""
    t = np.asarray(t, dtype=np.float64)
    C = np.asarray(C, dtype=np.float64)
    below = C < float(cfg.evolution.gamma)  # NaN compares False
    if not below.any():
        return 0
    d = np.diff(t)
    d = d[d > 0]
    dt = float(np.median(d)) if len(d) else 0.0
    return len(warning_times(t, C, cfg)) + int(float(below.sum()) * dt // RED_MINUTE_S)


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


def alarms_at(flights: list[Flight], factor: float, base: dict, alpha: float, cfg) -> dict[str, int]:
    hs = base.get("horizon_scale")
    return {f.name: false_alarms(f.t, credibility_series(
        f, alpha, base["error_scale"] * factor, base["seq_scale"] * factor,
        None if hs is None else hs * factor), cfg) for f in flights}


def choose_factor(flights: list[Flight], base: dict, alpha: float, cfg, allowed: int,
                  grid: tuple[float, ...] = GRID) -> float:
    """The smallest grid factor at which the flights' total WARNINGs are <= ``allowed`` there and at every
    larger grid factor; the largest grid factor when none qualifies (the caller says so)."""
    best = grid[-1]
    for fac in sorted(grid, reverse=True):
        if sum(alarms_at(flights, fac, base, alpha, cfg).values()) > allowed:
            break
        best = fac
    return best


def choose_scales(flights: list[Flight], base: dict, alpha: float, cfg, budget_per_h: float,
                  margin: float = 1.2, grid: tuple[float, ...] = GRID) -> dict:
    """The calibration result: factor, scales, and the evidence (flights, hours, alarms at the chosen
    scales and at the base ones, allowed, notes). ``base``: the model's k x validation-level scales
    (``error_scale``, ``seq_scale``, ``horizon_scale`` or None)."""
    if not flights:
        raise ValueError("calibration needs at least one nominal flight")
    hours = sum(f.hours for f in flights)
    allowed = allowed_alarms(budget_per_h, hours)
    fac0 = choose_factor(flights, base, alpha, cfg, allowed, grid)
    factor = fac0 * float(margin)
    at = alarms_at(flights, factor, base, alpha, cfg)
    notes = []
    if fac0 >= grid[-1] and sum(alarms_at(flights, grid[-1], base, alpha, cfg).values()) > allowed:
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
        "alarms_at_base": {k: int(v) for k, v in alarms_at(flights, 1.0, base, alpha, cfg).items()},
        "notes": notes,
    }


# ------------------------------------------------------------------------------------- the flights, the stage

_RAW_SEQ_SCALE = 1.0e6  # R of a nominal window is < 100 (min_motion floors the denominator)


def base_scales(model, cfg) -> dict:
    """The model's k x validation-level scales for this credibility config (no calibration applied)."""
    from mdk_mav.credibility.scales import scales_from_model

    sc = scales_from_model(model, cfg.replace("credibility", calibration="off").credibility)
    return {"error_scale": float(sc["error_scale"]), "seq_scale": float(sc["seq_scale"]),
            "horizon_scale": None if sc.get("horizon_scale") is None else float(sc["horizon_scale"])}


def nominal_flight(model, cfg, segments, name: str) -> Flight:
    """One frozen twin pass (evolution off) over ``segments``, as the raw terms calibration needs."""
    from mdk_mav.twin.batch import run_twin

    raw = cfg.replace("credibility", calibration="off", seq_scale=_RAW_SEQ_SCALE, detector="window")
    raw = raw.replace("evolution", enabled=False, background=False)
    run = run_twin(model, raw, segments)
    ratio = (1.0 - run.seq) * _RAW_SEQ_SCALE
    if np.any(run.seq[np.isfinite(run.seq)] <= 0.0):
        raise RuntimeError("calibration: the consistency ratio reached the raw seq_scale")
    U, R = _thrust_inputs(run, int(getattr(model, "n_motors", 4)))
    return Flight(name, run.t, run.error, run.error_h if run.combined else None, ratio,
                  _h_step_residual(model, cfg, segments, run), run.new_segment, U, R, _keep(segments))


def _keep(segments) -> list:
    """The flight's segments as (t, X, E), for the scores' pass (a StateSeries may be one log of many)."""
    segs = getattr(segments, "segments", segments)
    return [(s.t, s.X, getattr(s, "E", None)) if hasattr(s, "X") else tuple(s) for s in segs]


def _thrust_inputs(run, n_motors: int) -> tuple[np.ndarray, np.ndarray]:
    """What the twin hands its thrust test per sample: the motors where its gate says airborne (NaN rows
    elsewhere) and its one-step roll / pitch / yaw residual where it scored the sample (NaN elsewhere)."""
    X = np.asarray(run.x, dtype=float)
    air = ~np.asarray(run.ground, dtype=bool) & np.isfinite(X).all(axis=1)
    U = np.where(air[:, None], X[:, :n_motors], np.nan)
    att = slice(n_motors + 3, n_motors + 6)
    R = X[:, att] - np.asarray(run.y_hat, dtype=float)[:, att]
    R[:, 2] = np.arctan2(np.sin(R[:, 2]), np.cos(R[:, 2]))
    R[~(air & np.isfinite(run.C))] = np.nan
    return U, R


def _h_step_residual(model, cfg, segments, run) -> np.ndarray | None:
    """Per-sample ||e_H|| over the H-step channels (the twin's record) / the model's H-step validation
    mean (NaN where the twin gave no verdict), None without an H-step term."""
    from mdk_mav.credibility.meter import CredibilityMeter

    if not run.combined or run.sample_error_h is None:
        return None
    ccfg = cfg.replace("credibility", calibration="off").credibility
    meter = CredibilityMeter.from_model(model, ccfg)  # only its H-step scale: k x the validation mean
    out = np.where(np.isfinite(run.C), run.sample_error_h, np.nan)
    return out / (meter.horizon_scale / float(ccfg.horizon_error_k))


def calibrate_model(model, cfg, flights: list[Flight], method: str, store: bool = True) -> dict:
    """Choose the scales on ``flights`` within ``credibility.false_alarms_per_hour``, the CUSUM's h and the
    thrust test on the same flights and budget, and (``store``) keep them with their evidence in
    ``model.meta["calibration"]``, with the flights' scores under the calibration (cal["verdict"])."""
    from mdk_mav.credibility.scales import CALIBRATION_META_KEY, signature

    ccfg = cfg.credibility
    res = choose_scales(flights, base_scales(model, cfg), float(ccfg.alpha), cfg,
                        float(ccfg.false_alarms_per_hour), float(ccfg.calibration_margin))
    from mdk_mav.training.detectors import calibrate_thrust, choose_cusum, healthy_scores

    thrust_cal, why = calibrate_thrust(model, flights, float(ccfg.false_alarms_per_hour))
    if why:
        res["notes"].append(why)
    cal = {
        **res,
        "method": method,
        # the scales are chosen for the window rule on C (the telemetry, the evolution trigger and
        # credibility.detector window); the CUSUM's h (credibility.detector cusum, cusum_h model) on the
        # same flights and budget
        "detector": {"kind": str(ccfg.detector), "alert_threshold": float(cfg.evolution.gamma),
                     "alert_after_s": float(cfg.gcs.alert_after_s),
                     "cusum": choose_cusum(flights, res["allowed"], float(ccfg.calibration_margin),
                                           k=float(ccfg.cusum_k)),
                     "thrust": thrust_cal},
        "signature": signature(ccfg),
        "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }
    before = model.meta.get(CALIBRATION_META_KEY)
    model.meta[CALIBRATION_META_KEY] = cal  # the scores' pass runs the twin as calibrated
    try:
        cal["verdict"] = healthy_scores(model, cfg, flights)
    finally:
        if not store:
            model.meta[CALIBRATION_META_KEY] = before
    return cal


def after_training(model, cfg, val_series: list, val_names: list[str], tail_segments: list) -> dict | None:
    """``mdk-mav train``'s calibration: on the whole held-out flights (never a training flight), or, with
    none (one flight, or train.val_split time), on the validation tails ((t, X) pairs) of the training
    flights, which share their conditions (the notes say the calibration is weak). None when
    credibility.calibration is off."""
    if cfg.credibility.calibration != "model":
        return None
    if val_series:
        flights = [nominal_flight(model, cfg, s, n) for s, n in zip(val_series, val_names, strict=True)]
        method = "held-out flights"
    else:
        flights = [nominal_flight(model, cfg, [seg], f"validation tail {i + 1}")
                   for i, seg in enumerate(tail_segments) if len(seg[1]) > model.history + 2]
        method = "validation tail of the training flights"
    if not flights:
        return None
    cal = calibrate_model(model, cfg, flights, method)
    if not val_series:
        cal["notes"].append("calibrated on the last part of the training flights, not on flights of their "
                            "own: weak; add nominal flights with `mdk-mav calibrate`")
    return cal


def describe(cal: dict) -> list[str]:
    """The calibration in a few lines for the terminal."""
    sc = cal["scales"]
    n_alarms = sum(cal["alarms"].values())
    h = f", H-step {sc['horizon_scale']:.4g}" if sc.get("horizon_scale") else ""
    lines = [f"calibration ({cal['method']}): {len(cal['flights'])} flight(s), "
             f"{cal['airborne_hours'] * 60:.1f} airborne min; scales x {cal['factor']:.3g} of the "
             f"validation-level ones (error {sc['error_scale']:.4g}, S {sc['seq_scale']:.4g}{h}); "
             f"{n_alarms} false WARNING(s) there (budget {cal['budget_per_h']:g} per h, "
             f"{cal['allowed']} allowed; {sum(cal['alarms_at_base'].values())} at the uncalibrated scales)"]
    cu = (cal.get("detector") or {}).get("cusum")
    if cu:
        lines.append(f"CUSUM on the H-step error (what raises the WARNING with credibility.detector cusum): "
                     f"k {cu['k']:g} h {cu['h']:.4g} validation means, {sum(cu['alarms'].values())} "
                     "alarm(s) on these flights")
    th = (cal.get("detector") or {}).get("thrust")
    if th:
        b = th["bias"]
        lines.append(f"thrust-asymmetry test ({th['frame']['label']}): {', '.join(b['channels'])}, h "
                     f"{' '.join(f'{v:.3g}' for v in b['h'])} std x s, {sum(th['alarms'])} alarm(s) on "
                     "these flights")
    v = cal.get("verdict") or {}
    mx = v.get("max") or {}
    if v.get("flights"):
        peaks = ", ".join(f"{d} {mx[d]['peak']:.2f}" for d in ("cusum", "thrust", "events")
                          if mx.get(d) and mx[d].get("peak") is not None)
        sk = mx.get("skill_ratio")
        lines.append(f"healthy reference for replay verdicts: {len(v['flights'])} flight(s); peak evidence "
                     f"{peaks or '-'}" + (f"; one-step error <= {sk:.2f}x constant velocity" if sk else ""))
    lines += [f"note: {n}" for n in cal.get("notes", [])]
    return lines
