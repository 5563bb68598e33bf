"""summary.json of a replay, from the evolving and frozen :class:`~mdk_mav.twin.batch.TwinRun`.

One-step RMSE of both twins next to the persistence and constant-velocity baselines on the same samples,
the twin's counters and events (its own ``event`` column), the fault ground truth and detection latency,
the detectors' scores and findings with the flight's verdict against the model's healthy flights
(``detectors``, ``verdict``: offline/verdict.py), and - when credibility never came to be - why
(:func:`credibility_coverage`), so a replay that scored samples but never computed C says so instead of
printing ``triggers 0``.
"""

from __future__ import annotations

import numpy as np


def _runs(ok: np.ndarray) -> int:
    """Longest run of True in ``ok``."""
    best = cur = 0
    for v in ok.tolist():
        cur = cur + 1 if v else 0
        best = max(best, cur)
    return best


def credibility_coverage(run, history: int, window: int, evolution: bool = True) -> dict:
    """Whether C was computed and the credibility window ever filled, and if not, why, in counts.

    C needs two scored predictions in a row (S needs one increment): ``history + 2`` samples of a segment,
    off the ground. A trigger needs the window full: ``window`` scored samples in a row after the history,
    none of them ground-gated (the gate empties the window).
    """
    n = len(run.t)
    ground = np.asarray(run.ground, dtype=bool) if run.ground is not None else np.zeros(n, bool)
    defined = int(np.count_nonzero(np.isfinite(run.C)))
    lengths = list(run.segment_lengths) or [n]
    need_c, need_w = int(history) + 2, int(history) + int(window)
    short_c = sum(1 for L in lengths if L < need_c)
    short_w = sum(1 for L in lengths if L < need_w)
    longest, a = 0, 0
    for L in lengths:
        scored = ~ground[a : a + L]
        scored[: min(history, L)] = False
        longest = max(longest, _runs(scored))
        a += L
    g = int(ground.sum())
    why = []
    if g:
        why.append(f"{g} of {n} samples gated as on the ground")
    reason = None
    if defined == 0:
        if short_c:
            why.append(f"{short_c} of {len(lengths)} segments shorter than the {need_c} samples C needs "
                       f"(model history {history} + 2)")
        reason = "C was never computed: " + ("; ".join(why) or "no sample had a one-step prediction")
    elif longest < window and evolution:
        if short_w:
            why.append(f"{short_w} of {len(lengths)} segments shorter than history + window = {need_w}")
        why.append(f"longest scored stretch {longest} samples")
        reason = (f"the {window}-sample credibility window was never full, so evolution could not trigger: "
                  + "; ".join(why))
    return {"computed": defined > 0, "window_full": longest >= window, "longest_scored_run": longest,
            "samples_needed_for_c": need_c, "samples_needed_for_window": need_w,
            "segments_too_short_for_c": short_c, "segments_too_short_for_window": short_w,
            "undefined_reason": reason}


def input_block(prep) -> dict:
    """What was found in the input (``summary.json["input_log"]``; ``"input"`` stays the path): format by
    content, motors N and where N came from, the grid rate and the model's."""
    s, plan, rates = prep.series, prep.plan, getattr(prep, "rates", {}) or {}
    seg = next((x for x in s.segments if len(x)), None)
    return {"format": plan.get("format"), "motors": int(seg.X.shape[1]) - 6 if seg is not None else None,
            "motor_channels": getattr(s, "motor_channels", None),
            "motors_from": getattr(s, "motors_from", None),
            "grid_rate_hz": float(s.rate_hz), "model_rate_hz": rates.get("model_hz"),
            "slowest_stream_hz": rates.get("slowest_stream_hz"), "resampled": rates.get("resampled"),
            "rate_forced": rates.get("forced")}


def excluded_counts(run, rate_hz: float) -> dict:
    """Samples held out of scoring by reason (mdk_mav.state.segments), the airborne ones scored on their
    attitude only (a position jump, no horizontal position: credibility/ground.py), and the line a person
    reads."""
    from mdk_mav.state import segments as sg

    n = len(run.t)
    ex = run.excluded if run.excluded is not None else np.full(n, None, dtype=object)
    ground = np.asarray(run.ground, dtype=bool) if run.ground is not None else np.zeros(n, bool)
    partial = ~ground & ~np.equal(ex, None)
    labels = np.where(np.equal(ex, None) | partial, sg.AIRBORNE, ex)
    counts = sg.count([labels])
    att: dict[str, int] = {}
    for v in ex[partial].tolist():
        att[v] = att.get(v, 0) + 1
    line = sg.describe(counts, rate_hz)
    if att:
        line += "; scored on attitude only: " + ", ".join(f"{k.replace('_', ' ')} {v / rate_hz:.1f} s"
                                                         for k, v in att.items())
    return {"by_reason": {k: v for k, v in counts.items() if k != sg.AIRBORNE},
            "airborne": counts[sg.AIRBORNE], "attitude_only": att, "line": line}


def envelope_summary(run, rate_hz: float, why_unknown: str | None = None) -> dict:
    """Time outside the model's training envelope (credibility/envelope.py) over the judged (airborne)
    samples: with a flight condition outside (``outside_s``, ``fraction_outside``), with only motor levels
    outside (``motors_only_s``: how a motor fault looks), by feature, the worst value per feature, and
    the line a person reads."""
    from mdk_mav.credibility import envelope as ev

    if not getattr(run, "envelope_known", False) or run.envelope is None:
        why = why_unknown or "the model has no training envelope"
        return {"known": False, "reason": why, "line": f"training envelope unknown: {why}"}
    dt = 1.0 / float(rate_hz)
    judged = [e for e in run.envelope if e is not None]
    out = [e for e in judged if ev.conditions(e)]
    effort = sum(1 for e in judged if ev.verdict(e) == ev.EFFORT_ONLY)
    by: dict[str, int] = {}
    worst: dict[str, dict] = {}
    for e in judged:
        for o in e:
            by[o.name] = by.get(o.name, 0) + 1
            w = worst.get(o.name)
            if w is None or abs(o.value - o.limit) > abs(w["value"] - w["limit"]):
                worst[o.name] = {"value": o.value, "limit": o.limit, "text": o.text()}
    frac = len(out) / len(judged) if judged else None

    def feats(effort_only: bool) -> str:
        return ", ".join(f"{ev.describe_feature(k)[0]} {v * dt:.1f} s" for k, v in
                         sorted(by.items(), key=lambda kv: -kv[1]) if ev.is_effort(k) == effort_only)

    def worst_of(effort_only: bool) -> str:
        return max((w for k, w in worst.items() if ev.is_effort(k) == effort_only), key=_excess)["text"]

    if not out:
        line = f"flight conditions inside the training envelope ({len(judged) * dt:.1f} s airborne)"
    else:
        line = (f"outside the training envelope {len(out) * dt:.1f} s of {len(judged) * dt:.1f} s airborne "
                f"({100 * frac:.0f} %): {feats(False)}; worst {worst_of(False)}")
    if effort:
        line += (f"; motor levels beyond training with the flight conditions inside {effort * dt:.1f} s "
                 f"(as a motor fault looks), worst {worst_of(True)}")
    return {"known": True, "judged_samples": len(judged), "outside_samples": len(out),
            "airborne_s": len(judged) * dt, "outside_s": len(out) * dt, "fraction_outside": frac,
            "motors_only_samples": effort, "motors_only_s": effort * dt,
            "outside_s_by_feature": {k: v * dt for k, v in by.items()}, "worst": worst, "line": line}


def _excess(w: dict) -> float:
    return abs(w["value"] - w["limit"]) / max(abs(w["limit"]), 1e-9)


def detectors_block(prep, evo, frozen) -> dict:
    """The twin's detectors on this flight: which ran (the thrust test only on a model calibrated on
    healthy flights), the frozen twin's scores (twin/scores.py: what the verdict ranks) and the findings
    of the evolving twin (what the operator was told)."""
    from mdk_mav.credibility.terms import inverse_std
    from mdk_mav.twin import scores

    try:
        inv = inverse_std(prep.model)
    except Exception:  # a model without z-scores: the skill in physical units
        inv = None
    sc = scores.flight_scores(frozen, inv)
    off = ("credibility.detector window (the paper's rule on C alone)" if not evo.detectors else
           "the model has no thrust calibration (`mdk-mav calibrate MODEL LOGS` on healthy flights)")
    return {"enabled": bool(evo.detectors), "cusum": evo.detector,
            "thrust": evo.thrust if evo.thrust is not None else {"off": off},
            "events": bool(evo.detectors), "frame": (getattr(prep.model, "meta", None) or {}).get("frame"),
            "scores": sc, "findings": sc["findings"] if evo is frozen else scores.findings(evo)}


def build_summary(prep, evo, frozen, onset: float | None, sidecar: dict | None, sysid: int | None) -> dict:
    from mdk_mav import config as config_mod
    from mdk_mav.offline import verdict
    from mdk_mav.sinks import report
    from mdk_mav.sources.sidecar import sidecar_path
    from mdk_mav.state import checks

    series = prep.series
    _, X, _ = series.concat()
    P = report.per_segment(report.persistence_pred, [s.X for s in series.segments])
    V = report.per_segment(report.constvel_pred, [s.X for s in series.segments])
    # scored on nominal airborne samples only (the gate, mdk_mav.state.segments): ground contact, a
    # tip-over or an EKF jump is not the dynamics any of these models claims to predict
    airborne = ~np.asarray(evo.ground, dtype=bool)
    mask = report.common_mask(evo.y_hat, frozen.y_hat, P, V) & airborne
    try:
        inv = report.inverse_std(prep.model.normalize, X.shape[1])
    except Exception:  # a model without z-scores: physical numbers only
        inv = None
    gamma = float(prep.cfg.evolution.gamma)
    window = int(prep.cfg.credibility.window)
    ec = evo.counters
    t0 = float(evo.t[0]) if len(evo.t) else 0.0
    C = evo.C[np.isfinite(evo.C)]
    cred = {"mean": float(C.mean()) if len(C) else None, "min": float(C.min()) if len(C) else None,
            "defined_samples": int(len(C)),
            "ground_samples": int(evo.ground.sum()) if evo.ground is not None else 0}
    excluded = excluded_counts(evo, series.rate_hz)
    cred.update(credibility_coverage(evo, int(prep.model.history), window, bool(prep.cfg.evolution.enabled)))
    detectors = detectors_block(prep, evo, frozen)
    from mdk_mav.offline import context

    generic = context.generic_block(prep)
    return {
        "generic": generic,
        "input": str(prep.path),
        "input_resolved": str(prep.path.resolve()),
        "vehicle_sysid": sysid,
        "input_log": input_block(prep),
        "samples": int(series.n_samples),
        "segments": len(series.segments),
        "scored_samples": int(mask.sum()),
        "airborne_samples": int(airborne.sum()),
        "excluded": excluded,
        "duration_s": float(series.duration_s),
        "rate_hz": float(series.rate_hz),
        "position_source": series.position_source,
        "model": {"path": str(prep.model_path) if prep.model_path else None,
                  "kind": getattr(prep.model, "kind", None), "label": generic["label"] if generic else None,
                  "history": int(prep.model.history), "rate_hz": checks.model_rate(prep.model),
                  "n_motors": int(getattr(prep.model, "n_motors", 4))},
        "state_fields": list(report.fields_of(X)),
        "rmse": {
            "with_evolution": report.rmse_block(evo.y_hat, X, mask, inv),
            "without_evolution": report.rmse_block(frozen.y_hat, X, mask, inv),
            "persistence": report.rmse_block(P, X, mask, inv),
            "constvel": report.rmse_block(V, X, mask, inv),
        },
        "evolution": {
            "enabled": bool(prep.cfg.evolution.enabled),
            "gamma": gamma,
            "window": window,
            "triggers": int(ec.get("triggers", 0)),
            "accepted": int(ec.get("accepted", 0)),
            "rolled_back": int(ec.get("rolled_back", 0)),  # non-finite fine-tunes included
            "nonfinite": int(ec.get("nonfinite", 0)),
            "reverted": int(ec.get("reverted", 0)),  # accepted, then undone by the probation
            "kept": int(ec.get("kept", 0)),
            "time_below_gamma_s": float(ec.get("time_below_s", 0.0)),
            "events": [{"t": float(evo.t[k]), "t_rel_s": float(evo.t[k]) - t0, "outcome": e}
                       for k, e in enumerate(evo.event) if e is not None],
        },
        "frozen": {"time_below_gamma_s": float(frozen.counters.get("time_below_s", 0.0)),
                   "detection_latency_s": report.detection_latency(frozen.t, frozen.C, gamma, onset)},
        "credibility": cred,
        "envelope": envelope_summary(evo, series.rate_hz, _why_unknown(prep.model)),
        "fault": sidecar.get("fault", sidecar) if isinstance(sidecar, dict) else None,
        "sidecar": str(sidecar_path(prep.path)) if sidecar is not None else None,
        "fault_onset_t": onset,
        "detection_latency_s": report.detection_latency(evo.t, evo.C, gamma, onset),
        "detectors": detectors,
        "findings": context.findings_block(prep, evo, detectors["findings"]),
        "autopilot": context.autopilot_block(series, t0),
        "vehicle": context.vehicle_block(prep),
        "verdict": verdict.judge(detectors["scores"], verdict.reference(getattr(prep.model, "meta", None))),
        "config": config_mod.to_dict(prep.cfg),
        "warnings": prep.warnings,
        "timing_s": dict(prep.timing),
    }


def _why_unknown(model) -> str | None:
    from mdk_mav.credibility.envelope import usable

    return usable((getattr(model, "meta", None) or {}).get("envelope"))
