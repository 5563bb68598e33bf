"""report.png of a replay: truth vs one-step prediction for the pose and the motors, and C(t) with gamma,
the evolution events and the fault onset. Plain arrays in (project conventions: ``t`` (n,) seconds, states
(n, N + 6) in mdk_mav.layout order - N motors, then the pose - and physical units, NaN rows where there is
no prediction). One panel per motor, so a hexa's report shows six.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mdk_mav import layout
from mdk_mav.sinks.report import YAW, rmse_per_channel


def _break_gaps(t: np.ndarray, dt: float, *arrays: np.ndarray):
    """Insert a NaN row where consecutive times are more than 1.5 grid steps apart, so lines are not
    drawn across telemetry gaps."""
    t = np.asarray(t, dtype=np.float64)
    if len(t) < 2:
        return (t, *arrays)
    cut = np.flatnonzero(np.diff(t) > 1.5 * dt) + 1
    out_t = np.insert(t, cut, np.nan)
    out = [np.insert(np.asarray(a, dtype=np.float64), cut, np.nan, axis=0) for a in arrays]
    return (out_t, *out)


_UNITS = {**{f"m{i}": "0-1" for i in range(1, layout.MAX_MOTORS + 1)}, "x": "m", "y": "m", "z": "m",
          "roll": "deg", "pitch": "deg", "yaw": "deg"}
# smallest half-range a panel shows, so hover noise is not blown up
_FLOOR = {"m": 0.5, "deg": 2.0, "0-1": 0.05}


def truth_limits(y: np.ndarray, floor: float, margin: float = 0.25) -> tuple[float, float] | None:
    """y-limits around the finite values of ``y``: their range plus ``margin`` of it on each side, and at
    least ``floor`` either side of the centre."""
    y = np.asarray(y, dtype=np.float64)
    y = y[np.isfinite(y)]
    if len(y) == 0:
        return None
    lo, hi = float(y.min()), float(y.max())
    pad = margin * (hi - lo)
    lo, hi = lo - pad, hi + pad
    mid = 0.5 * (lo + hi)
    half = max(0.5 * (hi - lo), floor)
    return mid - half, mid + half


def wrap_deg(a: np.ndarray) -> np.ndarray:
    """Angles in degrees wrapped to [-180, 180), with NaN where the wrapped series jumps by more than
    180 degrees, so a line plot does not draw a vertical stroke across the panel at every wrap."""
    w = (np.asarray(a, dtype=np.float64) + 180.0) % 360.0 - 180.0
    if len(w) > 1:
        jump = np.abs(np.diff(w)) > 180.0
        w[1:][jump] = np.nan
    return w


def _panel_data(Y, Y_hat, Y_frozen):
    """The pose and motor columns for plotting: angles in degrees, yaw wrapped (an unwrapped yaw after a
    few turns reads as -2000 deg, which no operator recognises)."""
    out = []
    for A in (Y, Y_hat, Y_frozen):
        if A is None:
            out.append(None)
            continue
        B = np.asarray(A, dtype=np.float64).copy()
        att = layout.attitude(B.shape[1] - layout.N_POSE)
        B[:, att] = np.degrees(B[:, att])
        B[:, YAW] = wrap_deg(B[:, YAW])
        out.append(B)
    return out


def plot_report(path: str | Path, t, Y, Y_hat, C, gamma: float, *, dt: float,
                Y_frozen=None, C_frozen=None, accepted_t: Sequence[float] = (),
                rolled_back_t: Sequence[float] = (), fault_onset: float | None = None, title: str = "",
                mask: np.ndarray | None = None, note: str | None = None, banner: str | None = None,
                marks: Sequence[tuple] = ()) -> Path:
    """report.png: truth vs one-step prediction for the six pose channels and the N motors, and C(t)
    with the gamma line, the evolution events (accepted / rolled back) and the fault onset if known. Time
    axis in seconds from the first sample. ``mask`` selects the rows the RMSE in the panel titles is
    computed on (default: rows with a prediction), so the titles can match summary.json; ``note`` is
    written on the C panel (e.g. why C was never computed); ``banner`` in red under the title (the
    generic twin's label); ``marks`` (t from the first sample, lane "twin" | "autopilot", severity name,
    text): two lanes under C, the twin's WARNINGs and the autopilot's own records (timeline_marks)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.asarray(t, dtype=np.float64)
    t0 = float(t[0]) if len(t) else 0.0
    n = np.shape(Y)[1] - layout.N_POSE  # motors
    fields, att, yaw = layout.state_fields(n), layout.attitude(n), n + layout.N_POSE - 1
    # One-step predictions sit on top of the truth at any usable rate, so each title states the error.
    titles = []
    for A, tag in ((Y_hat, "twin" if Y_frozen is None else "evolving"), (Y_frozen, "frozen")):
        if A is not None:
            r = rmse_per_channel(A, Y, mask)
            r[att] = np.degrees(r[att])
            titles.append([f"{tag} {v:.3g}" for v in r])
    Yp, Yhp, Yfp = _panel_data(Y, Y_hat, Y_frozen)
    ts, Yp, Yhp, Cs = _break_gaps(t - t0, dt, Yp, Yhp, np.asarray(C, dtype=np.float64))
    if Yfp is not None:
        _, Yfp = _break_gaps(t - t0, dt, Yfp)
    onset = None if fault_onset is None else float(fault_onset) - t0

    fig = plt.figure(figsize=(15, 12), dpi=100, constrained_layout=True)
    cols = math.lcm(3, n)  # three pose panels a row, the n motor panels on one row, all of equal width
    pw, mw = cols // 3, cols // n
    gs = fig.add_gridspec(4, cols, height_ratios=[1, 1, 0.9, 1.1])
    cells = [(j, gs[(j - n) // 3, pw * ((j - n) % 3) : pw * ((j - n) % 3) + pw]) for j in range(n, n + 6)]
    cells += [(j, gs[2, mw * j : mw * j + mw]) for j in range(n)]
    for j, cell in cells:
        name = fields[j]
        ax = fig.add_subplot(cell)
        ax.plot(ts, Yp[:, j], color="black", lw=1.3, label="telemetry", zorder=3)  # on top: the reference
        if Yfp is not None:
            ax.plot(ts, Yfp[:, j], color="tab:orange", lw=0.9, ls="--", label="twin, frozen")
        ax.plot(ts, Yhp[:, j], color="tab:blue", lw=0.9, label="twin" if Yfp is None else "twin, evolving")
        if onset is not None:
            ax.axvline(onset, color="tab:red", lw=1.0, ls=":")
        # Scale to the telemetry: a twin that has lost track would otherwise flatten the truth to a line.
        lim = truth_limits(Yp[:, j], _FLOOR[_UNITS[name]])
        if lim is not None:
            if j == yaw:
                lim = (max(lim[0], -185.0), min(lim[1], 185.0))
                if lim[1] - lim[0] > 200:  # compass quarters read faster than 150 / -150
                    ax.set_yticks([-180, -90, 0, 90, 180])
            ax.set_ylim(*lim)
            preds = [A[:, j] for A in (Yhp, Yfp) if A is not None]
            if any(np.any((P < lim[0]) | (P > lim[1])) for P in preds):
                ax.text(0.99, 0.02, "predictions clipped", transform=ax.transAxes, ha="right", va="bottom",
                        fontsize=7, color="dimgray", zorder=5,
                        bbox={"facecolor": "white", "edgecolor": "none", "alpha": 0.8, "pad": 1.5})
        unit = "PWM scaled" if _UNITS[name] == "0-1" else _UNITS[name]
        label = f"{name}, wrapped" if j == yaw else name
        sep = "\n" if j < n else "   "
        ax.set_title(f"{label} [{unit}]{sep}RMSE " + " / ".join(rmse_txt[j] for rmse_txt in titles),
                     fontsize=9)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=8)
        if j == n:
            ax.legend(fontsize=8, loc="best")
    axc = fig.add_subplot(gs[3, :])
    if C_frozen is not None:
        _, Cf = _break_gaps(t - t0, dt, np.asarray(C_frozen, dtype=np.float64))
        axc.plot(ts, Cf, color="tab:orange", lw=0.8, alpha=0.8, label="C(t), frozen twin")
        Cs_all = np.concatenate([Cs, Cf])
    else:
        Cs_all = Cs
    axc.plot(ts, Cs, color="tab:blue", lw=1.0, label="credibility C(t)")
    axc.axhline(gamma, color="tab:gray", ls="--", lw=1.0, label=f"gamma = {gamma:g}")
    finite = Cs_all[np.isfinite(Cs_all)]
    # Zoom on the range that matters (C near gamma), never hiding the lowest C or the gamma line.
    lo = max(0.0, min(float(finite.min()) if len(finite) else 0.0, gamma) - 0.05)
    if len(accepted_t):
        a = np.asarray(accepted_t, dtype=np.float64) - t0
        axc.scatter(a, np.interp(a, t - t0, np.nan_to_num(C, nan=1.0)), marker="^", s=40, color="tab:green",
                    zorder=3, label=f"evolution accepted ({len(a)})")
    if len(rolled_back_t):
        r = np.asarray(rolled_back_t, dtype=np.float64) - t0
        axc.scatter(r, np.interp(r, t - t0, np.nan_to_num(C, nan=1.0)), marker="x", s=40, color="tab:red",
                    zorder=3, label=f"evolution rolled back ({len(r)})")
    if onset is not None:
        axc.axvline(onset, color="tab:red", lw=1.0, ls=":", label=f"fault onset (t = {onset:.1f} s)")
    if note:
        axc.text(0.5, 0.5, note, transform=axc.transAxes, ha="center", va="center", fontsize=9, wrap=True,
                 bbox={"facecolor": "lightyellow", "edgecolor": "tab:gray", "pad": 4})
    if marks:
        span = (float(np.nanmin(ts)), float(np.nanmax(ts))) if len(ts) else None
        lo = timeline_marks(axc, marks, lo, span)
    axc.set_ylim(lo - 0.02, 1.01)
    if len(ts):
        axc.set_xlim(float(np.nanmin(ts)), float(np.nanmax(ts)))
    axc.set_xlabel("time since first sample [s]")
    axc.set_ylabel("C")
    axc.grid(alpha=0.3)
    axc.legend(fontsize=8, loc="lower left", ncol=3)
    if title or banner:
        fig.suptitle(title + (f"\n{banner}" if banner else ""), fontsize=11,
                     color="tab:red" if banner else "black")
    path = Path(path)
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)
    return path


SEVERITY_COLOR = {"EMERGENCY": "darkred", "ALERT": "darkred", "CRITICAL": "tab:red", "ERROR": "tab:red",
                  "WARNING": "tab:orange", "NOTICE": "goldenrod", "INFO": "tab:gray", "DEBUG": "lightgray"}
LABELLED = ("EMERGENCY", "ALERT", "CRITICAL", "ERROR", "WARNING")
MAX_LABELS = 8  # texts written per lane (the first ones): more only clutter the panel


def timeline_marks(ax, marks, lo: float, span: tuple[float, float] | None = None) -> float:
    """Two lanes below the C curve: the twin's WARNINGs (upper) and the autopilot's records (lower), one
    tick per event coloured by severity, the first WARNING-or-worse texts written; returns the new bottom
    of the panel. Marks outside ``span`` (the plotted time range) are left out: a record logged before the
    first sample put its text far outside the axes, and constrained layout then ran for minutes
    (a PX4 SITL log, 2026-12-23)."""
    step = 0.06
    y = {"twin": lo - step, "autopilot": lo - 2 * step}
    labelled = {"twin": 0, "autopilot": 0}
    if span is not None:
        marks = [m for m in marks if np.isfinite(m[0]) and span[0] <= m[0] <= span[1]]
    for t, lane, sev, text in sorted(marks, key=lambda m: m[0]):
        yl = y.get(lane, y["autopilot"])
        ax.plot([t, t], [yl - 0.02, yl + 0.02], color=SEVERITY_COLOR.get(sev, "tab:gray"), lw=1.2)
        if sev in LABELLED and labelled.get(lane, 0) < MAX_LABELS:
            labelled[lane] = labelled.get(lane, 0) + 1
            ax.text(t, yl + 0.025, text[:40], fontsize=6, rotation=20, color=SEVERITY_COLOR.get(sev, "black"),
                    clip_on=True)  # a label near the right edge must not widen the figure's layout
    for lane, yl in y.items():
        ax.text(0.0, yl, f"{lane} ", transform=ax.get_yaxis_transform(), ha="right", va="center", fontsize=7)
    return lo - 2 * step - 0.03
