"""Model credibility C(t) (paper section 3.2): prediction error and sequence consistency over a window.

All quantities are in the model's normalized units (z-scores): only differences of states enter
(y - y_hat, y(t) - y(t-1)), so normalizing reduces to dividing each channel by its stored std.

    Error(t) = 1/N  sum_{i<N}   ||y(t-i) - y_hat(t-i)||
    R(t)     = sum_{i<N-1} ||dy(t-i) - dy_hat(t-i)||  /  max(sum_{i<N-1} ||dy(t-i)||, (N-1) * min_motion)
    S(t)     = clip(1 - R(t) / seq_scale, 0, 1)
    C(t)     = clip(alpha * (1 - min(1, Error(t) / error_scale)) + (1 - alpha) * S(t), 0, 1)

with dy(t) = y(t) - y(t-1). The paper's dy_hat is ambiguous; the default ("increment") is the increment a
one-step predictor actually claims, dy_hat(t) = y_hat(t) - y(t-1), so that R is the window's error
relative to the motion (R = 1 for a persistence forecast, 0 for a perfect one). "trend" is the literal
reading dy_hat(t) = y_hat(t) - y_hat(t-1), blind to a constant bias. A ratio of sums instead of the
paper's mean of ratios keeps S finite and meaningful in hover (dy ~ 0 at single samples).

Raw normalized errors of a good twin (0.05 - 0.6) would put C below any useful gamma all the time, so
both terms are scaled by the twin's own error level on its validation flights (``scales_from_model``):
error_scale = error_k * mean val ||y - y_hat|| and seq_scale = seq_k * (mean val ||y - y_hat|| / mean
val ||dy||). docs/CREDIBILITY.md has the calibration.

Horizon (opt-in, ``credibility.horizon`` H > 1, not in the paper): the Error term compares y(t) with the
H-step prediction made at t-H by ``model.rollout`` fed with the recorded motors up to t-1
(``horizon_predictions``), scaled by the model's H-step validation error level (``horizon_error_level``,
stored in meta by ``store_horizon_level``) or a configured number. S stays one-step. A one-step error is
mostly sensor noise; over H steps a changed dynamics (wind, a weak rotor) accumulates while the twin's
rollout stays close in nominal flight.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from mdk_mav.errors import CheckpointError, ConfigError

POSE_CHANNELS = (4, 5, 6, 7, 8, 9)
ALL_CHANNELS = tuple(range(10))
POSITION_CHANNELS = (4, 5, 6)
HORIZON_CHANNELS = ("same", "position")
SEQ_MODES = ("increment", "trend")


def horizon_error_channels(channels: str, horizon_channels: str) -> tuple[int, ...] | None:
    """Positions, within the ``channels`` selection, of the channels the H-step Error is taken over
    (None = all of them). "position": x y z only - wind shows as a position drift over H steps, while
    the H-step attitude error of agile nominal flight is large and would hide it."""
    if horizon_channels == "same":
        return None
    if horizon_channels == "position":
        sel = channel_indices(channels)
        return tuple(sel.index(c) for c in POSITION_CHANNELS)
    raise ConfigError(f"config: credibility.horizon_channels: {horizon_channels!r} is not one of "
                      f"{', '.join(HORIZON_CHANNELS)}")


def channel_indices(channels: str) -> tuple[int, ...]:
    if channels == "pose":
        return POSE_CHANNELS
    if channels == "all":
        return ALL_CHANNELS
    raise ConfigError(f"config: credibility.channels: {channels!r} is not one of pose, all")


# ---------------------------------------------------------------------------------------------- pure maths


def prediction_error(y: np.ndarray, y_hat: np.ndarray) -> float:
    """Mean Euclidean norm of y - y_hat over the rows of a window (N, d), normalized units."""
    y = np.atleast_2d(np.asarray(y, dtype=float))
    y_hat = np.atleast_2d(np.asarray(y_hat, dtype=float))
    return float(np.mean(np.linalg.norm(y - y_hat, axis=1)))


def consistency_ratio(
    y: np.ndarray, y_hat: np.ndarray, *, mode: str = "increment", min_motion: float = 1e-3
) -> float:
    """R = sum ||dy - dy_hat|| / max(sum ||dy||, (N-1) min_motion) over the N-1 increments of a window."""
    y = np.atleast_2d(np.asarray(y, dtype=float))
    y_hat = np.atleast_2d(np.asarray(y_hat, dtype=float))
    if len(y) < 2:
        raise ValueError("sequence consistency needs at least 2 samples")
    dy = np.diff(y, axis=0)
    if mode == "increment":
        dy_hat = y_hat[1:] - y[:-1]
    elif mode == "trend":
        dy_hat = np.diff(y_hat, axis=0)
    else:
        raise ValueError(f"unknown consistency mode {mode!r}")
    num = float(np.sum(np.linalg.norm(dy - dy_hat, axis=1)))
    den = float(np.sum(np.linalg.norm(dy, axis=1)))
    return num / max(den, (len(y) - 1) * min_motion, 1e-12)


def sequence_consistency(
    y: np.ndarray,
    y_hat: np.ndarray,
    *,
    mode: str = "increment",
    min_motion: float = 1e-3,
    scale: float = 1.0,
) -> float:
    """S = clip(1 - R / scale, 0, 1); scale = 1 is the unscaled paper form (with the hover guard)."""
    return seq_from_ratio(consistency_ratio(y, y_hat, mode=mode, min_motion=min_motion), scale)


def seq_from_ratio(ratio: float, scale: float = 1.0) -> float:
    return min(1.0, max(0.0, 1.0 - ratio / scale))


def credibility(error: float, seq: float, alpha: float, error_scale: float = 1.0) -> float:
    """C = alpha (1 - min(1, Error / error_scale)) + (1 - alpha) S, clipped to [0, 1]."""
    e = min(1.0, max(0.0, error / error_scale))
    s = min(1.0, max(0.0, seq))
    return min(1.0, max(0.0, alpha * (1.0 - e) + (1.0 - alpha) * s))


def combined_error(error: float, error_scale: float, error_h: float, horizon_scale: float) -> float:
    """The Error term of C in combined mode, scaled: max(Error / error_scale, Error_H / horizon_scale).

    A max, not a sum: each term alone is calibrated to stay low in nominal flight, and a fault shows in
    whichever sees it first (a battery sag in the one-step roll error, wind in the H-step position drift)."""
    return max(error / error_scale, error_h / horizon_scale)


class RollingMean:
    """Mean of the last ``n`` pushed values, O(1) per push (ring + running sum, re-summed every n pushes)."""

    def __init__(self, n: int) -> None:
        if n < 1:
            raise ValueError("rolling window must be >= 1")
        self.n = int(n)
        self._v = np.zeros(self.n)
        self.reset()

    def reset(self) -> None:
        self._v[:] = 0.0
        self._i = self.count = self._pushes = 0
        self._sum = 0.0

    def push(self, v: float) -> None:
        if self.count >= self.n:
            self._sum -= self._v[self._i]
        else:
            self.count += 1
        self._v[self._i] = v
        self._sum += v
        self._i = (self._i + 1) % self.n
        self._pushes += 1
        if self._pushes % self.n == 0:
            self._sum = float(self._v[: self.count].sum())

    @property
    def mean(self) -> float:
        return max(0.0, self._sum) / self.count if self.count else float("nan")


# --------------------------------------------------------------------------------------- model-derived scales


def inverse_std(model: Any) -> np.ndarray:
    """Per-channel 1/std of the model's z-scores, read back through ``model.normalize``.

    The z-score is affine per channel, so normalize(1) - normalize(0) is 1/std; a third point checks that
    the model's normalization really is affine (otherwise differences would not be meaningful).
    """
    z0 = np.asarray(model.normalize(np.zeros((1, 10))), dtype=float)[0]
    z1 = np.asarray(model.normalize(np.ones((1, 10))), dtype=float)[0]
    z3 = np.asarray(model.normalize(np.full((1, 10), 3.0)), dtype=float)[0]
    inv = z1 - z0
    if not (np.all(np.isfinite(inv)) and np.allclose(z3 - z0, 3 * inv, rtol=1e-5, atol=1e-9)):
        raise CheckpointError(
            "model: normalize() is not a per-channel affine z-score; cannot score credibility"
        )
    return inv


def _mean(stats: Any) -> float | None:
    try:
        v = float(stats["mean"])
    except (KeyError, TypeError, ValueError):
        return None
    return v if math.isfinite(v) and v > 0 else None


def error_levels(meta: dict, channels: str) -> tuple[float, float]:
    """(mean val ||y - y_hat||, mean val ||dy||) in normalized units from a model's meta.

    Reads meta["val_error_level"] as Forecaster.fit writes it ({"pose": {...}, "dy_pose": {...}, ...});
    meta["val_error"] is accepted as an alias.
    """
    lv = meta.get("val_error_level") or meta.get("val_error") or {}
    err = _mean(lv.get(channels)) if isinstance(lv, dict) else None
    dy = _mean(lv.get("dy_" + channels)) if isinstance(lv, dict) else None
    if err is None or dy is None:
        raise CheckpointError(
            f"model: meta has no validation error level for channels {channels!r} "
            "(meta['val_error_level']); retrain it or set credibility.error_scale and seq_scale to numbers"
        )
    return err, dy


# ------------------------------------------------------------------------------- horizon (multi-step) error

HORIZON_META_KEY = "val_horizon_error_level"
DEFAULT_LEVEL_HORIZONS = (15,)  # H-step levels Forecaster.fit stores (the default credibility.horizon)
_ROLLOUT_CHUNK = 2048  # rollout targets per call: bounds the (chunk, H, 10) array of a long flight


def horizon_predictions(model: Any, X: np.ndarray, horizon: int, first: int = 0) -> np.ndarray:
    """(n, 10): row k = the H-step prediction of X[k] made at k-H, i.e. ``model.rollout`` from start k-H
    (history X[..k-H]) fed with the recorded motors X[k-H .. k-1]; nothing at or after k is used.

    Rows before ``first`` and rows k < history - 1 + H (no full history at k-H) are NaN.
    """
    X = np.asarray(X, dtype=float)
    H = int(horizon)
    if H < 1:
        raise ValueError(f"horizon must be >= 1, got {H}")
    out = np.full((len(X), 10), np.nan)
    targets = np.arange(max(int(model.history) - 1 + H, int(first)), len(X))
    for a in range(0, len(targets), _ROLLOUT_CHUNK):
        tg = targets[a : a + _ROLLOUT_CHUNK]
        out[tg] = np.asarray(model.rollout(X, tg - H, H), dtype=float)[:, -1]
    return out


def horizon_error_level(model: Any, segments: Any, horizon: int) -> dict:
    """The model's H-step error level on (validation) segments: mean/p95/p99 over samples of
    ||normalize(y) - normalize(y_hat_H)|| (Euclidean, state z-scores) on the pose and on all channels,
    y_hat_H from ``horizon_predictions`` - the counterpart of meta["val_error_level"] for credibility.horizon.

    ``segments``: arrays (n, 10) or objects with ``.X`` (state Segments).
    """
    e_pose, e_all, e_pos = [], [], []
    for seg in segments:
        X = np.asarray(getattr(seg, "X", seg), dtype=float)
        Y = horizon_predictions(model, X, horizon)
        ok = np.all(np.isfinite(Y), axis=1)
        if not ok.any():
            continue
        E = np.asarray(model.normalize(X[ok]), dtype=float) - np.asarray(model.normalize(Y[ok]), dtype=float)
        e_pose.append(np.linalg.norm(E[:, list(POSE_CHANNELS)], axis=1))
        e_all.append(np.linalg.norm(E, axis=1))
        e_pos.append(np.linalg.norm(E[:, list(POSITION_CHANNELS)], axis=1))
    if not e_all:
        raise ValueError(f"no segment is longer than history + horizon ({model.history} + {horizon} samples)")

    def stats(parts: list[np.ndarray]) -> dict:
        v = np.concatenate(parts)
        p95, p99 = np.percentile(v, [95, 99])
        return {"mean": float(v.mean()), "p95": float(p95), "p99": float(p99)}

    return {"pose": stats(e_pose), "all": stats(e_all), "position": stats(e_pos),
            "n": int(sum(len(v) for v in e_all)),
            "horizon": int(horizon), "units": "state z-score (Forecaster.normalize), Euclidean norm"}


def store_horizon_level(model: Any, segments: Any, horizon: int) -> dict:
    """Compute ``horizon_error_level`` and keep it in ``model.meta[HORIZON_META_KEY][str(H)]`` so that a
    checkpoint saved afterwards carries it (``credibility.horizon_error_scale: model`` reads it)."""
    lv = horizon_error_level(model, segments, horizon)
    meta = getattr(model, "meta", None)
    if meta is None:
        meta = model.meta = {}
    meta.setdefault(HORIZON_META_KEY, {})[str(int(horizon))] = lv
    return lv


def horizon_level(meta: dict, channels: str, horizon: int) -> float:
    """Mean validation H-step ||y - y_hat_H|| (normalized units) stored by ``store_horizon_level``;
    ``channels``: pose | all | position."""
    lv = (meta.get(HORIZON_META_KEY) or {}) if isinstance(meta, dict) else {}
    entry = lv.get(str(int(horizon))) if isinstance(lv, dict) else None
    v = _mean(entry.get(channels)) if isinstance(entry, dict) else None
    if v is None:
        raise CheckpointError(
            f"model: meta has no {horizon}-step validation error level for channels {channels!r} "
            f"(meta['{HORIZON_META_KEY}']['{horizon}']); set credibility.horizon_error_scale to a number "
            f"(bench/credibility_calibration.py --horizon {horizon} prints one) or store it with "
            "mdk_mav.twin.credibility.store_horizon_level"
        )
    return v


def _horizon_error_scale(model: Any, ccfg: Any) -> float:
    if ccfg.horizon_error_scale == "model":
        key = "position" if ccfg.horizon_channels == "position" else ccfg.channels
        return ccfg.horizon_error_k * horizon_level(getattr(model, "meta", {}) or {}, key, ccfg.horizon)
    return float(ccfg.horizon_error_scale)


def scales_from_model(model: Any, ccfg: Any) -> dict:
    """Everything a CredibilityMeter needs from a model and the credibility config section.

    ``ccfg.horizon`` > 1 adds the H-step term (scale ``horizon_error_scale`` / ``horizon_error_k``):
    ``horizon_mode: combined`` keeps the one-step term too (``horizon_scale``, ``horizon_window`` for the
    meter), ``replace`` uses the H-step term alone (its scale is then the meter's ``error_scale``, and
    ``error_scale`` / ``error_k`` do not apply). S keeps the one-step scale either way.
    """
    channels = channel_indices(ccfg.channels)
    inv = inverse_std(model)[list(channels)]
    horizon = int(getattr(ccfg, "horizon", 1))
    combined = horizon > 1 and getattr(ccfg, "horizon_mode", "combined") == "combined"
    need_one_step = horizon == 1 or combined
    need_model = (ccfg.error_scale == "model" and need_one_step) or ccfg.seq_scale == "model"
    err_lvl = dy_lvl = None
    if need_model:
        err_lvl, dy_lvl = error_levels(getattr(model, "meta", {}) or {}, ccfg.channels)
    if not need_one_step:
        error_scale = _horizon_error_scale(model, ccfg)
    elif ccfg.error_scale == "model":
        error_scale = ccfg.error_k * err_lvl
    else:
        error_scale = float(ccfg.error_scale)
    if ccfg.seq_scale == "model":
        ratio_lvl = err_lvl / max(dy_lvl, ccfg.min_motion, 1e-12)
        seq_scale = ccfg.seq_k * ratio_lvl
    else:
        seq_scale = float(ccfg.seq_scale)
    if not (error_scale > 0 and seq_scale > 0):
        raise ConfigError("config: credibility.error_scale / seq_scale: must be positive")
    extra: dict = {}
    if horizon > 1 and ccfg.horizon_channels != "same":
        extra["error_channels"] = horizon_error_channels(ccfg.channels, ccfg.horizon_channels)
    if combined:
        try:
            extra["horizon_scale"] = _horizon_error_scale(model, ccfg)
        except CheckpointError:
            # An older checkpoint, or one trained on flights too short for H steps: the one-step term
            # still works, so run on it (Twin logs horizon_term_off) rather than refuse to start.
            return {**scales_from_model(model, dataclasses.replace(ccfg, horizon=1)), "horizon_missing": True}
        extra["horizon_window"] = int(ccfg.horizon_window) or int(ccfg.window)
        if not extra["horizon_scale"] > 0:
            raise ConfigError("config: credibility.horizon_error_scale: must be positive")
    return {**extra,
        "window": ccfg.window,
        "alpha": ccfg.alpha,
        "error_scale": error_scale,
        "seq_scale": seq_scale,
        "channels": channels,
        "inv_std": inv,
        "min_motion": ccfg.min_motion,
        "mode": ccfg.seq_mode,
    }


# ------------------------------------------------------------------------------------------ streaming meter


class CredibilityMeter:
    """Rolling-window credibility, O(1) per update (ring buffers + running sums).

    ``update(y, y_hat)`` takes one sample and the prediction that was made for it, both (10,) in physical
    units (or already channel-selected and normalized when ``channels=None, inv_std=None``). It returns
    ``(C, Error, S)`` - Error raw in normalized units, S scaled - or ``None`` while the window holds fewer
    than 2 samples (S needs one increment). Before the window is full the averages run over the samples
    seen so far; ``full`` says whether N samples are in.
    """

    def __init__(
        self,
        window: int = 80,
        alpha: float = 0.5,
        error_scale: float = 1.0,
        seq_scale: float = 1.0,
        channels: tuple[int, ...] | None = POSE_CHANNELS,
        inv_std: np.ndarray | None = None,
        min_motion: float = 1e-3,
        mode: str = "increment",
        error_channels: tuple[int, ...] | None = None,
        horizon_scale: float | None = None,
        horizon_window: int | None = None,
    ) -> None:
        if window < 2:
            raise ValueError("credibility window must be >= 2")
        if mode not in SEQ_MODES:
            raise ValueError(f"unknown consistency mode {mode!r}")
        self.window = int(window)
        self.alpha = float(alpha)
        self.error_scale = float(error_scale)
        self.seq_scale = float(seq_scale)
        self.channels = None if channels is None else np.asarray(channels, dtype=int)
        self.inv_std = None if inv_std is None else np.asarray(inv_std, dtype=float)
        self.min_motion = float(min_motion)
        self.mode = mode
        # positions (after channel selection) the Error term is taken over; None = all, S always uses all
        self.error_channels = None if error_channels is None else np.asarray(error_channels, dtype=int)
        # combined mode (credibility.horizon_mode): a second Error term from the H-step predictions, its own
        # rolling mean over horizon_window samples; the Error term of C is the larger of the two, each scaled
        self.horizon_scale = None if horizon_scale is None else float(horizon_scale)
        if self.horizon_scale is not None and not self.horizon_scale > 0:
            raise ValueError("horizon_scale must be positive")
        self._eh = RollingMean(int(horizon_window or window))
        self.horizon_missing = False  # from_model: an H-step term was asked for, the model has no level
        self._e = np.zeros(self.window)  # ||y - y_hat|| of the last N samples
        self._num = np.zeros(self.window)  # ||dy - dy_hat|| of the increments (slot of the later sample)
        self._den = np.zeros(self.window)  # ||dy||
        self._has_pair = np.zeros(self.window, dtype=bool)
        self.reset()

    def reset(self) -> None:
        self._e[:] = 0.0
        self._num[:] = 0.0
        self._den[:] = 0.0
        self._has_pair[:] = False
        self._i = 0  # next slot
        self._count = 0  # samples in the window
        self._pushes = 0
        self._sum_e = self._sum_num = self._sum_den = 0.0
        self._n_pairs = 0
        self._prev_y: np.ndarray | None = None
        self._prev_yh: np.ndarray | None = None
        self._eh.reset()
        self.last: tuple[float, float, float] | None = None
        self.last_ratio: float | None = None
        self.last_error_h: float | None = None  # combined mode: raw window H-step Error (normalized units)

    @property
    def count(self) -> int:
        return self._count

    @property
    def full(self) -> bool:
        return self._count >= self.window

    def _prep(self, v: np.ndarray) -> np.ndarray:
        v = np.asarray(v, dtype=float)
        if self.channels is not None:
            v = v[self.channels]
        if self.inv_std is not None:
            v = v * self.inv_std
        return v

    def update(
        self, y: np.ndarray, y_hat: np.ndarray, y_hat_err: np.ndarray | None = None
    ) -> tuple[float, float, float] | None:
        """``y_hat_err``: the H-step prediction of y. With ``horizon_scale`` (combined mode) it feeds the
        second Error term (None = no H-step prediction for this sample yet: that term keeps its last
        samples); without, it replaces the one-step prediction in the Error term (replace mode). S always
        uses ``y_hat``. None and no horizon_scale = the paper."""
        if y_hat_err is None and self.horizon_scale is None and self.error_channels is not None:
            y_hat_err = y_hat  # replace mode without an H-step prediction: the one-step error there
        y, yh, e_seq, eh = self._norms(y, y_hat, y_hat_err)
        e = e_seq
        if self.horizon_scale is None:
            e = e if eh is None else eh
        elif eh is not None:
            self._eh.push(eh)
        slot = self._i
        # the slot's old content leaves the window (only once the ring is full)
        if self._count >= self.window:
            self._sum_e -= self._e[slot]
            if self._has_pair[slot]:
                self._sum_num -= self._num[slot]
                self._sum_den -= self._den[slot]
                self._n_pairs -= 1
        else:
            self._count += 1
        self._e[slot] = e
        self._sum_e += e
        if self._prev_y is not None:
            dy = y - self._prev_y
            if self.mode == "increment":
                num = e_seq  # dy - (y_hat - y_prev) = y - y_hat
            else:
                num = float(np.linalg.norm(dy - (yh - self._prev_yh)))
            den = float(np.linalg.norm(dy))
            self._num[slot], self._den[slot], self._has_pair[slot] = num, den, True
            self._sum_num += num
            self._sum_den += den
            self._n_pairs += 1
        else:
            self._num[slot] = self._den[slot] = 0.0
            self._has_pair[slot] = False
        # The oldest sample's increment reaches outside the window: drop it so N samples give N-1 pairs.
        if self._count >= self.window:
            old = (slot + 1) % self.window
            if self._has_pair[old]:
                self._sum_num -= self._num[old]
                self._sum_den -= self._den[old]
                self._n_pairs -= 1
                self._has_pair[old] = False
                self._num[old] = self._den[old] = 0.0
        self._prev_y, self._prev_yh = y, yh
        self._i = (slot + 1) % self.window
        self._pushes += 1
        if self._pushes % self.window == 0:  # re-sum exactly now and then: running sums drift
            self._sum_e = float(self._e[: self._count].sum())
            self._sum_num = float(self._num[self._has_pair].sum())
            self._sum_den = float(self._den[self._has_pair].sum())
        if self._count < 2 or self._n_pairs < 1:
            self.last = None
            return None
        err = max(0.0, self._sum_e) / self._count
        ratio = max(0.0, self._sum_num) / max(self._sum_den, self._n_pairs * self.min_motion, 1e-12)
        s = seq_from_ratio(ratio, self.seq_scale)
        if self.horizon_scale is not None and self._eh.count:
            self.last_error_h = self._eh.mean
        c = credibility(self.error_term(err, self.last_error_h), s, self.alpha)
        self.last_ratio = ratio
        self.last = (c, err, s)
        return self.last

    def sample_errors(self, y: np.ndarray, y_hat: np.ndarray, y_hat_h: np.ndarray | None = None
                      ) -> tuple[float, float | None]:
        """This meter's per-sample error norms (normalized units): ||y - y_hat|| over its channels and,
        when given, the H-step one over its error channels - what the Error term(s) average."""
        return self._norms(y, y_hat, y_hat_h)[2:]

    def _norms(self, y, y_hat, y_hat_h):
        """(y, y_hat in meter units, ||y - y_hat||, ||y - y_hat_h|| over the error channels or None)."""
        y = self._prep(y)
        yh = self._prep(y_hat)
        e1 = float(np.linalg.norm(y - yh))
        if y_hat_h is None:
            return y, yh, e1, None
        d = y - self._prep(y_hat_h)
        return y, yh, e1, float(np.linalg.norm(d if self.error_channels is None else d[self.error_channels]))

    def error_term(self, e1: float, eh: float | None) -> float:
        """The scaled Error term C uses, for (mean) one-step and H-step errors: combined mode the max of
        the two scaled terms, replace mode the H-step one, otherwise the one-step one."""
        if self.horizon_scale is not None:
            return e1 / self.error_scale if eh is None else combined_error(e1, self.error_scale, eh,
                                                                          self.horizon_scale)
        if eh is not None:  # replace mode
            return eh / self.error_scale
        return e1 / self.error_scale

    @classmethod
    def from_model(cls, model: Any, ccfg: Any) -> CredibilityMeter:
        sc = scales_from_model(model, ccfg)
        missing = sc.pop("horizon_missing", False)
        m = cls(**sc)
        m.horizon_missing = missing
        return m
