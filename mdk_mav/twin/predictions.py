"""Where the twin's predictions come from: one interface, a live and a replay implementation.

At the end of every step the twin's loop (mdk_mav.twin.runtime) asks its source, for each model that
predicts - the current one and, during a probation, the one it replaced -

    source.next(model, rows, prepared) -> (one-step prediction, H-step prediction) of the next sample

(either None while the buffered rows are too few; the H-step one started horizon - 1 samples ago, None
when credibility.horizon is 1), then ``source.retain(models)``: a model not asked for at a step is
forgotten. The loop is the same live and in replay; only the source differs:

* ``StreamPredictions`` (live, ``Twin.step``): per model the in-flight rollouts of ``StreamingRollout``,
  one push per sample (horizon 1: ``predict_one``). A model it did not advance at the previous step
  (swapped in) is rebuilt from the buffered rows, or caught up from the rollouts the fine-tune's thread
  prepared on its trigger window (``Prepared``, built by ``preparer``): a few pushes instead of a rebuild
  in the loop. ``inline`` False: evolution runs as configured (evolution.background).
* ``BatchPredictions`` (replay, ``Twin.run_segment``): per model one ``model.predict`` and one batched
  ``horizon_predictions`` over the rest of the block of good samples, computed when the model first
  predicts there (the block start, or the sample after a swap), then read row by row. ``inline`` True:
  evolution runs in the loop, so a replay is deterministic.

Both give the same numbers within float rounding (tests/test_runtime.py: replay == stepping).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from mdk_mav.credibility.terms import horizon_predictions
from mdk_mav.model.rollout import StreamingRollout

Pair = tuple  # (one-step (D,) or None, H-step (D,) or None), D = N + 6
NONE: Pair = (None, None)


class Rows:
    """The last ``length`` rows of a stream, always available as one contiguous (length, d) view, O(1) per
    push. Each row is written twice, at i and i + length of a 2 * length buffer, so
    buf[i + 1 : i + 1 + length] is the window in order."""

    def __init__(self, length: int, dim: int = 10) -> None:
        self.length = length
        self.buf = np.zeros((2 * length, dim))
        self.epoch = -1
        self.reset()

    def reset(self) -> None:
        self.i = -1
        self.n = 0
        self.pushed = 0  # rows since the reset
        self.epoch += 1  # resets so far: tells stale row counts apart

    def push(self, x: np.ndarray) -> None:
        self.pushed += 1
        self.i = (self.i + 1) % self.length
        self.buf[self.i] = x
        self.buf[self.i + self.length] = x
        self.n = min(self.n + 1, self.length)

    def last(self, k: int) -> np.ndarray:
        """The last k rows (k <= n), oldest first."""
        end = self.i + self.length + 1
        return self.buf[end - k : end]


def predict_next(model: Any, window: np.ndarray) -> np.ndarray:
    """Prediction of the sample after ``window`` (the last ``model.history`` rows)."""
    fast = getattr(model, "predict_one", None)
    if fast is not None:
        return np.asarray(fast(window), dtype=float).reshape(-1)
    # predict(X)[k] uses only X[:k]: append a placeholder row and read the last prediction.
    X = np.vstack([window, window[-1:]])
    return np.asarray(model.predict(X), dtype=float)[-1]


# ------------------------------------------------------------------------------------------------- live


@dataclass(frozen=True)
class Prepared:
    """A new model's in-flight rollouts, rebuilt in the fine-tune's thread on the trigger window."""

    roll: StreamingRollout
    out: Pair  # its predictions of the sample after the window
    epoch: int  # Rows.epoch at the trigger
    done: int  # Rows.pushed at the trigger: the roll has taken the windows up to this row


class _Track:
    """One model's rollouts in ``StreamPredictions``: its roll, last predictions and the row it is at."""

    __slots__ = ("roll", "out", "epoch", "done")

    def __init__(self, roll: StreamingRollout, out: Pair, epoch: int, done: int) -> None:
        self.roll, self.out, self.epoch, self.done = roll, out, epoch, done


class StreamPredictions:
    """Live predictions, per sample; see the module docstring."""

    inline = False

    def __init__(self, horizon: int) -> None:
        self.horizon = int(horizon)
        self._tracks: list[_Track] = []

    def reset(self, rows: Rows) -> None:
        for tr in self._tracks:  # empty and in step with the fresh rows: the next sample is one push
            tr.roll.reset()
            tr.out, tr.epoch, tr.done = NONE, rows.epoch, 0

    def retain(self, *models: Any) -> None:
        tracks = self._tracks
        if len(tracks) > 1 or (tracks and tracks[0].roll.model is not models[0]):
            self._tracks = [tr for tr in tracks if any(tr.roll.model is m for m in models)]

    def preparer(self, rows: Rows):
        """``prepare(model, X)`` for Evolver.trigger: runs in the fine-tune's thread on an accepted model.
        The trigger window's position travels with the result (a trigger skipped while a fine-tune runs
        never calls it, so it cannot move the catch-up mark)."""
        if self.horizon == 1:
            return None
        epoch, done, horizon = rows.epoch, rows.pushed, self.horizon

        def prepare(model: Any, X: np.ndarray) -> Prepared:
            roll = StreamingRollout(model, horizon)
            return Prepared(roll, roll.rebuild(X[-roll.need :]), epoch, done)

        return prepare

    def next(self, model: Any, rows: Rows, prepared: Prepared | None = None) -> Pair:
        history = int(model.history)
        if rows.n < history:
            return NONE
        if self.horizon == 1:
            return predict_next(model, rows.last(history)), None
        for tr in self._tracks:
            if tr.roll.model is model:
                break
        else:
            tr = None
        if tr is None and prepared is not None and prepared.roll.model is model:
            tr = _Track(prepared.roll, prepared.out, prepared.epoch, prepared.done)
            self._tracks.append(tr)
        if tr is not None and self._catch_up(tr, rows, history):
            return tr.out
        roll = StreamingRollout(model, self.horizon)
        out = roll.rebuild(rows.last(min(rows.n, roll.need)))
        if tr is None:
            self._tracks.append(_Track(roll, out, rows.epoch, rows.pushed))
        else:
            tr.roll, tr.out, tr.epoch, tr.done = roll, out, rows.epoch, rows.pushed
        return out

    def _catch_up(self, tr: _Track, rows: Rows, history: int) -> bool:
        """Push the windows that ended since the track's last one: one per step normally, after a
        background fine-tune the samples that came in since its trigger. False: rebuild instead."""
        m = rows.pushed - max(tr.done, history - 1)
        if tr.epoch != rows.epoch or m < 0 or rows.n < history + m - 1:
            return False
        if m >= self.horizon:  # every in-flight start is newer than the track: a batched rebuild is cheaper
            return False
        for i in range(m):  # the window ending m - 1 - i rows before the newest
            tr.out = tr.roll.push(rows.last(history + m - 1 - i)[:history])
        tr.done = rows.pushed
        return True


# ----------------------------------------------------------------------------------------------- replay


class _Table:
    """One model's batched predictions over a block from row ``base``: Y[i - base] one-step of X[i],
    Yh[i - a] H-step of X[i] (a = block start)."""

    __slots__ = ("model", "a", "b", "base", "Y", "Yh")

    def __init__(self, model: Any, a: int, b: int, base: int, Y: np.ndarray, Yh: np.ndarray | None) -> None:
        self.model, self.a, self.b, self.base, self.Y, self.Yh = model, a, b, base, Y, Yh


class BatchPredictions:
    """Replay predictions over one segment X (n, D), batched per model and block; see the module
    docstring. The caller sets ``k``, the index in X of the sample being stepped, before each step."""

    inline = True

    def __init__(self, X: np.ndarray, horizon: int, dim: int | None = None) -> None:
        self.X = X
        self.horizon = int(horizon)
        # block ends: a non-finite state (the first ``dim`` columns: extras after them may be NaN)
        self._bad = np.flatnonzero(~np.all(np.isfinite(X[:, :dim]), axis=1))
        self.k = -1
        self._tables: list[_Table] = []

    def reset(self, rows: Rows) -> None:
        self._tables = []

    def retain(self, *models: Any) -> None:
        tables = self._tables
        if len(tables) > 1 or (tables and tables[0].model is not models[0]):
            self._tables = [tb for tb in tables if any(tb.model is m for m in models)]

    def preparer(self, rows: Rows):
        return None  # a new model's table is computed when it first predicts

    def next(self, model: Any, rows: Rows, prepared: Prepared | None = None) -> Pair:
        history = int(model.history)
        if rows.n < history:
            return NONE
        target = self.k + 1
        a = target - rows.pushed  # the block started at the last reset
        for tb in self._tables:
            if tb.model is model and tb.a == a:
                break
        else:
            tb = None
        if tb is None:
            j = np.searchsorted(self._bad, self.k, side="right")
            b = int(self._bad[j]) if j < len(self._bad) else len(self.X)
            if target >= b:
                return NONE
            tb = self._table(model, a, b, target - history, target)
            self._tables.append(tb)
        if target >= tb.b:
            return NONE
        y1 = tb.Y[target - tb.base]
        yh = tb.Yh[target - a] if tb.Yh is not None and target - a >= history + self.horizon - 1 else None
        return y1, yh

    def _table(self, model: Any, a: int, b: int, base: int, first: int) -> _Table:
        X = self.X
        Y = np.asarray(model.predict(X[base:b]), dtype=float)
        # from ``first`` on the H-step predictions are this model's, for every start (as a rebuild live)
        Yh = horizon_predictions(model, X[a:b], self.horizon, first=first - a) if self.horizon > 1 else None
        return _Table(model, a, b, base, Y, Yh)
