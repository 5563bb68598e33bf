"""The operator's view of a replay: which WARNING / CRITICAL STATUSTEXTs reach the GCS, and when.

    trace = run_trace(model, cfg, prep.series)            # a Twin over the flight + per-sample residuals
    msgs = operator_messages(trace, cfg)                  # what annotated.tlog / the daemon would send
    msgs = operator_messages(trace, cfg, alarm=on)        # ... had another detector decided (benches)
    ft = fault_times(sidecar, t_first)                    # onset, when it reached 10 %, when it is steady
    row = flight_row(trace, msgs, ft, gamma, after_s)     # false WARNINGs / h, latency, missed, recovery

The STATUSTEXTs come from the twin's own alert policy (``twin.alerts.replay_policy``: the same state
machine the twin runs per step), fed with the trace's C and evolution events and the detector's alarm:
the twin's CUSUM (``live``), the window rule on C, or an alarm given.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mdk_mav.record import CRITICAL, NOTICE, WARNING

SPOKEN = (WARNING, CRITICAL, NOTICE)


@dataclass
class Trace:
    """What the operator table needs of one twin's pass over a flight (per sample, segments joined)."""

    t: np.ndarray
    C: np.ndarray  # NaN where the twin gives no verdict (ground gate, window start)
    event: list  # None / "accepted" / "rolled_back" / "reverted"
    new_segment: np.ndarray
    ground: np.ndarray
    z: np.ndarray  # per-sample scaled residual (detector.scaled_residual), NaN where C is
    z1: np.ndarray  # its one-step part, ||e|| / error_scale
    zh: np.ndarray  # its H-step part, ||e_H|| / horizon_scale (NaN without an H-step term)
    evolved: np.ndarray
    counters: dict = field(default_factory=dict)
    seconds: float = 0.0
    alarm: np.ndarray | None = None  # the twin's own CUSUM alarm (credibility.detector cusum), else None
    detector: dict | None = None  # its cusum_params (k, h, unit, source)

    @property
    def dt(self) -> float:
        d = np.diff(self.t)
        d = d[d > 0]
        return float(np.median(d)) if len(d) else 0.0


def run_trace(model, cfg, segments, copy_model: bool = True) -> Trace:
    """``twin.batch.run_twin`` (inline evolution) plus the per-sample residuals C averages, scaled as in
    C, so they can be fed to a detector: the twin's own per-sample errors (its record), over the meter's
    scales."""
    from mdk_mav.credibility.detector import scaled_residual
    from mdk_mav.credibility.meter import CredibilityMeter
    from mdk_mav.twin.batch import run_twin

    run = run_twin(model, cfg, segments, copy_model=copy_model)
    meter = CredibilityMeter.from_model(model, cfg.credibility)  # only its scales
    e1 = run.sample_error  # the one-step error as the twin's Error term averaged it (noise-deflated)
    eh = run.sample_error_h if run.sample_error_h is not None else np.full(len(run.t), np.nan)
    eh = np.where(np.isfinite(run.C), eh, np.nan)
    hs = meter.horizon_scale if run.combined else None
    z = scaled_residual(e1, meter.error_scale, eh if hs else None, hs)
    zh = eh / hs if hs else np.full(len(eh), np.nan)
    return Trace(run.t, run.C, list(run.event), run.new_segment, run.ground, z, e1 / meter.error_scale, zh,
                 run.evolved, run.counters, run.seconds, run.alarm, run.detector)


def operator_messages(trace: Trace, cfg, C: np.ndarray | None = None, live: bool = True,
                      alarm: np.ndarray | None = None) -> list[tuple[float, int, str]]:
    """(t, severity, text) of every WARNING / CRITICAL / NOTICE STATUSTEXT the twin's policy sends over
    ``trace`` (the text as the GCS shows it). The policy decides on ``alarm`` when given (another
    detector's verdict per sample); else, with ``live`` and no replacement ``C``, on the twin's own alarm
    when it has one (credibility.detector cusum), as in replay and the daemon; else by the window rule on
    C (``C`` replaces the trace's)."""
    from mdk_mav.sinks.gcs import as_sent
    from mdk_mav.twin.alerts import replay_policy

    if alarm is None and live and C is None:
        alarm = trace.alarm
    C = trace.C if C is None else np.asarray(C, dtype=np.float64)
    said = replay_policy(trace.t, C, cfg, events=trace.event, alarm=alarm, new_segment=trace.new_segment)
    return [(t, sev, as_sent(text)) for t, sev, text in said if sev in SPOKEN]


@dataclass
class FaultTimes:
    kind: str
    profile: str
    onset: float  # tlog seconds
    reach: float | None  # when it reached the set magnitude (None: a disturbance, or it never does)
    steady: float  # when it stopped growing (onset + ramp)
    magnitude: float | None
    is_fault: bool  # False for wind: a disturbance the twin should adapt to, not a fault to flag


def fault_times(sidecar: dict | None, t_first: float, level: float = 0.1) -> FaultTimes | None:
    """Onset, time the fault reached ``level`` and time it is fully in, on the tlog clock, from an
    ``mdk-mav-sim/1`` sidecar (``sim.faults``: ramp01 is linear over ``ramp_s`` from the onset; motor
    thrust x (1 - magnitude r), battery voltage x (1 - magnitude r)). Sim and tlog clocks run at the same
    rate, so offsets from the onset carry over. None for a nominal flight."""
    from mdk_mav.sources.sidecar import fault_onset, first_tlog

    f = (sidecar or {}).get("fault")
    if not isinstance(f, dict):
        return None
    onset = fault_onset(sidecar, first_tlog(sidecar, t_first))
    if onset is None:
        return None
    kind = str(f.get("kind", "?"))
    ramp = float(f.get("ramp_s") or 0.0)
    mag = f.get("magnitude")
    mag = float(mag) if isinstance(mag, (int, float)) else None
    profile = str(f.get("profile") or ("abrupt" if ramp <= 0 else "gradual"))
    abrupt = profile == "abrupt" or ramp <= 0
    steady = onset + (0.0 if abrupt else ramp)
    if kind == "wind":
        return FaultTimes(kind, profile, onset, None, steady, mag, False)
    lv = f.get("level_10pct_s")  # the sidecar's own ground truth (newer flights), seconds like onset_s
    if abrupt:
        reach = onset
    elif level == 0.1 and isinstance(lv, (int, float)) and isinstance(f.get("onset_s"), (int, float)):
        reach = onset + float(lv) - float(f["onset_s"])
    elif mag and mag > 0 and level <= mag:
        reach = onset + ramp * level / mag
    else:
        reach = None
    return FaultTimes(kind, profile, onset, reach, steady, mag, True)


def _recovery(t: np.ndarray, C: np.ndarray, gamma: float, start: float, hold_s: float) -> float | None:
    """Seconds from ``start`` until C is >= gamma and stays there for ``hold_s`` (the policy's NOTICE
    rule); None if that never happens."""
    ok = np.isfinite(C) & (C >= gamma)
    since = None
    for k in np.flatnonzero(t >= start).tolist():
        if not np.isfinite(C[k]):
            since = None
            continue
        if ok[k]:
            since = t[k] if since is None else since
            if t[k] - since >= hold_s:
                return float(max(since - start, 0.0))
        else:
            since = None
    return None


def flight_row(trace: Trace, msgs: list[tuple[float, int, str]], ft: FaultTimes | None, gamma: float,
               hold_s: float, exclude: list[tuple[float, float]] | None = None) -> dict:
    """The operator figures of one flight: airborne and nominal hours (scored airborne samples before
    the onset, outside ``exclude`` windows in tlog seconds), false WARNINGs (on nominal time) and their
    rate, WARNINGs after the onset, latency of the first of those from the onset and from ``ft.reach``,
    missed (a fault with no WARNING after its onset), CRITICALs (all, and on nominal time) and the time
    from the fault being fully in to C >= gamma held for ``hold_s`` (inf: never; None: the fault is
    still growing at the end of the flight)."""
    t = trace.t
    dt = trace.dt
    scored = np.isfinite(trace.C)
    onset = ft.onset if ft is not None else math.inf
    excl = exclude or []

    def nominal_at(tk: float) -> bool:
        return tk < onset and not any(a <= tk <= b for a, b in excl)

    nominal = scored & (t < onset)
    for a, b in excl:
        nominal &= ~((t >= a) & (t <= b))
    warn = [m[0] for m in msgs if m[1] == WARNING]
    crit = [m[0] for m in msgs if m[1] == CRITICAL]
    false_w = [w for w in warn if nominal_at(w)]
    after = [w for w in warn if w >= onset]
    nom_h = float(nominal.sum() * dt / 3600.0)
    row = {
        "airborne_h": float((~trace.ground).sum() * dt / 3600.0),
        "nominal_h": nom_h,
        "false_warnings": len(false_w),
        "false_per_h": (len(false_w) / nom_h) if nom_h > 0 else None,
        "warnings_after_onset": len(after) if ft is not None else None,
        "latency_onset_s": None,
        "latency_reach_s": None,
        "missed": None,
        "criticals": len(crit),
        "criticals_nominal": len([c for c in crit if nominal_at(c)]),
        "recover_s": None,
        "first_warning_t": after[0] if after else None,
    }
    if ft is None:
        return row
    if after:
        row["latency_onset_s"] = after[0] - ft.onset
        if ft.reach is not None:
            row["latency_reach_s"] = after[0] - ft.reach
    row["missed"] = bool(ft.is_fault and not after)
    if scored.any() and ft.steady <= t[scored][-1] - hold_s:
        rec = _recovery(t, trace.C, gamma, ft.steady, hold_s)
        row["recover_s"] = math.inf if rec is None else rec
    return row
