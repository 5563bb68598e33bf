"""The detectors' thresholds on the held-out healthy flights, beside the credibility scales
(training/calibrate.py chooses those and calls these with the same flights and budget):

    choose_cusum(flights, allowed, margin)        # the CUSUM's h on the H-step error (credibility.detector)
    calibrate_thrust(model, flights, budget)      # the thrust-asymmetry test (credibility.thrust.calibrate)
    healthy_scores(model, cfg, flights)           # each flight's scores under the stored calibration: the
                                                  # reference a replayed flight's verdict is ranked against

``flights`` are training/calibrate.py ``Flight`` records (a frozen twin's pass over each flight).
"""

from __future__ import annotations

import numpy as np

CUSUM_K = 2.0  # reference: 2 x the H-step validation mean (bench/operator.py: k 0.08 of a 25 x level scale)
H_GRID = tuple(2.0 ** (i / 8.0) for i in range(-16, 97))  # 0.25 .. 4096 validation means


def cusum_alarms(f, k: float, h: float) -> int:
    """Alarm episodes of the twin's CUSUM on ``f.z_h`` (detector.alarm_episodes: what live sends)."""
    from mdk_mav.credibility import detector

    on = detector.alarm_episodes(f.z_h, k, h, f.new_segment)[1]
    return int(np.count_nonzero(on[1:] & ~on[:-1]) + (1 if len(on) and on[0] else 0))


def choose_cusum(flights: list, allowed: int, margin: float, k: float = CUSUM_K,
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



# -------------------------------------------------------------------------- the thrust test, the reference


def calibrate_thrust(model, flights: list, budget_per_h: float) -> tuple[dict | None, str | None]:
    """The thrust-asymmetry test's meta on the flights (credibility.thrust.calibrate, in the frame the
    model is for) and None, or None and why not."""
    from mdk_mav.credibility import thrust

    fl = [(f.t, f.U, f.R) for f in flights if f.U is not None and f.R is not None]
    if not fl:
        return None, "no motor outputs and residuals from these flights: the thrust test is off"
    geom = thrust.frame_geometry(getattr(model, "meta", None), int(getattr(model, "n_motors", 4)))
    try:
        return thrust.calibrate(fl, geom, budget_per_h=budget_per_h), None
    except ValueError as e:
        return None, f"thrust test not calibrated ({e}): it stays off"


def healthy_scores(model, cfg, flights: list) -> dict:
    """Each flight's scores (twin/scores.py) from a frozen pass of the twin as ``model.meta`` calibrates
    it, and the largest of each over the flights: the reference a replayed flight is ranked against."""
    from mdk_mav.credibility.terms import inverse_std
    from mdk_mav.twin.batch import run_twin
    from mdk_mav.twin.scores import flight_scores

    frozen = cfg.replace("evolution", enabled=False, background=False)
    inv = inverse_std(model)
    rows = []
    for f in flights:
        if not f.segments:
            continue
        s = flight_scores(run_twin(model, frozen, f.segments), inv)
        s.pop("findings", None)
        rows.append({"name": f.name, **s})
    return {"flights": rows, "max": _maxima(rows)}


def _maxima(rows: list[dict]) -> dict:
    out: dict = {}
    for det in ("cusum", "thrust", "events"):
        vals = [r[det] for r in rows if r.get(det)]
        out[det] = None if not vals else {k: max((v[k] for v in vals if v[k] is not None), default=None)
                                          for k in ("peak", "alarm_s", "alarms")}
    sk = [r["skill"]["ratio"] for r in rows if r.get("skill") and r["skill"].get("ratio") is not None]
    out["skill_ratio"] = max(sk) if sk else None
    return out
