"""Calibrate a model's credibility scales on nominal flights: the replay half of ``twin.calibrate``.

    flight = nominal_flight(model, cfg, segments, name)     # a frozen twin's raw window terms
    cal = calibrate_model(model, cfg, [flight, ...], method="held-out flights")
    model.meta["calibration"] == cal                          # what the meter reads (credibility/scales.py)

The frozen twin runs with ``credibility.calibration: off`` (the k x validation-level scales, whatever an
earlier calibration said) and with a huge fixed ``seq_scale``, so that S = 1 - R / seq_scale never clips
and R comes back exactly from the twin's own loop: nothing of the meter is re-implemented here.
"""

from __future__ import annotations

import datetime as _dt

import numpy as np

from mdk_mav.training.calibrate import Flight, choose_cusum, choose_scales

_RAW_SEQ_SCALE = 1.0e6  # R of a nominal window is < 100 (min_motion floors the denominator)


def base_scales(model, cfg) -> dict:
    """The model's k x validation-level scales for this credibility config (no calibration applied)."""
    from mdk_mav.credibility.scales import scales_from_model

    sc = scales_from_model(model, cfg.replace("credibility", calibration="off").credibility)
    return {"error_scale": float(sc["error_scale"]), "seq_scale": float(sc["seq_scale"]),
            "horizon_scale": None if sc.get("horizon_scale") is None else float(sc["horizon_scale"])}


def nominal_flight(model, cfg, segments, name: str) -> Flight:
    """One frozen twin pass (evolution off) over ``segments``, as the raw terms calibration needs."""
    from mdk_mav.offline.runner import run_twin

    raw = cfg.replace("credibility", calibration="off", seq_scale=_RAW_SEQ_SCALE, detector="window")
    raw = raw.replace("evolution", enabled=False, background=False)
    run = run_twin(model, raw, segments)
    ratio = (1.0 - run.seq) * _RAW_SEQ_SCALE
    if np.any(run.seq[np.isfinite(run.seq)] <= 0.0):
        raise RuntimeError("calibration: the consistency ratio reached the raw seq_scale")
    return Flight(name, run.t, run.error, run.error_h if run.combined else None, ratio,
                  _h_step_residual(model, cfg, segments, run), run.new_segment)


def _h_step_residual(model, cfg, segments, run) -> np.ndarray | None:
    """Per-sample ||e_H|| over the H-step channels / the model's H-step validation mean (NaN where the
    twin gave no verdict), None without an H-step term."""
    from mdk_mav.credibility.meter import CredibilityMeter
    from mdk_mav.offline.runner import _segments

    if not run.combined or run.y_hat_h is None:
        return None
    ccfg = cfg.replace("credibility", calibration="off").credibility
    meter = CredibilityMeter.from_model(model, ccfg)
    X = np.concatenate([x for _, x in _segments(segments)])
    out = np.full(len(run.t), np.nan)
    for k in np.flatnonzero(np.isfinite(run.C) & np.isfinite(run.y_hat_h).all(axis=1)).tolist():
        out[k] = meter.sample_errors(X[k], run.y_hat[k], run.y_hat_h[k])[1]
    return out / (meter.horizon_scale / float(ccfg.horizon_error_k))


def calibrate_model(model, cfg, flights: list[Flight], method: str, store: bool = True) -> dict:
    """Choose the scales on ``flights`` within ``credibility.false_alarms_per_hour`` and (``store``) keep
    them with their evidence in ``model.meta["calibration"]``."""
    from mdk_mav.credibility.scales import CALIBRATION_META_KEY, signature

    ccfg = cfg.credibility
    res = choose_scales(flights, base_scales(model, cfg), float(ccfg.alpha), cfg.gcs,
                        float(ccfg.false_alarms_per_hour), float(ccfg.calibration_margin))
    cal = {
        **res,
        "method": method,
        # the scales are chosen for the window rule on C (the telemetry, the evolution trigger and
        # credibility.detector window); the CUSUM's h (credibility.detector cusum, cusum_h model) on the
        # same flights and budget
        "detector": {"kind": str(ccfg.detector), "alert_threshold": float(cfg.gcs.alert_threshold),
                     "alert_after_s": float(cfg.gcs.alert_after_s),
                     "cusum": choose_cusum(flights, res["allowed"], float(ccfg.calibration_margin),
                                           k=float(ccfg.cusum_k))},
        "signature": signature(ccfg),
        "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }
    if store:
        model.meta[CALIBRATION_META_KEY] = cal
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
    lines += [f"note: {n}" for n in cal.get("notes", [])]
    return lines
