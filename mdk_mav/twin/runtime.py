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

With ``credibility.horizon`` H > 1 step 4 also computes the H-step prediction of x_{k+1}: the rollout from
sample k+1-H over the recorded motors x_{k+1-H} .. x_k (everything it uses is in by step k). Live it comes
from the H in-flight latent rollouts of ``StreamingRollout`` (one encoder pass + one batched Koopman step
per sample; rebuilt with the new weights after a swap), in replay from one batched ``model.rollout`` per
block. Step 2 scores it as the H-step Error term (docs/CREDIBILITY.md).

Probation (evolution.probation_s, ours): an accepted evolution is swapped in at once, but the old model
keeps predicting in the shadow for probation_s seconds of sample time; then the one whose Error term
(one-step and H-step errors over those samples, scaled as in C) is lower stays, and a loser new model is
reverted (counter ``reverted``). The held-out slice of the fine-tune's own window says whether it fits
what just happened; the probation whether it still fits what comes next. No trigger during a probation.

Ground gate (credibility.ground_gate, mdk_mav.twin.ground): samples on or near the ground are not scored
(C None, ``ground`` True) and cannot trigger an evolution; the credibility window starts afresh after them.
The model keeps predicting through them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from mdk_mav import log
from mdk_mav.twin.credibility import CredibilityMeter, horizon_predictions
from mdk_mav.twin.evolution import Evolver, FinetuneResult
from mdk_mav.twin.ground import GroundGate
from mdk_mav.twin.rollout import StreamingRollout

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
    error_h: float | None = None  # combined mode: raw window H-step Error, normalized units
    ground: bool = False  # the ground gate held this sample out of scoring
    reverted: bool = False  # a probation ended here and the evolution was undone (old model back)
    event: str | None = None  # "accepted" | "rolled_back" (non-finite included) | "reverted" | None


_EVENTS = ("accepted", "rolled_back", "reverted")


def _event(counters: dict, before: tuple) -> str | None:
    """The evolution outcome recorded since ``before`` (the counters of _EVENTS then); the last wins."""
    event = None
    for k, b in zip(_EVENTS, before, strict=True):
        if counters.get(k, 0) > b:
            event = k
    return event


class _Probation:
    """A swapped-in evolution on trial against the model it replaced (see module docstring)."""

    def __init__(self, old: Any, until: float) -> None:
        self.old = old
        self.until = float(until)
        self.roll: StreamingRollout | None = None  # live: the old model's in-flight rollouts
        self.pred: np.ndarray | None = None  # live: the old model's predictions of the next sample
        self.pred_h: np.ndarray | None = None
        self.arrays: tuple | None = None  # replay: the old model's batched (Y, base, Yh)
        self.n = self.nh = 0
        self.e1_new = self.e1_old = self.eh_new = self.eh_old = 0.0

    def add(self, meter: Any, x, new, new_h, old, old_h) -> None:
        if new is None or old is None:
            return
        both_h = new_h is not None and old_h is not None
        e1n, ehn = meter.sample_errors(x, new, new_h if both_h else None)
        e1o, eho = meter.sample_errors(x, old, old_h if both_h else None)
        self.n += 1
        self.e1_new += e1n
        self.e1_old += e1o
        if both_h:
            self.nh += 1
            self.eh_new += ehn
            self.eh_old += eho

    def scores(self, meter: Any) -> tuple[float, float]:
        """(new, old) scaled Error terms over the probation samples; (0, 0) with none scored."""
        if self.n == 0:
            return 0.0, 0.0
        hn = self.eh_new / self.nh if self.nh else None
        ho = self.eh_old / self.nh if self.nh else None
        return (meter.error_term(self.e1_new / self.n, hn), meter.error_term(self.e1_old / self.n, ho))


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
        self.pushed = 0  # rows since the reset
        self.epoch = getattr(self, "epoch", -1) + 1  # resets so far: tells stale row counts apart

    def push(self, x: np.ndarray) -> None:
        self.pushed += 1
        self.i = (self.i + 1) % self.L
        self.buf[self.i] = x
        self.buf[self.i + self.L] = x
        self.n = min(self.n + 1, self.L)

    def last(self, k: int) -> np.ndarray:
        """The last k rows (k <= n), oldest first."""
        end = self.i + self.L + 1
        return self.buf[end - k : end]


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
        self.combined = self.H > 1 and getattr(cfg.credibility, "horizon_mode", "combined") == "combined"
        self.meter = CredibilityMeter.from_model(model, cfg.credibility)
        if self.meter.horizon_missing:
            logger.warning("horizon_term_off", horizon=self.H,
                           reason="the model's meta has no H-step validation level (older checkpoint?); "
                                  "credibility runs on the one-step term. Retrain, or set "
                                  "credibility.horizon_error_scale to a number")
            self.H, self.combined = 1, False
        self.gate = GroundGate.from_config(cfg.credibility)
        self._roll = StreamingRollout(model, self.H) if self.H > 1 else None
        self.counters: dict = {"steps": 0, "rejected": 0, "time_below_s": 0.0, "evolutions_swapped": 0,
                               "reverted": 0, "kept": 0}
        self.evolver = None
        if cfg.evolution.enabled:
            self.evolver = Evolver(cfg.evolution, self.counters, horizon=self.H,
                                   horizon_channels=self._guard_channels(cfg.credibility))
        self._rows = _Rows(max(self.window + self.h, self.h + self.H))
        self.probation_s = float(getattr(cfg.evolution, "probation_s", 0.0))
        self._prob: _Probation | None = None
        self._pending_old: Any = None  # the model an accepted evolution just replaced (probation to start)
        self._prepared = None  # (the new model's prepared rollouts, (rows epoch, rows pushed) at trigger)
        self._trigger_at = (0, 0)
        self.reset()

    def _guard_channels(self, ccfg) -> tuple[int, ...]:
        """State indices of the credibility's H-step term (for the evolution's rollback guard)."""
        from mdk_mav.twin.credibility import POSITION_CHANNELS, channel_indices

        return POSITION_CHANNELS if ccfg.horizon_channels == "position" else channel_indices(ccfg.channels)

    # ------------------------------------------------------------------------------------------ state
    def reset(self) -> None:
        """After a gap / new segment: empty the history and the credibility window (a probation is
        decided on the samples it has)."""
        if getattr(self, "_prob", None) is not None:
            self._decide_probation(None, force=True)
        self._pending_old = None
        self._rows.reset()
        self.meter.reset()
        self._pred: np.ndarray | None = None
        self._pred_h: np.ndarray | None = None
        self._t_prev: float | None = None
        self._ground = False
        if self._roll is not None:
            self._roll.reset()
        self._spare_roll: StreamingRollout | None = None
        # the gate's ground reference survives: a gap does not move the take-off point

    def close(self, timeout: float | None = None) -> None:
        """Wait for a background fine-tune (and swap it in) - for shutdown."""
        if self.evolver is not None:
            self._swap(self.evolver.wait(timeout))

    def _swap(self, r: FinetuneResult | None) -> bool:
        if r is not None and r.accepted:
            if self.probation_s > 0:
                self._pending_old = self.model
            self.model = r.model
            self._prepared = r.prepared  # ((roll, its predictions), (rows epoch, rows pushed) at trigger)
            self.counters["evolutions_swapped"] += 1
            return True
        return False

    def _start_probation(self, t: float) -> _Probation | None:
        if self._pending_old is None:
            return None
        self._prob = _Probation(self._pending_old, t + self.probation_s)
        self._pending_old = None
        return self._prob

    def _decide_probation(self, t: float | None, force: bool = False) -> bool:
        """At the end of a probation: keep the new model or revert to the old one. True = reverted."""
        p = self._prob
        if p is None or (not force and (t is None or t < p.until)):
            return False
        self._prob = None
        new, old = p.scores(self.meter)
        revert = p.n > 0 and old < new
        self.counters["reverted" if revert else "kept"] += 1
        logger.info("evolution_probation", outcome="reverted" if revert else "kept", samples=p.n,
                    error_term_new=round(new, 4), error_term_old=round(old, 4))
        if revert:
            self.model = p.old
            self._spare_roll = p.roll  # the old model's in-flight rollouts, in sync (live)
        return revert

    def _window_rows(self) -> np.ndarray:
        return self._rows.last(self.window + self.h)

    def _score(self, t: float, x: np.ndarray, y_hat: np.ndarray | None, y_hat_h: np.ndarray | None = None):
        """(meter result or None, below gamma, on ground)."""
        ground = self.gate.update(x)
        if ground:
            if not self._ground:
                self.meter.reset()  # the window after the gate must not join samples across it
            self._ground = True
            self._t_prev = t
            return None, False, True
        self._ground = False
        if self.H == 1 or self.combined:  # combined: the H-step term joins once its predictions exist
            res = self.meter.update(x, y_hat, y_hat_h) if y_hat is not None else None
        else:  # replace: scored once both predictions exist (the H-step one needs H - 1 more samples)
            res = self.meter.update(x, y_hat, y_hat_h) if y_hat is not None and y_hat_h is not None else None
        below = res is not None and res[0] < self.gamma
        if below and self._t_prev is not None:
            self.counters["time_below_s"] += float(t - self._t_prev)
        self._t_prev = t
        return res, below, False

    def _maybe_trigger(self, t: float, res, sync: bool) -> tuple[bool, bool]:
        """(triggered, evolved inline)."""
        if self.evolver is None or res is None or not self.meter.full or not self.evolver.due(t, res[0]):
            return False, False
        if self._prob is not None or self._pending_old is not None:  # one evolution on trial at a time
            return False, False
        at = (self._rows.epoch, self._rows.pushed)
        if not self.evolver.busy:  # a trigger skipped while a fine-tune runs must not move the mark
            self._trigger_at = at
        prepare = None
        if self._roll is not None:
            def prepare(model, X):  # the window's position travels with its result
                return self._prepare_roll(model, X), at
        r = self.evolver.trigger(t, res[0], self.model, self._window_rows(), sync=sync, prepare=prepare)
        return True, self._swap(r)

    def _prepare_roll(self, model: Any, X: np.ndarray):
        """In the fine-tune's thread: the new model's in-flight rollouts over the trigger window, so the
        swap only has to push the samples that came in meanwhile (``_predict``)."""
        roll = StreamingRollout(model, self.H)
        return roll, roll.rebuild(X[-roll.need :])

    # ------------------------------------------------------------------------------------------- live
    def step(self, t: float, x: np.ndarray, new_segment: bool = False) -> StepResult:
        before = tuple(self.counters.get(k, 0) for k in _EVENTS)
        evolved = self._swap(self.evolver.poll()) if self.evolver is not None else False
        x = np.asarray(x, dtype=float).reshape(10)
        if new_segment:
            self.reset()
        if not np.all(np.isfinite(x)):
            # The sample grid is broken here; joining its neighbours would fake a dynamics step.
            self.counters["rejected"] += 1
            self.reset()
            return StepResult(float(t), None, None, None, None, None, False, evolved, False,
                              event=_event(self.counters, before))
        self.counters["steps"] += 1
        y_hat, y_hat_h = self._pred, self._pred_h
        res, below, ground = self._score(t, x, y_hat, y_hat_h)
        if self._prob is not None and not ground:
            self._prob.add(self.meter, x, y_hat, y_hat_h, self._prob.pred, self._prob.pred_h)
        self._rows.push(x)
        triggered, ev = self._maybe_trigger(t, res, sync=False)
        evolved = evolved or ev
        reverted = self._decide_probation(t)
        self._predict(evolved or reverted)
        self._predict_probation(t)
        c, e, s = res if res is not None else (None, None, None)
        eh = self.meter.last_error_h if res is not None and self.combined else None
        return StepResult(float(t), y_hat, self._pred, c, e, s, triggered, evolved, below, y_hat_h, eh,
                          ground, reverted, _event(self.counters, before))

    def _predict_probation(self, t: float) -> None:
        """Live: the old model's predictions of the next sample while a probation runs."""
        p = self._prob or self._start_probation(t)
        if p is None:
            return
        n = self._rows.n
        if n < self.h:
            p.pred = p.pred_h = None
        elif self.H == 1:
            p.pred = _predict_next(p.old, self._rows.last(self.h))
        else:
            if p.roll is None and self._spare_roll is not None and self._spare_roll.model is p.old:
                p.roll, self._spare_roll = self._spare_roll, None  # in sync through the last sample
            p.roll, (p.pred, p.pred_h) = self._advance(p.roll, p.old)

    def _advance(self, roll: StreamingRollout | None, model: Any):
        """(roll, its predictions of the next sample): one push when ``roll`` is ``model``'s (in sync
        through the previous sample), else a new roll rebuilt from the buffered rows."""
        if roll is not None and roll.model is model:
            return roll, roll.push(self._rows.last(self.h))
        roll = StreamingRollout(model, self.H)
        return roll, roll.rebuild(self._rows.last(min(self._rows.n, roll.need)))

    def _predict(self, swapped: bool) -> None:
        """Predictions of the next sample (one-step, and H-step when H > 1) from the buffered rows.

        After a model change the in-flight latents are the previous weights': they are kept as the
        spare (a probation's old model continues on them, a revert takes them back) and the current
        model's are rebuilt - or taken from the spare when it is the current model's (a revert)."""
        n = self._rows.n
        if n < self.h:
            self._pred = self._pred_h = None
            return
        if self._roll is None:
            self._pred = _predict_next(self.model, self._rows.last(self.h))
            return
        if self._roll.model is self.model and not swapped:
            self._roll, (self._pred, self._pred_h) = self._advance(self._roll, self.model)
            return
        spare = self._spare_roll
        self._spare_roll = self._roll if self._roll.model is not self.model else None
        prep, self._prepared = self._prepared, None
        caught_up = self._catch_up(prep) if prep is not None else None
        if caught_up is None:  # a revert takes the spare back; otherwise rebuild
            caught_up = self._advance(spare if spare is not None and spare.model is self.model else None,
                                      self.model)
        self._roll, (self._pred, self._pred_h) = caught_up

    def _catch_up(self, prep):
        """A roll the fine-tune prepared on its trigger window, pushed through the samples that came in
        since (one push each instead of a full rebuild in the loop); None when it does not apply."""
        (roll, out), (epoch, n0) = prep
        m = self._rows.pushed - n0
        if roll.model is not self.model or epoch != self._rows.epoch or m < 0 or self.h + m > self._rows.n:
            return None
        if m >= self.H:  # a slow fine-tune: every in-flight start is newer, a batched rebuild is cheaper
            return None
        for i in range(m):  # the window ending at the (n0 + i + 1)-th row
            out = roll.push(self._rows.last(self.h + m - 1 - i)[: self.h])
        return roll, out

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
        out["ground"] = np.zeros(n, dtype=bool)
        out["reverted"] = np.zeros(n, dtype=bool)  # a probation ended here and the old model came back
        out["event"] = np.full(n, None, dtype=object)  # StepResult.event per sample
        if self.H > 1:
            out["y_hat_h"] = np.full((n, 10), np.nan)
        if self.combined:
            out["error_h"] = np.full(n, np.nan)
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
            before = tuple(self.counters.get(e, 0) for e in _EVENTS)
            self.counters["steps"] += 1
            y_hat = Y[k - base] if k - a >= h else None
            y_hat_h = None
            if Yh is not None and k - a >= h + H - 1:
                y_hat_h = Yh[k - a]
                out["y_hat_h"][k] = y_hat_h
            res, _, ground = self._score(t[k], X[k], y_hat, y_hat_h)
            out["ground"][k] = ground
            p = self._prob
            if p is not None and not ground:
                Yo, base_o, Yho = p.arrays
                yo = Yo[k - base_o] if k - a >= h else None
                yo_h = Yho[k - a] if Yho is not None and k - a >= h + H - 1 else None
                p.add(self.meter, X[k], y_hat, y_hat_h, yo, yo_h)
            self._rows.push(X[k])
            triggered, evolved = self._maybe_trigger(t[k], res, sync=True)
            if self._decide_probation(t[k]):  # reverted: the old model's predictions again
                Y, base, Yh = p.arrays
                out["reverted"][k] = True
            if y_hat is not None:
                out["y_hat"][k] = y_hat
            if res is not None:
                out["C"][k], out["error"][k], out["seq"][k] = res
                if self.combined and self.meter.last_error_h is not None:
                    out["error_h"][k] = self.meter.last_error_h
            out["triggered"][k] = triggered
            out["evolved"][k] = evolved
            out["event"][k] = _event(self.counters, before)
            if evolved and self._start_probation(t[k]) is not None:
                self._prob.arrays = (Y, base, Yh)  # the old model's predictions, already batched
            if evolved and k + 1 < b:
                base = k + 1 - h
                Y = np.asarray(self.model.predict(X[base:b]), dtype=float)
                if Yh is not None:  # from k + 1 on the predictions are the new model's (as in step())
                    Yh = horizon_predictions(self.model, X[a:b], H, first=k + 1 - a)
