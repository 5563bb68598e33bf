"""Streaming H-step predictions for the live twin: the H in-flight latent rollouts advanced together.

``Forecaster.rollout(X, [s], H)`` predicts x[s+H] from the history up to s and the recorded motors
x[s .. s+H-1]. Live, the twin needs that for every sample: at step k, the prediction of x[k+1] started at
k+1-H. Re-running it per sample costs H model steps (O(H) torch calls, ~3.6 ms at H = 15). But the H
rollouts in flight at any time (starts k-H+1 .. k) share everything except their start: each new sample
adds one rollout (one encoder pass) and advances all of them by one Koopman step with the same motors.
For MDK / Koopman that is one encoder pass + one batched (H, 64) matmul per layer + one batched decode,
numpy float64 like ``predict_one``: about the cost of one ``predict_one``.

``StreamingRollout.push(window)`` after each sample returns (one-step prediction, H-step prediction) of
the next sample - the one-step one is the new rollout's first step, i.e. ``predict_one``. Models without
the numpy pieces (LSTM/GRU/DMDc/persistence...) fall back to ``predict_one`` + one ``model.rollout`` per
sample. Both give ``model.rollout``'s numbers (tests/test_rollout.py).

After a model swap (an accepted evolution) the in-flight latents belong to the old weights: ``rebuild``
replays the last H - 1 starts with the new model (H pushes, once per evolution), which is what the replay
does (predictions from the next sample on are the new model's, for every start).
"""

from __future__ import annotations

from typing import Any

import numpy as np


def _fast(model: Any) -> bool:
    return all(hasattr(model, a) for a in ("_encode_np", "_advance_decode_np", "_input_np", "_decode_q_np"))


class StreamingRollout:
    """H in-flight rollouts of one model; see the module docstring."""

    def __init__(self, model: Any, horizon: int) -> None:
        if int(horizon) < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        self.H = int(horizon)
        self.set_model(model)

    @property
    def need(self) -> int:
        """Rows ``rebuild`` wants: the windows of the last H - 1 starts and the newest one."""
        return self.h + self.H - 1

    def set_model(self, model: Any) -> None:
        self.model = model
        self.h = int(model.history)
        self.fast = _fast(model)
        self.reset()

    def reset(self) -> None:
        self._n = 0  # rollouts pushed since the reset (the in-flight ones are the last min(n, H))
        self._zs: list[np.ndarray] | None = None  # per layer (H, latent), ring slot = start mod H
        self._x = np.zeros((self.H, 10))  # each rollout's current predicted state (physical)
        self._gen: list[np.ndarray] = []  # generic path: the last history + H - 1 windows' rows

    def push(self, window: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """``window``: the last ``history`` samples (history, 10), newest last. Returns (prediction of the
        next sample, its H-step prediction started H - 1 samples ago or None while fewer are in flight)."""
        W = np.asarray(window, dtype=np.float64)
        if W.shape != (self.h, 10):
            raise ValueError(f"StreamingRollout.push needs the last {self.h} samples, got shape {W.shape}")
        return self._push_fast(W) if self.fast else self._push_generic(W)

    def rebuild(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Reset and replay the starts in ``rows`` (oldest first, at least ``history`` rows; the last
        ``need`` are used) with the current model; returns the last push's result."""
        rows = np.asarray(rows, dtype=np.float64)[-self.need :]
        if len(rows) < self.h:
            raise ValueError(f"rebuild needs at least {self.h} rows, got {len(rows)}")
        self.reset()
        if self.fast:  # one batched encoder pass for all starts, then the pushes' latent steps
            m = self.model
            c = m._np_cache()
            Ws = [rows[end - self.h : end] for end in range(self.h, len(rows) + 1)]
            FU = [m._input_np(W, c) for W in Ws]
            Z = m._encode_np(np.stack([f for f, _ in FU]), c)
            out = None
            for j, W in enumerate(Ws):
                out = self._push_fast(W, ([z[j] for z in Z], FU[j][1]), c)
            return out
        out = None
        for end in range(self.h, len(rows) + 1):
            out = self.push(rows[end - self.h : end])
        return out

    # ------------------------------------------------------------------------------- MDK / Koopman
    def _push_fast(self, W: np.ndarray, encoded=None, c=None) -> tuple[np.ndarray, np.ndarray | None]:
        m = self.model
        c = m._np_cache() if c is None else c
        if encoded is None:
            F, u = m._input_np(W, c)
            z_new = m._encode_np(F, c)
        else:  # rebuild: (latents, motors) computed in one batch
            z_new, u = encoded
        if self._zs is None or len(self._zs) != len(z_new) or self._zs[0].shape[1] != z_new[0].shape[0]:
            self._zs = [np.zeros((self.H, len(z))) for z in z_new]
        slot = self._n % self.H
        for Z, z in zip(self._zs, z_new, strict=True):
            Z[slot] = z
        self._x[slot] = W[-1]
        self._n += 1
        live = min(self._n, self.H)
        # the in-flight slots, oldest start first: slot + 1 - live .. slot (mod H)
        idx = (np.arange(slot + 1 - live, slot + 1)) % self.H
        zs = [Z[idx] for Z in self._zs]
        x = self._x[idx]
        if m.relative:  # the recorded motors of this sample anchor the motor increment (MDK._rollout_batch)
            x[:, :4] = W[-1, :4]
        zs, q = m._advance_decode_np(zs, u[None], c)
        x = m._decode_q_np(q, x, c)
        for Z, z in zip(self._zs, zs, strict=True):
            Z[idx] = z
        self._x[idx] = x
        y_h = x[0].copy() if live == self.H else None  # the oldest start has now made H steps
        y_1 = x[-1].copy()
        if self.H == 1:
            y_h = y_1
        return y_1, y_h

    # ---------------------------------------------------------------------------------- any model
    def _push_generic(self, W: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        m = self.model
        if self._gen:
            self._gen.append(W[-1])
        else:
            self._gen = list(W)
        self._gen = self._gen[-self.need :]
        y_1 = np.asarray(m.predict_one(W), dtype=float).reshape(10)
        if self.H == 1:
            return y_1, y_1
        if len(self._gen) < self.need:
            return y_1, None
        rows = np.asarray(self._gen)
        # rollout wants the target row to exist; it never reads it (motors up to start + H - 1 only)
        X = np.vstack([rows, rows[-1:]])
        y_h = np.asarray(m.rollout(X, [len(rows) - self.H], self.H), dtype=float)[0, -1]
        return y_1, y_h
