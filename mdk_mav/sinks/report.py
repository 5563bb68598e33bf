"""Replay outputs that take plain arrays: one-step RMSE (twin and honest baselines), credibility.csv,
summary.json and the console table (report.png: ``sinks.plot``).

Everything here is a small pure function over numpy arrays, so it is tested on hand-built numbers and
stays independent of how the twin produced them. Arrays follow the project conventions: time ``t`` (n,)
seconds, states ``Y`` / predictions ``Y_hat`` (n, N + 6) in mdk_mav.layout order (N motors, then the
pose) and physical units, with NaN rows where there is no prediction (the first ``history`` samples of
each segment).
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from mdk_mav import STATE_FIELDS, layout, record
from mdk_mav.credibility.envelope import verdict

YAW = -1  # the last channel of every frame's state (mdk_mav.layout)


def fields_of(Y: np.ndarray) -> tuple[str, ...]:
    """Channel names of states with ``Y.shape[-1]`` columns (N motors + the pose)."""
    return layout.state_fields(np.shape(Y)[-1] - layout.N_POSE)


# ---- errors and baselines -------------------------------------------------------------------------


def residuals(Y_hat: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """Y_hat - Y, with the yaw residual wrapped to (-pi, pi]: a prediction of 179 deg for a true -179 deg
    is 2 deg off, not 358 (yaw is unwrapped upstream, but a model may land on another branch)."""
    R = np.asarray(Y_hat, dtype=np.float64) - np.asarray(Y, dtype=np.float64)
    R[..., YAW] = np.arctan2(np.sin(R[..., YAW]), np.cos(R[..., YAW]))
    return R


def rmse_per_channel(Y_hat: np.ndarray, Y: np.ndarray, mask: np.ndarray | None = None,
                     scale: np.ndarray | None = None) -> np.ndarray:
    """Root mean square one-step error per channel over the rows in ``mask`` (default: rows where both
    are finite). ``scale`` (N + 6,) divides each channel first (normalized units). All-NaN if no row."""
    R = residuals(Y_hat, Y)
    if mask is None:
        mask = np.isfinite(R).all(axis=1)
    R = R[np.asarray(mask, dtype=bool)]
    if scale is not None:
        R = R / np.asarray(scale, dtype=np.float64)
    if len(R) == 0:
        return np.full(R.shape[1], np.nan)
    return np.sqrt(np.mean(R**2, axis=0))


def rmse_overall(per_channel: np.ndarray, channels: slice | Sequence[int] = slice(None)) -> float:
    """One number from per-channel RMSEs: sqrt of the mean of the squared channel RMSEs (= the RMSE over
    all scalar residuals of those channels, since every channel has the same rows)."""
    v = np.asarray(per_channel, dtype=np.float64)[channels]
    return float(np.sqrt(np.mean(v**2))) if len(v) else float("nan")


def persistence_pred(X: np.ndarray) -> np.ndarray:
    """One-step persistence forecast of one segment: Y[k] = X[k-1]; row 0 NaN."""
    X = np.asarray(X, dtype=np.float64)
    Y = np.full_like(X, np.nan)
    Y[1:] = X[:-1]
    return Y


def constvel_pred(X: np.ndarray) -> np.ndarray:
    """One-step constant-velocity forecast of one segment, the rule of twin.baselines.ConstVel: pose
    Y[k] = X[k-1] + (X[k-1] - X[k-2]) with the yaw step wrapped, motors persist; rows 0, 1 NaN."""
    X = np.asarray(X, dtype=np.float64)
    Y = np.full_like(X, np.nan)
    if len(X) < 3:
        return Y
    d = X[1:-1] - X[:-2]
    d[:, YAW] = np.arctan2(np.sin(d[:, YAW]), np.cos(d[:, YAW]))
    d[:, : X.shape[1] - layout.N_POSE] = 0.0
    Y[2:] = X[1:-1] + d
    return Y


def per_segment(fn: Callable[[np.ndarray], np.ndarray], segments: Sequence[np.ndarray]) -> np.ndarray:
    """Apply a one-segment forecaster to every segment and concatenate (never predicting across a gap)."""
    if not segments:
        return np.zeros((0, len(STATE_FIELDS)))
    return np.concatenate([fn(X) for X in segments])


def inverse_std(normalize: Callable[[np.ndarray], np.ndarray], d: int = len(STATE_FIELDS)) -> np.ndarray:
    # d: the state's channels, N + 6 (10 for the quad)
    """1/std per channel of an affine z-score map, probed at 0 and 1 (the map is (x - mean) / std)."""
    z0 = np.asarray(normalize(np.zeros((1, d))), dtype=np.float64)[0]
    z1 = np.asarray(normalize(np.ones((1, d))), dtype=np.float64)[0]
    return z1 - z0


def rmse_block(Y_hat: np.ndarray, Y: np.ndarray, mask: np.ndarray, inv_std: np.ndarray | None) -> dict:
    """RMSE of one forecaster as it goes into summary.json: physical and normalized, per channel, plus
    overall normalized numbers for the pose (what credibility scores) and for all N + 6 channels."""
    phys = rmse_per_channel(Y_hat, Y, mask)
    fields = fields_of(Y)
    out: dict = {"physical": dict(zip(fields, phys.tolist(), strict=True))}
    if inv_std is not None:
        norm = rmse_per_channel(Y_hat, Y, mask, scale=1.0 / np.asarray(inv_std))
        out["normalized"] = dict(zip(fields, norm.tolist(), strict=True))
        out["normalized_pose"] = rmse_overall(norm, layout.pose(len(fields) - layout.N_POSE))
        out["normalized_all"] = rmse_overall(norm)
    return out


def common_mask(*preds: np.ndarray) -> np.ndarray:
    """Rows where every forecaster has a finite prediction: comparisons are made on the same samples."""
    m = None
    for P in preds:
        ok = np.isfinite(np.asarray(P)).all(axis=1)
        m = ok if m is None else (m & ok)
    return m


# ---- credibility events -----------------------------------------------------------------------------


def detection_latency(t: np.ndarray, C: np.ndarray, gamma: float, onset: float | None) -> float | None:
    """Seconds from the fault onset to the first sample at or after it with C < gamma (None if the twin
    never flags it, or no onset is known)."""
    if onset is None:
        return None
    t = np.asarray(t, dtype=np.float64)
    C = np.asarray(C, dtype=np.float64)
    hit = np.flatnonzero((t >= onset) & np.isfinite(C) & (C < gamma))
    return float(t[hit[0]] - onset) if len(hit) else None


def time_below(t: np.ndarray, C: np.ndarray, gamma: float, dt: float) -> float:
    """Seconds with C < gamma, each sample standing for one grid step ``dt``."""
    C = np.asarray(C, dtype=np.float64)
    return float(np.count_nonzero(np.isfinite(C) & (C < gamma)) * dt)


# ---- files ------------------------------------------------------------------------------------------


_PAIRS = ("y_hat", "x")  # their columns are per state channel, interleaved: m1_pred, m1_true, m2_pred, ...
_CSV = tuple(f for f in record.FIELDS if f.csv and f.name not in _PAIRS)


def csv_columns(n_motors: int = 4) -> list[str]:
    """credibility.csv's header: every record field with csv columns (mdk_mav/record.py says what each
    is), then the predicted and true state per channel."""
    cols = [c for f in _CSV for c in f.csv]
    for name in layout.state_fields(n_motors):
        cols += [f"{name}_pred", f"{name}_true"]
    return cols


def _num(v: float) -> str:
    # Empty for undefined (pandas and spreadsheets read it as missing); repr keeps full precision.
    return "" if not math.isfinite(v) else repr(float(v))


def _envelope(v) -> list:
    # out_of_envelope: 1 a flight condition outside, 2 only motor levels outside, 0 inside, empty when not
    # judged; envelope_features: every feature outside, "+"-joined
    return ["" if v is None else verdict(v), "+".join(o.name for o in v or ())]


def _finding(v) -> list:
    # finding_kind, finding: the active finding's kind and the line the GCS was told (empty: no alarm)
    return ["", ""] if not isinstance(v, dict) else [v.get("kind", ""), v.get("text", "")]


def _cell(f, v) -> list:
    """The csv cells of field ``f``'s value ``v`` (None: the twin does not produce the field)."""
    if f.name == "envelope":
        return _envelope(v)
    if f.name == "finding":
        return _finding(v)
    if v is None:
        return [""]
    if f.name == "t":
        return [repr(float(v))]
    if f.kind in ("bool", "int"):
        return [int(v)]
    if f.kind == "flag":
        return ["" if not math.isfinite(v) else int(v)]
    return [_num(v)]


def write_csv(path: str | Path, run) -> Path:
    """credibility.csv: one row per sample of ``run`` (a twin.batch.TwinRun), the columns of
    ``csv_columns``."""
    path = Path(path)
    Y_hat = np.asarray(run.y_hat, dtype=np.float64)
    Y = np.asarray(run.x, dtype=np.float64)
    cols = [(f, getattr(run, f.name)) for f in _CSV]
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(csv_columns(Y.shape[1] - layout.N_POSE))
        for k in range(len(Y)):
            row = [c for f, col in cols for c in _cell(f, None if col is None else col[k])]
            for j in range(Y.shape[1]):
                row += [_num(Y_hat[k, j]), _num(Y[k, j])]
            w.writerow(row)
    os.replace(tmp, path)
    return path


def jsonable(obj):
    """Plain JSON types; non-finite floats become null (JSON has no NaN)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer, int)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def write_summary(path: str | Path, summary: dict) -> Path:
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(jsonable(summary), indent=2, allow_nan=False) + "\n")
    os.replace(tmp, path)
    return path


# ---- console ----------------------------------------------------------------------------------------


def _fmt(v, spec: str = ".4f", none: str = "-") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return none
    return format(v, spec) if isinstance(v, float) else str(v)


def format_table(summary: dict) -> str:
    """The short console table: normalized RMSE of the twin (with / without evolution) against the
    persistence and constant-velocity baselines on the same samples, then the evolution counters."""
    r = summary["rmse"]
    rows = [("forecaster", "RMSE pose (z)", "RMSE all (z)", "xyz [m]", "rpy [deg]")]
    for key, label in (("with_evolution", "twin, evolving"), ("without_evolution", "twin, frozen"),
                       ("persistence", "persistence"), ("constvel", "constant velocity")):
        b = r.get(key)
        if b is None:
            continue
        phys = b["physical"]
        xyz = rmse_overall(np.array([phys[c] for c in ("x", "y", "z")], dtype=float))
        rpy = math.degrees(rmse_overall(np.array([phys[c] for c in ("roll", "pitch", "yaw")], dtype=float)))
        rows.append((label, _fmt(b.get("normalized_pose")), _fmt(b.get("normalized_all")),
                     _fmt(xyz), _fmt(rpy, ".3f")))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) if i == 0 else c.rjust(w)
                       for i, (c, w) in enumerate(zip(row, widths, strict=True)))
             for row in rows]
    lines.insert(1, "-" * len(lines[0]))
    e = summary["evolution"]
    lat = summary.get("detection_latency_s")
    fault = summary.get("fault")
    lines += [
        "",
        f"samples {summary['samples']} ({summary['duration_s']:.1f} s), scored {summary['scored_samples']}"
        + (f"; {summary['excluded']['line']}" if summary.get("excluded") else ""),
        f"gamma {e['gamma']:g}: triggers {e['triggers']}, accepted {e['accepted']}, "
        f"rolled back {e['rolled_back']}, reverted by probation {e.get('reverted', 0)}, "
        f"time below gamma {e['time_below_gamma_s']:.1f} s",
    ]
    env = summary.get("envelope") or {}
    if env.get("outside_samples") or env.get("motors_only_samples"):
        lines.append(f"envelope: {env['line']}")
    reason = (summary.get("credibility") or {}).get("undefined_reason")
    if reason:
        lines.append(f"credibility: {reason}")
    dropped = summary.get("input_twin_frames_dropped")
    if dropped:
        lines.append(f"input: {dropped} twin frames of an earlier run dropped from annotated.tlog")
    if fault is not None:
        lines.append("detection latency: " + (f"{lat:.2f} s after the fault onset" if lat is not None
                                              else "not detected (C never fell below gamma after the onset)"))
    return "\n".join(lines)
