"""Accuracy of forecasters in state z-score units: RMSE, the error levels credibility scales by, the
comparison with persistence / constant velocity on common rows, and the verdict on that comparison.

Units: ``Forecaster.normalize`` (the state z-scores fitted on training data; yaw scaled by its circular
spread). "pose" = the 6 channels x y z roll pitch yaw, "all" = all N + 6 (10 for a quad).
"""

from __future__ import annotations

import math

import numpy as np

from mdk_mav import layout
from mdk_mav.model.batches import as_arrays

BASELINE_LABELS = {"persistence": "persistence", "constvel": "constant velocity"}
CONSEQUENCE = "this twin will not tell a fault from a manoeuvre"


def norm_stats(errors: np.ndarray) -> dict:
    """mean / p95 / p99 of a 1-D array of non-negative error magnitudes (NaN-free)."""
    if len(errors) == 0:
        return {"mean": float("nan"), "p95": float("nan"), "p99": float("nan")}
    return {
        "mean": float(np.mean(errors)),
        "p95": float(np.percentile(errors, 95)),
        "p99": float(np.percentile(errors, 99)),
    }


def _rmse(E: np.ndarray) -> tuple[float, float]:
    pose = layout.pose(E.shape[1] - layout.N_POSE)
    return float(np.sqrt(np.mean(E[:, pose] ** 2))), float(np.sqrt(np.mean(E**2)))


def evaluate(model, segments, horizon: int | None = None) -> dict:
    """One-step RMSE (pose, all) over every predicted row, and with ``horizon`` the RMSE at the last step
    of a ``horizon``-step rollout started at every valid sample."""
    err, roll = [], []
    for X in as_arrays(segments, model.dim):
        if len(X) <= model.history:
            continue
        Y = model.predict(X)
        ok = ~np.isnan(Y[:, 0])
        err.append(model.normalize(X[ok]) - model.normalize(Y[ok]))
        if horizon and len(X) > model.history + horizon:
            starts = np.arange(model.history - 1, len(X) - horizon)
            R = model.rollout(X, starts, horizon)[:, -1]
            roll.append(model.normalize(X[starts + horizon]) - model.normalize(R))
    out = {"n": int(sum(len(e) for e in err))}
    if err:
        pose, all_ = _rmse(np.concatenate(err))
        out.update(rmse_pose=pose, rmse_all=all_)
    if roll:
        pose, all_ = _rmse(np.concatenate(roll))
        out.update(horizon=int(horizon), roll_rmse_pose=pose, roll_rmse_all=all_)
    return out


def error_level(model, segments) -> dict:
    """One-step error level for credibility scaling: mean/p95/p99 over samples of ||y - y_hat|| and of
    ||y(t) - y(t-1)|| (Euclidean, state z-score units), over the 6 pose channels and over all N + 6."""
    pose = layout.pose(model.n_motors)
    e_pose, e_all, d_pose, d_all = [], [], [], []
    for X in as_arrays(segments, model.dim):
        if len(X) <= model.history:
            continue
        Y = model.predict(X)
        ok = ~np.isnan(Y[:, 0])
        E = model.normalize(X[ok]) - model.normalize(Y[ok])
        D = np.diff(model.normalize(X), axis=0)[ok[1:]]
        e_pose.append(np.linalg.norm(E[:, pose], axis=1))
        e_all.append(np.linalg.norm(E, axis=1))
        d_pose.append(np.linalg.norm(D[:, pose], axis=1))
        d_all.append(np.linalg.norm(D, axis=1))
    cat = lambda xs: np.concatenate(xs) if xs else np.zeros(0)  # noqa: E731
    return {
        "pose": norm_stats(cat(e_pose)), "all": norm_stats(cat(e_all)),
        "dy_pose": norm_stats(cat(d_pose)), "dy_all": norm_stats(cat(d_all)),
        "n": int(len(cat(e_all))), "units": "state z-score (Forecaster.normalize), Euclidean norm",
    }


def compare(models: dict, segments, horizon: int, ref) -> dict:
    """{name: {rmse_pose, rmse_all, roll_rmse_pose, roll_rmse_all, n, n_roll}} on common rows.

    One-step rows: k >= max history; rollouts start at every s >= max history - 1 with s + horizon inside
    the segment and are scored at their last step (X[s + horizon]). Units: ``ref.normalize``.
    """
    segs = as_arrays(segments, ref.dim)
    first = max(m.history for m in models.values())  # the first row every model predicts
    out = {}
    for name, m in models.items():
        e1, eh = [], []
        for X in segs:
            if len(X) <= first + 1:
                continue
            Y = m.predict(X)[first:]
            e1.append(ref.normalize(X[first:]) - ref.normalize(Y))
            if len(X) > first + horizon:
                starts = np.arange(first - 1, len(X) - horizon)
                R = m.rollout(X, starts, horizon)[:, -1]
                eh.append(ref.normalize(X[starts + horizon]) - ref.normalize(R))
        r = {"n": int(sum(len(e) for e in e1)), "n_roll": int(sum(len(e) for e in eh)), "horizon": horizon}
        if e1:
            r["rmse_pose"], r["rmse_all"] = _rmse(np.concatenate(e1))
        if eh:
            r["roll_rmse_pose"], r["roll_rmse_all"] = _rmse(np.concatenate(eh))
        out[name] = r
    return out


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


def versus_baselines(table: dict, name: str, rollout_s: float) -> dict:
    """Does model ``name`` of a ``compare`` table beat persistence and constant velocity on pose RMSE, one
    step ahead and at the end of the rollout? A twin that loses to persistence predicts the vehicle no
    better than "nothing changes", so its credibility cannot separate a fault from a manoeuvre.

    -> {"ok": no check lost, "worse": [one sentence per horizon with a lost check], "not_checked":
        [reasons], "checks": [{"at", "metric", "baseline", "model", "baseline_value", "worse"}]}
    """
    m = table[name]
    horizon = m.get("horizon")
    checks, worse, not_checked = [], [], []
    for key, at in (("rmse_pose", "one step"), ("roll_rmse_pose", f"{rollout_s:g} s ({horizon} steps)")):
        lost = []
        for base, label in BASELINE_LABELS.items():
            if base == name or base not in table:
                continue
            a, b = m.get(key), table[base].get(key)
            if not (_finite(a) and _finite(b)):
                not_checked.append(f"{label} at {at}: no common rows with a finite error")
                continue
            checks.append({"at": at, "metric": key, "baseline": base, "model": a, "baseline_value": b,
                           "worse": bool(a > b)})
            if a > b:
                lost.append((label, b))
        if lost:
            worse.append(f"{name} is worse than {' and '.join(label for label, _ in lost)} at {at}: "
                         f"pose RMSE {m[key]:.4f} vs {' and '.join(f'{b:.4f}' for _, b in lost)}"
                         f" - {CONSEQUENCE}")
    return {"ok": not worse, "worse": worse, "not_checked": not_checked, "checks": checks}
