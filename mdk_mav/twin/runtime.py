"""The running twin: history buffer -> one-step prediction -> credibility -> evolution.

Shared by `mdk-mav replay` (offline, ``run_segment``, evolution inline so a replay is deterministic) and
`mdk-mav run` (live, ``step`` per sample, evolution in a worker thread when configured).

Per step k (sample x_k at time t_k):
  1. a finished background fine-tune is swapped in (``evolved``), a single reference assignment;
  2. the prediction made at step k-1 (y_hat_k) is scored against x_k by the credibility meter;
  3. x_k enters the buffer; when the meter's window is full, C < gamma and the cooldown has passed,
     the evolver fires on the last window + history samples (``triggered``; inline: ``evolved`` too
     when the new weights are accepted);
  4. the current model predicts x_{k+1} from the last ``history`` samples (``y_pred_next``).

With ``credibility.horizon`` H > 1 (opt-in) step 4 also computes the H-step prediction of x_{k+1}: a
``model.rollout`` from sample k+1-H over the recorded motors x_{k+1-H} .. x_k (everything it uses is in by
step k; the model is the one current at step k). Step 2 then scores the Error term against it, S against
the one-step prediction. One rollout per step, O(H) model steps: generic over every Forecaster, at the cost
of re-running H latent steps a stateful in-flight buffer could share (docs/CREDIBILITY.md has the timing).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from mdk_mav import log
from mdk_mav.twin.credibility import CredibilityMeter, horizon_predictions
from mdk_mav.twin.evolution import Evolver, FinetuneResult

logger = log.get(__name__)


@dataclass
class StepResult:
    t: float
    y_hat: np.ndarray | None  # (10,) prediction of this sample, made at the previous step
    y_pred_next: np.ndarray | None  # (10,) prediction of the next sample
    C: float | None
    error: float | None  # raw window Error, normalized units
    seq: float | None  # scaled sequence consistency S
    triggered: bool
    evolved: bool  # a new model was swapped in at this step
    below: bool  # C < gamma
    y_hat_h: np.ndarray | None = None  # credibility.horizon > 1: H-step prediction of this sample, from t-H


class _Rows:
    """The last L rows of a stream, always available as one contiguous (L, d) view, O(1) per push.

    Each row is written twice, at i and i + L of a 2L buffer, so buf[i+1 : i+1+L] is the window in order.
    """

    def __init__(self, length: int, dim: int = 10) -> None:
        self.L = length
        self.buf = np.zeros((2 * length, dim))
        self.reset()

    def reset(self) -> None:
        self.i = -1
        self.n = 0

    def push(self, x: np.ndarray) -> None:
        self.i = (self.i + 1) % self.L
        self.buf[self.i] = x
        self.buf[self.i + self.L] = x
        self.n = min(self.n + 1, self.L)

    def last(self, k: int) -> np.ndarray:
        """The last k rows (k <= n), oldest first."""
        end = self.i + self.L + 1
        return self.buf[end - k : end]


def _predict_next_h(model: Any, rows: np.ndarray, H: int) -> np.ndarray:
    """H-step prediction of the sample after ``rows`` (the last history + H - 1 rows): rollout from the
    row H - 1 before the last one, over the recorded motors of the last H rows."""
    # rollout wants the target row to exist; it never reads it (motors up to start + H - 1 only).
    X = np.vstack([rows, rows[-1:]])
    return np.asarray(model.rollout(X, [len(rows) - H], H), dtype=float)[0, -1]


def _predict_next(model: Any, hist: np.ndarray) -> np.ndarray:
    """Prediction of the sample after ``hist`` (the last ``model.history`` rows)."""
    fast = getattr(model, "predict_one", None)
    if fast is not None:
        return np.asarray(fast(hist), dtype=float).reshape(10)
    # predict(X)[k] uses only X[:k]: append a placeholder row and read the last prediction.
    X = np.vstack([hist, hist[-1:]])
    return np.asarray(model.predict(X), dtype=float)[-1]


class Twin:
    """One twin: ``step`` per sample (live) or ``run_segment`` per segment (replay); see module doc."""

    def __init__(self, model: Any, cfg: Any) -> None:
        self.cfg = cfg
        self.model = model
        self.h = int(model.history)
        self.window = int(cfg.credibility.window)
        self.gamma = float(cfg.evolution.gamma)
        self.H = int(getattr(cfg.credibility, "horizon", 1))
        self.meter = CredibilityMeter.from_model(model, cfg.credibility)
        self.counters: dict = {"steps": 0, "rejected": 0, "time_below_s": 0.0, "evolutions_swapped": 0}
        self.evolver = Evolver(cfg.evolution, self.counters) if cfg.evolution.enabled else None
        self._rows = _Rows(max(self.window + self.h, self.h + self.H - 1))
        self.reset()

    # ------------------------------------------------------------------------------------------ state
    def reset(self) -> None:
        """After a gap / new segment: empty the history and the credibility window."""
        self._rows.reset()
        self.meter.reset()
        self._pred: np.ndarray | None = None
        self._pred_h: np.ndarray | None = None
        self._t_prev: float | None = None

    def close(self, timeout: float | None = None) -> None:
        """Wait for a background fine-tune (and swap it in) - for shutdown."""
        if self.evolver is not None:
            self._swap(self.evolver.wait(timeout))

    def _swap(self, r: FinetuneResult | None) -> bool:
        if r is not None and r.accepted:
            self.model = r.model
            self.counters["evolutions_swapped"] += 1
            return True
        return False

    def _window_rows(self) -> np.ndarray:
        return self._rows.last(self.window + self.h)

    def _score(self, t: float, x: np.ndarray, y_hat: np.ndarray | None, y_hat_h: np.ndarray | None = None):
        if self.H == 1:
            res = self.meter.update(x, y_hat) if y_hat is not None else None
        else:  # scored once both predictions exist (the H-step one needs H - 1 more samples)
            res = self.meter.update(x, y_hat, y_hat_h) if y_hat is not None and y_hat_h is not None else None
        below = res is not None and res[0] < self.gamma
        if below and self._t_prev is not None:
            self.counters["time_below_s"] += float(t - self._t_prev)
        self._t_prev = t
        return res, below

    def _maybe_trigger(self, t: float, res, sync: bool) -> tuple[bool, bool]:
        """(triggered, evolved inline)."""
        if self.evolver is None or res is None or not self.meter.full or not self.evolver.due(t, res[0]):
            return False, False
        r = self.evolver.trigger(t, res[0], self.model, self._window_rows(), sync=sync)
        return True, self._swap(r)

    # ------------------------------------------------------------------------------------------- live
    def step(self, t: float, x: np.ndarray, new_segment: bool = False) -> StepResult:
        evolved = self._swap(self.evolver.poll()) if self.evolver is not None else False
        x = np.asarray(x, dtype=float).reshape(10)
        if new_segment:
            self.reset()
        if not np.all(np.isfinite(x)):
            # The sample grid is broken here; joining its neighbours would fake a dynamics step.
            self.counters["rejected"] += 1
            self.reset()
            return StepResult(float(t), None, None, None, None, None, False, evolved, False)
        self.counters["steps"] += 1
        y_hat, y_hat_h = self._pred, self._pred_h
        res, below = self._score(t, x, y_hat, y_hat_h)
        self._rows.push(x)
        triggered, ev = self._maybe_trigger(t, res, sync=False)
        evolved = evolved or ev
        self._pred = _predict_next(self.model, self._rows.last(self.h)) if self._rows.n >= self.h else None
        if self.H > 1:
            need = self.h + self.H - 1
            self._pred_h = (_predict_next_h(self.model, self._rows.last(need), self.H)
                            if self._rows.n >= need else None)
        c, e, s = res if res is not None else (None, None, None)
        return StepResult(float(t), y_hat, self._pred, c, e, s, triggered, evolved, below, y_hat_h)

    # ------------------------------------------------------------------------------------------ replay
    def run_segment(self, t: np.ndarray, X: np.ndarray) -> dict:
        """One segment offline, equal to ``step`` per sample with inline evolution (the segment starts
        fresh). Predictions are batched with ``model.predict`` between evolutions; after an accepted
        evolution the rest of the segment is re-predicted with the new model."""
        t = np.asarray(t, dtype=float)
        X = np.asarray(X, dtype=float)
        if X.ndim != 2 or X.shape[1] != 10 or len(t) != len(X):
            raise ValueError(f"run_segment: need t (n,) and X (n, 10), got {t.shape} and {X.shape}")
        n = len(X)
        out = {
            "t": t.copy(),
            "y_hat": np.full((n, 10), np.nan),
            "C": np.full(n, np.nan),
            "error": np.full(n, np.nan),
            "seq": np.full(n, np.nan),
            "triggered": np.zeros(n, dtype=bool),
            "evolved": np.zeros(n, dtype=bool),
        }
        if self.H > 1:
            out["y_hat_h"] = np.full((n, 10), np.nan)
        if self.evolver is not None:
            self._swap(self.evolver.wait())
        self.reset()
        good = np.all(np.isfinite(X), axis=1)
        k = 0
        while k < n:
            if not good[k]:
                self.counters["rejected"] += 1
                self.reset()
                k += 1
                continue
            end = k
            while end < n and good[end]:
                end += 1
            self._run_block(t, X, k, end, out)
            self.reset()  # the next segment starts fresh anyway
            k = end
        return out

    def _run_block(self, t: np.ndarray, X: np.ndarray, a: int, b: int, out: dict) -> None:
        h, H = self.h, self.H
        base = a
        Y = np.asarray(self.model.predict(X[a:b]), dtype=float)
        # Yh[k - a]: H-step prediction of X[k] from start k - H (all starts of the block batched in rollout)
        Yh = horizon_predictions(self.model, X[a:b], H) if H > 1 else None
        for k in range(a, b):
            self.counters["steps"] += 1
            y_hat = Y[k - base] if k - a >= h else None
            y_hat_h = None
            if Yh is not None and k - a >= h + H - 1:
                y_hat_h = Yh[k - a]
                out["y_hat_h"][k] = y_hat_h
            res, _ = self._score(t[k], X[k], y_hat, y_hat_h)
            self._rows.push(X[k])
            triggered, evolved = self._maybe_trigger(t[k], res, sync=True)
            if y_hat is not None:
                out["y_hat"][k] = y_hat
            if res is not None:
                out["C"][k], out["error"][k], out["seq"][k] = res
            out["triggered"][k] = triggered
            out["evolved"][k] = evolved
            if evolved and k + 1 < b:
                base = k + 1 - h
                Y = np.asarray(self.model.predict(X[base:b]), dtype=float)
                if Yh is not None:  # from k + 1 on the predictions are the new model's (as in step())
                    Yh = horizon_predictions(self.model, X[a:b], H, first=k + 1 - a)
