"""What surrounds the twin's verdict in summary.json (issue 22 items 1-4): which twin ran and what it can
tell (``generic``), the autopilot's own words on the timeline (``autopilot``), every finding with its
kind, start and numbers (``findings``), and which vehicle this is against the one the model knows
(``vehicle``). Pure functions of the prepared log and the twin's pass.
"""

from __future__ import annotations

import dataclasses

from mdk_mav.state.health import SEVERITY_NAMES

MAX_TIMELINE = 400  # autopilot events listed in summary.json (a log's MSG records can be thousands)
CITED_SEVERITY = 4  # WARNING and worse: what a fleet row counts as the autopilot's alerts


def generic_block(prep) -> dict | None:
    """The generic twin's label, why it ran and what it can and cannot tell; None for a vehicle's model."""
    if not getattr(prep, "generic", None):
        return None
    g = dict((getattr(prep.model, "meta", None) or {}).get("generic") or {})
    return {"label": g.get("label"), "why": prep.generic, "levels_from": g.get("levels_from"),
            "levels_until_t": g.get("levels_until_t"), "can": g.get("can", []), "cannot": g.get("cannot", []),
            "warnings_from": "the clear events only (tumble, a motor at its limit, the setpoint not "
                             "followed); "
                             "no CUSUM, no thrust test, no evolution",
            "line": f"{g.get('label')} ({prep.generic}): it WARNs only on clear events; train a model on "
                    "this vehicle's flights for a twin of it (mdk-mav train, mdk-mav calibrate)"}


def _event(e, t0: float) -> dict:
    return {"t_rel_s": float(e.t) - t0, "kind": e.kind,
            "severity": SEVERITY_NAMES.get(e.severity, e.severity),
            "text": e.text, "source": e.source, "value": e.value}


def autopilot_block(series, t0: float) -> dict:
    """The autopilot's health records (state/health.py) on the replay's clock: the timeline (the first
    MAX_TIMELINE, WARNING-or-worse ones always in), counts by kind, the worst and the line."""
    from mdk_mav.state.health import summary

    events = list(getattr(series, "health", None) or [])
    serious = [e for e in events if e.severity <= CITED_SEVERITY]
    keep = serious + [e for e in events if e.severity > CITED_SEVERITY][: max(0, MAX_TIMELINE - len(serious))]
    keep.sort(key=lambda e: e.t)
    by: dict[str, int] = {}
    for e in events:
        by[e.kind] = by.get(e.kind, 0) + 1
    worst = min(events, key=lambda e: (e.severity, e.t)) if events else None
    return {"count": len(events), "warnings_or_worse": len(serious), "by_kind": by,
            "worst": None if worst is None else _event(worst, t0), "line": summary(events),
            "timeline": [_event(e, t0) for e in keep], "timeline_complete": len(keep) == len(events)}


def pass_findings(prep, run) -> list[dict]:
    """The findings of a whole pass (credibility/events.py): beyond the envelope, estimator trouble, a
    link or logging gap - each once, with when it started."""
    from mdk_mav.credibility import events as ev

    s = prep.series
    out = []
    if getattr(run, "envelope_known", False) and run.envelope is not None:
        out.append(ev.envelope_finding(run.t, run.envelope))
    out.append(ev.estimator_finding(list(getattr(s, "health", None) or [])))
    out.append(ev.gap_finding(s.segments, s.rate_hz, float(prep.cfg.state.gap_s)))
    return [f for f in out if f is not None]


def findings_block(prep, run, detector_findings: list[dict]) -> list[dict]:
    """Every finding of the flight, time order: the detectors' (what the operator was told) and the pass's,
    each {kind, meaning, text, t_rel_s, started_rel_s, numbers}."""
    from mdk_mav.credibility.finding import MEANING

    t0 = float(run.t[0]) if len(run.t) else 0.0
    out = [{**f, "meaning": MEANING.get(f["kind"], f["kind"])} for f in detector_findings]
    for f in pass_findings(prep, run):
        st = f["started"]
        out.append({"t_rel_s": None if st is None else st - t0, "kind": f["kind"],
                    "meaning": MEANING.get(f["kind"], f["kind"]), "text": f["text"],
                    "started_rel_s": None if st is None else st - t0, "numbers": f["numbers"]})
    return sorted(out, key=lambda f: (f["started_rel_s"] if f.get("started_rel_s") is not None else
                                      f.get("t_rel_s") or 0.0))


def vehicle_block(prep) -> dict:
    """Which vehicle the log is (state/identity.py) and how it differs from the one the model was trained
    on (``meta["vehicle"]``, stored by `mdk-mav train`)."""
    from mdk_mav.state.identity import compare, identity_of, summary_line

    log_id = identity_of(prep.series)
    known = (getattr(prep.model, "meta", None) or {}).get("vehicle")
    if getattr(prep, "generic", None):
        return {"log": log_id, "model": None, "compared": False, "differences": [], "line": None,
                "note": "the generic twin knows no vehicle"}
    if not known:
        return {"log": log_id, "model": None, "compared": False, "differences": [], "line": None,
                "note": "the model records no vehicle (trained before it was recorded)"}
    diffs = compare(known, log_id)
    return {"log": log_id, "model": identity_of(known), "compared": True,
            "differences": [dataclasses.asdict(d) for d in diffs], "line": summary_line(diffs)}
