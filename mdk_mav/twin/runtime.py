"""The running twin: history buffer -> one-step prediction -> credibility -> evolution.

One step loop, ``Twin.step``, for `mdk-mav run` (live, a sample at a time) and `mdk-mav replay`
(``run_segment``, which calls ``step`` for each sample of a segment). Per step k (sample x_k at time t_k):

  1. a finished background fine-tune is swapped in (``evolved``), a single reference assignment;
  2. the prediction made at step k-1 (y_hat_k) is scored against x_k by the credibility meter, and,
     during a probation, against the old model's;
  3. x_k enters the buffer; when the meter's window is full, C < gamma (for evolution.trigger_after_s)
     and the cooldown has passed, the evolver fires on the last window + history samples
     (``triggered``; inline: ``evolved`` too when the new weights are accepted);
  4. a probation that has run its time is decided (``reverted`` when the old model comes back);
  5. the current model (and during a probation the old one) predicts x_{k+1} (``y_pred_next``).

With ``credibility.horizon`` > 1 step 5 also gives the H-step prediction of x_{k+1}: the rollout from
sample k+1-horizon over the recorded motors up to x_k (everything it uses is in by step k); step 2
scores it as the H-step Error term (docs/CREDIBILITY.md). Beside the state, a sample may carry the extra
signals (``e``: mdk_mav.layout.EXTRA_FIELDS, NaN where missing); the twin hands them to its detectors
(twin/detectors.py: the CUSUM, the thrust-asymmetry test, the clear events), whose findings its alert
policy turns into what the operator is told (twin/alerts.py).

Who owns what: the Twin the history rows, the meter and the ground gate; ``ModelSwap`` (swap.py) the
current model, the probation and the fine-tune's prepared rollouts; the predictions source
(predictions.py) how step 5's predictions are made - live per sample from the in-flight rollouts, in
replay read from arrays batched over the segment (recomputed from the swap point after a model change).
The source also says whether evolution runs inline: always in replay (a replay is deterministic), live as
configured (evolution.background: the fine-tune in a worker thread, the loop predicting with the old
model until it is done). Replay and stepping give the same results (tests/test_runtime.py).

Ground gate (credibility.ground_gate, mdk_mav.credibility.ground): samples on or near the ground are not
scored (C None, ``ground`` True) and cannot trigger an evolution; the credibility window starts afresh after
them. The model keeps predicting through them.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mdk_mav import layout, log, record
from mdk_mav.config import Config
from mdk_mav.credibility.envelope import EnvelopeCheck
from mdk_mav.credibility.formulas import horizon_state_channels
from mdk_mav.credibility.ground import GroundGate
from mdk_mav.credibility.meter import CredibilityMeter
from mdk_mav.credibility.scales import settle
from mdk_mav.record import StepResult
from mdk_mav.twin.alerts import AlertPolicy
from mdk_mav.twin.detectors import TwinDetectors
from mdk_mav.twin.evolution import Evolver
from mdk_mav.twin.predictions import NONE, BatchPredictions, Rows, StreamPredictions
from mdk_mav.twin.prior import Prior
from mdk_mav.twin.swap import ModelSwap

logger = log.get(__name__)


_EVENTS = ("accepted", "rolled_back", "reverted")
_SAID = {"cusum_uncalibrated": False}


def _event(counters: dict, before: tuple) -> str | None:
    """The evolution outcome recorded since ``before`` (the counters of _EVENTS then); the last wins."""
    event = None
    for k, b in zip(_EVENTS, before, strict=True):
        if counters.get(k, 0) > b:
            event = k
    return event


class Twin:
    """One twin: ``step`` per sample (live), ``run_segment`` per segment (replay); see module doc."""

    def __init__(self, model: Any, cfg: Config) -> None:
        cfg = settle(model, cfg)  # the credibility keys the model was calibrated under win (model facts)
        ccfg, ecfg = cfg.credibility, cfg.evolution
        self.cfg = cfg
        self.history = int(model.history)
        # The frame is fixed for the twin's life: an evolution or probation swaps weights, never the layout.
        self.n_motors = int(getattr(model, "n_motors", 4))
        self.dim = self.n_motors + 6  # mdk_mav.layout.state_dim
        # a model that reads the control loop's signals (issue 21) takes rows of the state + its extras
        self.width = int(getattr(model, "width", self.dim))
        self._as_row = getattr(model, "check_states", None)  # rows of other widths -> the model's
        self.window = int(ccfg.window)
        self.gamma = float(ecfg.gamma)
        self.horizon = int(ccfg.horizon)
        self.combined = self.horizon > 1 and ccfg.horizon_mode == "combined"
        self.meter = CredibilityMeter.from_model(model, ccfg)
        if self.meter.horizon_missing:
            logger.warning("horizon_term_off", horizon=self.horizon,
                           reason="the model's meta has no H-step validation level (older checkpoint?); "
                                  "credibility runs on the one-step term. Retrain, or set "
                                  "credibility.horizon_error_scale to a number")
            self.horizon, self.combined = 1, False
        self.gate = GroundGate.from_config(ccfg)
        self.detectors = TwinDetectors(model, cfg, self.n_motors, self.combined)
        self.cusum_params = self.detectors.cusum_params
        self.cusum = self.detectors.cusum
        # the model the twin started with (its calibration's): the alarm's residual is the smaller of the
        # current model's and this one's, so an evolution can quiet a fault it has learned, but a poor
        # evolution cannot raise an alarm that the nominal model would not (Twin._detect); the thrust test
        # reads its one-step residual
        self.base_model = model
        if self.cusum_params is not None:
            if self.cusum_params["source"] == "default" and not _SAID["cusum_uncalibrated"]:
                _SAID["cusum_uncalibrated"] = True  # once per process: replay builds two twins per flight
                logger.info("cusum_uncalibrated", h=self.cusum_params["h"],
                            reason="the checkpoint has no calibrated CUSUM threshold; `mdk-mav calibrate` "
                                   "on this vehicle's nominal flights sets one")
        elif ccfg.detector == "cusum" and not self.detectors.events_only:
            logger.warning("cusum_off", reason="no H-step term (credibility.horizon 1, replace mode or an "
                                               "older checkpoint): the WARNING runs on C (detector window)")
        self.envelope = EnvelopeCheck.for_model(model)  # the base model's training envelope, across swaps
        # credibility.versus_prior: the base model's kinematic prior, the reference C is bounded by
        self.prior = Prior.of(model) if getattr(ccfg, "versus_prior", "off") != "off" else None
        self.counters: dict = {"steps": 0, "rejected": 0, "time_below_s": 0.0, "reverted": 0, "kept": 0}
        self.swap = ModelSwap(model, ecfg.probation_s, self.counters)
        self.evolver = None
        if ecfg.enabled:
            self.evolver = Evolver(ecfg, self.counters, horizon=self.horizon,
                                   horizon_channels=horizon_state_channels(ccfg, self.n_motors))
        # what the twin tells the operator (twin/alerts.py); the daemon asks it about the link too
        meta = getattr(model, "meta", None) or {}
        self.alerts = AlertPolicy(cfg, label=str(meta.get("label") or "") if meta.get("generic") else "")
        self._swaps = 0  # evolved models swapped in so far (StepResult.evolutions)
        # which of the record's optional fields this twin produces (mdk_mav.record: Field.only)
        self.produces = {"horizon": self.horizon > 1, "combined": self.combined, **self.detectors.flags}
        self._rows = Rows(max(self.window + self.history, self.history + self.horizon), self.width)
        self._live = StreamPredictions(self.horizon)
        self._source: StreamPredictions | BatchPredictions = self._live
        self.reset()

    @property
    def model(self) -> Any:
        """The current model: ModelSwap replaces the reference (in the loop's thread) when an evolution is
        accepted or a probation reverts it."""
        return self.swap.model

    # ------------------------------------------------------------------------------------------ state
    def reset(self) -> None:
        """After a gap / new segment: empty the history and the credibility window (a probation is
        decided on the samples it has)."""
        self.swap.reset(self.meter)
        self._rows.reset()
        self.meter.reset()
        self._source.reset(self._rows)
        self._pred: tuple = NONE  # (one-step, H-step) predictions of the next sample
        self._ref: tuple = NONE  # ... by the base model, when an evolution replaced it (the CUSUM's)
        self._prior_pred: tuple = NONE  # ... by the kinematic prior (versus_prior)
        self._t_prev: float | None = None
        self._ground = False
        self._ground_reason: str | None = None  # the gate's label while on the ground side
        self._jump_left = 0  # samples until a window holds no position jump (no evolution before)
        # the gate's ground reference survives: a gap does not move the take-off point, but the speed
        # across a gap is unknown
        self.gate.forget_motion()
        self.envelope.reset()
        self.detectors.reset()  # evidence never joins across a gap or a new segment

    def rebuild(self, model: Any, cfg: Config) -> None:
        """Start over as the twin of another model (the daemon's switch to the generic twin when the link
        shows a vehicle its model cannot run): a fresh twin in this object, so every part that holds it
        keeps a valid reference. A running fine-tune is dropped with the old model."""
        if self.evolver is not None:
            self.evolver = None
        self.__init__(model, cfg)

    def close(self, timeout: float | None = None) -> None:
        """Wait for a background fine-tune (and swap it in) - for shutdown."""
        if self.evolver is not None:
            self.swap.accept(self.evolver.wait(timeout))

    # ------------------------------------------------------------------------------------------- step
    def step(self, t: float, x: np.ndarray, new_segment: bool = False, e: np.ndarray | None = None
             ) -> StepResult:
        """One sample through the loop (module docstring); the live entry point, and replay's too. ``e``:
        the sample's extra signals (mdk_mav.layout.EXTRA_FIELDS, NaN where missing), None without any."""
        before = tuple(self.counters.get(k, 0) for k in _EVENTS)
        evolved = self.evolver is not None and self.swap.accept(self.evolver.poll())
        x = np.asarray(x, dtype=float).reshape(-1)
        if e is not None and self.width > self.dim and x.shape == (self.dim,):  # the model reads extras
            x = np.concatenate([x, np.asarray(e, dtype=float).reshape(-1)])
        if self._as_row is not None and x.shape != (self.width,):  # the state (extras NaN) or + the 12 extras
            x = self._as_row(x[None])[0] if x.shape in ((self.dim,), (self.dim + layout.N_EXTRA,)) else x
        if x.shape != (self.width,):
            raise ValueError(f"step: the model is for {self.n_motors} motors, a state of {self.dim} values; "
                             f"got shape {x.shape}")
        if new_segment:
            self.reset()
            self.alerts.reset_episode()  # a gap is neither below nor above
        if not np.isfinite(x[: self.dim]).all():  # a missing extra is NaN: the model reads its mean
            # The sample grid is broken here; joining its neighbours would fake a dynamics step.
            self.counters["rejected"] += 1
            self.reset()
            return self._result(t, StepResult(t=float(t), triggered=False, evolved=evolved, below=False,
                                              ground=False, reverted=False,
                                              event=_event(self.counters, before)))
        self.counters["steps"] += 1
        y_hat, y_hat_h = self._pred
        ref = self._ref
        res, below, ground = self._score(t, x, y_hat, y_hat_h, self._prior_pred)
        env = self.envelope.update(t, x[: self.dim], judge=not ground, noise_ratio=self.meter.noise_ratio)
        if not ground:
            self.swap.score(self.meter, *self.gate.masked(x[: self.dim], y_hat, y_hat_h))
        self._rows.push(x)
        triggered, inline = self._maybe_trigger(t, res)
        reverted = self.swap.decide(t, self.meter)
        self._predict(t)
        v = self._detect(t, res, x[: self.dim], e, ground, y_hat, ref)  # the detectors read the state
        c, err, s = res if res is not None else (None, None, None)
        scored = res is not None
        alarm, stat = v.cusum_on, v.cusum_s
        r = StepResult(
            t=float(t), x=x[: self.dim], y_hat=y_hat, y_pred_next=self._pred[0], C=c, error=err, seq=s,
            triggered=triggered, evolved=evolved or inline, below=below, y_hat_h=y_hat_h,
            error_h=self.meter.last_error_h if scored and self.combined else None, ground=ground,
            reverted=reverted, event=_event(self.counters, before),
            excluded=self.gate.reason if ground else self.gate.partial, envelope=env, alarm=alarm, cusum=stat,
            alarm_level=None if stat is None else stat / float(self.cusum_params["h"]),
            sample_error=self.meter.last_sample_error if scored else None,
            sample_error_h=self.meter.last_sample_error_h if scored and self.horizon > 1 else None,
            thrust_alarm=v.thrust_on, thrust_evidence=v.thrust_evidence, event_alarm=v.event_on,
            event_evidence=v.event_evidence, finding=v.findings[0] if v.findings else None)
        return self._result(t, r, v.findings)

    def _result(self, t: float, r: StepResult, findings: tuple = ()) -> StepResult:
        """The step's evolution count and what the operator is told (the alert policy's decision)."""
        self._swaps += bool(r.evolved)
        r.evolutions = self._swaps
        a = r.alarm if r.alarm is not None else \
            (False if self.cusum is not None or self.detectors.events_only else None)
        r.alerts = tuple(self.alerts.update(float(t), r.C, r.event, r.envelope, a, findings))
        return r

    def _detect(self, t: float, res, x: np.ndarray, e, ground: bool, y_hat, ref: tuple):
        """The detectors on this sample (twin/detectors.py). The CUSUM's input is the H-step error / its
        validation mean; a sample without a verdict (no C, no H-step prediction yet) restarts it, as
        ``detector.cusum`` does with a NaN. After an evolution the errors are the base model's too
        (``ref``: its predictions of this sample): the CUSUM takes the smaller H-step error, bounded by
        the residual its threshold was calibrated on; the thrust test the base model's one-step residual."""
        eh = None
        if self.cusum is not None and res is not None:
            eh = self.meter.last_sample_error_h
            if eh is not None and ref[0] is not None and ref[1] is not None:
                eh = min(eh, float(self.meter.sample_errors(x, ref[0], ref[1])[1]))
        z = None if eh is None else eh / self.cusum_params["unit"]
        y_base = (ref[0] if ref[0] is not None else y_hat) if res is not None else None  # no verdict: none
        return self.detectors.update(float(t), x, e, z, res is not None, not ground, y_base)

    def _score(self, t: float, x: np.ndarray, y_hat: np.ndarray | None, y_hat_h: np.ndarray | None,
               prior: tuple = NONE):
        """(meter result or None, below gamma, on ground)."""
        x = x[: self.dim]  # the state: the gate and the meter read it from the end (the rows carry extras)
        ground = self.gate.update(x, None if self._t_prev is None else float(t - self._t_prev))
        if ground:
            if not self._ground:
                self.meter.reset()  # the window after the gate must not join samples across it
            self._ground = True
            self._ground_reason = self.gate.reason
            self._t_prev = t
            return None, False, True
        if self._ground:
            self.detectors.take_off(self._ground_reason)
            # Take-off: the history rows hold ground contact, which the model never trained on (train uses
            # airborne stretches only) - its predictions from them mispredict the climb, and one false
            # WARNING there grew the calibrated scales 1.4-2.1x (docs/CREDIBILITY.md "Ground gate"). The
            # history restarts here; scoring resumes once the model has an airborne history.
            self._ground = False
            self._rows.reset()
            self._source.reset(self._rows)
            self._t_prev = t
            return None, False, False
        if self.gate.partial is not None:  # a position jump / no x y: attitude only (credibility/ground)
            x, y_hat, y_hat_h, *prior = self.gate.masked(x, y_hat, y_hat_h, *prior)
            if self.gate.partial == "position_jump":
                self._jump_left = self.window + self.history  # no evolution on windows that hold a jump
        if self.horizon == 1 or self.combined:  # combined: the H-step term joins once its predictions exist
            res = self.meter.update(x, y_hat, y_hat_h, *prior) if y_hat is not None else None
        else:  # replace: scored once both predictions exist (the H-step one needs horizon - 1 more samples)
            res = (self.meter.update(x, y_hat, y_hat_h, *prior)
                   if y_hat is not None and y_hat_h is not None else None)
        below = res is not None and res[0] < self.gamma
        if below and self._t_prev is not None:
            self.counters["time_below_s"] += float(t - self._t_prev)
        self._t_prev = t
        return res, below, False

    def _maybe_trigger(self, t: float, res) -> tuple[bool, bool]:
        """(triggered, evolved inline)."""
        ev = self.evolver
        if self._jump_left > 0:
            self._jump_left -= 1
            return False, False
        if ev is None or res is None or not self.meter.full or not ev.due(t, res[0]):
            return False, False
        if self.swap.probation is not None:  # one evolution on trial at a time
            return False, False
        window = self._rows.last(self.window + self.history)
        r = ev.trigger(t, res[0], self.swap.model, window, sync=self._source.inline,
                       prepare=self._source.preparer(self._rows))
        return True, self.swap.accept(r)

    def _predict(self, t: float) -> None:
        """Step 5: the current model's predictions of the next sample, and the old one's in a probation."""
        sw, src = self.swap, self._source
        self._pred = src.next(sw.model, self._rows, sw.take_prepared())
        self._prior_pred = self._prior_next()
        p = sw.probation
        if p is not None:
            sw.start(t)
            p.pred = src.next(p.old, self._rows)
        base = self.base_model if self.cusum is not None and sw.model is not self.base_model else None
        if base is None:
            self._ref = NONE
        else:
            self._ref = p.pred if p is not None and p.old is base else src.next(base, self._rows)
        src.retain(*(m for m in (sw.model, p.old if p is not None else None, base) if m is not None))

    def _prior_next(self) -> tuple:
        """The kinematic prior's one-step and H-step predictions of the next sample (versus_prior), from
        the same rows the twin's predictions use (NONE while fewer are in, or without versus_prior)."""
        rows, p, d = self._rows, self.prior, self.dim
        if p is None or rows.n < max(2, self.history):
            return NONE
        last = rows.last(2)  # full rows: a measured prior reads the current sample's rates / velocity
        one = p.next(last[0], last[1])[:d]
        h = None
        if self.horizon > 1 and rows.n >= max(self.history, 2) + self.horizon - 1:
            w = rows.last(self.horizon + 1)  # the rollout started at the sample horizon - 1 rows back
            h = p.rollout(w[0], w[1], self.horizon)
        return one, h

    # ------------------------------------------------------------------------------------------ replay
    def run_segment(self, t: np.ndarray, X: np.ndarray, E: np.ndarray | None = None) -> dict:
        """One segment offline: ``step`` per sample with inline evolution and the predictions batched
        (``BatchPredictions``); the segment starts fresh. ``E``: the segment's extras (n, 12), None
        without. Returns the per-sample columns of the step results (mdk_mav.record: every kept field the
        twin produces)."""
        t = np.asarray(t, dtype=float)
        X = np.asarray(X, dtype=float)
        if E is not None and (np.ndim(E) != 2 or len(E) != len(X)):  # before it is stacked beside X
            raise ValueError(f"run_segment: E must be (n, extras) beside X, got {np.shape(E)}")
        if E is not None and self.width > self.dim and X.ndim == 2 and X.shape[1] == self.dim:
            X = np.hstack([X, np.asarray(E, dtype=float)])  # the model's rows: the state and its extras
        if self._as_row is not None and X.ndim == 2 and X.shape[1] in (self.dim, self.dim + layout.N_EXTRA) \
                and X.shape[1] != self.width:
            X = self._as_row(X)
        if X.ndim != 2 or X.shape[1] != self.width or len(t) != len(X):
            raise ValueError(f"run_segment: need t (n,) and X (n, {self.dim}), got {t.shape} and {X.shape}")
        n = len(X)
        out = record.columns(n, self.dim, self.produces)
        out["t"][:] = t
        if self.evolver is not None:
            self.swap.accept(self.evolver.wait())
        self._source = src = BatchPredictions(X, self.horizon, self.dim)
        try:
            for k in range(n):
                src.k = k
                record.store(out, k, self.step(t[k], X[k], k == 0, None if E is None else E[k]))
        finally:
            self._source = self._live
            self.reset()  # the next segment starts fresh anyway; a probation is decided here
        return out
