"""Shared by bench/propeller.py and bench/rotor_faults.py: flights, a residual, the detectors over them.

A flight is what the product assembles (``state.logs.assemble_log``, the airborne gate of
``state.segments``), plus for DataFlash logs the autopilot's attitude setpoint (ATT.DesRoll / DesPitch /
DesYaw, read here with pymavlink's DFReader while the data layer for these extras is being built), on the
state's grid. The residual the bias detector reads stands in for the twin's one-step residual: a ridge
regression (``Ridge``) of the next change of roll, pitch, yaw and z on the motors, the last three changes
of each, the attitude, and (where the log has it) the desired-minus-achieved attitude, fitted on healthy
flights only. What the detectors are given per sample is what the twin would give them:
``ThrustAsymmetry.update(t, u, r)`` with u the motor outputs and r the residual (None = not scored).
"""

from __future__ import annotations

import os
import platform
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mdk_mav import geometry
from mdk_mav.config import StateConfig
from mdk_mav.credibility import thrust
from mdk_mav.state.logs import assemble_log
from mdk_mav.state.segments import AIRBORNE, AirborneGate, label_series

RESIDUALS = ("roll", "pitch", "yaw", "z")  # what the ridge predicts (the next change of each)
# The detector reads thrust.CHANNELS: the roll / pitch / yaw residual and the roll / pitch output demand.
# Left out, as measured 2026-12-23: the vertical residual (one weak motor is a torque; the altitude loop
# takes its collective share within a fraction of a second) raised the only false alarms of both benches
# when it was in - a figure-eight climb the ridge had not seen, a CUAV line flight; the yaw demand follows
# every yaw manoeuvre rather than holding a trim (a sine-yaw figure-eight swung it by 2.5-5 healthy std
# for 4 s), it stays with the locator.
KINDS = {"residual": thrust.RESIDUAL, "output": thrust.OUTPUT, "both": thrust.CHANNELS}
LAGS = 3
# ridge penalty x samples: 0.1 chosen on the CUAV leave-one-out (bench/propeller.py --lam: 1e-3 and 1e-2 were
# also run; with three training flights and four nearly collinear motors the weaker penalties let the motor
# coefficients swing between folds)
LAM = 0.1


@dataclass
class Flight:
    name: str
    t: np.ndarray
    X: np.ndarray  # (n, N + 6)
    air: np.ndarray  # bool: the airborne gate
    seg: np.ndarray  # segment index
    geom: geometry.FrameGeometry
    des: np.ndarray | None = None  # (n, 3) roll_des, pitch_des, yaw_des (rad), None without setpoints
    onset: float | None = None  # fault onset (state clock), None = healthy / no onset in the flight
    meta: dict | None = None

    @property
    def n_motors(self) -> int:
        return self.X.shape[1] - 6

    @property
    def takeoff(self) -> float:
        return float(self.t[np.flatnonzero(self.air)[0]])

    def motors_or_nan(self) -> np.ndarray:
        u = self.X[:, : self.n_motors].copy()
        u[~self.air] = np.nan
        return u


def _dataflash_setpoints(path: Path, t: np.ndarray) -> np.ndarray | None:
    from pymavlink import DFReader

    r = DFReader.DFReader_binary(str(path), zero_time_base=False)
    rows = []
    while True:
        m = r.recv_match(type=["ATT"])
        if m is None:
            break
        tt = m.TimeUS * 1e-6 if hasattr(m, "TimeUS") else m.TimeMS * 1e-3
        rows.append((tt, m.DesRoll, m.DesPitch, m.DesYaw))
    if len(rows) < 2:
        return None
    a = np.asarray(rows, dtype=float)
    yaw = np.unwrap(np.radians(a[:, 3]))
    return np.column_stack([np.interp(t, a[:, 0], np.radians(a[:, 1])),
                            np.interp(t, a[:, 0], np.radians(a[:, 2])), np.interp(t, a[:, 0], yaw)])


def load_flight(path: str | Path, onset: float | None = None, setpoints: bool = True) -> Flight:
    path = Path(path)
    s = assemble_log(path, StateConfig())
    labels = label_series(s.segments, AirborneGate())
    t = np.concatenate([g.t for g in s.segments])
    X = np.concatenate([g.X for g in s.segments])
    air = np.concatenate(labels) == AIRBORNE
    seg = np.concatenate([np.full(len(g), i) for i, g in enumerate(s.segments)])
    geom = geometry.from_declared(X.shape[1] - 6, s.motors_from)
    des = _dataflash_setpoints(path, t) if setpoints and path.suffix.lower() == ".bin" else None
    return Flight(path.stem, t, X, air, seg, geom, des, onset)


# ----------------------------------------------------------------------------------------- the residual


def _design(f: Flight) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, Y, ok): features per sample, the next change of roll pitch yaw z, rows usable (airborne from
    LAGS samples before to the next one, one segment)."""
    N = f.n_motors
    P = f.X[:, N:].copy()
    P[:, 5] = np.unwrap(P[:, 5])
    ch = P[:, [3, 4, 5, 2]]
    d = np.vstack([np.zeros((1, 4)), np.diff(ch, axis=0)])
    n = len(f.t)
    cols = [np.ones(n)] + [f.X[:, j] for j in range(N)]
    for lag in range(LAGS):
        cols += [np.roll(d[:, c], lag) for c in range(4)]
    cols += [P[:, 3], P[:, 4]]
    if f.des is not None:
        cols += [f.des[:, 0] - P[:, 3], f.des[:, 1] - P[:, 4],
                 np.remainder(f.des[:, 2] - P[:, 5] + np.pi, 2 * np.pi) - np.pi]
    A = np.column_stack(cols)
    Y = np.vstack([d[1:], np.zeros((1, 4))])
    ok = np.zeros(n, dtype=bool)
    good = f.air.copy()
    for i in range(LAGS, n - 1):
        ok[i] = good[i - LAGS:i + 2].all() and f.seg[i - LAGS] == f.seg[i + 1]
    return A, Y, ok


def change(f: Flight) -> np.ndarray:
    """(n, 4) the change of roll pitch yaw z from the previous sample, aligned as ``Ridge.residual``
    (row i: x[i] - x[i - 1]); what persistence predicts as zero."""
    _, Y, ok = _design(f)
    out = np.full_like(Y, np.nan)
    out[1:] = np.where(ok[:-1, None], Y[:-1], np.nan)
    return out


class Ridge:
    """The twin's stand-in: ridge regression of the next attitude / height change (fitted on healthy
    flights; all of them with setpoints or all without)."""

    def __init__(self, lam: float | None = None) -> None:
        self.lam = LAM if lam is None else lam
        self.W: np.ndarray | None = None

    def fit(self, flights: list[Flight]) -> Ridge:
        parts = [_design(f) for f in flights]
        A = np.concatenate([a[ok] for a, _, ok in parts])
        Y = np.concatenate([y[ok] for _, y, ok in parts])
        s = A.std(axis=0)
        s[0] = 1.0
        s[s == 0] = 1.0
        An = A / s
        W = np.linalg.solve(An.T @ An + self.lam * len(A) * np.eye(A.shape[1]), An.T @ Y)
        self.W = W / s[:, None]
        return self

    def residual(self, f: Flight) -> np.ndarray:
        """(n, 4) roll pitch yaw z: the next change minus the predicted one; NaN where not scored. Row i is
        known at sample i + 1 (the twin scores a prediction when the next state arrives)."""
        A, Y, ok = _design(f)
        r = Y - A @ self.W
        r[~ok] = np.nan
        out = np.full_like(r, np.nan)
        out[1:] = r[:-1]  # align to the sample at which the residual is known
        return out


# ------------------------------------------------------------------------------------------ running


def run(f: Flight, det: thrust.ThrustDetector, R: np.ndarray | None, onset: float | None = None,
        look_s: float | None = None) -> dict:
    """Feed ``det`` the flight sample by sample as the twin would (u = the motor outputs, None when not
    airborne; residual = the ridge's roll / pitch / yaw row, None when it has none; a new segment is a
    reset of the sums). Returns the first alarm before ``onset`` (a false one; None = no onset: every alarm
    counts as "after"), the first at or after it with its finding, the finding ``look_s`` after that
    alarm's reference (the onset, else the take-off) if the alarm is on then, and the alarm episodes."""
    U = f.X[:, : f.n_motors]
    ref = f.takeoff if onset is None else onset
    out = {"false": None, "false_finding": None, "alarm": None, "finding": None, "later": None, "episodes": 0}
    was, prev_seg = False, None
    for i, ti in enumerate(f.t.tolist()):
        if prev_seg is not None and f.seg[i] != prev_seg:
            det.bias.update(ti, None)
        prev_seg = f.seg[i]
        res = None if R is None or not np.all(np.isfinite(R[i, :3])) else R[i, :3]
        on = det.update(ti, U[i] if f.air[i] else None, res)
        rising = on and not was
        was = on
        out["episodes"] += int(rising)
        if onset is not None and rising and ti < onset and out["false"] is None:
            out["false"], out["false_finding"] = ti, det.finding()
        if on and (onset is None or ti >= onset) and out["alarm"] is None:
            out["alarm"], out["finding"] = ti, det.finding()
        if look_s is not None and out["later"] is None and ti >= ref + look_s and out["alarm"] is not None:
            out["later"] = det.finding() if on else out["finding"]
    if out["later"] is None:
        out["later"] = out["finding"]
    return out


def named(finding: dict | None) -> int | None:
    return (((finding or {}).get("numbers") or {}).get("location") or {}).get("motor")


def calibrate(train: list[Flight], kind: str, settings: dict | None = None) -> tuple[Ridge | None, dict]:
    """The detector of one split from its healthy ``train`` flights only (``thrust.calibrate`` on
    ``KINDS[kind]``, ``settings`` over its DEFAULTS). With residual channels it is calibrated on held-out
    residuals - each training flight's from a ridge fitted on the others, so the threshold sees flights
    the predictor did not - and the twin's stand-in is then the ridge fitted on all of them. Returns
    (ridge or None, the detector's meta: ``fresh`` makes one per flight)."""
    channels = KINDS[kind]
    needs = kind != "output"
    series = [(f.t, f.motors_or_nan(), Ridge().fit([g for g in train if g is not f]).residual(f)[:, :3]
               if needs else None) for f in train]
    meta = thrust.calibrate(series, train[0].geom, channels, settings=settings)
    model = Ridge().fit(train) if needs else None
    return model, meta


def fresh(meta: dict, f: Flight) -> thrust.ThrustDetector:
    return thrust.ThrustDetector.from_meta(meta, f.geom)


def header(title: str) -> str:
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    return (f"{title} - {time.strftime('%Y-%m-%d %H:%M %Z')}, {platform.machine()} {os.cpu_count()} cores "
            f"({platform.node()}), load average {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}")


def add_args(ap) -> None:
    """The detector settings both benches take (defaults: thrust.DEFAULTS) and the ridge's penalty."""
    r, o = thrust.DEFAULTS["residual"], thrust.DEFAULTS["output"]
    ap.add_argument("--k", type=float, default=r["k"], help="reference of the residual channels, std")
    ap.add_argument("--margin", type=float, default=r["margin"], help="threshold margin, residual channels")
    ap.add_argument("--k-out", type=float, default=o["k"], help="reference of the output channels, std")
    ap.add_argument("--margin-out", type=float, default=o["margin"], help="threshold margin, output channels")
    ap.add_argument("--smooth-out", type=float, default=o["smooth_s"], help="output channels boxcar, s")
    ap.add_argument("--kinds", default="both,residual,output", help="channel sets: both, residual, output")
    ap.add_argument("--lam", type=float, default=LAM, help="the ridge stand-in's penalty")


def settings_of(a) -> dict:
    global LAM
    LAM = a.lam
    return {"residual": {"k": a.k, "margin": a.margin},
            "output": {"k": a.k_out, "margin": a.margin_out, "smooth_s": a.smooth_out}}


def describe(a) -> str:
    return (f"residual channels (roll, pitch, yaw) k = {a.k} std, margin {a.margin}; output channels (roll, "
            f"pitch demand) k = {a.k_out} std, margin {a.margin_out}, boxcar {a.smooth_out:g} s; budget 1 "
            f"false alarm per airborne hour; ridge penalty {a.lam:g}")
