"""The training envelope: the range of conditions the twin was trained on, and whether a sample is in it.

A twin that was never shown 14 m/s or 35 degrees of bank has no basis to predict them: a low C there
may mean "the twin has never seen this" rather than "the vehicle is not behaving like itself". The
envelope lets the operator tell the two apart (docs/CREDIBILITY.md, "Training envelope").

    env = fit(train_arrays, rate_hz)          # at training time -> model.meta["envelope"] (JSON-like)
    check = EnvelopeCheck(env)                # owned by the Twin, fed every sample, reset on gaps
    out = check.update(t, x)                  # None: not judged; (): inside; (Outside, ...): outside

Features, from the state (mdk_mav.layout order) on the grid:
  h_speed    horizontal speed, m/s     |(x, y)[k] - (x, y)[k-m]| / (t[k] - t[k-m])
  v_speed    climb rate, m/s (up > 0)  -(z[k] - z[k-m]) / (t[k] - t[k-m])
  tilt       deg                       arccos(cos roll cos pitch)
  roll, pitch  deg
  yaw_rate   |d yaw / dt|, deg/s       over the same m samples (yaw step wrapped)
  m1 .. mN   motor output level [0, 1]
  motor_spread  max - min of the motor levels
  rate_hz    the grid rate, 1 / (t[k] - t[k-1])
  noise      the pose sensor noise over the last 10 s, RMS x the training level (credibility/noise.py; the
             credibility meter measures it, meta["envelope"]["noise"] holds the training level)
m = SPAN_S * rate_hz samples (at least 1): differences over 0.2 s rather than one grid step, so the noise of
one position sample does not read as a speed the vehicle never flew.

Each feature's range is its [0.5, 99.5] percentile over the nominal airborne training samples, widened
on both sides by MARGIN of the range plus a floor in the feature's unit (FLOOR): robust to the odd
outlier, and a flight exactly like the training ones stays inside. A sample is outside when any feature
is beyond its range; features that cannot be computed yet (the first m samples after a gap) are not
judged.

Conditions and effort: speeds, attitude, yaw rate and the grid rate describe what the vehicle is doing
(the flight conditions); the motor levels are also what the vehicle *answers* with - a degraded motor
drives its own output and the spread beyond anything seen in training while the flight conditions stay
ordinary. So "outside the envelope" (the flag: MDK_ENV 1, the csv's 1, the STATUSTEXT, the WARNING's
note) means a flight condition is outside; motor levels alone outside (``EFFORT_ONLY``: MDK_ENV 2) are
reported as such and never soften a warning - that is how a motor fault looks.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from mdk_mav import layout, log
from mdk_mav.credibility import noise

logger = log.get(__name__)

VERSION = 1
PERCENTILES = (0.5, 99.5)
MARGIN = 0.10  # of the feature's training range, on each side
SPAN_S = 0.2
MIN_SAMPLES = 50  # fewer training samples with every feature defined: no envelope (unknown)

# name -> (what a person reads, unit, floor of the margin in that unit)
POSE_FEATURES = {
    "h_speed": ("horizontal speed", "m/s", 0.5),
    "v_speed": ("vertical speed", "m/s", 0.3),
    "tilt": ("tilt", "deg", 3.0),
    "roll": ("roll", "deg", 3.0),
    "pitch": ("pitch", "deg", 3.0),
    "yaw_rate": ("yaw rate", "deg/s", 10.0),
}
SHORT = {"h_speed": "h speed", "v_speed": "v speed", "motor_spread": "spread", "rate_hz": "rate",
         "noise": "noise"}
MOTOR_FLOOR = 0.03
RATE_FLOOR = 0.05  # of the grid rate


INSIDE, CONDITIONS, EFFORT_ONLY = 0, 1, 2  # verdict(): the MDK_ENV value and the csv's out_of_envelope


def is_effort(name: str) -> bool:
    """A motor feature (m1 .. mN, motor_spread): the vehicle's answer rather than its flight condition."""
    return name == "motor_spread" or (name[:1] == "m" and name[1:].isdigit())


def conditions(found) -> tuple:
    """The flight-condition features among ``found`` (not the motor levels)."""
    return tuple(o for o in found or () if not is_effort(o.name))


def verdict(found) -> int | None:
    """None not judged; INSIDE; CONDITIONS (a flight condition outside); EFFORT_ONLY (motor levels only)."""
    if found is None:
        return None
    if not found:
        return INSIDE
    return CONDITIONS if conditions(found) else EFFORT_ONLY


class Outside(NamedTuple):
    """One feature outside its range: its value and the bound it crossed."""

    name: str
    value: float
    limit: float

    def text(self, short: bool = False) -> str:
        """``horizontal speed 14.2 m/s > 9.8``; ``short``: ``h speed ...`` (a STATUSTEXT has 50 bytes)."""
        label, unit = describe_feature(self.name)
        if short:
            label = SHORT.get(self.name, label)
        sign = ">" if self.value > self.limit else "<"
        d = _digits(unit)
        if f"{self.value:.{d}f}" == f"{self.limit:.{d}f}":
            d += 1  # "1.8 m/s > 1.8" reads as a bug: one more digit shows the two apart
        return f"{label} {self.value:.{d}f}{' ' + unit if unit else ''} {sign} {self.limit:.{d}f}"


def _digits(unit: str) -> int:
    return 2 if unit in ("", "level") else 1


def describe_feature(name: str) -> tuple[str, str]:
    """(label, unit) of a feature name."""
    if name in POSE_FEATURES:
        return POSE_FEATURES[name][:2]
    if name == "motor_spread":
        return "motor spread", ""
    if name == "rate_hz":
        return "grid rate", "Hz"
    if name == "noise":
        return "sensor noise", "x training"
    return f"motor {name[1:]}", ""


def feature_names(n_motors: int) -> list[str]:
    return [*POSE_FEATURES, *(f"m{i}" for i in range(1, n_motors + 1)), "motor_spread", "rate_hz"]


def span_samples(rate_hz: float) -> int:
    return max(1, int(round(SPAN_S * float(rate_hz))))


def feature_table(t: np.ndarray, X: np.ndarray, span: int) -> dict[str, np.ndarray]:
    """Every feature for every row of ONE segment (t (n,), X (n, N + 6)); NaN where it needs rows before
    the segment's start. The training fit and the runtime check both use this."""
    t = np.asarray(t, dtype=np.float64)
    X = np.asarray(X, dtype=np.float64)
    n, dim = X.shape
    nm = layout.n_motors_of(dim)
    ix, iy, iz, ir, ip, iw = range(nm, nm + 6)
    out = {}
    nan = np.full(n, np.nan)

    def back(col: np.ndarray, m: int) -> np.ndarray:
        d = nan.copy()
        d[m:] = col[m:] - col[:-m]
        return d

    dt = back(t, span)
    with np.errstate(invalid="ignore", divide="ignore"):
        out["h_speed"] = np.hypot(back(X[:, ix], span), back(X[:, iy], span)) / dt
        out["v_speed"] = -back(X[:, iz], span) / dt
        out["tilt"] = np.degrees(np.arccos(np.clip(np.cos(X[:, ir]) * np.cos(X[:, ip]), -1.0, 1.0)))
        out["roll"] = np.degrees(X[:, ir])
        out["pitch"] = np.degrees(X[:, ip])
        dyaw = back(X[:, iw], span)
        out["yaw_rate"] = np.degrees(np.abs(np.arctan2(np.sin(dyaw), np.cos(dyaw)))) / dt
        M = X[:, :nm]
        for i in range(nm):
            out[f"m{i + 1}"] = M[:, i].copy()
        out["motor_spread"] = M.max(axis=1) - M.min(axis=1)
        out["rate_hz"] = 1.0 / back(t, 1)
    return out


def sample_features(t: float, x, t_back: float | None, x_back, t_prev: float | None) -> dict[str, float]:
    """The features of one sample from it, the sample ``span`` rows back and the previous one's time
    (None before them: NaN); the runtime's per-sample form of :func:`feature_table` (same numbers, a
    tenth of the time on one row)."""
    nm = len(x) - layout.N_POSE
    px, py, pz, r, p, yaw = (float(v) for v in x[nm:])
    motors = [float(v) for v in x[:nm]]
    out = {"roll": math.degrees(r), "pitch": math.degrees(p),
           "tilt": math.degrees(math.acos(max(-1.0, min(1.0, math.cos(r) * math.cos(p)))))}
    nan = math.nan
    if t_back is None or t - t_back <= 0:
        out["h_speed"] = out["v_speed"] = out["yaw_rate"] = nan
    else:
        dt = t - t_back
        bx, by, bz, _, _, byaw = (float(v) for v in x_back[nm:])
        out["h_speed"] = math.hypot(px - bx, py - by) / dt
        out["v_speed"] = -(pz - bz) / dt
        dyaw = yaw - byaw
        out["yaw_rate"] = math.degrees(abs(math.atan2(math.sin(dyaw), math.cos(dyaw)))) / dt
    for i, v in enumerate(motors):
        out[f"m{i + 1}"] = v
    out["motor_spread"] = max(motors) - min(motors)
    out["rate_hz"] = nan if t_prev is None or t - t_prev <= 0 else 1.0 / (t - t_prev)
    return out


def fit(segments, rate_hz: float, model=None, probe=None) -> dict | None:
    """The envelope of training segments (arrays (n, N + 6) on a grid of ``rate_hz``, or objects with
    ``.t`` and ``.X``): per feature [lo, hi] (module doc). None when there are fewer than MIN_SAMPLES rows
    with every feature defined. With ``model``, its sensitivity to sensor noise is measured on ``probe``
    (the validation segments; default ``segments``) into ["noise"]["kappa"] and ["e2"]
    (credibility/noise.py)."""
    rate_hz = float(rate_hz)
    span = span_samples(rate_hz)
    cols: dict[str, list] = {}
    n_motors = None
    for s in segments:
        X = np.asarray(getattr(s, "X", s), dtype=np.float64)
        if len(X) <= span:
            continue
        t = np.asarray(s.t, dtype=np.float64) if hasattr(s, "t") else np.arange(len(X)) / rate_hz
        n_motors = layout.n_motors_of(X.shape[1])
        tab = feature_table(t, X, span)
        ok = np.all([np.isfinite(v) for v in tab.values()], axis=0)
        for k, v in tab.items():
            cols.setdefault(k, []).append(v[ok])
    if n_motors is None:
        return None
    values = {k: np.concatenate(v) for k, v in cols.items()}
    n = len(values["rate_hz"])
    if n < MIN_SAMPLES:
        return None
    feats = {}
    for name, v in values.items():
        p_lo, p_hi = (float(q) for q in np.percentile(v, PERCENTILES))
        pad = MARGIN * (p_hi - p_lo) + floor(name, rate_hz)
        feats[name] = {"lo": p_lo - pad, "hi": p_hi + pad, "p_lo": p_lo, "p_hi": p_hi}
    out = {"version": VERSION, "rate_hz": rate_hz, "span_s": SPAN_S, "percentiles": list(PERCENTILES),
           "margin": MARGIN, "samples": int(n), "n_motors": int(n_motors), "features": feats}
    nz = noise.fit(segments, rate_hz, PERCENTILES[1], MARGIN)  # the training sensor-noise level
    if nz is not None:
        # a feature like the others (the runtime value: the credibility meter's noise ratio, x training)
        feats["noise"] = {"lo": 0.0, "hi": nz.pop("hi")}
        if model is not None:
            sens = noise.sensitivity(model, probe if probe else segments, nz["var"])
            if sens is not None:
                nz["kappa"], nz["e2"] = sens
        out["noise"] = nz
    return out


def floor(name: str, rate_hz: float) -> float:
    if name in POSE_FEATURES:
        return POSE_FEATURES[name][2]
    if name == "rate_hz":
        return RATE_FLOOR * rate_hz
    return MOTOR_FLOOR


def outside(env: dict, values: dict[str, float]) -> tuple[Outside, ...]:
    """The features of one sample beyond their range (in the envelope's feature order); NaN values and
    features the envelope does not know are not judged."""
    out = []
    for name, b in env["features"].items():
        v = values.get(name)
        if v is None or not math.isfinite(v):
            continue
        if v > b["hi"]:
            out.append(Outside(name, float(v), float(b["hi"])))
        elif v < b["lo"]:
            out.append(Outside(name, float(v), float(b["lo"])))
    return tuple(out)


def describe(found) -> str:
    """One line: ``horizontal speed 14.2 m/s > 9.8, tilt 31.0 deg > 25.2``."""
    return ", ".join(o.text() for o in found)


def names(found) -> str:
    """``h_speed+tilt`` (the csv's form); "" for none."""
    return "+".join(o.name for o in found or ())


def usable(env) -> str | None:
    """Why ``env`` (a meta["envelope"] value) cannot be used, or None when it can."""
    if env is None:
        return "the model has no training envelope (a checkpoint from before it was recorded)"
    ok = isinstance(env, dict) and env.get("version") == VERSION and isinstance(env.get("features"), dict)
    if not ok:
        return f"the model's training envelope is not version {VERSION}"
    return None


class EnvelopeCheck:
    """The twin's envelope verdict per sample: ``update(t, x)`` with every sample (the speeds need the
    previous ones), ``reset()`` at every gap. ``known`` False: no envelope, every verdict None."""

    def __init__(self, env: dict | None) -> None:
        self.why_unknown = usable(env)
        self.env = env if self.why_unknown is None else None
        self.span = span_samples(env["rate_hz"]) if self.env else 1
        self._t: list[float] = []
        self._x: list[np.ndarray] = []

    @classmethod
    def for_model(cls, model) -> EnvelopeCheck:
        """The check of ``model.meta["envelope"]``; an unknown envelope is said once, here."""
        check = cls((getattr(model, "meta", None) or {}).get("envelope"))
        if not check.known and getattr(model, "kind", None) == "generic":
            check.why_unknown = "the generic twin has no training envelope (it is not a twin of this vehicle)"
        elif not check.known:
            logger.info("envelope_unknown", reason=check.why_unknown,
                        effect="no out-of-envelope flag (MDK_ENV, csv, summary); retrain to record one")
        return check

    @property
    def known(self) -> bool:
        return self.env is not None

    def reset(self) -> None:
        self._t, self._x = [], []

    def update(self, t: float, x: np.ndarray, judge: bool = True,
               noise_ratio: float | None = None) -> tuple[Outside, ...] | None:
        """``judge`` False (a ground-gated sample): the sample only extends the speed history.
        ``noise_ratio``: the credibility meter's sensor noise / the training level (None: not known yet),
        the "noise" feature."""
        if self.env is None:
            return None
        self._t.append(float(t))
        self._x.append(np.asarray(x, dtype=np.float64).tolist())  # floats: the per-sample maths in Python
        if len(self._t) > self.span + 1:
            del self._t[0], self._x[0]
        if not judge:
            return None
        full = len(self._t) > self.span
        prev = self._t[-2] if len(self._t) > 1 else None
        values = sample_features(self._t[-1], self._x[-1], self._t[0] if full else None,
                                 self._x[0] if full else None, prev)
        if noise_ratio is not None:
            values["noise"] = float(noise_ratio)
        return outside(self.env, values)
