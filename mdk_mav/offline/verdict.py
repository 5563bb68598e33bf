"""A verdict per flight (issue 21 item 6): does this flight look like the vehicle's healthy ones?

The reference is what calibration stored (training/calibrate.py ``healthy_scores``: meta["calibration"]
["verdict"]): the scores of a frozen pass of the calibrated twin over each held-out healthy flight
(twin/scores.py). A replayed flight's scores come from the same function on its frozen pass, so the
comparison is like for like:

    v = judge(scores, reference)      # {"status", "line", "score", "reasons", ...}

- ``unlike``: a detector alarmed on this flight (its finding, with its peak evidence against the largest on
  the healthy flights: "thrust low motor 1 (front-right) 97%, evidence 3.2x the healthy max"), or the twin
  fits it clearly worse than any healthy flight (one-step error against constant velocity more than
  ``SKILL_MARGIN`` x the healthy largest: a manoeuvre or a vehicle the twin does not know);
- ``healthy``: neither - "looks like your healthy ones";
- ``unknown``: the model has no healthy reference (not calibrated on held-out flights); an alarm is still
  said.

``score`` orders a fleet worst first (``rank_key``): the largest ratio of this flight's peak evidence (or
one-step skill) to the healthy largest, unlike flights before the others.
"""

from __future__ import annotations

DETECTORS = ("events", "thrust", "cusum")  # the most specific finding first
SKILL_MARGIN = 1.25  # x the largest healthy one-step error ratio: beyond it the twin fits the flight worse
ORDER = {"unlike": 0, "unknown": 1, "healthy": 2}


def reference(meta: dict | None) -> dict | None:
    """The healthy reference a model carries, None without one (or without a flight in it)."""
    cal = (meta or {}).get("calibration")
    ref = cal.get("verdict") if isinstance(cal, dict) else None
    return ref if isinstance(ref, dict) and ref.get("flights") else None


def _x(r: float) -> str:
    """3.2x, 41.1x, 12,013x (the uncapped evidence of a long alarm grows with its length)."""
    return f"{r:.1f}x" if r < 100 else f"{r:,.0f}x"


def _ratio(v: float | None, ref: float | None) -> float | None:
    if v is None or ref is None:
        return None
    return v / ref if ref > 1e-9 else (float("inf") if v > 1e-9 else 1.0)


_KINDS = {"events": ("tumble", "motor_limit", "setpoint_not_followed"),
          "thrust": ("thrust_asymmetry", "persistent_change"), "cusum": ("dynamics_changed",)}


def _by(f: dict) -> str:
    """Which detector a finding is from: a CUSUM alarm named after a motor covers "dynamics_changed"."""
    if "dynamics_changed" in ((f.get("numbers") or {}).get("covers") or ()):
        return "cusum"
    return next((d for d, k in _KINDS.items() if f.get("kind") in k), "")


def _finding_of(scores: dict, det: str) -> dict | None:
    """The detector's first finding on the flight, one that names a motor when there is one."""
    found = [f for f in scores.get("findings") or [] if _by(f) == det]
    located = [f for f in found if f["kind"] == "thrust_asymmetry"]  # the motor named beats "roll bias"
    return (located or found or [None])[0]


def judge(scores: dict, ref: dict | None) -> dict:
    """The flight's verdict (module docstring) from its scores and the model's healthy reference."""
    mx = (ref or {}).get("max") or {}
    reasons, ratios = [], {}
    for det in DETECTORS:
        s = scores.get(det)
        if not s:
            continue
        healthy = (mx.get(det) or {}).get("peak")
        r = _ratio(s.get("peak"), healthy)
        ratios[det] = r
        if s.get("alarms"):
            f = _finding_of(scores, det)
            text = f["text"] if f else f"{det} alarm"
            if r is not None and healthy is not None:
                text += f", evidence {_x(r)} the healthy max"
            reasons.append({"detector": det, "text": text, "alarm_s": s.get("alarm_s"),
                            "peak": s.get("peak"), "healthy_peak": healthy, "ratio": r})
    sk = (scores.get("skill") or {}).get("ratio")
    hsk = mx.get("skill_ratio")
    rs = _ratio(sk, hsk)
    ratios["skill"] = rs
    if rs is not None and rs > SKILL_MARGIN:
        reasons.append({"detector": "skill", "text": f"the twin fits it worse: one-step error {sk:.2f}x "
                        f"constant velocity, healthy <= {hsk:.2f}x", "ratio": rs})
    finite = [v for v in ratios.values() if v is not None]
    score = max(finite) if finite else None
    n = len((ref or {}).get("flights") or [])
    if ref is None:
        status = "unknown"
        line = ("no healthy reference (the model was not calibrated on held-out healthy flights: `mdk-mav "
                "calibrate MODEL LOGS`)" + (f"; alarm: {reasons[0]['text']}" if reasons else ""))
    elif reasons:
        status = "unlike"
        line = f"unlike your healthy ones: {reasons[0]['text']}"
    else:
        status = "healthy"
        line = f"looks like your healthy ones ({n} held-out flight{'s' if n != 1 else ''}" + (
            f"; largest evidence {score:.2f}x theirs)" if score is not None else ")")
    return {"status": status, "line": line, "score": score, "reasons": reasons, "ratios": ratios,
            "healthy_flights": n, "healthy_max": mx or None}


def rank_key(verdict: dict | None) -> tuple:
    """Worst first: unlike flights, then those without a reference, then the healthy-looking ones; within
    each the larger score first."""
    v = verdict or {}
    s = v.get("score")
    return (ORDER.get(v.get("status"), 1), -(s if s is not None else 0.0))
