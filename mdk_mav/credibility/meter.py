"""The streaming credibility: ``CredibilityMeter`` (O(1) per sample) and its ``RollingMean``.

The formulas are in the package's docstring (mdk_mav/credibility/__init__.py); tests/test_credibility.py
checks the meter against the batch forms in formulas.py.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mdk_mav.credibility.formulas import SEQ_MODES, combined_error, credibility, seq_from_ratio
from mdk_mav.credibility.noise import NoiseMeter
from mdk_mav.credibility.rolling import RollingMean
from mdk_mav.credibility.scales import calibrated_scales, scales_from_model
from mdk_mav.settings.credibility import CredibilityConfig


class CredibilityMeter:
    """Rolling-window credibility, O(1) per update (ring buffers + running sums).

    ``update(y, y_hat)`` takes one sample and the prediction that was made for it, both (N + 6,) in physical
    units (or already channel-selected and normalized when ``channels=None, inv_std=None``). It returns
    ``(C, Error, S)`` - Error raw in normalized units, S scaled - or ``None`` while the window holds fewer
    than 2 samples (S needs one increment). Before the window is full the averages run over the samples
    seen so far; ``full`` says whether N samples are in.
    """

    def __init__(
        self,
        window: int,
        alpha: float,
        error_scale: float,
        seq_scale: float,
        channels: tuple[int, ...] | None,
        inv_std: np.ndarray | None,
        min_motion: float,
        mode: str,
        error_channels: tuple[int, ...] | None = None,
        horizon_scale: float | None = None,
        horizon_window: int | None = None,
        noise: NoiseMeter | None = None,
        versus_prior: str = "off",
        prior_c: float = 0.9,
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
        # credibility.noise_floor (credibility/noise.py): the one-step Error term is deflated by the noise
        # energy beyond the training level
        self.noise = noise
        self.noise_ratio: float | None = None  # the last sample's noise RMS / the training level's
        # credibility.versus_prior (issue 21): C <= 1 - (1 - prior_c) rho, rho = the window's raw one-step
        # error / the twin's kinematic prior's on the same samples ("cap_h": the larger of that and the
        # H-step ratio over horizon_window); pairs (twin, prior) averaged together, so the ratio is exact
        if versus_prior not in ("off", "cap", "cap_h"):
            raise ValueError(f"unknown versus_prior {versus_prior!r}")
        self.versus_prior = versus_prior
        self.prior_c = float(prior_c)
        self._vp = RollingMean(self.window, (2,))
        self._vp_h = RollingMean(int(horizon_window or window), (2,))
        self.calibrated = False  # from_model: the scales came from meta["calibration"]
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
        self._vp.reset()
        self._vp_h.reset()
        self.last_rho: float | None = None  # versus_prior: the window's twin / prior error ratio
        self.last_rho_h: float | None = None
        if self.noise is not None:
            self.noise.reset()
        self.noise_ratio = None
        self.last_sample_error: float | None = None
        self.last: tuple[float, float, float] | None = None
        self.last_ratio: float | None = None
        self.last_error_h: float | None = None  # combined mode: raw window H-step Error (normalized units)
        self.last_sample_error_h: float | None = None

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
        self, y: np.ndarray, y_hat: np.ndarray, y_hat_err: np.ndarray | None = None,
        y_prior: np.ndarray | None = None, y_prior_h: np.ndarray | None = None,
    ) -> tuple[float, float, float] | None:
        """``y_hat_err``: the H-step prediction of y. With ``horizon_scale`` (combined mode) it feeds the
        second Error term (None = no H-step prediction for this sample yet: that term keeps its last
        samples); without, it replaces the one-step prediction in the Error term (replace mode). S always
        uses ``y_hat``. None and no horizon_scale = the paper. ``y_prior`` / ``y_prior_h``: the kinematic
        prior's one-step / H-step predictions of y (versus_prior; None = not for this sample)."""
        if y_hat_err is None and self.horizon_scale is None and self.error_channels is not None:
            y_hat_err = y_hat  # replace mode without an H-step prediction: the one-step error there
        shrink = 1.0
        if self.noise is not None:
            shrink = self.noise.observe(y)
            self.noise_ratio = self.noise.ratio()
        y_in = y
        y, yh, e_seq, eh = self._norms(y, y_hat, y_hat_err)
        self.last_sample_error_h = eh  # this sample's ||e_H|| (None: no H-step prediction): the CUSUM's input
        if self.versus_prior != "off" and y_prior is not None:
            self._vp.push((e_seq, float(np.linalg.norm(y - self._prep(y_prior)))))
            if self.versus_prior == "cap_h" and eh is not None and y_prior_h is not None:
                eph = self._norms(y_in, y_hat, y_prior_h)[3]
                self._vp_h.push((eh, eph))
        e = e_seq * shrink
        self.last_sample_error = e  # what the one-step Error term averages for this sample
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
        c = self._versus_prior(c)
        self.last_ratio = ratio
        self.last = (c, err, s)
        return self.last

    def _versus_prior(self, c: float) -> float:
        """C bounded by the prior's cap (versus_prior): 1 - (1 - prior_c) rho, clipped to [0, 1]."""
        if self.versus_prior == "off" or self._vp.count < 2:
            return c
        twin, prior = self._vp.total
        self.last_rho = rho = max(0.0, twin) / max(prior, 1e-12)
        if self.versus_prior == "cap_h" and self._vp_h.count >= 2:
            th, ph = self._vp_h.total
            self.last_rho_h = max(0.0, th) / max(ph, 1e-12)
            rho = max(rho, self.last_rho_h)
        return min(c, min(1.0, max(0.0, 1.0 - (1.0 - self.prior_c) * rho)))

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
    def from_model(cls, model: Any, ccfg: CredibilityConfig) -> CredibilityMeter:
        sc = scales_from_model(model, ccfg)
        missing = sc.pop("horizon_missing", False)
        m = cls(**sc)
        m.horizon_missing = missing
        # scales from the checkpoint's calibration (mdk-mav train / calibrate), not k x validation level
        m.calibrated = calibrated_scales(getattr(model, "meta", {}) or {}, ccfg, quiet=True) is not None
        return m
