"""What one twin pass over a flight scored, per detector: the numbers a flight's verdict compares.

    s = flight_scores(run, inv_std)      # run: twin.batch.TwinRun; inv_std: the model's 1 / std per channel

The same function reads the held-out healthy flights at calibration (training/calibrate.py stores their
scores in meta["calibration"]["verdict"]) and a replayed flight (offline/verdict.py ranks it against
them), so the two are the same twin's numbers on the same terms - never re-derived from other inputs:

- per detector (``cusum``, ``thrust``, ``events``; None when the twin did not run it): ``peak`` its largest
  evidence (1 = its threshold: the CUSUM's S / h and the thrust test's S / h without the cap that ends an
  episode early - how far past its threshold the evidence went -, a rule's value over its limit; the
  twin's ``TwinRun.peaks``, else the largest of its evidence column), ``alarm_s`` the airborne time with
  its alarm on, ``alarms`` its alarm episodes;
- ``skill``: the twin's one-step pose error (RMSE in the model's z-scores) against constant velocity's on
  the same airborne samples (``ratio`` < 1: the twin predicts better than its kinematic prior);
- ``findings``: each distinct finding the twin reported, in time order (kind, text, t_rel_s, numbers).
"""

from __future__ import annotations

import math

import numpy as np

from mdk_mav import layout

MAX_FINDINGS = 20
_DETECTORS = {"cusum": ("alarm_level", "alarm"), "thrust": ("thrust_evidence", "thrust_alarm"),
              "events": ("event_evidence", "event_alarm")}


def _dt(t: np.ndarray) -> float:
    d = np.diff(np.asarray(t, dtype=float))
    d = d[d > 0]
    return float(np.median(d)) if len(d) else 0.0


def episodes(on: np.ndarray, new_segment: np.ndarray | None = None) -> int:
    """Rising edges of a 1 / 0 / NaN alarm column (NaN is off; a new segment ends an episode)."""
    a = np.asarray(on, dtype=float) == 1.0
    prev = np.concatenate([[False], a[:-1]])
    if new_segment is not None:
        prev = prev & ~np.asarray(new_segment, dtype=bool)
    return int(np.count_nonzero(a & ~prev))


def detector_scores(run, airborne: np.ndarray, dt: float) -> dict:
    out = {}
    for name, (ev_col, on_col) in _DETECTORS.items():
        ev, on = getattr(run, ev_col), getattr(run, on_col)
        if ev is None or on is None:
            out[name] = None
            continue
        ev = np.asarray(ev, dtype=float)
        fin = ev[np.isfinite(ev)]
        peak = (getattr(run, "peaks", None) or {}).get(name)
        if peak is None:
            peak = float(fin.max()) if len(fin) else None
        hot = (np.asarray(on, dtype=float) == 1.0) & airborne
        out[name] = {"peak": peak, "alarm_s": float(hot.sum()) * dt,
                     "alarms": episodes(on, run.new_segment)}
    return out


def constvel(X: np.ndarray, new_segment: np.ndarray) -> np.ndarray:
    """One-step constant velocity over concatenated segments, the rule of sinks.report.constvel_pred:
    pose X[k-1] + (X[k-1] - X[k-2]) with the yaw step wrapped, motors held; NaN for the first two samples
    of each segment."""
    X = np.asarray(X, dtype=float)
    Y = np.full_like(X, np.nan)
    if len(X) < 3:
        return Y
    d = X[1:-1] - X[:-2]
    d[:, -1] = np.arctan2(np.sin(d[:, -1]), np.cos(d[:, -1]))
    d[:, : X.shape[1] - layout.N_POSE] = 0.0
    Y[2:] = X[1:-1] + d
    seg = np.asarray(new_segment, dtype=bool)
    starts = np.flatnonzero(seg)
    for s in starts.tolist():
        Y[s : s + 2] = np.nan
    return Y


def skill(run, airborne: np.ndarray, inv_std: np.ndarray | None) -> dict | None:
    """The twin's one-step pose RMSE (z-scores; physical units without ``inv_std``) and constant
    velocity's on the same airborne samples, and their ratio; None without such samples."""
    X = np.asarray(run.x, dtype=float)
    Y = np.asarray(run.y_hat, dtype=float)
    if X.ndim != 2 or len(X) < 3:
        return None
    V = constvel(X, run.new_segment)
    pose = layout.pose(X.shape[1] - layout.N_POSE)
    ok = airborne & np.isfinite(Y[:, pose]).all(axis=1) & np.isfinite(V[:, pose]).all(axis=1)
    if ok.sum() < 2:
        return None
    scale = np.ones(layout.N_POSE) if inv_std is None else np.asarray(inv_std, dtype=float)[pose]

    def rmse(P):
        R = (P[ok][:, pose] - X[ok][:, pose])
        R[:, -1] = np.arctan2(np.sin(R[:, -1]), np.cos(R[:, -1]))
        return float(np.sqrt(np.mean((R * scale) ** 2)))

    twin, cv = rmse(Y), rmse(V)
    return {"twin": twin, "constvel": cv, "ratio": twin / cv if cv > 0 else None, "samples": int(ok.sum())}


def _key(f: dict) -> tuple:
    """What makes a finding new: its kind and what else it covers (a CUSUM alarm named after a motor is
    not the thrust test's finding), and for a located thrust asymmetry the motor (the locator's confidence
    moves while the alarm is on; the same motor is the same finding)."""
    nb = f.get("numbers") or {}
    loc = nb.get("location") or {}
    return (f["kind"], tuple(nb.get("covers") or ()), loc.get("motor") if f["kind"] == "thrust_asymmetry"
            else None)


def findings(run) -> list[dict]:
    """Each distinct finding (``_key``) of the pass, at the first sample it was the active one."""
    col = getattr(run, "finding", None)
    if col is None or not len(run.t):
        return []
    t0 = float(run.t[0])
    out, seen = [], set()
    for k, f in enumerate(col):
        if not isinstance(f, dict) or _key(f) in seen:
            continue
        seen.add(_key(f))
        out.append({"t_rel_s": float(run.t[k]) - t0, "kind": f["kind"], "text": f["text"],
                    "started_rel_s": None if f.get("started") is None else float(f["started"]) - t0,
                    "numbers": f.get("numbers", {})})
        if len(out) >= MAX_FINDINGS:
            break
    return out


def flight_scores(run, inv_std: np.ndarray | None = None) -> dict:
    """The flight's scores (module docstring) from one twin pass."""
    n = len(run.t)
    ground = np.asarray(run.ground, dtype=bool) if run.ground is not None else np.zeros(n, dtype=bool)
    airborne = ~ground & np.isfinite(np.asarray(run.x, dtype=float)).all(axis=1)
    dt = _dt(run.t)
    out = {"airborne_s": float(airborne.sum()) * dt, **detector_scores(run, airborne, dt),
           "skill": skill(run, airborne, inv_std), "findings": findings(run)}
    return _clean(out)


def _clean(v):
    """Plain floats (NaN -> None) for the checkpoint's meta and summary.json."""
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, (float, np.floating)):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, (np.integer,)):
        return int(v)
    return v
