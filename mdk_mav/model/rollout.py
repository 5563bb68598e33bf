"""Streaming horizon-step predictions for the live twin: the in-flight latent rollouts advanced together.

``Forecaster.rollout(X, [s], H)`` (H = ``horizon``) predicts x[s+H] from the history up to s and the
recorded motors x[s .. s+H-1]. Live, the twin needs that for every sample: at step k, the prediction of
x[k+1] started at k+1-H. Re-running it per sample costs H model steps (O(H) torch calls, ~3.6 ms at
H = 15). But the H rollouts in flight at any time (starts k-H+1 .. k) share everything except their
start: each new sample adds one rollout (one encoder pass) and advances all of them by one Koopman step
with the same motors. For MDK / Koopman that is, on the model's numpy kernel (``model.numpy_kernel()``,
a kernel.LatentKernel): one ``encode``, one batched (H, 64) ``advance`` per layer and one batched
``decode``: about the cost of one ``predict_one``.

``model.rollout: window`` (the default since 2026-12-24) re-embeds each predicted row instead of stepping
the latent: rollout j of the H in flight reads the recorded rows up to its start and its own predictions
after it. Each push turns the H - 1 pending predictions of the new sample into rows (its recorded motors and
setpoints, the body rates and velocity of the predicted step) and runs all H windows through the numpy
kernel as one batch (``_push_window``): one batched encode of H windows, not H model calls.

``StreamingRollout.push(window)`` after each sample returns (one-step prediction, H-step prediction) of
the next sample - the one-step one is the new rollout's first step, i.e. ``predict_one``. Models without
a latent kernel (LSTM/GRU/DMDc/persistence...: ``numpy_kernel()`` None or not ``latent``) take the
generic path: ``predict_one`` + one ``model.rollout`` per sample. Both give ``model.rollout``'s numbers
(tests/test_rollout.py).

After a model swap (an accepted evolution) the in-flight latents belong to the old weights: ``rebuild``
replays the last H - 1 starts with the new model (H pushes, once per evolution), which is what the replay
does (predictions from the next sample on are the new model's, for every start).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mdk_mav.model.extras import note_missing


def _kernel(model: Any):
    get = getattr(model, "numpy_kernel", None)
    return get() if get is not None else None


def latent_kernel(model: Any):
    """The model's numpy kernel if it has the latent pieces (kernel.LatentKernel: MDK, Koopman) and rolls
    out in latent space, else None. Models that are not Forecasters (no ``numpy_kernel``) take the generic
    path too."""
    kernel = _kernel(model)
    return kernel if kernel is not None and kernel.latent else None


def window_kernel(model: Any):
    """The numpy kernel of an MDK / Koopman with ``model.rollout: window`` (the latent pieces, rolled out by
    re-embedding the predicted rows), else None."""
    kernel = _kernel(model)
    return kernel if kernel is not None and not kernel.latent and hasattr(kernel, "encode") else None


class StreamingRollout:
    """``horizon`` in-flight rollouts of one model; see the module docstring."""

    def __init__(self, model: Any, horizon: int) -> None:
        if int(horizon) < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        self.horizon = int(horizon)
        self.set_model(model)

    @property
    def need(self) -> int:
        """Rows ``rebuild`` wants: the windows of the last horizon - 1 starts and the newest one."""
        return self.history + self.horizon - 1

    def set_model(self, model: Any) -> None:
        self.model = model
        self.history = int(model.history)
        self.n_motors = int(getattr(model, "n_motors", 4))
        self.dim = self.n_motors + 6  # mdk_mav.layout.state_dim
        self.width = int(getattr(model, "width", self.dim))  # the rows' channels (state + a model's extras)
        self.fast = latent_kernel(model) is not None
        self.windowed = not self.fast and window_kernel(model) is not None
        if self.windowed:  # which window row each (age, lag) reads: recorded (in the window) or predicted
            lags = [self.history - 1 - int(r) for r in model.input_rows]  # newest last
            h = self.horizon
            hist = self.history
            self._idx = np.array([[hist - 1 - lag if lag >= a else hist + a * h + (a - 1 - lag)
                                   for lag in lags] for a in range(h)])
        self.reset()

    def reset(self) -> None:
        self._n = 0  # rollouts pushed since the reset (the in-flight ones are the last min(n, horizon))
        self._zs: list[np.ndarray] | None = None  # per layer (horizon, latent), ring slot = start mod horizon
        self._x = np.zeros((self.horizon, self.dim))  # each rollout's current predicted state (physical)
        self._xp = np.zeros((self.horizon, self.dim))  # ... and the one before it (the kinematic prior)
        self._gen: list[np.ndarray] = []  # generic path: the last history + horizon - 1 windows' rows
        if getattr(self, "windowed", False):  # by age a (samples since its start): the a rows it predicted
            self._P = np.zeros((self.horizon, self.horizon, self.width))
            self._y = np.zeros((self.horizon, self.dim))  # each age's prediction of the next sample

    def push(self, window: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """``window``: the last ``history`` samples (history, N + 6), newest last. Returns (prediction of the
        next sample, its horizon-step prediction started horizon - 1 samples ago or None while fewer are
        in flight)."""
        W = np.asarray(window, dtype=np.float64)
        if W.ndim == 2 and W.shape[1] != self.width and hasattr(self.model, "check_states"):
            W = self.model.check_states(W)  # states alone (the model's extras NaN) or + the 12 extras
        if W.shape != (self.history, self.width):
            raise ValueError(
                f"StreamingRollout.push needs the last {self.history} samples, got shape {W.shape}"
            )
        if self.width > self.dim and not self.model.__dict__.get("_extras_noted"):
            note_missing(self.model, W)  # once: the line when this link / log lacks a signal the model reads
        if self.fast:
            return self._push_fast(W)
        return self._push_window(W) if self.windowed else self._push_generic(W)

    def rebuild(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Reset and replay the starts in ``rows`` (oldest first, at least ``history`` rows; the last
        ``need`` are used) with the current model; returns the last push's result."""
        rows = np.asarray(rows, dtype=np.float64)[-self.need :]
        history = self.history
        if len(rows) < history:
            raise ValueError(f"rebuild needs at least {history} rows, got {len(rows)}")
        self.reset()
        windows = [rows[end - history : end] for end in range(history, len(rows) + 1)]
        out = None
        if not self.fast:  # window / generic: one push per start (the window path batches within a push)
            for W in windows:
                out = self.push(W)
            return out
        kernel = latent_kernel(self.model)  # one batched encoder pass for all starts, then the latent steps
        FU = [kernel.inputs(W) for W in windows]
        Z = kernel.encode(np.stack([F for F, _ in FU]))
        for j, W in enumerate(windows):
            out = self._push_fast(W, ([z[j] for z in Z], FU[j][1]), kernel)
        return out

    # ------------------------------------------------------------------------------- MDK / Koopman
    def _push_fast(self, W: np.ndarray, encoded=None, kernel=None) -> tuple[np.ndarray, np.ndarray | None]:
        # the kernel is fetched per push: a fine-tune step in place gives a new one (rebuild passes its own)
        kernel = latent_kernel(self.model) if kernel is None else kernel
        if encoded is None:
            F, u = kernel.inputs(W)
            z_new = kernel.encode(F)
        else:  # rebuild: (latents, motors) computed in one batch
            z_new, u = encoded
        horizon = self.horizon
        if self._zs is None or len(self._zs) != len(z_new) or self._zs[0].shape[1] != z_new[0].shape[0]:
            self._zs = [np.zeros((horizon, len(z))) for z in z_new]
        slot = self._n % horizon
        for Z, z in zip(self._zs, z_new, strict=True):
            Z[slot] = z
        self._x[slot] = W[-1, : self.dim]
        self._xp[slot] = (W[-2] if len(W) > 1 else W[-1])[: self.dim]
        self._n += 1
        live = min(self._n, horizon)
        # the in-flight slots, oldest start first: slot + 1 - live .. slot (mod horizon)
        idx = (np.arange(slot + 1 - live, slot + 1)) % horizon
        zs = [Z[idx] for Z in self._zs]
        x = self._x[idx]
        if kernel.relative:  # this sample's recorded motors anchor the motor increment (MDK._rollout_batch)
            x[:, : self.n_motors] = W[-1, : self.n_motors]
        zs = kernel.advance(zs, u[None])
        x_new = kernel.outputs(kernel.decode(zs), x, self._xp[idx])
        for Z, z in zip(self._zs, zs, strict=True):
            Z[idx] = z
        self._xp[idx] = x
        self._x[idx] = x = x_new
        y_h = x[0].copy() if live == horizon else None  # the oldest start has now made horizon steps
        y_1 = x[-1].copy()
        if horizon == 1:
            y_h = y_1
        return y_1, y_h

    # ---------------------------------------------------------------- MDK / Koopman, model.rollout window
    def _push_window(self, W: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Forecaster._rollout_batch for the in-flight starts, one step each, batched: the rollout of age a
        (started a samples ago) reads its window - the recorded rows up to its start, then its own
        predictions, each with the recorded motors and setpoints of its sample and the body rates and
        velocity of its predicted step (kernel.next_extras) - and predicts the sample after the newest."""
        kernel = window_kernel(self.model)
        h, d, m = self.horizon, self.dim, self.n_motors
        P, y = self._P, self._y
        old = min(self._n, h - 1)  # the starts still in flight, ages 0 .. old - 1 before this sample
        if old:  # their predictions of this sample become their newest rows, with its recorded inputs
            rows = np.repeat(W[-1][None], old, axis=0)
            rows[:, m:d] = y[:old, m:]
            if self.width > d:
                rec = np.repeat(W[-1][None, d:], old, axis=0)
                rows[:, d:] = kernel.next_extras(rec, self._prev_rows(W, old, older=True), rows)
            P[1 : old + 1] = P[:old].copy()
            P[np.arange(1, old + 1), np.arange(old)] = rows
            y[1 : old + 1] = y[:old].copy()
        self._n += 1
        live = min(self._n, h)
        R = np.concatenate([W, P.reshape(-1, self.width)])[self._idx[:live]]
        F, u = kernel.inputs_many(R)
        zs = kernel.advance(kernel.encode(F), u[:1])  # every start's control: this sample's recorded one
        y[:live] = kernel.outputs(kernel.decode(zs), R[:, -1], self._prev_rows(W, live))
        y_1 = y[0].copy()
        if h == 1:
            return y_1, y_1
        return y_1, (y[h - 1].copy() if live == h else None)  # the oldest start has made horizon steps

    def _prev_rows(self, W: np.ndarray, n: int, older: bool = False) -> np.ndarray:
        """Each age's row before its newest (the kinematic prior's x[k-1]) for ages 0 .. n - 1: recorded for
        the youngest, else the age's own prediction; ``older``: the ages before this sample's rows join."""
        first = 1 if older else 2
        out = np.repeat((W[-2] if len(W) > 1 else W[-1])[None], n, axis=0)
        if n > first:
            a = np.arange(first, n)
            out[first:] = self._P[a, a - first]
        return out

    # ---------------------------------------------------------------------------------- any model
    def _push_generic(self, W: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        m = self.model
        if self._gen:
            self._gen.append(W[-1])
        else:
            self._gen = list(W)
        self._gen = self._gen[-self.need :]
        y_1 = np.asarray(m.predict_one(W), dtype=float).reshape(self.dim)
        if self.horizon == 1:
            return y_1, y_1
        if len(self._gen) < self.need:
            return y_1, None
        rows = np.asarray(self._gen)
        # rollout wants the target row to exist; it never reads it (motors up to start + horizon - 1 only)
        X = np.vstack([rows, rows[-1:]])
        y_h = np.asarray(m.rollout(X, [len(rows) - self.horizon], self.horizon), dtype=float)[0, -1]
        return y_1, y_h
