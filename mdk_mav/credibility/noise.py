"""Sensor noise on the pose channels: its level, and the part of the one-step error it explains.

A one-step prediction cannot beat the noise of the sample it predicts: with white measurement noise of
variance s2 on a channel, ||y - y_hat||^2 carries about KAPPA x s2 of it (the noise of the target, plus the
noise of the last sample a persistence-like prediction carries; measured 2.24 on a 20 Hz MDK, 2026-12-19).
On the simulated flights that floor is most of the nominal one-step error, so a flight with 4x the sensor
noise of training reads as a twin that fits 3.5x worse, and C sits below gamma all flight although the
dynamics are the vehicle's own. The credibility's one-step Error term therefore shrinks each sample's
error by ``deflation``: sqrt(e2 / (e2 + kappa x excess)), e2 the model's mean squared validation error,
excess the noise energy *beyond the training level* (a ratio, not a subtraction: subtracting from single
samples and clipping at 0 biases the window mean up). Kappa and e2 are measured per model when the
envelope is fitted (``sensitivity``). The H-step term and the CUSUM (the WARNING) are left as they are:
on a 0.5 s horizon the noise averages out. docs/CREDIBILITY.md, "Sensor noise".

The estimator: the second difference d2_k = y_{k+1} - 2 y_k + y_{k-1} of white noise has lag-1
autocovariance -4 s2, and a smooth manoeuvre makes it positive (accelerations are correlated from one
sample to the next), so

    s2_hat = max(0, -mean(d2_k * d2_{k+1}) / 4)

reads the noise, not the manoeuvre (a manoeuvre biases it low, never high). It is taken over the last
WINDOW_S of samples (``NoiseMeter``, O(1) per sample) or over a whole segment (``noise_var``).
"""

from __future__ import annotations

import math

import numpy as np

from mdk_mav import layout
from mdk_mav.credibility.rolling import RollingMean
from mdk_mav.model.features import wrap_angle

WINDOW_S = 10.0
KAPPA = 2.0
MIN_FILL = 0.2  # of the window (2 s): fewer products and the level is not known yet (no correction, no flag)
# The training level is at least this per channel (x y z in m^2, roll pitch yaw in rad^2: 1 cm, 1 mrad):
# EKF outputs of real logs are smoother than the estimator can resolve (it reads 0 on the Erle flights'
# y, roll, pitch and yaw, 2026-12-19), and a ratio to 0 would call every breath of noise "77x training"
VAR_FLOOR = np.array([1e-4, 1e-4, 1e-4, 1e-6, 1e-6, 1e-6])
LIMIT_FLOOR = 1.5  # the envelope's noise limit (x the training level's RMS) is at least this


def _wrap(d: np.ndarray) -> np.ndarray:
    """Pose differences (..., 6) with roll pitch yaw wrapped to (-pi, pi]: a yaw through +-180 deg is no
    jump."""
    d = np.array(d, dtype=np.float64)
    d[..., 3:] = wrap_angle(d[..., 3:])
    return d


def _products(Z: np.ndarray) -> np.ndarray:
    """(n - 3, 6): d2_k * d2_{k+1} per channel of the pose rows Z (n, 6)."""
    Z = np.asarray(Z, dtype=np.float64)
    if len(Z) < 4:
        return np.zeros((0, Z.shape[1]))
    d2 = np.diff(_wrap(np.diff(Z, axis=0)), axis=0)
    return d2[1:] * d2[:-1]


def _var(mean_product: np.ndarray) -> np.ndarray:
    """The white-noise variance from the mean lag-1 product of second differences (module doc)."""
    return np.maximum(0.0, -np.asarray(mean_product) / 4.0)


def noise_var(Z: np.ndarray) -> np.ndarray:
    """Per-channel white-noise variance of the pose rows Z (n, 6), physical units, over the whole array
    (module doc); NaN when n < 4."""
    P = _products(Z)
    if not len(P):
        return np.full(np.asarray(Z).shape[1], np.nan)
    return _var(P.mean(axis=0))


def deflation(e2: float, floor2: float) -> float:
    """The factor a sample's one-step error is multiplied by: sqrt(e2 / (e2 + floor2)), floor2 = kappa x
    the excess noise energy (z-scores squared); 1 at the training noise."""
    return math.sqrt(e2 / (e2 + floor2)) if floor2 > 0 and e2 > 0 else 1.0


def window_samples(rate_hz: float, window_s: float = WINDOW_S) -> int:
    return max(8, int(round(float(window_s) * float(rate_hz))))


def ratio(var: np.ndarray, ref: np.ndarray, weights: np.ndarray) -> float:
    """RMS noise relative to the reference: sqrt(sum w var / sum w ref) (w: 1 / std^2 of each channel, so
    the sum is the noise energy in the z-scores the credibility measures in)."""
    den = float(np.sum(weights * ref))
    return math.sqrt(max(0.0, float(np.sum(weights * var))) / den) if den > 0 else float("nan")


def fit(segments, rate_hz: float, percentile: float, margin: float) -> dict | None:
    """The training noise level of the pose channels, for meta["envelope"]["noise"]: per channel the
    variance (physical units, layout.POSE_FIELDS order, at least VAR_FLOOR) over every training segment,
    and ``hi``, the ``percentile`` of the ``ratio`` of WINDOW_S windows of training samples to it, times
    1 + ``margin`` (the envelope's own), at least LIMIT_FLOOR. None without enough samples."""
    win = window_samples(rate_hz)
    prods, pose_rows = [], []
    for s in segments:
        X = np.asarray(getattr(s, "X", s), dtype=np.float64)
        nm = layout.n_motors_of(X.shape[1])
        Z = X[:, nm:nm + layout.N_POSE]
        prods.append(_products(Z))
        pose_rows.append(Z)
    P = np.concatenate(prods) if prods else np.zeros((0, layout.N_POSE))
    if len(P) < win:
        return None
    var = np.maximum(VAR_FLOOR, _var(P.mean(axis=0)))
    std = np.concatenate(pose_rows).std(axis=0)
    w = np.where(std > 0, 1.0 / np.maximum(std, 1e-12) ** 2, 0.0)
    if not float(np.sum(w * var)) > 0:
        return None
    ratios = []
    for p in prods:  # windows never straddle two segments (a gap joins nothing)
        if len(p) < win:
            continue
        c = np.cumsum(np.vstack([np.zeros((1, p.shape[1])), p]), axis=0)
        wv = _var((c[win:] - c[:-win]) / win)
        ratios.append(np.sqrt(np.maximum(0.0, wv @ w) / float(np.sum(w * var))))
    hi = LIMIT_FLOOR
    if ratios:
        p_hi = float(np.percentile(np.concatenate(ratios), percentile))
        hi = max(LIMIT_FLOOR, p_hi * (1.0 + margin))
    return {"var": [float(v) for v in var], "channels": list(layout.POSE_FIELDS), "window_s": WINDOW_S,
            "hi": float(hi)}


class NoiseMeter:
    """The pose noise level over the last ``window`` samples, O(1) per sample (ring of the products), and
    what it does to the one-step error.

    ``observe(y)`` takes a raw state sample (the pose at ``index``, physical units) and returns the factor
    its one-step error is multiplied by (``deflation``). ``ref``: the training variances (fit's "var");
    ``weights``: 1 / std^2 of the pose channels (the model's z-scores); ``kappa``, ``e2``: the model's
    (``sensitivity``). ``excess()``: per channel max(0, level - ref), None until MIN_FILL of the window is in.
    """

    def __init__(self, ref: np.ndarray, weights: np.ndarray, window: int, kappa: float = KAPPA,
                 e2: float = 0.0, index: tuple[int, ...] | None = None) -> None:
        self.ref = np.asarray(ref, dtype=np.float64)
        self.weights = np.asarray(weights, dtype=np.float64)
        self.window = int(window)
        self.kappa, self.e2 = float(kappa), float(e2)
        self.index = None if index is None else np.asarray(index, dtype=int)
        self._p = RollingMean(self.window, (len(self.ref),))  # the products d2_k * d2_{k+1}
        self.reset()

    def reset(self) -> None:
        self._p.reset()
        self._z: list[np.ndarray] = []  # the last 3 samples
        self._d2: np.ndarray | None = None
        self._level: np.ndarray | None = None

    def update(self, z: np.ndarray) -> None:
        """One pose sample (x y z roll pitch yaw, physical units)."""
        self._z.append(np.asarray(z, dtype=np.float64))
        if len(self._z) > 3:
            del self._z[0]
        if len(self._z) < 3:
            return
        d2 = _wrap(self._z[2] - self._z[1]) - _wrap(self._z[1] - self._z[0])
        prev, self._d2 = self._d2, d2
        if prev is None:
            return
        self._p.push(prev * d2)
        self._level = None

    def observe(self, y: np.ndarray) -> float:
        """Feed the raw state sample ``y``; the deflation of its one-step error."""
        self.update(np.asarray(y, dtype=np.float64)[self.index])
        ex = self.excess()
        return 1.0 if ex is None else deflation(self.e2, self.kappa * float(np.dot(ex, self.weights)))

    @property
    def known(self) -> bool:
        return self._p.count >= MIN_FILL * self.window

    def level(self) -> np.ndarray | None:
        """Per-channel variance over the window, None while not ``known``."""
        if not self.known:
            return None
        if self._level is None:  # once per sample: excess() and ratio() both read it
            self._level = _var(self._p.total / self._p.count)
        return self._level

    def excess(self) -> np.ndarray | None:
        lv = self.level()
        return None if lv is None else np.maximum(0.0, lv - self.ref)

    def ratio(self) -> float | None:
        lv = self.level()
        return None if lv is None else ratio(lv, self.ref, self.weights)


def sensitivity(model, segments, var, factor: float = 3.0, seed: int = 0) -> tuple[float, float] | None:
    """(kappa, e2) of this model, measured on (validation) segments: e2 = the mean squared one-step pose
    error (state z-scores), kappa = its growth when white noise of ``factor`` x the training variances
    ``var`` is added to the pose (scored against the noisy samples), divided by the added noise energy,
    clipped to [1, 10]. None when no segment is long enough to predict. Seeded: the same model and
    segments give the same numbers."""
    from mdk_mav.credibility.terms import horizon_predictions, inverse_std

    nm = int(getattr(model, "n_motors", 4))
    pose = layout.pose(nm)
    inv = inverse_std(model)[pose]
    add = float(factor) * np.asarray(var, dtype=float)
    rng = np.random.default_rng(seed)
    clean, noisy = [], []
    for s in segments:
        X = np.asarray(getattr(s, "X", s), dtype=np.float64)
        Xn = X.copy()
        Xn[:, pose] += rng.normal(0.0, 1.0, (len(X), layout.N_POSE)) * np.sqrt(add)
        Y, Yn = horizon_predictions(model, X, 1), horizon_predictions(model, Xn, 1)
        ok = np.all(np.isfinite(Y), axis=1) & np.all(np.isfinite(Yn), axis=1)
        if not ok.any():
            continue
        clean.append(np.sum(((X[ok, pose] - Y[ok, pose]) * inv) ** 2, axis=1))
        noisy.append(np.sum(((Xn[ok, pose] - Yn[ok, pose]) * inv) ** 2, axis=1))
    energy = float(np.sum(inv ** 2 * add))
    if not clean or not energy > 0:
        return None
    e2 = float(np.concatenate(clean).mean())
    k = (float(np.concatenate(noisy).mean()) - e2) / energy
    return float(min(10.0, max(1.0, k))), e2
